"""Trial-batched lockstep (team/batch.py): K worlds per tick give every trial exactly the
headless engine's episodes and Q-tables; K = 1 layouts are today's."""

import random

import numpy as np
import pytest

from boxpush_ros.core.params import ALGORITHMS, ModelParams
from boxpush_ros.core.trials import run_comparison
from boxpush_ros.team import batch_kernel as K
from boxpush_ros.team import protocol as P
from boxpush_ros.team.batch import BatchLoopback, BatchWorldSim
from test_readings import LEVELS

SHORT = ModelParams().with_overrides(dict(episodes=3, max_iterations=60))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_batched_team_equals_the_engine_per_trial(algorithm):
    k = 3
    world, learners, finals = BatchLoopback(SHORT, algorithm, k).run()
    assert world.done and all(l.done for l in learners)
    ref = run_comparison(SHORT, [algorithm], k, 0)
    got = sorted((e["trial"], e["episode"], e["iterations"], e["return"])
                 for w in world.worlds for e in w.episodes_done)
    assert np.array_equal(np.array([g[2] for g in got]).reshape(k, -1), ref.episodes["iterations"])
    assert np.array_equal(np.array([g[3] for g in got]).reshape(k, -1), ref.episodes["return"])
    spec = world.spec
    for trial in range(k):
        for i in range(spec.n_robots):
            assert np.array_equal(finals[(i, trial)], ref.q_tables[trial, spec.table_of_robot[i]])
    assert not any(l.dropped for l in learners)


def test_batched_layout_header():
    step = P.step_layout(3)
    assert P.batched_layout(step, 1) == step            # K = 1: today's record
    assert P.batched_step_layout(3, 1) == step and P.batched_step_row(3, 1) == P.step_length(3)
    assert P.batch_size(step) == 1 and P.batch_size(P.DELTA_LAYOUT) == 1
    four = P.batched_step_layout(3, 4)
    # K > 1: each row is the single-trial record, then the robots' actions
    assert four[0] == (P.TRIALS_LABEL, 4, 4 * (P.step_length(3) + 3))
    assert four[1:] == step + [(P.ACTIONS_LABEL, 3, 1)]
    assert P.batch_size(four) == 4 and P.record_length(four[1:]) == P.step_length(3) + 3
    world = BatchWorldSim(SHORT, "cooperative", 4)
    assert world.layout == four and len(world.record()) == 4 * (P.step_length(3) + 3)
    one = BatchWorldSim(SHORT, "shared", 1)             # K = 1 stays today's protocol
    assert one.layout == step and len(one.record()) == P.step_length(3)
    with pytest.raises(P.MessageError):
        P.batch_rows([0.0] * 5, 2, 3, "x")


def _columns_by_label(layout, label):
    """(offset, size) of the dim ``label`` within a row, read from layout.dim alone as a
    third-party reader would: dim[0] the trials, dim[1] the fields (size values), each
    later dim size x stride values."""
    assert layout[0][0] == P.TRIALS_LABEL
    offset = layout[1][1]
    for name, size, stride in layout[2:]:
        if name == label:
            return offset, size
        offset += size * stride
    raise AssertionError(f"no {label} dim")


@pytest.mark.parametrize("algorithm", ["shared", "cooperative", "separate"])
def test_batched_record_names_and_carries_the_actions_the_learners_sent(algorithm):
    """Each row of a K > 1 step record carries, in the dim labelled "actions", every
    robot's action in the move that led to it: the action its batched command sent for
    the row's previous tick, NO_ACTION where it did not act (another's turn, an episode's
    first record, a finished row)."""
    k, n = 3, 3
    records, sent = [], {}

    class Watch(BatchLoopback):
        def publish_record(self, data):
            records.append(np.array(data).reshape(k, -1))
            super().publish_record(data)

        def on_command(self, robot, rows):
            for j, row in enumerate(rows):
                if row[3] != P.NO_ACTION:
                    sent[(j, P.stamp_ns(row[0], row[1]), robot)] = int(row[3])
            super().on_command(robot, rows)
    team = Watch(SHORT, algorithm, k)
    team.run()
    at, size = _columns_by_label(team.world.layout, P.ACTIONS_LABEL)
    assert size == n and records[0].shape[1] == at + n
    f = {name: i for i, name in enumerate(P.STEP_FIELDS)}
    previous, checked, acted = {}, 0, 0
    for rec in records:
        for j, row in enumerate(rec):
            stamp = P.stamp_ns(row[f["stamp_sec"]], row[f["stamp_nanosec"]])
            before = previous.get(j)
            for r in range(n):
                want = P.NO_ACTION
                if before is not None and row[f["step"]] > 0 and not row[f["done"]]:
                    want = sent.get((j, before, r), P.NO_ACTION)
                assert row[at + r] == want, (j, int(row[f["tick"]]), r)
                checked += 1
                acted += want != P.NO_ACTION
            previous[j] = stamp
    assert acted == len(sent) > 0 and checked > acted


def test_batched_shared_replica_takes_no_peer_deltas_and_equals_the_engine():
    """K > 1 shared: each learner applies every robot's transition from the step records
    (the robots' states from their ranges, their actions, the reward), so it reads no
    peer's delta and waits for nobody; every trial still equals train's.  K = 1 keeps
    today's protocol: the peers' deltas."""
    delivered = {1: 0, 3: 0}

    def count(k):
        def tamper(dest, kind, src, data):
            delivered[k] += kind == "delta"
        return tamper
    for k in (3, 1):
        world, learners, _ = assert_batched_equals_engine(SHORT, "shared", k, tamper=count(k),
                                                          interleave=random.Random(k))
        assert [l.peers for l in learners] == ([[], [], []] if k > 1
                                               else [[1, 2], [0, 2], [0, 1]])
        assert not any(l.dropped for l in learners)
    assert delivered[3] == 0 and delivered[1] > 0


def test_finished_worlds_stay_as_idle_rows():
    """Trials end at different ticks; a finished world keeps its row (done = 1) while
    the others run on, and every trial still equals the engine's."""
    params = ModelParams().with_overrides(dict(episodes=3, max_iterations=200))
    ref = run_comparison(params, ["single"], 2, 0)
    assert len(set(ref.episodes["iterations"].sum(axis=1))) == 2   # trials of unequal length
    seen = []

    class Watch(BatchLoopback):
        def publish_record(self, data):
            seen.append(P.batch_rows(data, 2, self.world.row_length, "step"))
            super().publish_record(data)
    world, _, _ = Watch(params, "single", 2).run()
    done = P.STEP_FIELDS.index("done")
    flags = [tuple(r[done] for r in rows) for rows in seen]
    assert (1.0, 0.0) in flags and flags[-1] == (1.0, 1.0)   # trial 0 idles, trial 1 runs
    assert world.worlds[0].tick < world.worlds[1].tick == world.tick
    got = np.array([[e["iterations"] for e in w.episodes_done] for w in world.worlds])
    assert np.array_equal(got, ref.episodes["iterations"])


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["cooperative", "shared"])
def test_batched_team_over_dds_equals_the_engine(algorithm):
    """K = 3 trials per tick through real DDS (one process), every episode as train's.
    The graph while it runs: a cooperative learner reads its peers' q_delta topics, a
    K > 1 shared one none (it takes the transitions from the step records)."""
    from rclpy.node import Node

    from boxpush_ros.nodes.launch import run_team_in_process
    readers = {i: set() for i in range(3)}

    def watch(context):
        node = Node("graph_watch", context=context)

        def look():
            for i in range(3):
                readers[i].add(node.count_subscribers(P.robot_topic(i, "q_delta")))
        node.create_timer(0.05, look)
        return node
    run = run_team_in_process(SHORT, algorithm, trials=3, timeout=180, batch=True,
                              extra_nodes=[watch])
    most = {i: max(seen) for i, seen in readers.items()}   # seen while the team ran
    assert most == {i: 0 if algorithm == "shared" else 2 for i in range(3)}, readers
    ref = run_comparison(SHORT, [algorithm], 3, 0)
    got = sorted(run.episodes, key=lambda e: (e["trial"], e["episode"]))
    assert np.array_equal(np.array([e["iterations"] for e in got]).reshape(3, -1),
                          ref.episodes["iterations"])
    assert np.array_equal(np.array([e["return"] for e in got]).reshape(3, -1),
                          ref.episodes["return"])


def _cli(args, env, timeout=600):
    import subprocess
    import sys
    return subprocess.run([sys.executable, "-m", "boxpush_ros", *args], env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("where", ["processes", "in-process"])
def test_experiment_batches_its_trials_and_equals_train(tmp_path, ros_env, where):
    """experiment --trials 3 runs each algorithm's 3 trials in one team (K = 3 per tick;
    forked node processes, or every node in one process) and writes train's episodes.csv
    byte for byte, for every algorithm."""
    import json
    base = ["--algorithm", "all", "--trials", "3", "--episodes", "2", "--max-iterations", "40",
            "--quiet"]
    exp = _cli(["experiment", *base, *(["--in-process"] if where == "in-process" else []),
                "--out", str(tmp_path / "ros")], ros_env)
    assert exp.returncode == 0, exp.stderr[-2000:]
    assert json.loads((tmp_path / "ros" / "run.json").read_text())["trials_per_tick"] == 3
    tr = _cli(["train", *base, "--out", str(tmp_path / "headless")], ros_env)
    assert tr.returncode == 0, tr.stderr[-2000:]
    assert (tmp_path / "ros" / "episodes.csv").read_bytes() == \
        (tmp_path / "headless" / "episodes.csv").read_bytes()


@pytest.mark.ros
@pytest.mark.slow
def test_batched_experiment_records_with_executables_and_analyze_reads_it(tmp_path, ros_env):
    """BOXPUSH_SPAWN=exec: the team runs as the batch_learner / batch_world_sim
    executables (ros2 run's programs); experiment --record writes one bag per algorithm
    whose table is episodes.csv, and analyze works on the bags."""
    import json
    from boxpush_ros.analysis.bagdata import load_bag
    from boxpush_ros.results import write_episodes_csv
    out = tmp_path / "ros"
    exp = _cli(["experiment", "--algorithm", "single,shared", "--trials", "3", "--episodes", "2",
                "--max-iterations", "40", "--quiet", "--record", "--out", str(out)],
               dict(ros_env, BOXPUSH_SPAWN="exec"))
    assert exp.returncode == 0, exp.stderr[-2000:]
    assert json.loads((out / "run.json").read_text())["trials_per_tick"] == 3
    logs = sorted(p.name for p in (out / "logs" / "shared").iterdir())
    assert logs == ["batch_learner_0.log", "batch_learner_1.log", "batch_learner_2.log",
                    "batch_world_sim_3.log"]
    for alg in ("single", "shared"):
        run = load_bag(out / "bags" / alg)
        assert run.trials_per_tick == 3 and run.warnings == []
        write_episodes_csv(tmp_path / f"{alg}.csv", run.table)
    csv = (out / "episodes.csv").read_text().splitlines()
    assert csv[0] + "\n" + "\n".join(
        line for alg in ("single", "shared")
        for line in (tmp_path / f"{alg}.csv").read_text().splitlines()[1:]) == "\n".join(csv)
    an = _cli(["analyze", str(out / "bags"), "--out", str(tmp_path / "analysis")], ros_env)
    assert an.returncode == 0, an.stderr[-2000:]
    assert any((tmp_path / "analysis").iterdir())


@pytest.mark.parametrize("args, batch", [
    (["--trials", "3"], True),
    (["--trials", "3", "--batch"], True),
    (["--trials", "3", "--no-batch"], False),
    (["--trials", "1"], False),
    (["--trials", "3", "--respawn", "0"], True),
    (["--trials", "3", "--respawn", "2"], True),     # batched recovery: the learners
    (["--trials", "3", "--batch", "--respawn", "1"], True),
    (["--trials", "1", "--respawn", "2"], False),
])
def test_experiment_chooses_the_batched_team_unless_told(args, batch, capsys):
    from boxpush_ros.cli.experiment import build_parser, choose_batch
    assert choose_batch(build_parser().parse_args(args)) is batch
    assert capsys.readouterr().err == ""


@pytest.mark.ros
@pytest.mark.slow
def test_batched_team_reports_its_drops_on_status():
    """The batch nodes' final /boxpush/status reports reach the team run (all zero)."""
    from boxpush_ros.nodes.launch import run_team_in_process
    run = run_team_in_process(SHORT, "separate", trials=2, timeout=180, batch=True)
    assert set(run.dropped) == {"world_sim", "learner_0", "learner_1", "learner_2"}
    assert not any(run.dropped.values())


def _recorded_batch(tmp_path, algorithm, k, **extra):
    """A K-trial batched team that records (one process), its bag and the engine's run."""
    from boxpush_ros.cli.experiment import bag_metadata
    from boxpush_ros.nodes.launch import run_team_in_process
    bag = tmp_path / "bag"
    run = run_team_in_process(SHORT, algorithm, trials=k, timeout=180, batch=True, world_extra={
        "record": str(bag), "record_metadata": bag_metadata(SHORT, algorithm, k, 0), **extra})
    return run, bag, run_comparison(SHORT, [algorithm], k, 0, record_paths=True)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["single", "cooperative"])
def test_batched_world_records_one_bag_that_analysis_reads(tmp_path, algorithm):
    """record:= on the batched world: one bag whose table is train's episodes.csv byte for
    byte, with every (trial, episode)'s path, each trial's obstacles and final Q-tables;
    the step records carry the "trials" dim, the commands and the deltas are in it with
    record_commands and record_deltas (cooperative here; single's bag, as by default, has
    neither)."""
    from boxpush_ros.analysis.bagdata import load_bag
    from boxpush_ros.bag import BagReader
    from boxpush_ros.core.algorithms import get_spec
    from boxpush_ros.core.trials import trial_seeds
    from boxpush_ros.core.world import generate_obstacles
    from boxpush_ros.results import table_from_batch, write_episodes_csv
    k = 3
    deltas = algorithm == "cooperative"
    run, bag, ref = _recorded_batch(tmp_path, algorithm, k, record_tables="all",
                                    record_deltas=deltas, record_commands=deltas)
    data = load_bag(bag)
    assert data.trials_per_tick == k and data.algorithm == algorithm and data.warnings == []
    write_episodes_csv(tmp_path / "bag.csv", data.table)
    write_episodes_csv(tmp_path / "train.csv", table_from_batch(ref, list(range(k))))
    assert (tmp_path / "bag.csv").read_bytes() == (tmp_path / "train.csv").read_bytes()
    steps = ref.episodes["iterations"]        # box moves (iteration_unit=move)
    assert sorted(data.paths) == [(t, e) for t in range(k) for e in range(steps.shape[1])]
    for (t, e), path in data.paths.items():
        want = ref.paths[t, e, :path.shape[0]]
        assert path.shape[0] == steps[t, e] + 1
        assert np.array_equal(path[:, :2], want[:, :2])
        assert np.allclose(path[:, 2], want[:, 2])
    spec = get_spec(algorithm)
    for t in range(k):
        assert np.array_equal(data.obstacles[t], generate_obstacles(SHORT, trial_seeds(0, t)[0]))
        for i in range(spec.n_robots):
            assert np.array_equal(data.trial_q_tables[(i, t)], ref.q_tables[t, spec.table_of_robot[i]])
    counts = {topic.name: topic.count for topic in BagReader(str(bag)).topics}
    assert counts[P.STEP_TOPIC] == run.ticks + 1       # the first record, then one per tick
    assert counts[P.EPISODE_TOPIC] == k * (SHORT.episodes + 1)
    for i in range(spec.n_robots):
        assert counts[P.robot_topic(i, "q_table")] == k * (SHORT.episodes + 1)
        assert (counts.get(P.robot_topic(i, "cmd_batch"), 0) > 0) == deltas
        assert (counts.get(P.robot_topic(i, "q_delta"), 0) > 0) == deltas
    assert not any(run.dropped.values())


@pytest.mark.ros
@pytest.mark.slow
def test_batched_bag_keeps_the_snapshots_record_tables_says(tmp_path):
    """By default (record_tables=last) each trial's final snapshot only."""
    from boxpush_ros.analysis.bagdata import load_bag
    from boxpush_ros.bag import BagReader
    run, bag, ref = _recorded_batch(tmp_path, "separate", 2)
    counts = {topic.name: topic.count for topic in BagReader(str(bag)).topics}
    assert all(counts[P.robot_topic(i, "q_table")] == 2 for i in range(3))
    data = load_bag(bag)
    for (i, t), table in data.trial_q_tables.items():
        assert np.array_equal(table, ref.q_tables[t, i])
    assert sorted(data.trial_q_tables) == [(i, t) for i in range(3) for t in range(2)]


def assert_batched_equals_engine(params, algorithm, k, loopback=BatchLoopback, **options):
    world, learners, finals = loopback(params, algorithm, k, **options).run()
    assert world.done and all(l.done for l in learners)
    ref = run_comparison(params, [algorithm], k, 0)
    got = {f: np.array([[e[f] for e in w.episodes_done] for w in world.worlds])
           for f in ("iterations", "rounds", "return", "reached_goal", "collisions")}
    for f, values in got.items():
        np.testing.assert_array_equal(values, ref.episodes[f], err_msg=f)
    for trial in range(k):
        for i in range(world.spec.n_robots):
            np.testing.assert_array_equal(finals[(i, trial)],
                                          ref.q_tables[trial, world.spec.table_of_robot[i]])
    return world, learners, ref


# the readings (test_readings.LEVELS) and the other model switches a learner reads
READINGS = [("cooperative", levels) for levels in LEVELS] + [
    ("cooperative", dict(coop_schedule="joint", coop_pool="own_pair",
                         coop_reset_each_episode="false")),
    ("cooperative", dict(coop_schedule="turns", coop_pool="own_pair",
                         coop_reset_each_episode="false", terminal_at_goal="false")),
    ("shared", dict(combine="sum")), ("separate", dict(combine="sum")),
    ("single", dict(terminal_at_goal="false", eval_learn="true")),
    ("shared", dict(iteration_unit="round", terminal_at_goal="false"))]


@pytest.mark.parametrize("algorithm, levels", READINGS,
                         ids=lambda v: v if isinstance(v, str)
                         else ",".join(f"{k}={x}" for k, x in v.items()))
def test_batched_team_equals_the_engine_at_every_reading(algorithm, levels):
    """Every reading of the paper (iteration_unit, coop_pool, coop_schedule,
    coop_reset_each_episode, combine, terminal_at_goal, ...) through the batched
    learners, messages interleaved at random: each trial is train's."""
    params = ModelParams().with_overrides(dict(episodes=3, max_iterations=60, **levels))
    assert_batched_equals_engine(params, algorithm, 3, interleave=random.Random(5))


@pytest.mark.parametrize("algorithm, k", [("cooperative", 3), ("shared", 1), ("shared", 3)])
def test_batched_learners_drop_duplicates_and_strays(algorithm, k):
    """Every message delivered twice, a peer's delta also on the wrong topic, and one
    with a stranger's identity: dropped and counted, and every trial is still train's.
    A K > 1 shared replica (no deltas) gets each step record also with an action out of
    range: malformed."""
    actions = P.batched_step_row(3, k) - 3

    def tamper(dest, kind, src, data):
        extra = [(dest, kind, src, data)]                   # a duplicate
        if kind == "step" and k > 1:
            bad = np.array(data, dtype=np.float64).reshape(k, -1)
            bad[:, actions + 1] = 6.0
            extra.append((dest, kind, src, bad.ravel()))
        if kind == "delta":
            wrong = (src + 1) % 3
            if wrong != dest:
                extra.append((dest, kind, wrong, data))     # on another robot's topic
            stranger = np.array(data, dtype=np.float64).reshape(k, -1)
            stranger[:, P.DELTA_FIELDS.index("sender")] += 1.0
            extra.append((dest, kind, src, stranger.ravel()))
        return extra

    _world, learners, _ref = assert_batched_equals_engine(
        SHORT, algorithm, k, interleave=random.Random(2), tamper=tamper)
    total = {}
    for l in learners:
        for reason, n in l.dropped.items():
            total[reason] = total.get(reason, 0) + n
    assert total.get("duplicate", 0) > 0
    if algorithm == "shared" and k > 1:
        # (its rows never wait: a record is taken at once, so a copy delivered after it is
        # stale, one delivered before it is taken a duplicate)
        assert total.get("malformed", 0) > 0 and set(total) <= {"duplicate", "stale",
                                                                 "malformed"}
    else:
        assert total.get("foreign", 0) > 0 and set(total) <= {"duplicate", "stale", "foreign"}


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_a_replayed_episode_takes_its_rows_back_to_the_episode_start(algorithm):
    """Recovery per row: world 1 replays its current episode from its start (at a later
    tick) while the others run on; each learner's row 1 returns to the memory it kept
    at that episode's start, the abandoned attempt's deltas are dropped, and every
    trial still equals train's."""
    class Replay(BatchLoopback):
        records = 0

        def publish_record(self, data):
            self.records += 1
            w = self.world.worlds[1]
            if self.records == 100 and not w.done and not w.over:
                assert w.episode >= 1 and self.world.w.ints[1, K.W_STEP] > 0
                self.world.rewind_row(1, w.episode, w.tick + 50)
                data = self.world.record()
            super().publish_record(data)

    world, learners, _ref = assert_batched_equals_engine(SHORT, algorithm, 3, loopback=Replay)
    assert all(l.rows.ints[1, K.REWINDS] == 1 for l in learners)
    assert all(l.rows.ints[0, K.REWINDS] == 0 for l in learners)
