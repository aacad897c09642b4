"""The engine: the four algorithms' update order on hand-worked transitions,
cooperative Eq. 4, determinism, batched == unbatched, and the learning check.

docs/MODEL.md "Q-learning" and "The four algorithms".  Hand-worked transitions call ``engine.run_episode`` with preset
Q-tables so that the greedy actions are known without the random stream.
"""

import math

import numpy as np
import pytest

from boxpush_ros.core import engine, world
from boxpush_ros.core.params import ModelParams, constants
from boxpush_ros.core.state import N_STATES

ALPHA, GAMMA, OMEGA = 0.3, 0.4, 0.3
W1, W2, W3, CD = 0.7, 0.05, 0.25, 0.9
TEAM = ((-60.0, 0.0), (0.0, -40.0), (0.0, 40.0))
FAST = {"episodes": 6, "max_iterations": 150}


def dist(x, y):
    return math.hypot(800.0 - x, 700.0 - y)


def free_reward(x0, y0, x1, y1, dphi=0.0):
    return W1 * (dist(x0, y0) - dist(x1, y1)) * CD + W2 * (math.cos(dphi) - 0.9) + W3 * 1.0


def td(q, target):
    return q + ALPHA * (target - q)


class Episode:
    """Arguments of one ``run_episode`` call, with no obstacles and all-zero tables."""

    def __init__(self, n_robots, n_tables, tables, turn_taking=False, cooperative=False,
                 start=(0.0, 0.0, 0.0), overrides=None, contacts=TEAM):
        p = ModelParams().with_overrides(dict({"n_obstacles": 0}, **(overrides or {})))
        self.c = constants(p)
        self.n_robots, self.turn_taking, self.cooperative = n_robots, turn_taking, cooperative
        self.tables = np.zeros(3, dtype=np.int64)
        self.tables[:n_robots] = tables
        self.contacts = np.zeros((3, 2))
        self.contacts[:n_robots] = np.asarray(contacts, dtype=np.float64)[:n_robots]
        self.neighbors = np.zeros((3, 3), dtype=np.bool_)
        self.neighbors[:n_robots, :n_robots] = ~np.eye(n_robots, dtype=bool)
        self.keys = np.array([11, 22, 33], dtype=np.uint64)
        self.obstacles = np.zeros((0, 2))
        self.q = np.zeros((n_tables, N_STATES, 6))
        self.decisions = np.zeros(3, dtype=np.uint64)
        self.latest_s = np.zeros(3, dtype=np.int64)
        self.latest_a = np.full(3, -1, dtype=np.int64)
        self.start = np.array(start, dtype=np.float64)
        self.effects = world.action_effects(p)
        self.path = np.full((p.max_iterations + 1, 3), np.nan)

    def run(self, epsilon=0.0, learn=True):
        team = engine.Team(self.n_robots, self.turn_taking, self.cooperative, self.tables,
                           self.contacts, self.neighbors, self.keys, self.obstacles)
        learning = engine.Learning(self.q, self.decisions, self.latest_s, self.latest_a)
        model = engine.Model(self.c, self.effects, self.start)
        return engine.run_episode(team, learning, model, epsilon, learn, self.path, True)


# States below are worked out by hand: no obstacles -> sector code 0; theta bits from
# the goal bearing.  From (0, 0) .. (30, 0), heading 0: atan2(700, 800 - x) is 41.2 ..
# 42.3 deg -> bin 3.  From (100, 100) and (103.3, 103.3) heading 3.3 deg: 40.6 and
# 37.2 deg -> bin 3.
S = 3


# ----------------------------------------------------------------------------- single


def test_single_one_transition():
    ep = Episode(1, 1, (0,), overrides={"max_iterations": 1}, contacts=((-60.0, 0.0),))
    ep.q[0, S, 0] = 1.0                       # greedy: push +x
    it, ret, coll, reached = ep.run()
    assert (it, coll, reached) == (1, 0, False)
    r = free_reward(0, 0, 10, 0)
    assert ret == pytest.approx(r, abs=1e-12)
    assert ep.q[0, S, 0] == pytest.approx(td(1.0, r + GAMMA * 1.0), abs=1e-12)
    assert np.count_nonzero(ep.q) == 1
    np.testing.assert_allclose(ep.path[:2], [[0, 0, 0], [10, 0, 0]], atol=1e-12)


def test_single_collision_transition():
    ep = Episode(1, 1, (0,), overrides={"max_iterations": 1}, contacts=((-60.0, 0.0),))
    ep.q[0, S, 1] = 0.5                       # greedy: push -x, out of the arena
    it, ret, coll, reached = ep.run()
    assert coll == 1
    r = W2 * 0.1 + W3 * -9.0
    assert ret == pytest.approx(r, abs=1e-12)
    # the box stays: s' = s, max Q(s') = 0.5 (before the update)
    assert ep.q[0, S, 1] == pytest.approx(td(0.5, r + GAMMA * 0.5), abs=1e-12)
    np.testing.assert_allclose(ep.path[1], [0, 0, 0])


def test_no_learning_leaves_tables():
    ep = Episode(1, 1, (0,), overrides={"max_iterations": 3}, contacts=((-60.0, 0.0),))
    ep.q[0, S, 0] = 1.0
    before = ep.q.copy()
    ep.run(learn=False)
    np.testing.assert_array_equal(ep.q, before)


def test_terminal_transition_target_is_reward():
    # start 40 below the goal, heading 90 deg: push +x (along the box axis = world +y)
    # ends 30 from the goal -> terminal.  theta: goal straight ahead -> bin 0.
    ep = Episode(1, 1, (0,), start=(800.0, 660.0, math.pi / 2),
                 overrides={"max_iterations": 5}, contacts=((-60.0, 0.0),))
    ep.q[0, 0, 0] = 1.0
    it, ret, coll, reached = ep.run()
    assert (it, reached) == (1, True)
    r = W1 * (40.0 - 30.0) * CD + W2 * 0.1 + W3
    assert ret == pytest.approx(r, abs=1e-9)
    assert ep.q[0, 0, 0] == pytest.approx(td(1.0, r), abs=1e-9)     # not r + gamma * 1
    assert ep.path[1] == pytest.approx([800.0, 670.0, math.pi / 2], abs=1e-9)


def test_terminal_at_goal_off_bootstraps():
    ep = Episode(1, 1, (0,), start=(800.0, 660.0, math.pi / 2),
                 overrides={"max_iterations": 5, "terminal_at_goal": False},
                 contacts=((-60.0, 0.0),))
    ep.q[0, 0, 0] = 1.0
    ep.run()
    r = W1 * 10.0 * CD + W2 * 0.1 + W3
    assert ep.q[0, 0, 0] == pytest.approx(td(1.0, r + GAMMA * 1.0), abs=1e-9)


# ----------------------------------------------------------------------------- separate


def test_separate_joint_mean_move_and_own_tables():
    ep = Episode(3, 3, (0, 1, 2), start=(100.0, 100.0, 0.0), overrides={"max_iterations": 1})
    for i, a in enumerate((0, 2, 4)):        # greedy: +x, +y, CCW
        ep.q[i, S, a] = 1.0
    it, ret, coll, reached = ep.run()
    da = math.radians(10.0) / 3
    x1, y1 = 100.0 + 10.0 / 3, 100.0 + 10.0 / 3
    np.testing.assert_allclose(ep.path[1], [x1, y1, da], atol=1e-12)
    r = free_reward(100, 100, x1, y1, da)
    assert ret == pytest.approx(r, abs=1e-12)
    for i, a in enumerate((0, 2, 4)):
        assert ep.q[i, S, a] == pytest.approx(td(1.0, r + GAMMA * 1.0), abs=1e-12)
    assert np.count_nonzero(ep.q) == 3
    np.testing.assert_array_equal(ep.decisions, [1, 1, 1])


def test_separate_sum_combine():
    ep = Episode(3, 3, (0, 1, 2), start=(100.0, 100.0, 0.0),
                 overrides={"max_iterations": 1, "combine": "sum"})
    for i, a in enumerate((0, 0, 2)):
        ep.q[i, S, a] = 1.0
    ep.run()
    np.testing.assert_allclose(ep.path[1], [120.0, 110.0, 0.0], atol=1e-12)


# ----------------------------------------------------------------------------- shared


def test_shared_updates_sequential_in_robot_order():
    ep = Episode(3, 1, (0, 0, 0), overrides={"max_iterations": 1})
    ep.q[0, S, 0] = 1.0                       # all three robots: s = 3, greedy +x
    ep.run()
    r = free_reward(0, 0, 10, 0)             # mean of three +x pushes = +x by l
    # sequential: each robot sees the previous update, also in max Q(s') (s' = s)
    q = 1.0
    for _ in range(3):
        q = td(q, r + GAMMA * q)
    # parallel: all from the old value, the last write wins
    parallel = td(1.0, r + GAMMA * 1.0)
    assert abs(q - parallel) > 0.5
    assert ep.q[0, S, 0] == pytest.approx(q, abs=1e-12)
    assert np.count_nonzero(ep.q) == 1


def test_shared_two_robots_same_pair():
    # two robots of a shared team: 2 sequential updates of one (s, a)
    ep = Episode(2, 1, (0, 0), overrides={"max_iterations": 1})
    ep.q[0, S, 2] = 2.0                       # greedy +y
    ep.run()
    r = free_reward(0, 0, 0, 10)
    # (0, 10): atan2(690, 800) = 40.8 deg -> bin 3, s' = s
    q1 = td(2.0, r + GAMMA * 2.0)
    q2 = td(q1, r + GAMMA * q1)
    assert ep.q[0, S, 2] == pytest.approx(q2, abs=1e-12)
    assert ep.q[0, S, 2] != pytest.approx(q1, abs=1e-3)


# ----------------------------------------------------------------------------- cooperative


def coop_three_turns(normalize):
    ep = Episode(3, 3, (0, 1, 2), turn_taking=True, cooperative=True,
                 overrides={"max_iterations": 3, "coop_normalize": normalize})
    for i in range(3):
        ep.q[i, S, 0] = 1.0                   # every robot: greedy +x
    it, ret, coll, reached = ep.run()
    r1, r2, r3 = (free_reward(10 * k, 0, 10 * (k + 1), 0) for k in range(3))
    # each turn moves the box by the acting robot's action alone: +l
    np.testing.assert_allclose(ep.path[:4, 0], [0, 10, 20, 30], atol=1e-12)
    assert ret == pytest.approx(r1 + r2 + r3, abs=1e-12)
    q0 = td(1.0, r1 + GAMMA * 1.0)            # robot 0: no neighbour acted yet
    q1 = td(1.0, r2 + GAMMA * 1.0)
    q1 = OMEGA * q1 + (1 - OMEGA) * q0        # one neighbour (robot 0)
    q2 = td(1.0, r3 + GAMMA * 1.0)
    pooled = (q0 + q1) / 2 if normalize else (q0 + q1)
    q2 = OMEGA * q2 + (1 - OMEGA) * pooled    # two neighbours
    return ep, (q0, q1, q2)


def test_cooperative_turns_normalized():
    ep, (q0, q1, q2) = coop_three_turns(True)
    assert ep.q[0, S, 0] == pytest.approx(q0, abs=1e-12)
    assert ep.q[1, S, 0] == pytest.approx(q1, abs=1e-12)
    assert ep.q[2, S, 0] == pytest.approx(q2, abs=1e-12)
    np.testing.assert_array_equal(ep.decisions, [1, 1, 1])
    np.testing.assert_array_equal(ep.latest_a, [0, 0, 0])
    np.testing.assert_array_equal(ep.latest_s, [S, S, S])


def test_cooperative_turns_literal_sum():
    ep, (q0, q1, q2) = coop_three_turns(False)
    assert ep.q[0, S, 0] == pytest.approx(q0, abs=1e-12)
    assert ep.q[1, S, 0] == pytest.approx(q1, abs=1e-12)
    assert ep.q[2, S, 0] == pytest.approx(q2, abs=1e-12)
    _, (_, _, q2_norm) = coop_three_turns(True)
    assert abs(q2 - q2_norm) > 0.1


def test_cooperative_turn_order_restarts_each_episode():
    ep = Episode(3, 3, (0, 1, 2), turn_taking=True, cooperative=True,
                 overrides={"max_iterations": 2})
    ep.run()
    np.testing.assert_array_equal(ep.decisions, [1, 1, 0])
    ep.latest_a[:] = -1
    ep.run()                                   # robot 0 acts first again
    np.testing.assert_array_equal(ep.decisions, [2, 2, 0])


def coop_step(i, s_i, a_i, tables, nb, q, ls, la, c):
    """engine.cooperative_step for a 3-robot cooperative team."""
    team = engine.Team(3, True, True, tables, np.zeros((3, 2)), nb,
                       np.zeros(3, dtype=np.uint64), np.zeros((0, 2)))
    learning = engine.Learning(q, np.zeros(3, dtype=np.uint64), ls, la)
    engine.cooperative_step(i, s_i, a_i, team, learning, np.zeros(3), np.zeros(3, bool), c)


def test_cooperative_step_hand_numbers():
    c_norm = constants(ModelParams())
    c_sum = constants(ModelParams().with_overrides({"coop_normalize": False}))
    tables = np.array([0, 1, 2], dtype=np.int64)
    nb = ~np.eye(3, dtype=bool)
    for c, expected in ((c_norm, 0.3 * 1.0 + 0.7 * 3.0), (c_sum, 0.3 * 1.0 + 0.7 * 6.0)):
        q = np.zeros((3, N_STATES, 6))
        q[0, 5, 1], q[1, 7, 2], q[2, 9, 3] = 2.0, 4.0, 1.0
        ls = np.array([5, 7, 0], dtype=np.int64)
        la = np.array([1, 2, -1], dtype=np.int64)
        coop_step(2, 9, 3, tables, nb, q, ls, la, c)
        assert q[2, 9, 3] == pytest.approx(expected, abs=1e-12)
        assert (ls[2], la[2]) == (9, 3)
        assert (q[0, 5, 1], q[1, 7, 2]) == (2.0, 4.0)   # neighbours untouched


def test_cooperative_step_zero_and_partial_neighbours():
    c = constants(ModelParams())
    tables = np.array([0, 1, 2], dtype=np.int64)
    nb = ~np.eye(3, dtype=bool)
    q = np.zeros((3, N_STATES, 6))
    q[0, 4, 4] = 1.5
    ls = np.zeros(3, dtype=np.int64)
    la = np.full(3, -1, dtype=np.int64)
    coop_step(0, 4, 4, tables, nb, q, ls, la, c)
    assert q[0, 4, 4] == 1.5                          # nobody acted yet: unchanged
    q[1, 6, 0] = -1.0
    coop_step(1, 6, 0, tables, nb, q, ls, la, c)
    # robot 1: only robot 0 has acted: 0.3 * -1 + 0.7 * 1.5
    assert q[1, 6, 0] == pytest.approx(-0.3 + 1.05, abs=1e-12)
    assert q[0, 4, 4] == 1.5


def test_neighbor_matrix():
    nb = engine.neighbor_matrix(TEAM, math.inf)
    np.testing.assert_array_equal(nb, ~np.eye(3, dtype=bool))
    # contact distances: 0-1 and 0-2 are 72.1, 1-2 is 80
    nb = engine.neighbor_matrix(TEAM, 75.0)
    np.testing.assert_array_equal(nb, [[False, True, True], [True, False, False],
                                       [True, False, False]])


def test_rounds_of():
    assert engine.rounds_of(7, True, 3) == 3
    assert engine.rounds_of(6, True, 3) == 2
    assert engine.rounds_of(7, False, 3) == 7


# ----------------------------------------------------------------------------- batches


def fast_params(**extra):
    return ModelParams().with_overrides(dict(FAST, **extra))


def assert_same_result(a, b):
    for f in engine.EPISODE_MEASURES:
        np.testing.assert_array_equal(a.episodes[f], b.episodes[f], err_msg=f)
    np.testing.assert_array_equal(a.q_tables, b.q_tables)
    assert a.env_steps == b.env_steps


@pytest.mark.parametrize("alg", ["single", "separate", "shared", "cooperative"])
def test_run_batch_deterministic(alg):
    p = fast_params()
    a = engine.run_batch(p, alg, [3, 4], [10, 11])
    b = engine.run_batch(p, alg, [3, 4], [10, 11])
    assert_same_result(a, b)
    assert a.q_tables.any()
    c = engine.run_batch(p, alg, [3, 4], [12, 13])
    assert not np.array_equal(a.q_tables, c.q_tables)
    assert not all(np.array_equal(a.episodes[f], c.episodes[f])
                   for f in ("iterations", "return"))


def test_run_batch_layout_seed_matters():
    p = fast_params()
    a = engine.run_batch(p, "single", [3], [10])
    b = engine.run_batch(p, "single", [5], [10])
    assert not np.array_equal(a.q_tables, b.q_tables)


def test_batched_equals_unbatched_all_algorithms():
    p = fast_params()
    runs = [("single", 1, 100), ("separate", 2, 101), ("shared", 3, 102),
            ("cooperative", 4, 103), ("single", 2, 104), ("cooperative", 1, 100),
            ("shared", 1, 100), ("separate", 4, 105)]
    batch = engine.run_batch(p, [r[0] for r in runs], [r[1] for r in runs],
                             [r[2] for r in runs])
    assert batch.q_tables.shape == (len(runs), 3, N_STATES, 6)
    for k, (alg, layout, learning) in enumerate(runs):
        alone = engine.run_batch(p, alg, [layout], [learning])
        n = alone.n_tables[0]
        assert batch.n_tables[k] == n == {"single": 1, "shared": 1}.get(alg, 3)
        np.testing.assert_array_equal(batch.q_tables[k, :n], alone.q_tables[0, :n])
        assert not batch.q_tables[k, n:].any()
        for f in engine.EPISODE_MEASURES:
            np.testing.assert_array_equal(batch.episodes[f][k], alone.episodes[f][0],
                                          err_msg=f"{alg} {f}")


def test_batch_result_shape_and_eval_column():
    p = fast_params()
    res = engine.run_batch(p, "cooperative", [1], [2], record_paths=True)
    it = res.episodes["iterations"]
    assert it.shape == (1, FAST["episodes"] + 1)
    assert res.is_eval().tolist() == [False] * FAST["episodes"] + [True]
    assert (it <= FAST["max_iterations"]).all() and (it >= 1).all()
    np.testing.assert_array_equal(res.episodes["rounds"], -(-it // 3))
    assert res.env_steps == it.sum()
    assert res.paths.shape == (1, FAST["episodes"] + 1, FAST["max_iterations"] + 1, 3)
    np.testing.assert_array_equal(res.paths[0, :, 0], np.zeros((FAST["episodes"] + 1, 3)))
    # an episode ends at the goal or at the cap
    reached = res.episodes["reached_goal"][0]
    assert (it[0][reached == 0] == FAST["max_iterations"]).all()


def test_greedy_evaluation_does_not_learn():
    with_eval = engine.run_batch(fast_params(), "shared", [1], [2])
    without = engine.run_batch(fast_params(greedy_eval=False), "shared", [1], [2])
    assert with_eval.episodes["iterations"].shape[1] == without.episodes["iterations"].shape[1] + 1
    np.testing.assert_array_equal(with_eval.q_tables, without.q_tables)
    for f in engine.EPISODE_MEASURES:
        np.testing.assert_array_equal(with_eval.episodes[f][:, :-1], without.episodes[f])
    learning = engine.run_batch(fast_params(eval_learn=True), "shared", [1], [2])
    assert not np.array_equal(learning.q_tables, with_eval.q_tables)


def test_tables_persist_across_episodes():
    one = engine.run_batch(fast_params(episodes=1, greedy_eval=False), "single", [1], [2])
    two = engine.run_batch(fast_params(episodes=2, greedy_eval=False), "single", [1], [2])
    np.testing.assert_array_equal(one.episodes["iterations"][0], two.episodes["iterations"][0, :1])
    assert np.count_nonzero(two.q_tables) > np.count_nonzero(one.q_tables)


# ----------------------------------------------------------------------------- learning


@pytest.mark.parametrize("learning_seed", [0, 1, 2])
def test_single_agent_learns_obstacle_free_route(learning_seed):
    p = ModelParams().with_overrides({"n_obstacles": 0})
    res = engine.run_batch(p, "single", [learning_seed], [learning_seed])
    bound = 1.5 * math.ceil((math.hypot(800.0, 700.0) - 30.0) / 10.0)   # 156
    assert bound == 156.0
    assert res.episodes["reached_goal"][0, -1] == 1
    assert res.episodes["iterations"][0, -1] <= bound
    assert res.episodes["iterations"].shape == (1, 81)
