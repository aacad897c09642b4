"""Fault tolerance (msg_docs/recovery.md): a team that loses a member recovers exactly,
or stops within a bounded time with a clear reason and everything completed kept.

Every team runs as separate processes (world_sim and one learner each, as ``ros2 run``
starts them) on a leased ROS domain; faults are injected from the launcher's loop
(``run_team_processes(fault=...)``).  Each recovery test checks that the episodes and
the final Q-tables equal the headless engine's (``train``).
"""

import glob
import os
import signal
import time

import random

import numpy as np
import pytest
import yaml

from boxpush_ros.core.params import ModelParams
from boxpush_ros.nodes.launch import Team, run_team_processes, team_commands
from boxpush_ros.team.learner import LearnerCore, introduce, snapshot_gap
from boxpush_ros.team.loopback import Loopback, Stalled
from boxpush_ros.team.world_sim import WorldSim
from test_parallel_teams import assert_csv_equals_train
from test_ros_team import assert_matches_engine

SHORT = ModelParams().with_overrides(dict(episodes=3, max_iterations=250))
# a crash in episode 0 or 1 and its replay need no third training episode
SHORTER = SHORT.with_overrides(dict(episodes=2))



class CrashingLoopback(Loopback):
    """The team in memory (no DDS), with one crash at tick ``at`` (or once ``at(world)``
    is true): learner ``victim`` (a new LearnerCore, a new identity; the world hands it
    its last snapshot on ``restore`` and replays) or, with victim None, the world (a new
    WorldSim resumes from the learners' progress).  Messages in flight to the crashed
    member are lost; those from a dead world still arrive.

    ``resent_first``: the new learner first gets the world's last 2N + 2 step records (a
    waiting world re-sent them after the new learner's reader matched, before it saw its
    ``ready``).  ``lost_snapshot``: the world never got the victim's last snapshot (it
    was killed before the snapshot reached the world), so it hands back an older one, or
    none and replays the trial's first episode."""

    def __init__(self, params, algorithm, victim, at, resent_first=False, lost_snapshot=False,
                 **kw):
        super().__init__(params, algorithm, **kw)
        self.victim, self.at, self.crashed = victim, at, False
        self.resent_first, self.lost_snapshot = resent_first, lost_snapshot
        self.kept = {}      # the world's copy of each robot's last snapshot
        self.older = {}     # and the one before it (what it holds when the last is lost)

    def on_snapshot(self, robot, snapshot):
        super().on_snapshot(robot, snapshot)
        if robot in self.kept:
            self.older[robot] = self.kept[robot]
        self.kept[robot] = snapshot

    def on_command(self, robot, cmd):
        if cmd.stamp_ns != self.world.tick * self.world.tick_ns:
            return      # an answer to an abandoned attempt: the world drops it as stale
        super().on_command(robot, cmd)
        due = self.at(self.world) if callable(self.at) else self.world.tick >= self.at
        if not self.crashed and due:
            self.crashed = True
            self.crash()

    def crash(self):
        w = self.world
        if self.victim is None:
            new = WorldSim(w.params, w.algorithm, trials=w.trials, base_seed=w.base_seed)
            new.episodes_done = w.episodes_done     # summaries already out stay out
            trial, episode, tick = new.resume_point([l.progress() for l in self.learners])
            new.rewind_to(trial, episode, tick)
            self.world = new
        else:
            k = self.victim
            self.queue = [m for m in self.queue if m[0] != k]
            old = self.learners[k]
            fresh = LearnerCore(old.params, old.algorithm, k, old.base_seed)
            self.learners[k] = fresh
            introduce(self.learners)
            if self.resent_first:
                for stamp, record in self.recent:
                    self.send(k, "step", (stamp, record))
            kept = self.older.get(k) if self.lost_snapshot else self.kept.get(k)
            target = (w.first_trial, 0) if kept is None else \
                w.episode_after(int(kept.header["trial"]), int(kept.header["episode"]))
            gap = snapshot_gap(w.params, w.algorithm, target[1])
            if gap:     # the world stops with this reason (nodes/world_sim.py)
                raise Refused(gap)
            if kept is not None:    # on restore: it may arrive after the step records
                self.send(k, "restore", (None, kept))
            w.rewind_to(*target, w.tick + 1)
            self.recent.clear()     # the abandoned attempt's records (as the node does)
        self.publish_observation(self.world.observation())


class Refused(Exception):
    """A restarted learner cannot rejoin exactly (``snapshot_gap``)."""


READINGS = {"shared": {}, "cooperative": {}, "own_pair": {"coop_pool": "own_pair"},
            "no_reset": {"coop_reset_each_episode": False}}


@pytest.mark.parametrize("reading", list(READINGS))
@pytest.mark.parametrize("victim, at", [(2, 100), (1, 252)] + [
    pytest.param(*case, marks=pytest.mark.slow)      # the full suite's part of the matrix
    for case in ((0, 251), (None, 252), (None, 600))])
def test_in_memory_crash_and_replay_equal_the_engine(reading, victim, at):
    """The recovery rules alone: any crash tick (mid-episode, at the boundary), any
    member, interleaved delivery; the run equals the engine's.  Under the readings whose
    learners carry more than a snapshot from episode to episode (own_pair, no per-episode
    reset), a learner restarted in a trial's later episode is refused with the reason;
    everything else recovers exactly."""
    algorithm = "shared" if reading == "shared" else "cooperative"
    params = SHORT.with_overrides(READINGS[reading])
    team = CrashingLoopback(params, algorithm, victim, at, interleave=random.Random(at))
    try:
        world, learners, finals = team.run()
    except Refused as e:
        assert reading in ("own_pair", "no_reset") and victim is not None and at > 250
        assert "which a snapshot does not hold" in str(e)
        return
    assert team.crashed
    _assert_equals_engine(params, algorithm, world, finals)


def _assert_equals_engine(params, algorithm, world, finals):
    """The last version of each episode and the final tables are the engine's."""
    from boxpush_ros.core.trials import run_comparison
    ref = run_comparison(params, [algorithm], 1, 0)
    done = {(e["trial"], e["episode"]): e for e in world.episodes_done}   # last version
    got = [done[k] for k in sorted(done)]
    assert np.array_equal([e["iterations"] for e in got], ref.episodes["iterations"].ravel())
    assert np.array_equal([e["return"] for e in got], ref.episodes["return"].ravel())
    for i in range(world.spec.n_robots):
        assert np.array_equal(finals[i], ref.q_tables[0, world.spec.table_of_robot[i]])


def _after_first_episode(world):
    """Crash point: the world is at step 1 of episode 1, so its last 2N + 2 step records
    hold the end of episode 0 and the start of episode 1 (as in the CI failure: ticks 251
    and 252 buffered by the respawned learner)."""
    return len(world.episodes_done) >= 1 and world.step_index >= 1


def _restart_given_resent_records(params, algorithm, at, lost, seed):
    """A learner (2, or 1 of separate) restarted at ``at`` that first gets the world's
    re-sent records (``lost``: the world lacks its last snapshot), delivery interleaved by
    ``seed``; checked equal to the engine: (team, learners)."""
    team = CrashingLoopback(params, algorithm, 2 if algorithm != "separate" else 1, at,
                            resent_first=True, lost_snapshot=lost,
                            interleave=random.Random(seed))
    world, learners, finals = team.run()
    assert team.crashed
    _assert_equals_engine(params, algorithm, world, finals)
    return team, learners


@pytest.mark.parametrize("algorithm", ["shared", "cooperative", "separate"])
@pytest.mark.parametrize("at, lost", [
    pytest.param(_after_first_episode, True, id="ep1-no-snapshot"),   # the race of CI's failure
    # the full suite's part of the matrix
    pytest.param(_after_first_episode, False, id="ep1-snapshot", marks=pytest.mark.slow),
    pytest.param(100, True, id="mid-ep0", marks=pytest.mark.slow),
    pytest.param(2, True, id="ep0-start", marks=pytest.mark.slow)])
def test_restarted_learner_that_first_gets_resent_records_rejoins(algorithm, at, lost):
    """The learner-restart race of CI (msg_docs/recovery.md): a respawned learner first
    receives records the waiting world re-sent before it saw the new learner's ready
    (old stamps: the end of episode 0, the start of episode 1), then the replay.  With no
    snapshot of the victim the world replays episode 0 and hands nothing back; the old
    start of episode 1 must not make the new learner wait, in front of the replay, for a
    restore that never comes.  With a snapshot (handed back on restore, possibly after
    the records) it rejoins at episode 1.  Each run (two interleaved delivery orders)
    equals the engine; without the rule (``LearnerCore._drop_superseded``) the first
    case stalls in every algorithm."""
    for seed in range(2):
        team, learners = _restart_given_resent_records(SHORTER, algorithm, at, lost, seed)
        victim = learners[team.victim]
        # the re-sent records were there: dropped, or taken and then rewound
        assert victim.dropped["before_start"] + victim.rewinds > 0


# Episodes shorter than the world's re-send window (2N + 2 records: a small cap), so that
# the records a waiting world re-sent to the new learner hold episode starts, even a
# trial's first; (algorithm, max_iterations, crash tick, lost_snapshot, delivery seed)
SHORT_EPISODES = [("shared", 3, 6, False, 0), ("shared", 4, 7, False, 0),
                  ("cooperative", 4, 9, True, 0), ("cooperative", 3, 7, True, 0),
                  ("cooperative", 1, 3, False, 1), ("separate", 2, 5, True, 0),
                  ("separate", 4, 9, True, 1)]


@pytest.mark.parametrize("algorithm, cap, at, lost, seed", SHORT_EPISODES)
def test_new_learner_that_began_on_resent_records_follows_the_replay(algorithm, cap, at,
                                                                     lost, seed):
    """A fresh learner (K = 1) takes an old re-sent episode start (a trial's first: a fresh
    learner can begin there) and goes on through the re-sent records before the replay
    comes (msg_docs/recovery.md, "A learner restarts", 3).  The replay is then an episode
    it did not keep the start of: the one after the snapshot the world hands back (which
    came after it had begun), or one before its own (the world holds no snapshot and
    replays the trial's first episode, the peers went on too).  It begins the replay from
    the hand-back, or from the memory it was created with (``LearnerCore._beginning``)
    and the run equals the engine's.  Before, the first four cases stalled (the
    hand-back was ignored, the learner waited for a tick the replay skipped), the others
    went on with the wrong memory and differed from the engine."""
    params = ModelParams().with_overrides(dict(episodes=4, max_iterations=cap))
    _team, learners = _restart_given_resent_records(params, algorithm, at, lost, seed)
    assert sum(l.rewinds for l in learners) >= 1


def test_a_replay_no_learner_can_return_to_is_not_followed():
    """The world replays an episode two before the peers' (it holds only an old snapshot
    of the restarted learner: its last one lost, the peers a whole episode further): they
    keep no start of it and nothing they can begin it from, so they do not go on with the
    wrong memory (they did before, and the run differed from the engine); the team stops,
    each learner saying what it cannot follow (over ROS: the world's give_up_after)."""
    params = ModelParams().with_overrides(dict(episodes=4, max_iterations=1))
    team = CrashingLoopback(params, "separate", 1, 5, resent_first=True, lost_snapshot=True,
                            interleave=random.Random(0))
    with pytest.raises(Stalled, match="nothing it can follow: the world replays trial 0 "
                                      "episode 1, whose start it no longer keeps"):
        team.run()


class KillOnce:
    """Kill process ``which`` (an index into the team's commands, -1 = world_sim) with
    ``sig`` once ``after`` episodes are done; with ``restart`` start it again by hand
    (the same command, as a person would)."""

    def __init__(self, which, after=1, sig=signal.SIGKILL, restart=False):
        self.which, self.after, self.sig, self.restart = which, after, sig, restart
        self.killed_at = None
        self.episodes_at_kill = None
        self.exited_before = None   # the victim's exit code if it had ended before the kill

    def __call__(self, team, monitor):
        if self.killed_at is None and len(monitor.episodes) >= self.after:
            k = self.which % len(team.procs)
            self.exited_before = team.procs[k].poll()
            team.procs[k].send_signal(self.sig)
            team.procs[k].wait(timeout=10)
            self.killed_at = time.monotonic()
            self.episodes_at_kill = len(monitor.episodes)
            if self.restart:
                team.restart(k)


@pytest.mark.ros
@pytest.mark.slow
def test_learner_killed_and_restarted_by_hand_equals_train(tmp_path):
    """SIGKILL of one cooperative learner mid-run; the same command starts it again; the
    world hands it its episode-start snapshot and the team replays the episode."""
    fault = KillOnce(1, restart=True)
    run = run_team_processes(SHORT, "cooperative", trials=1, timeout=180,
                             log_dir=str(tmp_path), fault=fault)
    assert fault.killed_at is not None, "the run ended before the fault"
    assert_matches_engine(run, SHORT, "cooperative", 1)
    log = (tmp_path / "world_sim_3.log").read_text()
    assert "robot 1 restarted" in log


@pytest.mark.ros
@pytest.mark.slow
def test_respawned_learner_equals_train(tmp_path):
    """The launcher respawns a killed shared learner (like launch's respawn)."""
    fault = KillOnce(2)
    run = run_team_processes(SHORT, "shared", trials=1, timeout=180, log_dir=str(tmp_path),
                             fault=fault, respawn=1)
    assert fault.killed_at is not None, "the run ended before the fault"
    assert run.restarts == {"learner_2": 1}
    assert_matches_engine(run, SHORT, "shared", 1)


@pytest.mark.ros
@pytest.mark.slow
def test_respawned_learner_given_resent_records_first_rejoins_over_ros(ros_env, tmp_path):
    """The CI race over DDS, made deterministic (nodes in this process, one executor):
    shared learner 2 dies as it ends episode 0, before its snapshot and last delta go
    out, so the world holds no snapshot of it; the world, waiting at the start of
    episode 1, re-sends its last step records (every 0.2 s); the new learner 2 says
    ``ready`` only once it has received them.  The world replays episode 0 and hands
    nothing back; the new learner begins at the replay's start, and the run equals
    train's.  (Before the fix it waited for a restore in front of the replay, and the
    world gave up.)"""
    import rclpy
    from rclpy.parameter import Parameter

    from boxpush_ros.nodes.launch import _checkpoint, node_parameters
    from boxpush_ros.nodes.learner import LearnerNode
    from boxpush_ros.nodes.runner import make_executor
    from boxpush_ros.nodes.world_sim import WorldSimNode
    from boxpush_ros.team.learner import Snapshot

    class DiesAtItsFirstSnapshot(LearnerNode):
        """Gone as it would publish its first snapshot: nothing of that poll goes out."""
        dead = False

        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            poll = self.core.poll

            def guarded():
                out = poll()
                if any(isinstance(m, Snapshot) for m in out):
                    self.dead = True
                    return []
                return out
            self.core.poll = guarded

        def pump(self):
            if not self.dead:
                super().pump()

    class ReadyAfterResentRecords(LearnerNode):
        """Says ready only once the waiting world's re-sent step records reached it."""
        def check_ready(self):
            if self.core.newest_stamp >= 0:
                super().check_ready()

    params, algorithm = SHORT, "shared"
    world_p, learner_p = node_parameters(params, algorithm, 1, 0, 0.2,
                                         {"give_up_after": 30.0})
    learner_p["observers"] = 0      # no monitor here

    def overrides(d):
        return [Parameter(k, value=v) for k, v in d.items()]

    def learner(cls, i):
        return cls(f"learner_{i}", context=context, parameter_overrides=overrides(
            {**learner_p, "robot_id": i, **_checkpoint(str(tmp_path), i)}))

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    nodes = []
    try:
        learners = [learner(LearnerNode, 0), learner(LearnerNode, 1),
                    learner(DiesAtItsFirstSnapshot, 2)]
        world = WorldSimNode(context=context, parameter_overrides=overrides(world_p))
        nodes = [*learners, world]
        ex = make_executor("events", context=context)
        for n in nodes:
            ex.add_node(n)
        deadline, replaced = time.monotonic() + 150, None
        while time.monotonic() < deadline and not world.finished.done():
            ex.spin_once(timeout_sec=0.05)
            if replaced is None and learners[2].dead:
                replaced = time.monotonic()
                ex.remove_node(learners[2])
                learners[2].destroy_node()
                nodes.remove(learners[2])
                learners[2] = learner(ReadyAfterResentRecords, 2)
                nodes.append(learners[2])
                ex.add_node(learners[2])
        assert replaced is not None, "learner 2 never ended an episode"
        assert world.finished.done() and world.finished.result() == 0, \
            f"the world did not finish: robot 2 waits for {learners[2].core.waiting_for()}"
        end = time.monotonic() + 10     # the learners take the 'done' record
        while time.monotonic() < end and not all(l.core.done for l in learners):
            ex.spin_once(timeout_sec=0.05)
        new = learners[2].core
        assert new.dropped["before_start"] > 0    # it had the re-sent records
        assert new.rewinds == 0 and new.done
        finals = {i: l.core.q.copy() for i, l in enumerate(learners)}
        _assert_equals_engine(params, algorithm, world.world, finals)
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=context)


@pytest.mark.ros
@pytest.mark.slow
def test_world_killed_and_respawned_resumes_into_one_bag(tmp_path):
    """SIGKILL of the recording world_sim; respawned with the same command it resumes at
    the learners' episode, and its bag stays one bag (two storage files) that rosbags
    and analyze read whole."""
    from boxpush_ros.analysis.bagdata import load_bag
    from boxpush_ros.core.trials import run_comparison

    bag = tmp_path / "bag"
    fault = KillOnce(-1)
    run = run_team_processes(SHORT, "cooperative", trials=1, timeout=180,
                             log_dir=str(tmp_path), fault=fault, respawn=1,
                             world_extra={"record": str(bag), "record_metadata": "{}"})
    assert fault.killed_at is not None, "the run ended before the fault"
    assert run.restarts == {"world_sim_3": 1}
    assert_matches_engine(run, SHORT, "cooperative", 1)
    assert "resuming there" in (tmp_path / "world_sim_3.log").read_text()
    assert_one_bag_of_two_files(bag)
    data = load_bag(str(bag))
    ref = run_comparison(SHORT, ["cooperative"], 1, 0)
    order = np.lexsort((data.table["episode"], data.table["trial"]))
    assert np.array_equal(np.asarray(data.table["iterations"])[order],
                          ref.episodes["iterations"].ravel())


@pytest.mark.ros
@pytest.mark.slow
def test_world_gives_up_on_a_lost_learner_and_keeps_what_is_complete(tmp_path, ros_env):
    """No restart: the world names the missing robot and the tick, exits 1 within
    give_up_after, and its bag holds the completed episodes."""
    from boxpush_ros.analysis.bagdata import load_bag
    from boxpush_ros.core.trials import run_comparison

    bag = tmp_path / "bag"
    commands = team_commands(SHORT, "cooperative", step_timeout=0.5, world_extra={
        "record": str(bag), "record_metadata": "{}", "give_up_after": 10.0, "observers": 0},
        learner_extra={"observers": 0})     # no monitor here
    team = Team(commands, ros_env, str(tmp_path))
    try:
        log = tmp_path / "world_sim_3.log"
        deadline = time.monotonic() + 90
        while "trial 0 episode 0:" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.05)
        team.procs[0].kill()
        killed = time.monotonic()
        code = team.procs[-1].wait(timeout=60)
        waited = time.monotonic() - killed
    finally:
        team.close()
    assert code == 1 and 10.0 <= waited < 40
    lines = [ln for ln in log.read_text().splitlines() if "giving up" in ln]
    assert len(lines) == 1 and "robot(s) [0]" in lines[0] and "at tick" in lines[0]
    data = load_bag(str(bag))           # closed on the way out: all of it readable
    done = len(data.table["episode"])
    assert done >= 1
    ref = run_comparison(SHORT, ["cooperative"], 1, 0)
    assert np.array_equal(np.asarray(data.table["iterations"]),
                          ref.episodes["iterations"].ravel()[:done])


@pytest.mark.ros
@pytest.mark.slow
def test_learner_without_world_gives_up(ros_env, tmp_path):
    """A learner whose world is gone (here: never there) says every few seconds while it
    is not ready which endpoints it still waits for and what its DDS sees (as the batched
    learner, handshake.not_ready_line), then exits 1 after world_timeout with one line that
    says it too, its checkpoint where a restart finds it."""
    import subprocess

    from boxpush_ros.nodes.handshake import NOT_READY_LOG_S
    from boxpush_ros.nodes.launch import executable_path
    t0 = time.monotonic()
    r = subprocess.run([executable_path("learner"), "--ros-args", "-p", "algorithm:=cooperative",
                        "-p", "robot_id:=1", "-p", f"world_timeout:={NOT_READY_LOG_S + 2.0}",
                        "-p", f"checkpoint:={tmp_path / 'robot1.npz'}"],
                       env=ros_env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and time.monotonic() - t0 < 40, r.stderr[-2000:]
    lines = r.stderr.splitlines()
    gave_up = [k for k, ln in enumerate(lines) if "giving up" in ln]
    waiting = [k for k, ln in enumerate(lines) if "robot 1 (cooperative) not ready after" in ln]
    assert len(gave_up) == 1 and "world_timeout" in lines[gave_up[0]], r.stderr[-2000:]
    assert waiting and waiting[0] < gave_up[0], r.stderr[-2000:]
    for k in (waiting[0], gave_up[0]):
        for needed in ("/boxpush/step 0/1 writer(s)", "/boxpush/robot_1/restore 0/1 writer(s)",
                       "/boxpush/robot_1/cmd 0/1 reader(s)", "/boxpush/robot_1/q_delta 0/2 reader(s)",
                       "/boxpush/robot_0/q_delta 0/1 writer(s)",
                       "the progress (identity) of robot(s) [0, 2]; sees 0 step writer(s)"):
            assert needed in lines[k], lines[k]


@pytest.mark.ros
@pytest.mark.slow
def test_batched_learner_without_world_says_what_it_waits_for_and_gives_up(ros_env, tmp_path):
    """A batched learner that is not ready (here: no world, no peers) says every few
    seconds which endpoints it still waits for and what its DDS sees
    (handshake.not_ready_line; before, it said nothing until it gave up), then exits 1
    after world_timeout with one line that says it too, its checkpoint kept."""
    import re
    import subprocess

    from boxpush_ros.nodes.handshake import NOT_READY_LOG_S
    from boxpush_ros.nodes.launch import executable_path
    from boxpush_ros.nodes.zygote import warm_kernels
    warm_kernels(batch=True)
    timeout = 2 * NOT_READY_LOG_S + 2.0
    r = subprocess.run([executable_path("batch_learner"), "--ros-args",
                        "-p", "algorithm:=cooperative", "-p", "robot_id:=1", "-p", "trials:=2",
                        "-p", f"world_timeout:={timeout}",
                        "-p", f"checkpoint:={tmp_path / 'robot_1.journal'}"],
                       env=ros_env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stderr[-2000:]
    lines = r.stderr.splitlines()
    gave_up = [k for k, ln in enumerate(lines) if "giving up" in ln]
    waiting = [k for k, ln in enumerate(lines) if "not ready after" in ln]
    assert len(gave_up) == 1 and "world_timeout" in lines[gave_up[0]], r.stderr[-2000:]
    assert waiting and waiting[0] < gave_up[0], r.stderr[-2000:]
    # every endpoint it lacks, by topic, and the peers' identities; then its graph
    for k in (waiting[0], gave_up[0]):
        line = lines[k]
        for needed in ("/boxpush/step 0/1 writer(s)", "/boxpush/robot_1/restore 0/1 writer(s)",
                       "/boxpush/robot_1/cmd_batch 0/1 reader(s)",
                       "/boxpush/robot_1/q_delta 0/2 reader(s)",
                       "/boxpush/robot_0/q_delta 0/1 writer(s)",
                       "/boxpush/robot_2/q_delta 0/1 writer(s)",
                       "the progress (identity) of robot(s) [0, 2]; sees 0 step writer(s)"):
            assert needed in line, line
    # within the bound: before world_timeout, which it counts from its start too
    assert re.search(r"robot 1 \(2 trials\) not ready after \d+ s: waiting for /boxpush/",
                     lines[waiting[0]]), lines[waiting[0]]
    assert os.path.exists(tmp_path / "robot_1.journal")


def assert_one_bag_of_two_files(bag):
    """A restarted world's bag: one rosbag2 bag of two storage files, both listed in
    metadata.yaml, which rosbags reads whole (every message)."""
    from rosbags.rosbag2 import Reader
    assert sorted(os.listdir(bag)) == ["bag_0.mcap", "bag_1.mcap", "metadata.yaml"]
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["relative_file_paths"] == ["bag_0.mcap", "bag_1.mcap"]
    with Reader(bag) as r:      # rosbags reads both files, every message
        assert sum(1 for _ in r.messages()) == r.message_count == meta["message_count"] > 0


class StopFor:
    """SIGSTOP process ``which`` once ``after`` episodes are done; SIGCONT ``seconds`` later.
    ``after`` a tuple of episode counts: one such stop at each, in turn (``stops``: their
    (SIGSTOP, SIGCONT) times; ``resumed_at``: the last one's SIGCONT)."""

    def __init__(self, which, seconds, after=1):
        self.which, self.seconds = which, seconds
        self.afters = tuple(after) if isinstance(after, (tuple, list)) else (after,)
        self.stops = []
        self.stopped_at = self.resumed_at = None

    def __call__(self, team, monitor):
        p = team.procs[self.which % len(team.procs)]
        if self.stopped_at is None:
            if len(self.stops) < len(self.afters) \
                    and len(monitor.episodes) >= self.afters[len(self.stops)]:
                p.send_signal(signal.SIGSTOP)
                self.stopped_at = time.monotonic()
        elif time.monotonic() - self.stopped_at >= self.seconds:
            p.send_signal(signal.SIGCONT)
            self.stops.append((self.stopped_at, time.monotonic()))
            self.stopped_at = None
            if len(self.stops) == len(self.afters):
                self.resumed_at = self.stops[-1][1]


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("which", [1, -1], ids=["learner", "world"])
def test_participant_stopped_for_60_s_recovers_exactly(which, tmp_path):
    """SIGSTOP for 60 s (it neither sends nor takes a message in that time; the team's
    participant lease, 120 s, keeps it in discovery: msg_docs/recovery.md, "Stalls"), then
    SIGCONT: the re-sent step records and the learners' re-sent answers restart the
    lockstep; the run equals the engine's."""
    stall = StopFor(which, 60.0)
    run = run_team_processes(SHORT, "cooperative", trials=1, timeout=400,
                             log_dir=str(tmp_path), fault=stall)
    assert stall.resumed_at is not None, "the run ended before the stall was over"
    assert_matches_engine(run, SHORT, "cooperative", 1)


# a short participant lease (BOXPUSH_DDS_LEASE) and a stall of three times it: the peers
# drop the stopped member from discovery long before it resumes
SHORT_LEASE_S = 5.0


def stall_past_the_lease(which, tmp_path, batch=False, seconds=3 * SHORT_LEASE_S,
                         params=SHORT, after=None):
    """SIGSTOP of process ``which`` for ``seconds`` (3 x the lease) after the first
    episode (``after``: StopFor's, by default the first episode of every trial), on a team
    with a 5 s participant lease; the run (bounded: the team gives up after 60 s without
    progress) and the stopped process's log."""
    trials = 2 if batch else 1
    stall = StopFor(which, seconds, after=trials if after is None else after)
    run = run_team_processes(params, "cooperative", trials=trials, timeout=240, batch=batch,
                             log_dir=str(tmp_path), fault=stall,
                             env=dict(os.environ, BOXPUSH_DDS_LEASE=str(SHORT_LEASE_S)),
                             world_extra={"give_up_after": 60.0},
                             learner_extra={"world_timeout": 60.0})
    assert stall.resumed_at is not None, "the run ended before the stall was over"
    assert_matches_engine(run, params, "cooperative", trials)
    kind = ("batch_" if batch else "") + ("world_sim" if which == -1 else "learner")
    (path,) = glob.glob(str(tmp_path / f"{kind}_{which % 4}.log"))
    return open(path).read()


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("which", [1, -1], ids=["learner", "world"])
def test_a_stall_longer_than_the_lease_rejoins_and_recovers_exactly(which, tmp_path):
    """Stopped for 3 x the DDS participant lease, the member is dropped by its peers; on
    SIGCONT it finds the gap in its own clock, makes a new DDS participant with its
    identity and memory (nodes/runner.py, "rejoin"), every peer discovers it afresh and
    takes it back, and the run equals the engine's (msg_docs/recovery.md, "Stalls")."""
    log = stall_past_the_lease(which, tmp_path)
    assert log.count("rejoined the team with a new DDS participant") == 1


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_learner_stalled_past_the_lease_twice_rejoins_twice_and_recovers_exactly(tmp_path):
    """One learner process stopped for 3 x the lease twice in one run (after the first
    and after the second of four episodes): it rejoins twice, the second time with a third
    DDS participant (which takes the first one's participant id, and so its ports, again:
    msg_docs/recovery.md, "Stalls"), and the run still equals the engine's."""
    log = stall_past_the_lease(1, tmp_path, params=SHORT.with_overrides(dict(episodes=4)),
                               after=(1, 2))
    assert log.count("rejoined the team with a new DDS participant") == 2


# A node that holds its executor past rejoin_after (a stall, without a signal) rejoins;
# it prints, at its first callback of each participant, the UDP ports its process has
# bound in its domain's range (the participant's unicast ports; its shared-memory ports
# have the same numbers) -- after the rejoin, once the old participant is gone.
REJOIN_PROBE = r"""
import os, sys, time
from rclpy.node import Node
from rclpy.task import Future
from boxpush_ros.nodes.runner import spin_node

def domain_ports():
    base = 7400 + 250 * int(os.environ["ROS_DOMAIN_ID"])
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            link = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    ports = set()
    with open("/proc/net/udp") as f:
        for line in f.readlines()[1:]:
            cols = line.split()
            port = int(cols[1].split(":")[1], 16)
            if cols[9] in inodes and base <= port < base + 250:
                ports.add(port)
    return sorted(ports)

class Probe(Node):
    def __init__(self, carry=None, **kw):
        super().__init__("rejoin_probe", **kw)
        self.finished = Future()
        self.generation = 0 if carry is None else carry["generation"] + 1
        self.timer = self.create_timer(0.2, self.tick)

    def tick(self):
        print(f"generation {self.generation} ports {domain_ports()}", flush=True)
        if self.generation == 0:
            time.sleep(3.0)     # > rejoin_after (0.75 x the 2 s lease): it rejoins
        else:
            self.finished.set_result(0)

    def handover(self):
        return {"generation": self.generation}

sys.exit(spin_node(Probe, [], "rejoin_probe", "a rejoin probe"))
"""


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_a_rejoined_node_has_a_participant_on_ports_of_its_own(ros_env):
    """A rejoin's new DDS participant binds none of the old participant's ports (nor
    so its shared-memory port segments): the old participant leaves only after the new
    one exists (nodes/runner.py).  Before, the new one took the old one's participant id
    in the process and so its very ports, and in one run of the 15 s stall test the
    rejoined world then heard nothing from any learner for 60 s (msg_docs/recovery.md,
    "Stalls")."""
    import re
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-c", REJOIN_PROBE],
                       env=dict(ros_env, BOXPUSH_DDS_LEASE="2"), capture_output=True,
                       text=True, timeout=90)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stderr.count("rejoined the team with a new DDS participant") == 1, r.stderr
    ports = {int(g): set(map(int, re.findall(r"\d+", p)))
             for g, p in re.findall(r"generation (\d) ports \[([\d, ]*)\]", r.stdout)}
    assert set(ports) == {0, 1} and ports[0] and ports[1], r.stdout
    assert not ports[0] & ports[1], f"the new participant took the old one's ports: {ports}"

@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("trials", [1, 2], ids=["K1", "batched"])
def test_in_process_team_stopped_past_the_lease_resumes_exactly(trials, tmp_path, ros_env):
    """experiment --in-process: every node is a thread of one process and of one DDS
    participant, so a SIGSTOP stops the whole team together, and no member's lease expires
    at a live peer (msg_docs/recovery.md, "Stalls"): stopped for 3 x a 5 s lease after its
    first episode, the team simply resumes on SIGCONT (there is no rejoin: the in-process
    launcher spins no StallWatch), and episodes.csv equals train's byte for byte."""
    import re
    import subprocess
    import sys
    base = ["--algorithm", "cooperative", "--trials", str(trials), "--episodes", "8",
            "--max-iterations", "250"]
    env = dict(ros_env, BOXPUSH_DDS_LEASE=str(SHORT_LEASE_S), BOXPUSH_PROGRESS="plain",
               BOXPUSH_PROGRESS_INTERVAL="0", BOXPUSH_PROGRESS_DELAY="0")
    proc = subprocess.Popen([sys.executable, "-m", "boxpush_ros", "experiment", *base,
                             "--in-process", "--step-timeout", "1", "--out",
                             str(tmp_path / "ros")], env=env, stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True)
    lines, stopped = [], None
    try:
        for line in proc.stderr:
            lines.append(line)
            done = re.search(r" (\d+)/(\d+) episodes", line)
            if stopped is None and done and int(done[1]) >= 1:
                proc.send_signal(signal.SIGSTOP)
                stopped = done[1], done[2]
                time.sleep(3 * SHORT_LEASE_S)
                proc.send_signal(signal.SIGCONT)
        assert proc.wait(timeout=240) == 0, "".join(lines)[-3000:]
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.kill()
            proc.wait()
    assert stopped is not None and int(stopped[0]) < int(stopped[1]), \
        "the run ended before the stop"
    assert_csv_equals_train(base, tmp_path, env)


class Forger:
    """Another participant on the team's topics: for every real delta of robot 1 it sends
    well-formed deltas of robot 1 for the next steps (before the real ones), with wrong
    values and its own identity, and commands for robot 0 with its own identity."""

    def __init__(self, context):
        from geometry_msgs.msg import TwistStamped
        from rclpy.node import Node
        from std_msgs.msg import Float64MultiArray

        from boxpush_ros.nodes import qos
        from boxpush_ros.team import protocol as P
        self.P, self.Float64MultiArray, self.TwistStamped = P, Float64MultiArray, TwistStamped
        self.node = node = Node("forger", context=context)
        self.delta = node.create_publisher(Float64MultiArray, P.robot_topic(1, "q_delta"),
                                           qos.STEP_QOS)
        self.cmd = node.create_publisher(TwistStamped, P.robot_topic(0, "cmd"), qos.STEP_QOS)
        node.create_subscription(Float64MultiArray, P.robot_topic(1, "q_delta"), self.on_delta,
                                 qos.STEP_QOS)
        node.create_subscription(Float64MultiArray, P.STEP_TOPIC, self.on_step, qos.STEP_QOS)
        self.identity = P.new_identity()
        self.sent = 0

    def on_delta(self, msg):
        P = self.P
        f = dict(zip(P.DELTA_FIELDS, msg.data))
        if f["sender"] == self.identity:
            return
        for ahead in (3, 6):      # robot 1's next turns (cooperative: every 3rd step)
            forged = dict(f, step=f["step"] + ahead, value=f["value"] + 1000.0,
                          sender=self.identity)
            self.delta.publish(self.Float64MultiArray(data=P.pack(P.DELTA_FIELDS, forged)))
            self.sent += 1

    def on_step(self, msg):
        P = self.P
        f = dict(zip(P.STEP_FIELDS, msg.data))
        if f["acting_robot"] != 0:
            return
        cmd = self.TwistStamped()
        cmd.header.frame_id = "robot_0"
        cmd.header.stamp.sec, cmd.header.stamp.nanosec = int(f["stamp_sec"]), int(f["stamp_nanosec"])
        cmd.twist.linear.x = -10.0          # a valid action (0's effect), a foreign identity
        cmd.twist.linear.z = float(self.identity)
        self.cmd.publish(cmd)

    def __getattr__(self, name):            # the launcher treats it as a node
        return getattr(self.node, name)


@pytest.mark.ros
@pytest.mark.slow
def test_forged_deltas_and_commands_change_nothing():
    """Well-formed deltas and commands of another participant, sent before the real ones,
    are dropped as foreign; the run equals the engine's."""
    from boxpush_ros.nodes.launch import run_team_in_process
    forgers = []

    def make(context):
        forgers.append(Forger(context))
        return forgers[-1].node
    # no team key: the identities do it (with a key these are 'forged': test_forgery.py)
    run = run_team_in_process(SHORT, "cooperative", trials=1, timeout=180, extra_nodes=[make],
                              team_key=False)
    assert_matches_engine(run, SHORT, "cooperative", 1)
    assert forgers[0].sent > 50
    foreign = sum(d.get("foreign", 0) for k, d in run.dropped.items() if k != "world_sim")
    assert foreign >= forgers[0].sent        # learners 0 and 2 each drop every forgery
    assert run.dropped["world_sim"].get("foreign", 0) > 20


def _child_with(parent_pid: int, needle: str):
    """PID of a child process of ``parent_pid`` whose command line contains ``needle``."""
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if ppid == parent_pid and needle in cmd:
            return int(pid)
    return None


def kill_child_once_logged(p, log, marker: str, needle: str, settle: float = 0.0):
    """SIGKILL the child of ``p`` whose command line holds ``needle`` once ``log`` holds
    ``marker`` (and ``settle`` seconds later); then wait for ``p`` (its stderr returned)."""
    end = time.monotonic() + 180
    while time.monotonic() < end and p.poll() is None and not (
            log.exists() and marker in log.read_text(errors="replace")):
        time.sleep(0.1)
    time.sleep(settle)
    victim = _child_with(p.pid, needle)
    assert victim is not None, p.communicate()[1][-2000:]
    os.kill(victim, signal.SIGKILL)
    return p.communicate(timeout=240)[1]


@pytest.mark.ros
@pytest.mark.slow
def test_experiment_respawns_a_killed_learner_and_equals_train(tmp_path, ros_env):
    """``experiment`` (the CLI, as a user runs it): one of its learners is SIGKILLed from
    outside; it is respawned, the team replays, and episodes.csv equals train's."""
    import json
    import subprocess
    import sys

    from boxpush_ros.core.trials import run_comparison
    from boxpush_ros.results import read_episodes_csv
    out = tmp_path / "ros"
    p = subprocess.Popen([sys.executable, "-m", "boxpush_ros", "experiment", "--algorithm",
                          "cooperative", "--episodes", "3", "--max-iterations", "250",
                          "--quiet", "--out", str(out)],
                         env=dict(ros_env, BOXPUSH_SPAWN="exec"),   # children of experiment
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = kill_child_once_logged(p, out / "logs" / "cooperative" / "world_sim_3.log",
                                 "episode 0:", "__node:=learner_1")
    assert p.returncode == 0, err[-2000:]
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "ok" and run["restarts"] == {"cooperative": {"learner_1": 1}}
    table = read_episodes_csv(out / "episodes.csv")
    ref = run_comparison(SHORT, ["cooperative"], 1, 0)
    order = np.argsort(table["episode"], kind="stable")
    assert np.array_equal(table["iterations"][order], ref.episodes["iterations"][0])
    assert np.array_equal(table["return"][order], ref.episodes["return"][0])


class LoseWorld:
    """SIGKILL world_sim once ``after`` episodes are done.  ``robot``: SIGKILL that
    learner with it, then start both again with the same commands (lost together).
    ``robot`` None: the learners lose their world and give up (world_timeout); then
    every process is started again with the same commands, as a person would."""

    def __init__(self, robot, home, after=1):
        self.robot, self.home, self.after = robot, home, after
        self.done = False
        self.learner_codes = None

    def __call__(self, team, monitor):
        if self.done or len(monitor.episodes) < self.after:
            return
        saved = glob.glob(os.path.join(self.home, "*", f"robot_{self.robot or 0}.npz"))
        if not saved:       # its first episode end is not on disk yet
            return
        self.done = True
        n = len(team.procs) - 1
        victims = [n] + ([self.robot] if self.robot is not None else [])
        for k in victims:
            team.procs[k].send_signal(signal.SIGKILL)
        for k in victims:
            team.procs[k].wait(timeout=10)
        if self.robot is None:      # the learners give up by themselves
            self.learner_codes = [team.procs[k].wait(timeout=120) for k in range(n)]
            victims = list(range(n)) + [n]
        for k in victims:
            team.restart(k)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("robot", [1, None], ids=["world_and_learner", "learners_gave_up"])
def test_restart_with_the_same_commands_finds_the_default_checkpoint(robot, tmp_path, ros_env):
    """The learners keep their state in the default location (no checkpoint parameter);
    after the world and a learner are lost together, or after the world is lost and its
    learners gave up (exit 1, one line naming the saved state), the same commands resume
    the team and the run equals train.  A finished run leaves no checkpoint behind."""
    home = os.path.join(ros_env["ROS_HOME"], "boxpush", "checkpoints")
    fault = LoseWorld(robot, home)
    run = run_team_processes(SHORT, "cooperative", trials=1, timeout=400, env=ros_env,
                             log_dir=str(tmp_path), fault=fault, checkpoint_dir="",
                             step_timeout=2.0, learner_extra={"world_timeout": 15.0})
    assert fault.done, "the run ended before the fault"
    assert_matches_engine(run, SHORT, "cooperative", 1)
    assert "resuming there" in (tmp_path / "world_sim_3.log").read_text()
    restarted = [robot] if robot is not None else [0, 1, 2]
    for i in restarted:
        log = (tmp_path / f"learner_{i}.log").read_text()
        assert f"restored Q-table from {home}" in log, log[-2000:]
    if robot is None:
        assert fault.learner_codes == [1, 1, 1]
        for i in range(3):
            lines = [ln for ln in (tmp_path / f"learner_{i}.log").read_text().splitlines()
                     if "giving up" in ln]
            assert len(lines) == 1 and f"state saved in {home}" in lines[0], lines
    left = [f for _, _, files in os.walk(home) for f in files]
    assert left == [], left


@pytest.mark.parametrize("victim", [None, 1])
def test_progress_key_changes_whenever_the_progress_does(victim, monkeypatch):
    """The learner node publishes its progress only when ``progress_key`` changes, so
    the key must change whenever the progress does: through a run with a crash, a
    restore and a replay, no key is seen with two different progress records."""
    seen = {}
    poll = LearnerCore.poll

    def watched(self):
        out = poll(self)
        key = (id(self), self.progress_key())
        assert seen.setdefault(key, self.progress()) == self.progress(), key
        return out
    monkeypatch.setattr(LearnerCore, "poll", watched)
    team = CrashingLoopback(SHORT, "cooperative", victim, 252, interleave=random.Random(3))
    world, _learners, finals = team.run()
    _assert_equals_engine(SHORT, "cooperative", world, finals)
    assert len({k for _i, k in seen}) > 10      # the progress moved on many times
