"""The batched learner's checkpoint journal (team/batch_checkpoint.py, msg_docs/recovery.md
"The batched learner's checkpoint"), and a batched world and learner lost together: in
memory here, over ROS in test_batch_recovery.py."""

import os
import random

import numpy as np
import pytest

from boxpush_ros.core.params import ALGORITHMS, ModelParams
from boxpush_ros.team import batch_checkpoint as BC
from boxpush_ros.team import batch_kernel as K
from boxpush_ros.team import protocol as P
from boxpush_ros.team.batch import BatchLearnerCore, BatchWorldSim
from boxpush_ros.team.learner import introduce
from test_batch_recovery import (SHORT, TrialEndCrashingBatchLoopback, WorldCrashingBatchLoopback,
                                 _run_crashing)

CELLS = BC.CELLS


def _snapshots(rng, trials, episodes, robot=1):
    """A learner's snapshots in the order a run makes them: each row's table changes a
    few hundred entries per episode, most of them ones it visited before (as
    Q-learning's do)."""
    tables = np.zeros((trials, 8192, 6))
    out = []
    for e in range(episodes):
        for k in rng.permutation(trials):
            idx = rng.integers(0, 1500, 300) * 7 % CELLS
            tables[k].reshape(-1)[idx] = rng.normal(size=idx.size)
            out.append(({"trial": float(k), "episode": float(e), "robot": float(robot),
                         "decisions": float(100 * e + k), "n_tables": 1.0},
                        tables[k].copy()))
    return out


def test_journal_keeps_each_rows_last_two_snapshots_in_small_records(tmp_path):
    """Written by the thread, read back whole: each row's newest snapshot and the one
    before, bit for bit; far fewer bytes than whole tables; a fresh copy when it grows
    (compact_min small here) changes nothing read back."""
    path = str(tmp_path / "robot_1.journal")
    snaps = _snapshots(np.random.default_rng(0), 5, 12)
    for compact_min in (1 << 30, 50_000):
        j = BC.CheckpointJournal(path, 5, 1, {}, compact_factor=1.2, compact_min=compact_min)
        for header, table in snaps:
            j.submit(header, table)
        j.wait()
        j.close()
        rows, torn = BC.load(path, 5, 1)
        assert torn == 0 and sorted(rows) == list(range(5))
        for k, kept in rows.items():
            mine = [s for s in snaps if s[0]["trial"] == k][-2:]
            assert [h for h, _ in kept] == [h for h, _ in mine]
            for (_, a), (_, b) in zip(kept, mine):
                assert a.tobytes() == b.tobytes()
        whole = len(snaps) * CELLS * 8
        assert j.records == len(snaps) and j.bytes_written < whole / 10, (j.bytes_written, whole)
        if compact_min < 1 << 30:
            assert j.compactions > 1        # the first is the (empty) file's start
            assert os.path.getsize(path) < j.bytes_written / 2


def test_a_torn_last_record_leaves_the_one_before(tmp_path):
    """A kill while the thread appends: a short or corrupt last record is ignored, the
    row's previous snapshot stays; a file of another robot, K or format is refused."""
    path = str(tmp_path / "j")
    snaps = _snapshots(np.random.default_rng(1), 2, 3)
    j = BC.CheckpointJournal(path, 2, 1)
    for header, table in snaps:
        j.submit(header, table)
    j.close()
    data = open(path, "rb").read()
    last = snaps[-1][0]
    for cut in (data[:-1], data[:-200], data[:-1] + bytes([data[-1] ^ 1])):
        open(path, "wb").write(cut)
        rows, torn = BC.load(path, 2, 1)
        assert torn > 0
        kept = rows[int(last["trial"])]
        assert kept[-1][0]["episode"] == last["episode"] - 1
    open(path, "wb").write(data)
    with pytest.raises(ValueError, match="holds robot 1's 2 trials, not robot 0's 2"):
        BC.load(path, 2, 0)
    with pytest.raises(ValueError, match="not robot 1's 3"):
        BC.load(path, 3, 1)
    open(path, "wb").write(b"PK\x03\x04 an npz")
    with pytest.raises(ValueError, match="is not a batched learner's checkpoint"):
        BC.load(path, 2, 1)


def test_a_replayed_episode_replaces_its_first_attempts_snapshot(tmp_path):
    """Kept per row: the newest, and the newest of an earlier episode."""
    path = str(tmp_path / "j")
    (h0, t0), (h1, t1) = _snapshots(np.random.default_rng(2), 1, 2)
    j = BC.CheckpointJournal(path, 1, 1)
    for header, table in [(h0, t0), (h1, t1), (h0, t0 + 1.0), (h1, t1 + 2.0)]:
        j.submit(header, table)
    j.close()
    rows, _ = BC.load(path, 1, 1)
    assert [h["episode"] for h, _ in rows[0]] == [0.0, 1.0]
    assert np.array_equal(rows[0][0][1], t0 + 1.0) and np.array_equal(rows[0][1][1], t1 + 2.0)


class LostTogetherBatchLoopback(WorldCrashingBatchLoopback):
    """The world dies at step record ``at`` and learner ``victim`` with it, once it has
    taken what was in flight to it; every learner keeps a checkpoint journal (a file,
    written by its thread, as the node does: submitted at each snapshot, waited for
    before each command).  The victim's file is taken as it was at its last command
    (``lag`` = 'gate': the least the wait rule guarantees) or with everything written
    ('all').  The same command starts it again: a new BatchLearnerCore restored from
    that file (restore_rows); a new world resumes from every learner's progress."""

    victim, lag, folder = 1, "gate", None

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        n = len(self.learners)
        self.victim %= n
        self.paths = [os.path.join(self.folder, f"robot_{i}.journal") for i in range(n)]
        self.journals = [BC.CheckpointJournal(p, self.args[2], i)
                         for i, p in enumerate(self.paths)]
        self.at_last_command = open(self.paths[self.victim], "rb").read()
        self.restored = None

    def on_snapshot(self, robot, snapshot):
        super().on_snapshot(robot, snapshot)
        self.journals[robot].submit(snapshot.header, snapshot.tables[0])

    def on_command(self, robot, rows):
        self.journals[robot].wait()
        if robot == self.victim:
            self.at_last_command = open(self.paths[robot], "rb").read()
        super().on_command(robot, rows)

    def restart_world(self):
        v = self.victim
        old = self.learners[v]
        self.journals[v].close()                # the victim is killed
        if self.lag == "gate":
            open(self.paths[v], "wb").write(self.at_last_command)
        fresh = BatchLearnerCore(old.params, old.algorithm, v, old.k, old.base_seed)
        rows, _ = BC.load(self.paths[v], old.k, v)
        self.restored = BC.restore_rows(fresh, rows)
        self.journals[v] = BC.CheckpointJournal(self.paths[v], old.k, v, rows)
        self.learners[v] = fresh
        introduce(self.learners)
        self.published[v] = fresh.take_progress()
        super().restart_world()

    def drain(self):
        try:
            return super().drain()
        finally:
            for j in self.journals:
                j.close()


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("at", [40, 130])
@pytest.mark.parametrize("lag", ["gate", "all"])
def test_batched_world_and_learner_lost_together_equal_the_engine(algorithm, at, lag,
                                                                  tmp_path):
    """The restarted learner's rows come from its journal (the episode after each row's
    kept snapshot), the new world resumes every trial where all three can return, and
    every trial's episodes and final tables equal train's.  (Before: a batched learner
    kept no file, and the new world refused: no common start.)"""
    n = 3 if algorithm != "single" else 1

    class Crash(LostTogetherBatchLoopback):
        pass
    Crash.at, Crash.victim, Crash.lag, Crash.folder = at, at % n, lag, str(tmp_path)
    world, learners, t = _run_crashing(Crash, algorithm, at)
    assert t.plan is not None, "the run ended before the crash"
    if at > 100:        # rows past their first episode: restored from the file
        assert t.restored and any(e > 0 for e in t.plan.values() if e is not None), \
            (t.plan, t.restored)


class TrialEndLostTogether(LostTogetherBatchLoopback, TrialEndCrashingBatchLoopback):
    """The world dies right after the record that ends a trial, which only learner 0
    took (TrialEndCrashingBatchLoopback), and learner 0 with it: its file holds that
    trial's final snapshot (everything it submitted written)."""

    victim, lag = 0, "all"


@pytest.mark.parametrize("algorithm", ["separate", "shared", "cooperative"])
def test_a_finished_row_in_the_file_replays_the_trials_last_episode(algorithm, tmp_path):
    """Learner 0 had finished a trial (its final snapshot on file) when it died with the
    world; the others had not.  Restored from the start of that trial's last episode
    (the snapshot before the final one), it replays the last episode with the others
    (before: 'a finished one kept no start of its last episode'), and every trial equals
    the engine's."""
    near = SHORT.with_overrides(dict(goal_x=60.0, goal_y=30.0))

    class Crash(TrialEndLostTogether):
        pass
    Crash.victim, Crash.folder = 0, str(tmp_path)
    world, learners, t = _run_crashing(Crash, algorithm, 11, near)
    n_eps = learners[0].cfg.n_episodes
    assert t.ended, "no trial ended before the others"
    for k in t.ended:
        assert t.restored[k] == n_eps - 2       # the snapshot that starts the last episode
        assert t.plan[k] == n_eps - 1


class EveryTrialOverCrash(TrialEndCrashingBatchLoopback):
    """The world dies right after the record in which its last trial ends (every row
    done), which only robot 0 took: every trial is over for robot 0, the others are in
    the last trial's last episode.  Robot 0 lives on (the node stays until the others
    report their trials finished, nodes/batch.py finish_when_all_are)."""

    every = True


@pytest.mark.parametrize("algorithm", ["separate", "shared", "cooperative"])
def test_batched_world_dead_when_every_trial_is_over_for_one_learner(algorithm):
    """Robot 0 has finished every trial, the others have not: the new world replays the
    last trial's last episode with all of them (robot 0's finished rows kept its start),
    and every trial equals the engine's."""
    world, learners, t = _run_crashing(EveryTrialOverCrash, algorithm, 11)
    n_eps = learners[0].cfg.n_episodes
    assert t.ended and t.plan
    replayed = [k for k, e in t.plan.items() if e is not None]
    assert replayed and all(t.plan[k] == n_eps - 1 for k in replayed)


def test_a_row_restored_with_the_snapshot_before_can_take_the_episode_before():
    """Progress tick -2 (restored from a snapshot, the one before it held too): the new
    world may resume one episode earlier, where the others can return; with -1 it
    cannot (the reason given)."""
    from boxpush_ros.team.world_sim import SNAPSHOT_AND_BEFORE, resume_point
    others = [{"identity": 2.0, "trial": 1, "episode": 2, "tick": 500},
              {"identity": 3.0, "trial": 1, "episode": 2, "tick": 500}]
    ahead = {"identity": 1.0, "trial": 1, "episode": 3}
    assert resume_point([dict(ahead, tick=SNAPSHOT_AND_BEFORE)] + others, 100)[:2] == (1, 2)
    with pytest.raises(ValueError, match="no common episode start"):
        resume_point([dict(ahead, tick=-1)] + others, 100)


# Episodes of fewer moves than robots (a small cap): a cooperative robot that does not act
# in one took no command before its end; (cap, victim, the record at which the world and
# the victim die).  Cap 1: robots 1 and 2 never act; cap 2: robot 2 never acts.
SHORT_EPISODES = [(1, 1, 7), (1, 2, 11), (2, 2, 9), (2, 2, 15)]


@pytest.mark.parametrize("cap, victim, at", SHORT_EPISODES)
def test_a_robot_that_does_not_act_in_short_episodes_lost_with_the_world(cap, victim, at,
                                                                         tmp_path):
    """The world and a cooperative learner that acts in no move of the episodes die
    together past the first episodes; its file is taken as the wait rule leaves it (at
    its last command).  Every robot answers an episode's start (schedule.answers: an
    acknowledgement where it does not act, after the node's wait for its journal), so
    its file holds the end of the episode before, the new world resumes where all three
    can return, and every trial equals the engine's.  (Before, such a robot sent no
    command and waited for nothing: its file lagged the others' kept starts and the new
    world refused: no common episode start.)"""
    params = ModelParams().with_overrides(dict(episodes=6, max_iterations=cap))

    class Crash(LostTogetherBatchLoopback):
        pass
    Crash.at, Crash.victim, Crash.lag, Crash.folder = at, victim, "gate", str(tmp_path)
    world, learners, t = _run_crashing(Crash, "cooperative", at, params)
    assert t.plan and t.restored, (t.plan, t.restored)
    assert all(e is None or e >= 2 for e in t.plan.values()), t.plan   # past episode 1


def test_the_batched_world_waits_for_every_robots_answer_at_an_episode_start():
    """At an episode's first step a turn-taking batched world steps once the acting
    robot's action and the others' acknowledgements (NO_ACTION at the record's stamp)
    are in; one at another stamp does not count; later steps wait for the actor only."""
    w = BatchWorldSim(ModelParams(), "cooperative", 1)
    idle = [[0.0, 0.0, 0.0, P.NO_ACTION]]
    assert w.submit(0, [[0.0, 0.0, 0.0, 2.0]]) == ["ok"] and not w.ready()
    assert w.missing() == [1, 2]
    assert w.submit(1, idle) == ["idle"] and w.missing() == [2]
    assert w.submit(2, [[5.0, 0.0, 0.0, P.NO_ACTION]]) == ["idle"] and not w.ready()
    assert w.submit(2, idle) == ["idle"] and w.ready()

    class Sink:
        def publish_record(self, data):
            pass

        def publish_episode(self, summary):
            pass
    w.step(Sink())
    assert w.worlds[0].tick == 1 and w.missing() == [1]      # step 1: robot 1 acts alone
