"""Several single-trial (K = 1) learners lost at once while the world lives
(msg_docs/recovery.md, "Several learners lost at once"): the world plans the pending
restarts together (``WorldSim.replay_for_restarted``, the rule ``world_sim.plan_replay``
the batched world applies to each of its rows), keeps each robot's last two snapshots
(``HeldSnapshots``) and hands the snapshot before the replayed episode to every robot
that cannot return there by itself.  In memory (``team.loopback``), as
test_batch_recovery.py's several-lost tests for K > 1."""

import random

import numpy as np
import pytest

from boxpush_ros.core.params import ModelParams
from boxpush_ros.core.trials import run_comparison
from boxpush_ros.team import world_sim as W
from boxpush_ros.team.learner import LearnerCore
from boxpush_ros.team.loopback import Loopback, Stalled
from boxpush_ros.team.world_sim import HeldSnapshots
from test_batch_recovery import LosesLearners

SHORT = ModelParams().with_overrides(dict(episodes=3, max_iterations=60))


class SeveralLostLoopback(LosesLearners, Loopback):
    """A K = 1 team in memory that loses learners while the world lives: in episode
    ``at``, a few ticks in, learner ``robots[0]`` is replaced (a new LearnerCore, a new
    identity, nothing kept); with ``apart``, ``robots[1]`` is replaced once the first one
    answered the world's replay (it began there) and before the world steps on, else
    both at once (one replay for both).  ``lost``: :class:`LosesLearners`.  With
    ``checkpoint`` a replaced learner first restores its own newest snapshot (its
    checkpoint file, as a respawned learner node does), also one the world never got.
    The world's hand-backs go out on ``restore`` as messages, in any order with the
    records."""

    checkpoint = False

    def on_command(self, robot, cmd):
        w = self.world
        now = cmd.stamp_ns == w.tick * w.tick_ns
        if self.stage == 0 and (w.trial, w.episode) == (self.trial, self.at) \
                and w.step_index >= 2 and not w.done:
            self.replace(self.robots[:1] if self.apart else self.robots)
        elif self.apart and self.stage == 1 and robot == self.robots[0] and now:
            # the first one answered the replay: the second one is lost before the
            # world steps on, its replay at once
            self.replace([self.robots[1]])
        if cmd.stamp_ns != w.tick * w.tick_ns:
            return      # an answer to an abandoned attempt: the world drops it as stale
        super().on_command(robot, cmd)

    def new_learner(self, old, snapshots):
        fresh = LearnerCore(old.params, old.algorithm, old.robot_id, old.base_seed)
        if self.checkpoint and snapshots:
            fresh.restore(snapshots[-1].header, snapshots[-1].tables[0].copy())
        return fresh

    def replace(self, robots):
        for robot, _trial, snap in self.lose(robots):   # on restore: it may arrive
            self.send(robot, "restore", (None, snap))   # after the records
        self.recent.clear()     # the abandoned attempt's records (as the node does)
        self.publish_observation(self.world.observation())


def run_lost(algorithm, robots, apart, at, lost, checkpoint=False, params=SHORT, trial=0):
    """The team of :class:`SeveralLostLoopback` for this case (``trial`` + 1 trials, the
    loss in trial ``trial``), delivery interleaved by a seed of it: (team, world,
    finals)."""
    class Lost(SeveralLostLoopback):
        pass
    Lost.robots, Lost.apart, Lost.at, Lost.lost = robots, apart, at, lost
    Lost.checkpoint, Lost.trial = checkpoint, trial
    team = Lost(params, algorithm, trials=trial + 1,
                interleave=random.Random(at + 7 * apart))
    world, _learners, finals = team.run()
    return team, world, finals


def assert_equals_engine(params, algorithm, world, finals, trials=1):
    """The last version of each episode and the final tables are the engine's."""
    ref = run_comparison(params, [algorithm], trials, 0)
    assert world.done
    done = {(e["trial"], e["episode"]): e for e in world.episodes_done}   # last version
    got = [done[k] for k in sorted(done)]
    for f in ("iterations", "rounds", "return", "reached_goal", "collisions"):
        np.testing.assert_array_equal([e[f] for e in got], ref.episodes[f].ravel(),
                                      err_msg=f)
    for i in range(world.spec.n_robots):
        np.testing.assert_array_equal(finals[i],
                                      ref.q_tables[trials - 1, world.spec.table_of_robot[i]])


# (robots, apart, at, lost, the replays' episodes, what the last replay hands back:
# (robot, trial 0, the episode its snapshot ends)) -- test_batch_recovery.SEVERAL_LOST's
# cases that a K = 1 learner can follow
SEVERAL_LOST = [
    # learner 2 replaced in episode 2 (handed its snapshot after episode 1: it begins
    # episode 2, keeping no start of episode 1), then learner 0, whose newest snapshot
    # the world lacks: back to episode 1, and learner 2 is handed its snapshot before
    ((2, 0), True, 2, {0: 1}, [2, 1], [(0, 0, 0), (2, 0, 0)]),
    # learner 1's newest lost: back to episode 1; then learner 2, whose newest snapshot
    # starts episode 2, joins there with its older one
    ((1, 2), True, 2, {1: 1}, [1, 1], [(2, 0, 0)]),
    # the same two at once: one replay, learner 2 handed its older snapshot at once
    ((2, 0), False, 2, {0: 1}, [1], [(0, 0, 0), (2, 0, 0)]),
    # the whole team at once, two of them missing their newest: each handed the
    # snapshot that ends episode 0 (learner 1 its older one)
    ((2, 0, 1), False, 2, {0: 1, 2: 1}, [1], [(0, 0, 0), (1, 0, 0), (2, 0, 0)]),
]


@pytest.mark.parametrize("checkpoint", [False, True], ids=["fresh", "checkpoint"])
@pytest.mark.parametrize("algorithm", ["cooperative", "shared", "separate"])
@pytest.mark.parametrize("robots, apart, at, lost, replays, handed", SEVERAL_LOST)
def test_several_learners_lost_at_once_recover_exactly(algorithm, robots, apart, at, lost,
                                                       replays, handed, checkpoint):
    """Learners of a K = 1 team lost, one record apart or at once, the world alive and
    missing the newest snapshot of one of them: each replay goes back to the earliest
    episode a restarted robot can return to, and every robot that cannot return to its
    start is handed the snapshot before it.  The run equals the engine's.  Before (the
    world took each restarted robot alone, with its newest snapshot) learner 2 was
    replayed an episode it kept no start of (the first case: it did not follow, the
    world gave up), or the world went forward to the episode after its newest (the
    second).  Each restarted learner new, or first restored from its own newest snapshot
    (its checkpoint: the world's hand-back replaces it)."""
    team, world, finals = run_lost(algorithm, robots, apart, at, lost, checkpoint)
    assert team.stage == len(robots)
    assert [t[1] for t in team.targets] == replays, team.targets
    assert team.handed[-1] == handed, team.handed
    assert_equals_engine(SHORT, algorithm, world, finals)


def test_hand_backs_to_living_robots_are_needed(monkeypatch):
    """The first case with the world's hand-backs limited to the robots it replays for
    (the K = 1 world's rule before): learner 2, living, began episode 2 from its
    hand-back and keeps no start of episode 1; it does not follow that replay (``lost``)
    and the team stops, never a wrong result."""
    plan = W.plan_replay

    def restarted_only(params, algorithm, restarted, *a):
        episode, hand, left, reason = plan(params, algorithm, restarted, *a)
        return episode, [h for h in hand if h[0] in restarted], left, reason
    monkeypatch.setattr(W, "plan_replay", restarted_only)
    with pytest.raises(Stalled, match="robot 2 waits for nothing it can follow: the world "
                                      "replays trial 0 episode 1"):
        run_lost("cooperative", (2, 0), True, 2, {0: 1})


@pytest.mark.parametrize("algorithm", ["cooperative", "shared", "separate"])
@pytest.mark.parametrize("robots, lost", [((2, 0), {0: 1}), ((1, 0), {1: 1, 0: 2})])
def test_a_first_episode_replay_a_restored_learner_begins_afresh(algorithm, robots, lost):
    """The world goes back to the trial's first episode (it holds no snapshot of the
    second restarted learner) and hands nothing back, as for a batched row; a living K = 1
    learner that began from a hand-back of that trial (the first replay's) keeps no start
    of that episode and begins it afresh (``LearnerCore._beginning``'s fresh memory, as
    the batch kernel's ``POINT_AFRESH``).  Before, it did not follow (``lost``) and the
    team stopped."""
    team, world, finals = run_lost(algorithm, robots, True, 1 if robots == (2, 0) else 2,
                                   lost)
    assert (0, 0) in team.targets
    assert_equals_engine(SHORT, algorithm, world, finals)


@pytest.mark.parametrize("algorithm", ["cooperative", "shared", "separate"])
def test_a_learner_restored_ahead_of_the_world_rejoins_a_later_trials_first_episode(
        algorithm):
    """Trial 1 of 2, episode 1: learner 2 is lost and respawned with its checkpoint, the
    snapshot ending trial 1's episode 0, which never reached the world.  The world holds
    none of trial 1 of it, so it replays trial 1's first episode and hands back the
    snapshot that ends trial 0 (the K = 1 world's rule before did too); the learner
    takes it instead of its checkpoint and the run equals the engine's.  Without it the
    learner waited for a restore that never came."""
    team, world, finals = run_lost(algorithm, (2,), False, 1, {2: 1}, checkpoint=True,
                                   trial=1)
    assert team.targets == [(1, 0)] and team.handed == [[(2, 0, world.n_episodes - 1)]]
    assert_equals_engine(SHORT, algorithm, world, finals, trials=2)


def test_held_snapshots_keep_the_newest_and_the_newest_of_an_earlier_episode():
    held = HeldSnapshots()
    for episode in (0, 1, 1, 2):
        held.add(1, {"trial": 0, "episode": episode}, ("t0", episode))
    held.add(1, {"trial": 1, "episode": 0}, ("t1", 0))
    held.add(1, {"trial": 0, "episode": 0}, "older than both: not kept")
    assert held.newest(1, 0) == ({"trial": 0, "episode": 2}, ("t0", 2))
    assert held.ending(1, 0, 1)[1] == ("t0", 1)
    assert held.ending(1, 0, 0) is None and held.newest(0, 0) is None
    assert held.newest(1, 1)[1] == ("t1", 0)
    held.forget_before(1)       # (the K = 1 world: trials in sequence)
    assert held.newest(1, 0) is None and held.newest(1, 1)[1] == ("t1", 0)


def test_a_replay_the_world_holds_no_snapshot_for_is_refused_and_changes_nothing():
    """A living robot whose learner cannot return to the replayed episode and whose
    snapshot ending the episode before the world does not hold: the world refuses with
    the reason (the node stops with it) and nothing is rewound."""
    world = W.WorldSim(SHORT, "cooperative")
    world.rewind_to(0, 2, 500)
    held = HeldSnapshots()
    for r in range(3):
        held.add(r, {"trial": 0, "episode": 1}, f"robot {r} after episode 1")
    held.add(0, {"trial": 0, "episode": 0}, "robot 0 after episode 0")
    world.reach[(2, 0)] = 2     # an earlier replay: robot 2 began episode 2 from a hand-back
    target, hand, reason = world.replay_for_restarted([0], held)
    assert target == (0, 2) and [h[0] for h in hand] == [0] and reason is None
    assert world.tick == 501 and world.reach[(2, 0)] == 2
    world.rewind_to(0, 2, 600)
    held = HeldSnapshots()
    held.add(0, {"trial": 0, "episode": 0}, "robot 0 after episode 0")
    target, hand, reason = world.replay_for_restarted([0], held)
    assert target is None and hand == [] and reason == (
        "trial 0 goes back to episode 1, and the world holds no snapshot of robot 2's "
        "episode 0 (it can return to episode 2 only)")
    assert (world.episode, world.tick) == (2, 600)


@pytest.mark.ros
@pytest.mark.slow
def test_k1_learners_container_killed_and_respawned_equals_train(tmp_path):
    """Over ROS: SIGKILL of a single-trial cooperative team's ``learners`` container
    mid-run (every learner lost at once, the world alive).  The launcher's respawn starts
    the same command again; the learners take up their checkpoints, the world replays
    for them (together, or one by one as their readers match: in the runs seen while
    this was written, one by one, every newest snapshot held) and hands back the
    snapshots each needs; the run equals train's."""
    from boxpush_ros.nodes.launch import run_team_processes
    from test_container import SHORT as CONTAINER_SHORT
    from test_recovery import KillOnce
    from test_ros_team import assert_matches_engine
    fault = KillOnce(0, after=3)
    run = run_team_processes(CONTAINER_SHORT, "cooperative", trials=2, timeout=120,
                             batch=False, layout="learners", log_dir=str(tmp_path),
                             fault=fault, respawn=1)
    assert fault.killed_at is not None, "the run ended before the fault"
    assert run.restarts == {"container_0": 1}
    assert_matches_engine(run, CONTAINER_SHORT, "cooperative", 2)
    log = "".join(p.read_text() for p in tmp_path.glob("world_sim*.log"))
    assert "restarted (new identity): replaying trial 0 episode" in log, log[-2000:]
