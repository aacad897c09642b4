"""Trial-batched lockstep (team/batch.py): K worlds per tick give every trial exactly the
headless engine's episodes and Q-tables; K = 1 layouts are today's."""

import numpy as np
import pytest

from boxpush_ros.core.params import ALGORITHMS, ModelParams
from boxpush_ros.core.trials import run_comparison
from boxpush_ros.team import protocol as P
from boxpush_ros.team.batch import BatchLoopback, BatchWorldSim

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
    assert not any(c.dropped for l in learners for c in l.cores)


def test_batched_layout_header():
    step = P.step_layout(3)
    assert P.batched_layout(step, 1) == step            # K = 1: today's record
    assert P.batch_size(step) == 1 and P.batch_size(P.DELTA_LAYOUT) == 1
    four = P.batched_layout(step, 4)
    assert four[0] == (P.TRIALS_LABEL, 4, 4 * P.step_length(3)) and four[1:] == step
    assert P.batch_size(four) == 4
    world = BatchWorldSim(SHORT, "cooperative", 4)
    assert world.layout == four and len(world.record()) == 4 * P.step_length(3)
    with pytest.raises(P.MessageError):
        P.batch_rows([0.0] * 5, 2, 3, "x")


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
    """K = 3 trials per tick through real DDS (one process), every episode as train's."""
    from boxpush_ros.nodes.launch import run_team_in_process
    run = run_team_in_process(SHORT, algorithm, trials=3, timeout=180, batch=True)
    ref = run_comparison(SHORT, [algorithm], 3, 0)
    got = sorted(run.episodes, key=lambda e: (e["trial"], e["episode"]))
    assert np.array_equal(np.array([e["iterations"] for e in got]).reshape(3, -1),
                          ref.episodes["iterations"])
    assert np.array_equal(np.array([e["return"] for e in got]).reshape(3, -1),
                          ref.episodes["return"])


@pytest.mark.ros
@pytest.mark.slow
def test_batched_experiment_csv_equals_train_across_processes(tmp_path, ros_env):
    """experiment --batch (forked node processes, one team per algorithm, K = 3 per
    tick) writes train's episodes.csv byte for byte."""
    import subprocess
    import sys
    base = ["--algorithm", "single,cooperative", "--trials", "3", "--episodes", "2",
            "--max-iterations", "40", "--quiet"]
    exp = subprocess.run([sys.executable, "-m", "boxpush_ros", "experiment", *base, "--batch",
                          "--out", str(tmp_path / "ros")], env=ros_env, capture_output=True,
                         text=True, timeout=300)
    assert exp.returncode == 0, exp.stderr[-2000:]
    tr = subprocess.run([sys.executable, "-m", "boxpush_ros", "train", *base,
                         "--out", str(tmp_path / "headless")], env=ros_env, capture_output=True,
                        text=True, timeout=300)
    assert tr.returncode == 0, tr.stderr[-2000:]
    assert (tmp_path / "ros" / "episodes.csv").read_bytes() == \
        (tmp_path / "headless" / "episodes.csv").read_bytes()


@pytest.mark.ros
@pytest.mark.slow
def test_batched_team_reports_its_drops_on_status():
    """The batch nodes' final /boxpush/status reports reach the team run (all zero)."""
    from boxpush_ros.nodes.launch import run_team_in_process
    run = run_team_in_process(SHORT, "separate", trials=2, timeout=180, batch=True)
    assert set(run.dropped) == {"world_sim", "learner_0", "learner_1", "learner_2"}
    assert not any(run.dropped.values())
