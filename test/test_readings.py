"""The paper's ambiguous readings as parameters (docs/MODEL.md rules 31-33):
iteration_unit, coop_pool and coop_schedule on hand-worked cases, and the team protocol
(in memory and over ROS 2) equal to the engine at every level."""

import math
import random

import numpy as np
import pytest

from boxpush_ros.core import engine, world
from boxpush_ros.core.params import ModelParams, constants
from boxpush_ros.core.state import N_STATES
from boxpush_ros.core.trials import run_comparison
from boxpush_ros.team.loopback import run_loopback

ALPHA, GAMMA, OMEGA = 0.3, 0.4, 0.3
TEAM = ((-60.0, 0.0), (0.0, -40.0), (0.0, 40.0))
S = 3   # the state at (0, 0) .. (30, 0), heading 0, no obstacles (test_core_engine)


def cooperative_episode(q, **overrides):
    """One cooperative episode from (0, 0) without obstacles; returns (moves, decisions)."""
    p = ModelParams().with_overrides(dict({"n_obstacles": 0}, **overrides))
    team = engine.Team(3, p.coop_schedule == "turns", True, np.arange(3, dtype=np.int64), np.array(TEAM),
                       ~np.eye(3, dtype=bool), np.array([11, 22, 33], dtype=np.uint64),
                       np.zeros((0, 2)))
    learning = engine.Learning(q, np.zeros(3, dtype=np.uint64), np.zeros(3, dtype=np.int64),
                               np.full(3, -1, dtype=np.int64))
    model = engine.Model(constants(p), world.action_effects(p), np.zeros(3))
    path = np.full((3 * p.max_iterations + 1, 3), np.nan)
    moves, _ret, _coll, _reached = engine.run_episode(team, learning, model, 0.0, True, path,
                                                      True)
    return moves, learning.decisions


def test_a_round_capped_cooperative_episode_stops_after_3_x_cap_moves():
    q = np.zeros((3, N_STATES, 6))
    q[:, S, 0] = 1.0                       # every robot pushes +x: no goal within 6 moves
    moves, decisions = cooperative_episode(q, max_iterations=2, iteration_unit="round")
    assert moves == 6
    np.testing.assert_array_equal(decisions, [2, 2, 2])
    q[:] = 0.0
    q[:, S, 0] = 1.0
    moves, decisions = cooperative_episode(q, max_iterations=2, iteration_unit="move")
    assert moves == 2
    np.testing.assert_array_equal(decisions, [1, 1, 0])


def test_round_unit_counts_rounds_and_leaves_joint_algorithms_alone():
    base = dict(episodes=3, max_iterations=40)
    by_move = ModelParams().with_overrides(base)
    by_round = ModelParams().with_overrides(dict(base, iteration_unit="round"))
    coop = engine.run_batch(by_round, "cooperative", [1], [2])
    it, rounds = coop.episodes["iterations"], coop.episodes["rounds"]
    np.testing.assert_array_equal(it, rounds)                 # an iteration is a round
    capped = coop.episodes["reached_goal"] == 0
    assert capped.any() and (it[capped] == 40).all()          # capped at 40 rounds
    assert coop.env_steps > it.sum() and coop.env_steps <= 3 * it.sum()   # 120 moves each
    for alg in ("single", "separate", "shared"):              # a round is one move
        a = engine.run_batch(by_move, alg, [1], [2])
        b = engine.run_batch(by_round, alg, [1], [2])
        for f in engine.EPISODE_MEASURES:
            np.testing.assert_array_equal(a.episodes[f], b.episodes[f])
        np.testing.assert_array_equal(a.q_tables, b.q_tables)


def free_reward(x0, x1):
    d = lambda x: math.hypot(800.0 - x, 700.0)
    return 0.7 * (d(x0) - d(x1)) * 0.9 + 0.05 * (1.0 - 0.9) + 0.25


@pytest.mark.parametrize("pool, pooled", [("neighbor_pairs", None), ("own_pair", 3.0)])
def test_own_pair_pools_the_neighbours_values_at_the_robots_own_pair(pool, pooled):
    q = np.zeros((3, N_STATES, 6))
    q[0, S, 0] = 1.0                       # robot 0 (the only one to act) pushes +x
    q[1, S, 0], q[2, S, 0] = 2.0, 4.0      # the neighbours' values at robot 0's pair
    moves, _ = cooperative_episode(q, max_iterations=1, coop_pool=pool)
    assert moves == 1
    td = 1.0 + ALPHA * (free_reward(0.0, 10.0) + GAMMA * 1.0 - 1.0)
    # neighbor_pairs: no neighbour has acted, Eq. 4 leaves the TD value; own_pair pools
    # Q_1(s_0, a_0) = 2 and Q_2(s_0, a_0) = 4 (mean 3)
    expected = td if pooled is None else OMEGA * td + (1 - OMEGA) * pooled
    assert q[0, S, 0] == pytest.approx(expected, abs=1e-12)
    assert (q[1, S, 0], q[2, S, 0]) == (2.0, 4.0)


def test_joint_schedule_moves_together_then_pools_the_values_from_before_the_move():
    q = np.zeros((3, N_STATES, 6))
    q[:, S, 0] = 1.0                       # all three push +x at once: the mean is +l
    moves, decisions = cooperative_episode(q, max_iterations=2, coop_schedule="joint")
    assert moves == 2
    np.testing.assert_array_equal(decisions, [2, 2, 2])      # every robot acts every move
    r1, r2 = free_reward(0.0, 10.0), free_reward(10.0, 20.0)
    td1 = 1.0 + ALPHA * (r1 + GAMMA * 1.0 - 1.0)   # move 1: no neighbour acted before it
    td2 = td1 + ALPHA * (r2 + GAMMA * td1 - td1)
    # move 2: Eq. 4 pools the neighbours' Q_j(s_j, a_j) as they were before move 2 (td1)
    expected = OMEGA * td2 + (1 - OMEGA) * td1
    for i in range(3):
        assert q[i, S, 0] == pytest.approx(expected, abs=1e-12)


def test_unknown_levels_are_rejected_naming_the_parameter():
    for name in ("iteration_unit", "coop_pool", "coop_schedule"):
        with pytest.raises(ValueError, match=f"'{name}'"):
            ModelParams().with_overrides({name: "bogus"})


LEVELS = [dict(iteration_unit="round"), dict(coop_pool="own_pair"),
          dict(coop_pool="own_pair", coop_reset_each_episode="false", neighbor_range="75"),
          dict(coop_pool="own_pair", iteration_unit="round"), dict(coop_schedule="joint"),
          dict(coop_schedule="joint", coop_pool="own_pair", combine="sum"),
          dict(coop_schedule="joint", coop_reset_each_episode="false", neighbor_range="75")]


def assert_loopback_equals_engine(params, algorithm, trials=2):
    world_, _learners, finals = run_loopback(params, algorithm, trials=trials,
                                             interleave=random.Random(11))
    ref = run_comparison(params, [algorithm], trials, 0)
    for f in ("iterations", "rounds", "return"):
        got = np.array([e[f] for e in world_.episodes_done]).reshape(trials, -1)
        np.testing.assert_array_equal(got, ref.episodes[f], err_msg=f)
    for i in range(world_.spec.n_robots):
        np.testing.assert_array_equal(finals[i],
                                      ref.q_tables[trials - 1, world_.spec.table_of_robot[i]])
    return ref


@pytest.mark.parametrize("levels", LEVELS, ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()))
def test_protocol_equals_engine_at_every_level(levels):
    params = ModelParams().with_overrides(dict(episodes=3, max_iterations=60, **levels))
    ref = assert_loopback_equals_engine(params, "cooperative")
    default = run_comparison(ModelParams().with_overrides(dict(episodes=3, max_iterations=60)),
                             ["cooperative"], 2, 0)
    assert not np.array_equal(ref.q_tables, default.q_tables)   # the level changes the run


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("levels", [dict(iteration_unit="round"), dict(coop_pool="own_pair"),
                                    dict(coop_schedule="joint")],
                         ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()))
def test_ros_team_equals_engine_at_the_new_levels(levels):
    from boxpush_ros.nodes.launch import run_team_in_process

    params = ModelParams().with_overrides(dict(episodes=2, max_iterations=30, **levels))
    run = run_team_in_process(params, "cooperative", trials=1, timeout=120)
    ref = run_comparison(params, ["cooperative"], 1, 0)
    got = sorted(run.episodes, key=lambda e: (e["trial"], e["episode"]))
    for f in ("iterations", "rounds", "return"):
        np.testing.assert_array_equal(np.array([[e[f] for e in got]]), ref.episodes[f],
                                      err_msg=f)
    for i in range(3):
        np.testing.assert_array_equal(run.tables[i][1], ref.q_tables[0, i])
