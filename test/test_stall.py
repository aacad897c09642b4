"""Stalls in memory (msg_docs/recovery.md, "Stalls and lost messages"): a participant
stopped longer than the DDS lease loses every lockstep message to and from it, on both
sides; the world's re-sent step records and the learners' re-sent answers (team layer:
``Loopback.timeout``, ``LearnerCore.poll``) bring the team back, and the run equals the
headless engine's.

The ROS test of the same (test_recovery.py, SIGSTOP for 60 s) depends on when the stop
hits; here every cut point of a stretch around an episode boundary is tried.
"""

import functools
import random
from collections import Counter, deque

import numpy as np
import pytest

from boxpush_ros.core.params import ModelParams
from boxpush_ros.core.trials import run_comparison
from boxpush_ros.team.learner import Command, Delta, LearnerCore
from boxpush_ros.team.loopback import Loopback, Stalled
from boxpush_ros.team import protocol as P

PARAMS = ModelParams().with_overrides(dict(episodes=2, max_iterations=30))


class Partitioned(Loopback):
    """The team in memory with one member (``"world"`` or a robot) stopped: from the
    ``at``-th message sent on, every message to or from it is lost (step records,
    commands, deltas), those still in flight too except a seeded share ``keep`` (sent
    before the peers dropped it).  The stop ends when nothing is left to deliver (the
    rest of the team waits); then the world's timeout re-sends."""

    def __init__(self, params, algorithm, member, at, keep=0.0, seed=0):
        super().__init__(params, algorithm)
        self.member, self.at, self.keep = member, at, keep
        self.rng = random.Random(seed)
        self.sent = 0
        self.cut = self.resumed = False
        self.lost = Counter()
        self.ticks = []         # the world's tick when each message was sent
        self.over_ticks = []    # ticks of the episode_over records

    def publish_observation(self, obs):
        if obs.step["episode_over"]:
            self.over_ticks.append(obs.step["tick"])
        super().publish_observation(obs)

    def _involves(self, dest, kind, payload) -> bool:
        if self.member == "world":
            return kind == "step"
        return dest == self.member or (kind == "delta" and payload[0] == self.member)

    def _count(self):
        """One more message sent (a record, a delta, a command): the stop may begin."""
        self.sent += 1
        self.ticks.append(self.world.tick)
        if self.sent == self.at:
            self.cut = True
            kept = []
            for item in self.queue:
                if self._involves(*item) and self.rng.random() >= self.keep:
                    self.lost[item[1]] += 1
                else:
                    kept.append(item)
            self.queue = kept

    def send(self, dest, kind, payload):
        self._count()
        if self.cut and self._involves(dest, kind, payload):
            self.lost[kind] += 1
            return
        super().send(dest, kind, payload)

    def on_command(self, robot, cmd):
        self._count()
        if self.cut and self.member in ("world", robot):
            self.lost["cmd"] += 1
            return
        super().on_command(robot, cmd)

    def timeout(self):
        if self.cut:
            self.cut, self.resumed = False, True
        super().timeout()


@functools.lru_cache
def reference(params, algorithm):
    return run_comparison(params, [algorithm], 1, 0)


def assert_engine(world, finals, algorithm, params=PARAMS):
    ref = reference(params, algorithm)
    assert np.array_equal([e["iterations"] for e in world.episodes_done],
                          ref.episodes["iterations"].ravel())
    assert np.array_equal([e["return"] for e in world.episodes_done],
                          ref.episodes["return"].ravel())
    for i in range(world.spec.n_robots):
        assert np.array_equal(finals[i], ref.q_tables[0, world.spec.table_of_robot[i]])


def boundary_sends(algorithm):
    """Indices of the messages sent from two ticks before the first episode's end to
    four after it (the stall tests stop a member there)."""
    dry = Partitioned(PARAMS, algorithm, "world", at=-1)
    dry.run()
    end = dry.over_ticks[0]
    return [k + 1 for k, t in enumerate(dry.ticks) if end - 2 <= t <= end + 4]


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["cooperative", "shared"])
@pytest.mark.parametrize("member", ["world", 0, 1, 2])
def test_a_stop_at_any_point_around_an_episode_end_recovers_exactly(algorithm, member):
    for at in boundary_sends(algorithm):
        for keep in (0.0, 0.5):
            team = Partitioned(PARAMS, algorithm, member, at, keep, seed=at)
            world, learners, finals = team.run()
            assert team.resumed and sum(team.lost.values()) > 0, (at, keep)
            assert_engine(world, finals, algorithm)


@pytest.mark.slow
@pytest.mark.parametrize("member", ["world", 1])
def test_a_stop_mid_episode_under_the_joint_schedule_recovers_exactly(member):
    params = PARAMS.with_overrides(dict(coop_schedule="joint"))
    dry = Partitioned(params, "cooperative", member, at=-1)
    dry.run()
    for at in range(len(dry.ticks) // 3, len(dry.ticks) // 3 + 12):
        team = Partitioned(params, "cooperative", member, at, keep=0.3, seed=at)
        world, _, finals = team.run()
        assert team.resumed
        assert_engine(world, finals, "cooperative", params)


def test_without_the_learners_re_sent_answers_a_stopped_world_hangs():
    """The control of the sweeps above: the same stops of the world, with learners that
    keep no answers to send again, leave the team waiting for good (a command sent while
    the world was stopped is lost, and only its re-send brings it back)."""
    hung = 0
    for at in boundary_sends("cooperative")[:12]:
        team = Partitioned(PARAMS, "cooperative", "world", at)
        for learner in team.learners:
            learner._recent = deque(maxlen=0)
        try:
            team.run()
        except Stalled as e:
            assert "waits for" in str(e)
            hung += 1
        team = Partitioned(PARAMS, "cooperative", "world", at)
        world, _, finals = team.run()
        assert_engine(world, finals, "cooperative")
    assert hung > 0


def test_a_learner_answers_a_repeated_record_with_its_last_commands_and_deltas():
    """The re-send rule itself (LearnerCore): the world's record again (the newest the
    learner had) brings back its recent answers; an older repeated one does not."""
    team = Loopback(PARAMS, "cooperative")
    team.run(max_ticks=12)
    learner = team.learners[0]
    for dest, kind, (key, value) in team.queue:     # what is still in flight to it
        if dest == 0:
            learner.on_step(value) if kind == "step" else learner.on_delta(key, value)
    learner.poll()
    assert learner.poll() == [] and not learner.dropped
    learner.on_step(team.recent[-1][1])     # the world's newest record again
    again = learner.poll()
    assert again and all(isinstance(m, (Command, Delta)) for m in again)
    assert len(again) <= P.resend_window(3)
    assert any(isinstance(m, Command) for m in again)
    assert sum(learner.dropped.values()) == 1
    learner.on_step(team.recent[0][1])      # an older record again: nothing to answer
    assert learner.poll() == []


def test_a_team_that_cannot_recover_raises_stalled_naming_what_it_waits_for():
    """Everything to robot 1 lost for good: the in-memory team stops after
    ``max_timeouts`` re-sends without progress, naming what each learner waits for."""

    class Deaf(Loopback):
        def send(self, dest, kind, payload):
            if dest != 1 or self.world.tick < 5:
                super().send(dest, kind, payload)

    team = Deaf(PARAMS, "cooperative")
    with pytest.raises(Stalled, match=r"robot 1 waits for the step record of tick \d+"):
        team.run()
    assert team.timeouts == team.max_timeouts


def test_a_learner_names_the_peer_delta_it_waits_for():
    """Every delta to robot 1 lost for good: it waits in Eq. 4 for a neighbour's delta,
    and says which (its waiting and give-up log lines use the same words)."""

    class NoDeltasTo1(Loopback):
        def send(self, dest, kind, payload):
            if not (dest == 1 and kind == "delta" and self.world.tick >= 5):
                super().send(dest, kind, payload)

    assert LearnerCore(PARAMS, "cooperative", 1).waiting_for() == "the first step record"
    with pytest.raises(Stalled, match=r"robot 1 waits for robot \d's delta of trial 0 "
                                      r"episode 0 step \d+ \(tick \d+\)"):
        NoDeltasTo1(PARAMS, "cooperative").run()

