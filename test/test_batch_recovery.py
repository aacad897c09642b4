"""Recovery in trial-batched teams (msg_docs/recovery.md, "A batched learner restarts"):
a batched learner lost and restarted gets back each trial's last snapshot from the
world, every active world replays its own current episode, and every trial equals the
headless engine's.  In memory here; over ROS in test_recovery_batch_ros (same file)."""

import os
import random
import re
from collections import deque

import numpy as np
import pytest

from boxpush_ros.core.params import ALGORITHMS, ModelParams
from boxpush_ros.team import batch_kernel as K
from boxpush_ros.team import protocol as P
from boxpush_ros.team.batch import BatchLearnerCore, BatchLoopback, HeldSnapshots
from boxpush_ros.team.learner import introduce
from test_batch import assert_batched_equals_engine

SHORT = ModelParams().with_overrides(dict(episodes=3, max_iterations=60))


def held_of(history, missing=()):
    """The world's HeldSnapshots after it got the snapshots of ``history`` [(robot,
    Snapshot)] in order, except those in ``missing`` (ids: lost in flight)."""
    held = HeldSnapshots()
    for robot, snap in history:
        if id(snap) not in missing:
            held.add(robot, snap.header, snap)
    return held


def stale_answers_dropped(world, rows):
    """A batched command's rows with the answers to records other than each row's current
    one (an attempt the world abandoned) made NO_ACTION (-1): in memory nothing else tells
    the world they are stale."""
    stamps = rows[:, 0] * 1e9 + rows[:, 1]
    now = world.w.ints[:, K.W_TICK] * world.tick_ns
    rows = rows.copy()
    rows[(stamps != now), 3] = -1
    return rows


class CrashingBatchLoopback(BatchLoopback):
    """A batched team in memory with one crash: at step record ``at`` learner ``victim``
    is replaced by a new BatchLearnerCore (a new identity, nothing kept); messages in
    flight to it are lost; the world hands it its last snapshot of each trial and
    replays every active world's episode (BatchWorldSim.replay_for_restarted)."""

    victim, at = 1, 100

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.records = 0
        self.kept = {}          # the victim's last snapshot per trial
        self.history = []       # every (robot, snapshot) published, in order
        self.missing = set()    # ids of those that never reached the world
        self.targets = None
        self.refused = None

    def on_snapshot(self, robot, snapshot):
        super().on_snapshot(robot, snapshot)
        self.history.append((robot, snapshot))
        if robot == self.victim:
            self.kept[int(snapshot.header["trial"])] = snapshot

    def replay(self, held):
        """The world's replay for the victim (BatchWorldSim.replay_for_restarted): its
        targets; the hand-backs, [(robot, trial, Snapshot)]."""
        self.targets, hand, self.refused = self.world.replay_for_restarted([self.victim],
                                                                           held)
        if self.refused:
            raise RuntimeError(self.refused)
        assert all(r == self.victim for r, _t, _s in hand), hand    # one learner lost
        return hand

    def on_command(self, robot, rows):
        if self.targets is not None:     # answers to an abandoned attempt: stale
            rows = stale_answers_dropped(self.world, rows)
        super().on_command(robot, rows)

    def publish_record(self, data):
        self.records += 1
        if self.records == self.at and self.targets is None and not self.world.done:
            self.crash()
            data = self.world.record()
        super().publish_record(data)

    def crash(self):
        v = self.victim
        self.queue = [m for m in self.queue if m[0] != v]
        old = self.learners[v]
        fresh = BatchLearnerCore(old.params, old.algorithm, v, old.k, old.base_seed)
        self.learners[v] = fresh
        introduce(self.learners)
        for _r, _t, s in self.replay(held_of(self.history, self.missing)):
            fresh.restore(s.header, s.tables[0])


def _run_crashing(team_class, algorithm, at, params=SHORT):
    """A 3-trial batched team of ``team_class`` (a crashing loopback), messages
    interleaved by a seed of ``at``, checked equal to the engine: (world, learners, team)."""
    team = {}

    def make(*a, **kw):
        team["t"] = team_class(*a, interleave=random.Random(at), **kw)
        return team["t"]
    world, learners, _ref = assert_batched_equals_engine(params, algorithm, 3, loopback=make)
    return world, learners, team["t"]


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("at", [40, 130])
def test_batched_learner_restarted_in_memory_equals_the_engine(algorithm, at):
    """Any member, mid-episode or near a boundary, rows in different episodes: the
    restarted learner's rows restart from the world's snapshots, the others rewind,
    and every trial equals train's (the last version of each episode)."""
    n = 4 if algorithm in ("cooperative", "shared", "separate") else 1
    victim = at % n

    class Crash(CrashingBatchLoopback):
        pass
    Crash.victim, Crash.at = victim, at
    world, learners, t = _run_crashing(Crash, algorithm, at)
    assert t.targets, "the crash came after every trial had finished"
    # rows replayed from a later episode than the first had their snapshot handed back
    assert any(e > 0 for e in t.targets.values()) or at < 60
    others = [l for i, l in enumerate(learners) if i != victim]
    for k in t.targets:
        assert all(l.rows.ints[k, K.REWINDS] == 1 for l in others)


class ResentFirstBatchLoopback(CrashingBatchLoopback):
    """The learner-restart race (msg_docs/recovery.md, "A learner restarts"), batched:
    the victim dies at the first record in which a row starts a later episode than its
    trial's first, before its snapshot of that trial's last episode reached the world
    (so the world replays that trial from its first episode and hands nothing back for
    it), and the new learner first gets that record, as the waiting world re-sent it
    before it saw the new ready, then the replay's."""

    lost = None

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.victim = len(self.learners) - 1       # the last robot

    def publish_record(self, data):
        rec = np.asarray(data, dtype=np.float64).reshape(self.world.k, -1)
        later = [k for k in range(rec.shape[0]) if rec[k, K.S_STEP] == 0
                 and rec[k, K.S_EPISODE] >= 1 and not rec[k, K.S_OVER]
                 and not rec[k, K.S_DONE]]
        if not later or self.targets is not None or self.world.done:
            BatchLoopback.publish_record(self, data)
            return
        old = np.array(data, dtype=np.float64)
        BatchLoopback.publish_record(self, old)     # the victim's copy is lost below
        self.lost = later
        for k in later:
            if k in self.kept:
                self.missing.add(id(self.kept[k]))
        self.crash()
        self.queue.append((self.victim, "step", None, old))    # re-sent, first
        BatchLoopback.publish_record(self, self.world.record())


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_restarted_batched_learner_that_first_gets_a_resent_record_rejoins(algorithm):
    """A row of the new learner whose first record is a later episode's start waits for
    a snapshot; one the world does not hold must not keep it waiting in front of the
    replay's record (team/batch_kernel.py _accept_steps: a row that has processed
    nothing begins at the newest episode start it got).  Every trial equals the
    engine's (before that rule the team stalled in every algorithm)."""
    world, learners, t = _run_crashing(ResentFirstBatchLoopback, algorithm, 7)
    assert t.lost and all(t.targets[k] == 0 for k in t.lost), (t.lost, t.targets)


class ResentWindowBatchLoopback(CrashingBatchLoopback):
    """The learner-restart race with episodes shorter than the re-send window (msg_docs/
    recovery.md, "A learner restarts", 3), batched: learner ``victim`` dies at record
    ``at``; the new one first gets the world's last 2N + 2 records (re-sent before the
    world saw its ``ready``: episode starts among them, a row may begin on one and go on
    through the abandoned attempt), then the replay's; the world's hand-back comes on
    ``restore`` as a message (so possibly after those records).  ``lost``: the world
    never got the victim's last snapshot of each trial (it hands back the one before, or
    none and replays the trial's first episode)."""

    lost = False

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.recent = deque(maxlen=P.resend_window(len(self.learners)))

    def publish_record(self, data):
        self.records += 1
        # (at a tick that waits for commands: the world's step() returns after it)
        if self.records >= self.at and self.targets is None and not self.world.done \
                and self.world.waits_for_commands():
            self.crash()
        else:
            self.recent.append(np.array(data, dtype=np.float64))
            BatchLoopback.publish_record(self, data)

    def crash(self):
        v = self.victim
        self.queue = [m for m in self.queue if m[0] != v]
        old = self.learners[v]
        self.learners[v] = BatchLearnerCore(old.params, old.algorithm, v, old.k, old.base_seed)
        introduce(self.learners)
        for data in self.recent:
            self.queue.append((v, "step", None, data))
        if self.lost:
            self.missing.update(id(s) for s in self.kept.values())
        for _r, _t, s in self.replay(held_of(self.history, self.missing)):
            self.queue.append((v, "restore", None, s))
        self.recent.clear()
        BatchLoopback.publish_record(self, self.world.record())


# (algorithm, max_iterations, the record of the crash, lost): episodes shorter than the
# re-send window, so that the re-sent records hold episode starts; the first four
# stalled before the hand-back rule (team/batch.py BatchLearnerCore._keep_handed_back)
SHORT_EPISODE_RESTARTS = [("cooperative", 2, 7, False), ("cooperative", 3, 7, False),
                          ("cooperative", 4, 7, False), ("cooperative", 4, 9, False),
                          ("cooperative", 1, 3, True), ("shared", 3, 7, False),
                          ("separate", 2, 5, True)]


@pytest.mark.parametrize("algorithm, cap, at, lost", SHORT_EPISODE_RESTARTS)
def test_restarted_batched_learner_that_began_on_resent_records_follows_the_replay(
        algorithm, cap, at, lost):
    """K > 1, as test_recovery.py's K = 1 test: the new learner's rows begin on episode
    starts among the re-sent records (a fresh row can begin its trial's first episode)
    and go on through the abandoned attempt; the world's hand-back comes after that, and
    a row that has begun keeps it as its start of the episode after it, to which the
    replay's first record takes it back (the kernel's rewind).  Before, the hand-back
    was ignored: the row waited for a delta or a tick of the abandoned attempt in front
    of the replay and the team stalled.  Every trial equals the engine's."""
    params = ModelParams().with_overrides(dict(episodes=4, max_iterations=cap))
    n = 3 if algorithm != "single" else 1

    class Crash(ResentWindowBatchLoopback):
        pass
    Crash.at, Crash.victim, Crash.lost = at, at % n, lost
    world, learners, t = _run_crashing(Crash, algorithm, at, params)
    assert t.targets, "the crash came after every trial had finished"


class LateHandBackBatchLoopback(CrashingBatchLoopback):
    """As CrashingBatchLoopback (the new learner restored before the replay, as from its
    own file), and the world's hand-back of the same snapshots arrives again on
    ``restore`` three records into the replay, after the rows began there
    (``unchanged``: the rows' kept starts are as before it)."""

    after, unchanged = 0, None

    def publish_record(self, data):
        super().publish_record(data)
        if self.targets is not None:
            self.after += 1
            if self.after == 3:
                v = self.learners[self.victim]
                starts = v.rows.ints[:, K.START0:K.START0 + 10].copy()
                for t, snap in self.kept.items():
                    if self.targets.get(t, 0) > 0:
                        v.restore(snap.header, snap.tables[0], handed_back=True)
                self.unchanged = np.array_equal(starts,
                                                v.rows.ints[:, K.START0:K.START0 + 10])


@pytest.mark.parametrize("algorithm", ["cooperative", "shared"])
def test_a_late_hand_back_leaves_a_row_that_began_at_its_episode_alone(algorithm):
    """A row that kept its own start of the episode the hand-back is for (it began
    there) keeps it: replacing it dated the attempt anew, so the replay's deltas sent
    before then that had not arrived yet were dropped as 'stale', and a cooperative row
    waited for them for good (seen once over ROS during this change: a learner killed
    by hand and restored from its journal; in memory the deltas are in by then, so the
    run alone does not show it).  Every trial equals the engine's."""
    class Crash(LateHandBackBatchLoopback):
        pass
    Crash.victim, Crash.at = 1, 130
    world, learners, t = _run_crashing(Crash, algorithm, 130)
    assert t.after >= 3 and any(e > 0 for e in t.targets.values()), t.targets
    assert t.unchanged, "the late hand-back replaced a start the row kept"


def test_a_replay_some_robot_cannot_return_to_is_refused():
    """The world would go back to an episode that a robot can return to neither by
    itself (a living row keeps its current and previous episode's start) nor from a
    snapshot the world holds (each robot's last two of each trial): it refuses with the
    reason and changes nothing.  Holding that snapshot, it hands it to every robot that
    needs it; a trial's first episode needs none (every row can begin it afresh)."""
    from boxpush_ros.team.batch import BatchWorldSim
    params = ModelParams().with_overrides(dict(episodes=5, max_iterations=60))

    def head(robot, trial, episode):
        return {"trial": trial, "episode": episode, "robot": robot, "decisions": 9,
                "n_tables": 1}
    w = BatchWorldSim(params, "cooperative", 2)
    w.w.ints[:, K.W_EPISODE] = 3
    held = HeldSnapshots()
    for k in range(2):
        for e in (0, 1, 2):         # robot 0: the last two are kept
            held.add(0, head(0, k, e), f"0:{k}:{e}")
        held.add(1, head(1, k, 0), f"1:{k}:0")      # the restarted one's newest ends 0
    assert held.ending(0, 0, 0) is None and held.newest(0, 1)[1] == "0:1:2"
    before = w.w.ints.copy()
    targets, hand, reason = w.replay_for_restarted([1], held)
    assert (targets, hand) == ({}, []), (targets, hand)
    assert "holds no snapshot of robot 0's episode 0 (it can return to episode 2" in reason
    np.testing.assert_array_equal(w.w.ints, before)
    # the world in episode 2: robots 0 and 2 go back to episode 1 by themselves
    for k in range(2):
        held.add(2, head(2, k, 0), f"2:{k}:0")
    w.w.ints[:, K.W_EPISODE] = 2
    targets, hand, reason = w.replay_for_restarted([1], held)
    assert reason is None and targets == {0: 1, 1: 1}
    assert hand == [(1, 0, "1:0:0"), (1, 1, "1:1:0")]   # robots 0 and 2 keep episode 1
    # robot 2 restarted now, nothing of it held: the trials' first episodes, afresh
    held = HeldSnapshots()
    targets, hand, reason = w.replay_for_restarted([2], held)
    assert reason is None and targets == {0: 0, 1: 0} and hand == []
    assert w.reach[(1, 0)] == 0 and w.reach[(0, 0)] == 0


class WorldCrashingBatchLoopback(BatchLoopback):
    """A batched team in memory whose world dies at step record ``at`` (before
    publishing it) and is started again with the same parameters: what was in flight
    still reaches the learners (their commands to the dead world are lost); the new
    world gets each learner's last published progress (its latched ``progress``),
    resumes every row (BatchWorldSim.resume) and publishes its first record.  The run
    then returns the episodes as the episode topic's readers keep them: the last
    version of each (trial, episode)."""

    at = 100

    def __init__(self, params, algorithm, trials, **kw):
        super().__init__(params, algorithm, trials, **kw)
        self.args = (params, algorithm, trials, kw.get("base_seed", 0))
        self.records, self.dead, self.plan = 0, False, None
        self.published = {}          # robot -> its last progress (the latched topic)
        self.stale = 0

    def publish_record(self, data):
        self.records += 1
        if self.records == self.at and self.plan is None and not self.world.done:
            self.dead = True
        if not self.dead:
            super().publish_record(data)

    def on_command(self, robot, rows):
        if self.dead:
            return                      # to a dead world: lost
        if self.plan is not None:       # answers to the previous world's records: stale
            status = self.world.submit(robot, rows)
            self.stale += status.count("stale")
            bad = [s for s in status if s not in ("ok", "idle", "stale")]
            if bad:
                raise RuntimeError(f"world rejected robot {robot}'s command: {status}")
            if self.world.ready() and not self.world.done:
                self.world.step(self)
            return
        super().on_command(robot, rows)

    def drain(self):
        while True:
            for learner in self.learners:           # what each would publish by now
                progress = learner.take_progress()
                if progress is not None:
                    self.published[learner.robot_id] = progress
            super().drain()
            if not self.dead:
                break
            self.restart_world()
        for row in self.world.worlds:
            last = {}
            for e in self.episodes:
                if e["trial"] == row.trial - row.done:
                    last[e["episode"]] = e
            row.episodes_done[:] = [last[e] for e in sorted(last)]
        return self.world, self.learners, self.finals

    def restart_world(self):
        from boxpush_ros.team.batch import BatchWorldSim
        for learner in self.learners:
            progress = learner.take_progress()
            if progress is not None:
                self.published[learner.robot_id] = progress
        params, algorithm, trials, seed = self.args
        self.world = BatchWorldSim(params, algorithm, trials, base_seed=seed)
        # {} for a fresh team (nobody reports an episode: all restarted without a file)
        self.plan = self.world.resume([self.published[i] for i in range(len(self.learners))])
        self.plan = {} if self.plan is None else self.plan
        self.dead = False
        self.publish_record(self.world.record())


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("at", [2, 40, 130])
def test_batched_world_restarted_in_memory_equals_the_engine(algorithm, at):
    """The world dies at step record ``at`` (right after the first, mid-episode, rows in
    different episodes) and a new one resumes from the learners' progress:
    every world rewinds to the start of its own episode, the learners' rows rewind with
    it, and every trial's episodes and final tables equal train's."""
    class Crash(WorldCrashingBatchLoopback):
        pass
    Crash.at = at
    world, learners, t = _run_crashing(Crash, algorithm, at)
    assert t.plan, "the crash came after every trial had finished"
    resumed = [k for k, e in t.plan.items() if e is not None]
    # every learner's row of a resumed trial went back to that episode's start
    assert resumed and all(l.rows.ints[k, K.REWINDS] >= 1 for l in learners
                           for k in resumed)


class TrialEndCrashingBatchLoopback(WorldCrashingBatchLoopback):
    """The world dies right after it published the record in which a trial ended (its
    row done), which only robot 0 received: robot 0 has finished that trial, the others
    are still in its last episode.  (Before, the new world refused: "trial t is finished
    for robot(s) [0] and not for robot(s) [1, 2]".)  ``every``: the record in which the
    last trial ends instead (every row done)."""

    every = False

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.seen, self.ended = set(), None

    def publish_record(self, data):
        rec = np.asarray(data, dtype=np.float64).reshape(self.world.k, -1)
        done = {k for k in range(rec.shape[0]) if rec[k, K.S_DONE]}
        if self.plan is None and not self.dead and done - self.seen \
                and (len(done) == rec.shape[0]) == self.every:
            self.ended = sorted(done - self.seen)
            self.queue.append((0, "step", None, rec.ravel().copy()))    # robot 0's copy
            self.dead = True
            return
        self.seen |= done
        if not self.dead:
            BatchLoopback.publish_record(self, data)


@pytest.mark.parametrize("algorithm", ["separate", "shared", "cooperative"])
def test_batched_world_dead_between_a_trials_end_and_every_learner_resumes(algorithm):
    """The trial that robot 0 finished and the others did not is replayed from its last
    episode's start (robot 0's finished row goes back there too), the other trials
    resume as usual, and every trial equals the engine's.  (Teams of several learners:
    with one, a trial is finished for all or none.)"""
    # a goal near the start: the trials end at different ticks
    near = SHORT.with_overrides(dict(goal_x=60.0, goal_y=30.0))
    world, learners, t = _run_crashing(TrialEndCrashingBatchLoopback, algorithm, 11, near)
    n_eps = learners[0].cfg.n_episodes
    assert t.ended and t.plan, "no trial ended before the others"
    for k in t.ended:
        assert t.plan[k] == n_eps - 1
        assert learners[0].rows.ints[k, K.REWINDS] >= 1     # the finished row went back


def test_batched_world_resume_refuses_rows_it_cannot_replay():
    """A trial some learners finished and others did not, or one whose learners can
    return to no common start: ValueError with the reason, nothing changed."""
    from boxpush_ros.team.batch import BatchWorldSim
    w = BatchWorldSim(SHORT, "cooperative", 2)
    before = w.w.ints.copy()

    def row(trial, episode, tick):
        return {"identity": 1.0, "trial": trial, "episode": episode, "tick": tick}
    fresh = [[row(-1, -1, -1)] * 2] * 3
    assert w.resume(fresh) is None
    n = w.wc.n_episodes   # one past the last episode: finished
    split = [[row(0, n, -1), row(1, 1, 50)], [row(0, 2, 40), row(1, 1, 50)],
             [row(0, n, -1), row(1, 1, 50)]]
    with pytest.raises(ValueError, match=r"trial 0 is finished for robot\(s\) \[0, 2\]"):
        w.resume(split)
    apart = [[row(0, 2, 40), row(1, 2, 80)]] * 2 + [[row(0, 2, 40), row(1, 0, 0)]]
    with pytest.raises(ValueError, match="trial 1: the learners can return to no common"):
        w.resume(apart)
    np.testing.assert_array_equal(w.w.ints, before)
    # finished for some, the others in its last episode, the finished ones kept its start:
    # the last episode again for all (the world died between the trial's end and them)
    end = [[row(0, n, 40), row(1, 1, 50)], [row(0, n - 1, 40), row(1, 1, 50)],
           [row(0, n - 1, 40), row(1, 1, 50)]]
    assert BatchWorldSim(SHORT, "cooperative", 2).resume(end) == {0: n - 1, 1: 1}
    plan = w.resume([[row(0, n, -1), row(1, 2, 80)]] * 2 + [[row(0, n, -1), row(1, 1, 30)]])
    assert plan == {0: None, 1: 1}
    assert w.worlds[0].done and not w.worlds[1].done and w.worlds[1].episode == 1
    assert w.tick == w.worlds[1].tick > 80


# --- over ROS: separate processes ---------------------------------------------------
ROS_SHORT = ModelParams().with_overrides(dict(episodes=3, max_iterations=250))
# A fault the launcher injects lands a moment after it sees the summaries that trigger
# it; under load a ROS_SHORT run (1,000 ticks, ~1-3 s) could end within that moment (a
# kill then came after the learner had finished).  These runs last 3-4 times as long,
# and their trial 1 still ends after trial 0 (the last snapshots assert_matches_engine
# reads), for both algorithms the faulted tests run.
ROS_FAULTED = ROS_SHORT.with_overrides(dict(episodes=6, max_iterations=500))


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("how, algorithm", [("by_hand", "cooperative"),
                                            ("respawn", "cooperative"), ("respawn", "shared")])
def test_batched_learner_killed_and_restarted_equals_train(how, algorithm, tmp_path):
    """SIGKILL of one learner of a batched team (K = 2) mid-run; the same command starts
    it again (by hand, or the launcher's respawn); the world hands it its last snapshot
    of each trial, every world replays its episode, and every trial's episodes and
    final tables equal train's.  Shared: its replicas learn from the step records alone
    (no peer deltas); a replayed row starts at an episode's first record, where no
    transition is pending."""
    import glob

    from boxpush_ros.nodes.launch import run_team_processes
    from test_recovery import KillOnce
    from test_ros_team import assert_matches_engine
    # by hand: late enough that both trials' first snapshots are with the world; mid-run
    # (ROS_FAULTED)
    params = ROS_FAULTED
    fault = KillOnce(1, after=3 if how == "by_hand" else 1, restart=how == "by_hand")
    run = run_team_processes(params, algorithm, trials=2, timeout=240, batch=True,
                             log_dir=str(tmp_path), fault=fault,
                             respawn=1 if how == "respawn" else 0)
    assert fault.killed_at is not None, "the run ended before the fault"
    assert fault.exited_before is None, \
        f"learner 1 had exited ({fault.exited_before}) before the kill: not mid-run"
    assert_matches_engine(run, params, algorithm, 2)
    if how == "respawn":
        assert run.restarts == {"batch_learner_1": 1}
    log = "".join(open(p).read() for p in glob.glob(str(tmp_path / "*world_sim*.log")))
    assert "robot 1 restarted (new identity): replaying 2 trial(s)" in log
    if how == "by_hand":
        assert "(2 snapshot(s) handed back)" in log
        # each trial from its own checkpoint journal (the launcher's private folder) or
        # from the world's snapshot (a row that has observed nothing takes the last one
        # it gets; once it has, a later one is stale): both are the same snapshot
        restored = open(tmp_path / "batch_learner_1.log").read()
        from_file = re.search(r"restored (\d+) trial\(s\) from", restored)
        assert restored.count("from the world's snapshot") \
            + (int(from_file.group(1)) if from_file else 0) >= 2, restored[-2000:]


def _experiment_killed(tmp_path, ros_env, needles, settle=0.0):
    """``experiment --trials 2`` (a batched cooperative team, as a user runs it; respawn
    by default) whose children named by ``needles`` (command-line parts) are SIGKILLed
    together from outside once its world logged a first episode end (the team is
    running: a learner killed before the start would only join late; seen under load
    with the learner's own "waiting for the world" line as the marker), ``settle`` s
    later.  Checks that it exits 0 and that episodes.csv is byte-identical to train's;
    returns (run.json, its log folder)."""
    import json
    import signal
    import subprocess
    import sys
    import time

    from test_recovery import _child_with
    base = ["--algorithm", "cooperative", "--trials", "2", "--episodes", "3",
            "--max-iterations", "250", "--quiet"]
    out = tmp_path / "ros"
    p = subprocess.Popen([sys.executable, "-m", "boxpush_ros", "experiment", *base,
                          "--out", str(out)],
                         env=dict(ros_env, BOXPUSH_SPAWN="exec"),   # children of experiment
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    logs = out / "logs" / "cooperative"
    log = logs / "batch_world_sim_3.log"
    end = time.monotonic() + 180
    while time.monotonic() < end and p.poll() is None and not (
            log.exists() and "episode 0:" in log.read_text(errors="replace")):
        time.sleep(0.1)
    time.sleep(settle)
    victims = [_child_with(p.pid, needle) for needle in needles]
    assert None not in victims, p.communicate()[1][-2000:]
    for pid in victims:
        os.kill(pid, signal.SIGKILL)
    err = p.communicate(timeout=400)[1]
    assert p.returncode == 0, err[-2000:]
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "ok" and run["trials_per_tick"] == 2
    tr = subprocess.run([sys.executable, "-m", "boxpush_ros", "train", *base, "--out",
                         str(tmp_path / "headless")], env=ros_env, capture_output=True,
                        text=True, timeout=300)
    assert tr.returncode == 0, tr.stderr[-2000:]
    assert (out / "episodes.csv").read_bytes() == \
        (tmp_path / "headless" / "episodes.csv").read_bytes()
    return run, logs


@pytest.mark.ros
@pytest.mark.slow
def test_experiment_respawns_a_killed_batched_learner_and_equals_train(tmp_path, ros_env):
    """``experiment --trials 2``: one of its learners is SIGKILLed from outside,
    respawned, every world replays its episode, and episodes.csv is byte-identical to
    train's."""
    run, logs = _experiment_killed(tmp_path, ros_env, ["__node:=learner_1"])
    assert run["restarts"] == {"cooperative": {"batch_learner_1": 1}}, run["restarts"]
    assert "robot 1 restarted (new identity)" in (logs / "batch_world_sim_3.log").read_text()


@pytest.mark.ros
@pytest.mark.slow
def test_experiment_respawns_a_killed_batched_world_and_equals_train(tmp_path, ros_env):
    """``experiment --trials 2``: its world is SIGKILLed from outside inside the second
    episodes; it is respawned with the same command, resumes every world at its episode,
    and episodes.csv is byte-identical to train's."""
    run, logs = _experiment_killed(tmp_path, ros_env, ["batch_world_sim"], settle=0.3)
    assert run["restarts"] == {"cooperative": {"batch_world_sim_3": 1}}, run["restarts"]
    assert "resuming there" in (logs / "batch_world_sim_3.log").read_text()


def _team_past_its_first_episode(tmp_path, ros_env, world_extra):
    """A batched cooperative team (K = 2) as separate processes, short timeouts
    (give_up_after 8 s, world_timeout 20 s), once the world logged its first episode end.

    The batched kernels are compiled first, as run_team_processes does: on a fresh
    clone's cold numba cache the learners' first tick would otherwise take longer than
    give_up_after and the world would give up before the fault (seen in CI)."""
    import time

    from boxpush_ros.nodes.launch import Team, team_commands
    from boxpush_ros.nodes.zygote import warm_kernels
    warm_kernels(batch=True)
    commands = team_commands(ROS_SHORT, "cooperative", trials=2, step_timeout=0.5, batch=True,
                             world_extra={"give_up_after": 8.0, "observers": 0, **world_extra},
                             learner_extra={"observers": 0, "world_timeout": 20.0})
    team = Team(commands, ros_env, str(tmp_path))
    log = tmp_path / "batch_world_sim_3.log"
    deadline = time.monotonic() + 90
    while "episode 0:" not in log.read_text() and team.procs[-1].poll() is None \
            and time.monotonic() < deadline:
        time.sleep(0.05)
    if "episode 0:" not in log.read_text():
        team.close()
        pytest.fail("the batched team did not finish a first episode before the fault: "
                    + log.read_text()[-1500:])
    return team, log


@pytest.mark.ros
@pytest.mark.slow
def test_batched_world_gives_up_on_a_lost_learner_and_keeps_what_is_complete(tmp_path,
                                                                              ros_env):
    """No restart: the batched world names the missing robot and the tick in one line,
    exits 1 after give_up_after, and its bag holds the completed episodes (equal to
    train's); the other learners, whose world is then gone, give up after world_timeout."""
    import time

    from boxpush_ros.analysis.bagdata import load_bag
    from boxpush_ros.core.trials import run_comparison
    bag = tmp_path / "bag"
    team, log = _team_past_its_first_episode(tmp_path, ros_env, {
        "record": str(bag), "record_metadata": "{}"})
    try:
        team.procs[0].kill()
        killed = time.monotonic()
        code = team.procs[-1].wait(timeout=60)
        waited = time.monotonic() - killed
        others = [team.procs[k].wait(timeout=90) for k in (1, 2)]
    finally:
        team.close()
    assert code == 1 and waited >= 8.0
    lines = [ln for ln in log.read_text().splitlines() if "giving up" in ln]
    # the robots whose commands the world waits for: robot 0 itself, or (its command for
    # the tick already in) a peer that waits for robot 0's delta to answer
    assert len(lines) == 1 and re.search(r"waiting for robot\(s\) \[\d", lines[0]) \
        and "at tick" in lines[0], lines
    assert others == [1, 1]
    for k in (1, 2):
        gave_up = [ln for ln in (tmp_path / f"batch_learner_{k}.log").read_text().splitlines()
                   if "giving up" in ln]
        assert len(gave_up) == 1 and "world_timeout" in gave_up[0]
    data = load_bag(str(bag))           # closed on the way out: all of it readable
    done = len(data.table["episode"])
    assert done >= 1
    ref = run_comparison(ROS_SHORT, ["cooperative"], 2, 0)
    for trial, episode, iterations in zip(data.table["trial"], data.table["episode"],
                                          data.table["iterations"]):
        assert iterations == ref.episodes["iterations"][trial, episode]


@pytest.mark.ros
@pytest.mark.slow
def test_batched_world_killed_and_restarted_resumes_exactly_into_one_bag(tmp_path):
    """SIGKILL of a recording batched world (K = 2, cooperative, separate processes)
    mid-run; the same command starts it again (by hand): it resumes every world at the
    start of its own episode from the learners' progress, the learners rewind their
    rows, every trial's episodes and final tables equal train's, and its bag stays one
    bag (a second storage file) that rosbags and load_bag read whole, each replayed
    episode superseded by its last version."""
    from boxpush_ros.analysis.bagdata import load_bag
    from boxpush_ros.core.trials import run_comparison
    from boxpush_ros.nodes.launch import run_team_processes
    from test_recovery import KillOnce, assert_one_bag_of_two_files
    from test_ros_team import assert_matches_engine
    import time

    class KillMidEpisode(KillOnce):
        """Once the first episodes are in, a moment later: inside the next ones."""
        def __call__(self, team, monitor):
            if len(monitor.episodes) >= self.after and self.killed_at is None:
                self.first = getattr(self, "first", time.monotonic())
                if time.monotonic() - self.first >= 0.3:
                    super().__call__(team, monitor)
    bag = tmp_path / "bag"
    fault = KillMidEpisode(-1, after=2, restart=True)
    run = run_team_processes(ROS_SHORT, "cooperative", trials=2, timeout=240, batch=True,
                             log_dir=str(tmp_path), fault=fault,
                             world_extra={"record": str(bag), "record_metadata": "{}"})
    assert fault.killed_at is not None, "the run ended before the fault"
    assert_matches_engine(run, ROS_SHORT, "cooperative", 2)
    log = (tmp_path / "batch_world_sim_3.log").read_text()
    assert log.count("all learners ready: starting") == 1
    assert "the learners are at (trial:episode)" in log and "resuming there" in log
    assert_one_bag_of_two_files(bag)
    data = load_bag(str(bag))
    ref = run_comparison(ROS_SHORT, ["cooperative"], 2, 0)
    order = np.lexsort((data.table["episode"], data.table["trial"]))
    for f in ("iterations", "return", "reached_goal", "collisions"):
        assert np.array_equal(np.asarray(data.table[f])[order], ref.episodes[f].ravel()), f
    for (robot, trial), table in data.trial_q_tables.items():
        assert np.array_equal(table, ref.q_tables[trial, robot])
    assert sorted(data.trial_q_tables) == [(i, t) for i in range(3) for t in range(2)]
    # the abandoned attempt's step records are in the bag too; each path is the last
    # attempt's alone (its first record to its episode_over)
    n_eps = ref.episodes["iterations"].shape[1]
    assert sorted(data.paths) == [(t, e) for t in range(2) for e in range(n_eps)]
    for (t, e), path in data.paths.items():     # cooperative: one move per iteration
        assert len(path) == ref.episodes["iterations"][t, e] + 1, (t, e)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("which", [1, -1], ids=["learner", "world"])
def test_batched_member_stopped_for_60_s_recovers_exactly(which, tmp_path):
    """A batched cooperative team (K = 2, separate processes): the world or a learner
    SIGSTOPped for 60 s once both trials' first episodes are done, then SIGCONT (the
    120 s participant lease keeps it in discovery): the waiting world's re-sent record
    and the learners' re-sent answers restart the lockstep; every trial's episodes and
    final tables equal train's."""
    from boxpush_ros.nodes.launch import run_team_processes
    from test_recovery import StopFor
    from test_ros_team import assert_matches_engine
    stall = StopFor(which, 60.0, after=2)
    run = run_team_processes(ROS_FAULTED, "cooperative", trials=2, timeout=400, batch=True,
                             log_dir=str(tmp_path), fault=stall)
    assert stall.resumed_at is not None, "the run ended before the stall was over"
    assert_matches_engine(run, ROS_FAULTED, "cooperative", 2)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("which", [1, -1], ids=["learner", "world"])
def test_batched_member_stalled_past_the_lease_rejoins_and_recovers_exactly(which, tmp_path):
    """As test_recovery's K = 1 test: a 5 s participant lease, a 15 s SIGSTOP; the
    resumed member rejoins with a new DDS participant, the run equals train's.  While a
    learner is stopped, the world's waiting lines say what it waits for and what its DDS
    sees (as the K = 1 world's); while the world is, the learners' do."""
    import re
    from test_recovery import stall_past_the_lease
    log = stall_past_the_lease(which, tmp_path, batch=True)
    assert log.count("rejoined the team with a new DDS participant") == 1
    if which == -1:     # the learners waited 15 s: what for, and what their DDS saw
        learner = (tmp_path / "batch_learner_0.log").read_text()
        assert re.search(r"robot 0: no new step record taken for \d+ s \(last step record "
                         r"\d+ s ago\); its trials at \(trial:episode\) [\d:, -]+, last "
                         r"tick/stage [\d/, -]+; sees \d+ step writer\(s\), \d+ cmd reader",
                         learner), learner[-3000:]
    if which == 1:
        world = (tmp_path / "batch_world_sim_3.log").read_text()
        assert re.search(r"still waiting for robot\(s\) \[[\d, ]*1[\d, ]*\] \([\d.]+ s; "
                         r"re-sending the step records; \d+ step reader\(s\), cmd writers "
                         r"per robot \[\d+, \d+, \d+\]\)", world), world[-3000:]


# --- the world and a learner lost together (msg_docs/recovery.md) -----------------------
class LoseWorldAndLearner:
    """SIGKILL the batched world and learner ``robot`` together once ``after`` episode
    summaries are in, then start both again with the same commands, as a person would."""

    def __init__(self, robot, after):
        self.robot, self.after = robot, after
        self.killed_at = None

    def __call__(self, team, monitor):
        import signal
        import time
        if self.killed_at is not None or len(monitor.episodes) < self.after:
            return
        self.killed_at = time.monotonic()
        victims = [len(team.procs) - 1, self.robot]
        for k in victims:
            team.procs[k].send_signal(signal.SIGKILL)
        for k in victims:
            team.procs[k].wait(timeout=10)
        for k in victims:
            team.restart(k)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_batched_world_and_learner_lost_together_restart_with_the_same_commands(tmp_path,
                                                                                ros_env):
    """K = 2, cooperative, separate processes, the learners' default checkpoint location
    (no checkpoint parameter): the world and learner 1 SIGKILLed together inside the
    second episodes and started again with the same commands; learner 1 restores its
    rows from its journal, the world resumes every trial where all can return, and every
    trial's episodes and final tables equal train's.  A finished run leaves no file."""
    import glob

    from boxpush_ros.nodes.launch import run_team_processes
    from test_ros_team import assert_matches_engine
    home = os.path.join(ros_env["ROS_HOME"], "boxpush", "checkpoints")
    fault = LoseWorldAndLearner(1, after=3)
    run = run_team_processes(ROS_SHORT, "cooperative", trials=2, timeout=400, batch=True,
                             env=ros_env, log_dir=str(tmp_path), fault=fault,
                             checkpoint_dir="")
    assert fault.killed_at is not None, "the run ended before the fault"
    assert_matches_engine(run, ROS_SHORT, "cooperative", 2)
    world = "".join(open(p).read() for p in glob.glob(str(tmp_path / "*world_sim*.log")))
    assert "resuming there" in world, world[-2000:]
    learner = (tmp_path / "batch_learner_1.log").read_text()
    assert f"from {home}" in learner and "left by an unfinished run" in learner, \
        learner[-2000:]
    left = [f for _, _, files in os.walk(home) for f in files]
    assert left == [], left


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_experiment_respawns_a_batched_world_and_learner_lost_together(tmp_path, ros_env):
    """``experiment --trials 2``: its world and learner 1 SIGKILLed together from outside
    inside the second episodes; both are respawned, the learner finds its journal (the
    run's private folder), the world resumes, and episodes.csv is byte-identical to
    train's.  (Before, a batched learner kept no file: the new world refused.)"""
    run, logs = _experiment_killed(tmp_path, ros_env, ["batch_world_sim", "__node:=learner_1"],
                                   settle=0.3)
    assert run["restarts"] == {"cooperative": {"batch_world_sim_3": 1,
                                               "batch_learner_1": 1}}, run["restarts"]
    assert "resuming there" in (logs / "batch_world_sim_3.log").read_text()
    learner = (logs / "batch_learner_1.log").read_text()
    assert "restored " in learner and ".journal" in learner, learner[-2000:]


class LosesLearners:
    """What a loopback that loses learners while the world lives does (this file's
    batched one, test_recovery_several.py's K = 1 one): it keeps every snapshot
    published and those lost in flight; :meth:`lose` replaces learners and plans one
    replay for them with the snapshots the world holds.  ``lost[robot]``: how many of
    its newest snapshots of trial ``trial`` (0) never reached the world (it holds an
    older one, or none)."""

    robots, apart, at, lost, trial = (2, 0), True, 2, {0: 1}, 0

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.history = []       # every (robot, snapshot) published, in order
        self.missing = set()    # ids of those that never reached the world
        self.stage = 0          # learners replaced so far
        self.targets, self.handed = [], []

    def on_snapshot(self, robot, snapshot):
        super().on_snapshot(robot, snapshot)
        self.history.append((robot, snapshot))

    def lose(self, robots):
        """Replace ``robots``' learners (``new_learner(old, its snapshots of the trial)``;
        messages in flight to them lost) and plan the world's one replay for them: its
        hand-backs, [(robot, trial, Snapshot)]."""
        for robot in robots:
            self.stage += 1
            self.queue = [m for m in self.queue if m[0] != robot]
            mine = [s for r, s in self.history
                    if r == robot and int(s.header["trial"]) == self.trial]
            self.learners[robot] = self.new_learner(self.learners[robot], mine)
            self.missing.update(id(s) for s in mine[len(mine) - self.lost.get(robot, 0):])
        introduce(self.learners)
        targets, hand, refused = self.world.replay_for_restarted(
            robots, held_of(self.history, self.missing))
        assert not refused, refused
        self.targets.append(targets)
        self.handed.append(sorted({(r, t, int(s.header["episode"])) for r, t, s in hand}))
        return hand


class SeveralLostBatchLoopback(LosesLearners, BatchLoopback):
    """Batched learners lost while the world lives (a container of learners killed:
    msg_docs/recovery.md, "Several learners lost at once").  Once trial 0 is a
    tick into its episode ``at``, learner ``robots[0]`` is replaced (a new identity,
    nothing kept); with ``apart``, ``robots[1]`` is replaced after the first one answered
    the world's replay (its rows began there) and before the world steps on, else both
    at once (one replay for both).  ``lost``: :class:`LosesLearners`.  The world's
    hand-backs (BatchWorldSim.replay_for_restarted) go out on ``restore`` as messages,
    in any order with the records."""

    def on_command(self, robot, rows):
        if self.apart and self.stage == 1 and robot == self.robots[0]:
            # the first one answered the replay's first record: the second one is lost
            # before the world steps on, its replay the next tick
            self.replace([self.robots[1]])
        if self.stage:          # answers to an abandoned attempt: stale
            rows = stale_answers_dropped(self.world, rows)
        super().on_command(robot, rows)

    def publish_record(self, data):
        w0 = self.world.worlds[0]
        if self.stage == 0 and w0.episode == self.at and w0.tick > w0.episode_start_tick + 1 \
                and not self.world.done:
            self.replace(self.robots[:1] if self.apart else self.robots)
            return
        super().publish_record(data)

    @staticmethod
    def new_learner(old, _snapshots):
        return BatchLearnerCore(old.params, old.algorithm, old.robot_id, old.k, old.base_seed)

    def replace(self, robots):
        for robot, _trial, snap in self.lose(robots):
            self.queue.append((robot, "restore", None, snap))
        BatchLoopback.publish_record(self, self.world.record())


# (robots, apart, at, lost, trial 0's replays, what the second replay hands back: (robot,
# trial 0, the episode its snapshot ends)); before the planned replay each of these ended
# with wrong returns (before the kernel's 'lost' rule) or stopped (after it)
SEVERAL_LOST = [
    # the container test's case: learner 2's row began episode 2 from its hand-back, then
    # the world goes back to episode 1 for learner 0 and hands learner 2 its snapshot
    # before (the one that ends episode 0)
    ((2, 0), True, 2, {0: 1}, [2, 1], [(0, 0, 0), (2, 0, 0)]),
    # learner 1's newest lost: trial 0 back to episode 1; then learner 2, whose newest
    # snapshot starts episode 2, joins there with its older one (before: the world
    # refused, "trial 0 is in episode 1, and the world holds a snapshot of its episode
    # 1": the container test's learners variant, once in 4 runs)
    ((1, 2), True, 2, {1: 1}, [1, 1], [(2, 0, 0)]),
    # the same two at once: one replay, learner 2 handed its older snapshot at once
    ((2, 0), False, 2, {0: 1}, [1], [(0, 0, 0), (2, 0, 0)]),
    # the world holds no snapshot of learner 0's trial 0: its first episode, which
    # learner 2's row (begun at episode 1) begins afresh
    ((2, 0), True, 1, {0: 1}, [1, 0], []),
    # learner 1 first, its newest lost (the living rows go back to episode 1, keeping no
    # start before it), then learner 0 with nothing held: every row afresh
    ((1, 0), True, 2, {1: 1, 0: 2}, [1, 0], []),
]


@pytest.mark.parametrize("algorithm", ["cooperative", "shared", "separate"])
@pytest.mark.parametrize("robots, apart, at, lost, replays, handed", SEVERAL_LOST)
def test_several_batched_learners_lost_at_once_recover_exactly(algorithm, robots, apart, at,
                                                                lost, replays, handed):
    """Two learners of a batched team lost, one record apart or at once, the world
    alive, the world missing the newest snapshots of one of them: each replay goes back
    to the earliest episode a restarted robot can return to, and every robot that cannot
    return to its start is handed the snapshot before it (or begins a trial's first
    episode afresh).  Every trial equals the engine's.  Before (the world took each
    restarted robot alone, with its newest snapshot) learner 2's row was replayed an
    episode it kept no start of: wrong returns, then (the kernel's 'lost' rule) a team
    that stopped there."""
    def make(*a, **kw):
        class Lost(SeveralLostBatchLoopback):
            pass
        Lost.robots, Lost.apart, Lost.at, Lost.lost = robots, apart, at, lost
        team["t"] = Lost(*a, interleave=random.Random(at + 7 * apart), **kw)
        return team["t"]
    team = {}
    assert_batched_equals_engine(SHORT, algorithm, 2, loopback=make)
    t = team["t"]
    assert t.stage == 2 and [tg[0] for tg in t.targets] == replays, t.targets
    assert [h for h in t.handed[-1] if h[1] == 0] == handed, t.handed
