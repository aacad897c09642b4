"""Unit tests of the Q-learning rules (paper Eqs. 1-4; docs/MODEL.md "Q-learning")."""

import math

import numpy as np
import pytest

from boxpush_ros.core import qlearning, rng
from boxpush_ros.core.params import ModelParams

ALPHA, GAMMA, OMEGA = 0.3, 0.4, 0.3


# ----------------------------------------------------------------------------- TD


def test_td_target_nonterminal():
    row = np.array([0.5, 2.0, -1.0, 0.0, 1.5, -3.0])
    assert qlearning.td_target(1.0, row, GAMMA, False) == pytest.approx(1.0 + 0.4 * 2.0)


def test_td_target_all_negative_row_uses_max():
    row = np.array([-5.0, -2.0, -1.0, -4.0, -1.5, -3.0])
    assert qlearning.td_target(0.5, row, GAMMA, False) == pytest.approx(0.5 - 0.4)


def test_td_target_terminal_is_reward():
    row = np.array([0.5, 2.0, -1.0, 0.0, 1.5, -3.0])
    assert qlearning.td_target(1.25, row, GAMMA, True) == 1.25


def test_td_update_numbers():
    # Q = 2, target 1.8: 2 + 0.3 (1.8 - 2) = 1.94
    assert qlearning.td_update(2.0, 1.8, ALPHA) == pytest.approx(1.94, abs=1e-15)
    # from 0 with r = 5, next row max 0: 0.3 * 5 = 1.5
    t = qlearning.td_target(5.0, np.zeros(6), GAMMA, False)
    assert qlearning.td_update(0.0, t, ALPHA) == pytest.approx(1.5, abs=1e-15)


def test_td_update_equals_paper_eq2_form():
    # (1 - alpha) Q + alpha (r + gamma max Q')
    q, r, row = 0.7, -2.245, np.array([0.1, 0.9, 0.3, 0.0, 0.0, 0.2])
    t = qlearning.td_target(r, row, GAMMA, False)
    expected = (1 - ALPHA) * q + ALPHA * (r + GAMMA * 0.9)
    assert qlearning.td_update(q, t, ALPHA) == pytest.approx(expected, abs=1e-14)


def test_new_q_table():
    q = qlearning.new_q_table(3)
    assert q.shape == (3, 8192, 6) and q.dtype == np.float64 and not q.any()
    assert qlearning.new_q_table().shape == (1, 8192, 6)


# ----------------------------------------------------------------------------- cooperative


def test_cooperative_update_normalized():
    # omega 0.3, own 1.0, neighbours 2.0 and 4.0: 0.3 + 0.7 * 3 = 2.4
    assert qlearning.cooperative_update(1.0, 6.0, 2, OMEGA, True) == pytest.approx(2.4)


def test_cooperative_update_literal_sum():
    # 0.3 + 0.7 * 6 = 4.5
    assert qlearning.cooperative_update(1.0, 6.0, 2, OMEGA, False) == pytest.approx(4.5)


def test_cooperative_update_one_neighbour_same_both_ways():
    for norm in (True, False):
        assert qlearning.cooperative_update(1.0, 2.0, 1, OMEGA, norm) == pytest.approx(1.7)


def test_cooperative_update_no_neighbour_unchanged():
    for norm in (True, False):
        assert qlearning.cooperative_update(1.234, 0.0, 0, OMEGA, norm) == 1.234


# ----------------------------------------------------------------------------- select


def grid(n):
    return (np.arange(n) + 0.5) / n


def test_select_greedy_unique_max():
    row = np.array([0.1, -1.0, 0.2, 3.0, 2.9, 0.0])
    for u in grid(200):
        assert qlearning.select_action(row, 0.5, u, 0.0) == 3
    row = np.array([-5.0, -2.0, -1.0, -4.0, -0.5, -3.0])
    assert qlearning.select_action(row, 0.99, 0.3, 0.0) == 4


def test_select_greedy_ties_uniform():
    row = np.array([0.0, 5.0, 0.0, 5.0, 5.0, 0.0])
    picks = [qlearning.select_action(row, 0.9, u, 0.0) for u in grid(3000)]
    counts = np.bincount(picks, minlength=6)
    assert counts[[0, 2, 5]].sum() == 0
    np.testing.assert_array_equal(counts[[1, 3, 4]], [1000, 1000, 1000])
    # all zero (fresh table): every action 1/6
    counts = np.bincount([qlearning.select_action(np.zeros(6), 0.9, u, 0.3)
                          for u in grid(600)], minlength=6)
    np.testing.assert_array_equal(counts, [100] * 6)


def test_select_ties_with_real_draws_frequency():
    # with the engine's random stream, the tied actions come up about equally often
    row = np.array([1.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    key = rng.stream_key(12345, 0)
    picks = []
    for d in range(4000):
        ue, up = rng.decision_uniforms(key, d)
        picks.append(qlearning.select_action(row, ue, up, 0.0))
    counts = np.bincount(picks, minlength=6)
    assert counts[[1, 3, 4, 5]].sum() == 0
    assert abs(counts[0] - 2000) < 4 * math.sqrt(1000)


def test_select_epsilon_one_uniform_over_all_actions():
    row = np.array([0.0, 0.0, 9.0, 0.0, 0.0, 0.0])
    counts = np.bincount([qlearning.select_action(row, ue, up, 1.0)
                          for ue in grid(10) for up in grid(600)], minlength=6)
    np.testing.assert_array_equal(counts, [1000] * 6)


def test_select_explore_probability_is_epsilon():
    row = np.array([0.0, 0.0, 9.0, 0.0, 0.0, 0.0])
    # u_explore < epsilon -> random (u_pick = 0.05 -> action 0); else greedy (2)
    assert qlearning.select_action(row, 0.2999, 0.05, 0.3) == 0
    assert qlearning.select_action(row, 0.3001, 0.05, 0.3) == 2
    ue = grid(1000)
    explored = sum(qlearning.select_action(row, u, 0.05, 0.3) != 2 for u in ue)
    assert explored == 300


def test_select_epsilon_with_random_stream():
    row = np.array([0.0, 0.0, 9.0, 0.0, 0.0, 0.0])
    key = rng.stream_key(7, 1)
    picks = np.array([qlearning.select_action(row, *rng.decision_uniforms(key, d), 0.3)
                      for d in range(6000)])
    # greedy 0.7 + 0.3/6 for action 2; 0.05 for each other
    frac = np.bincount(picks, minlength=6) / len(picks)
    assert frac[2] == pytest.approx(0.75, abs=0.025)
    for a in (0, 1, 3, 4, 5):
        assert frac[a] == pytest.approx(0.05, abs=0.015)


# ----------------------------------------------------------------------------- epsilon


def test_epsilon_constant_and_eval():
    p = ModelParams()
    assert qlearning.epsilon_for_episode(p, 0) == 0.3
    assert qlearning.epsilon_for_episode(p, 79) == 0.3
    assert qlearning.epsilon_for_episode(p, 80) == 0.0            # greedy evaluation
    assert qlearning.epsilon_for_episode(p, 3, evaluating=True) == 0.0


def test_epsilon_linear_schedule():
    p = ModelParams().with_overrides({"episodes": 5, "epsilon_schedule": "linear",
                                      "epsilon": 0.4, "epsilon_final": 0.0})
    eps = [qlearning.epsilon_for_episode(p, e) for e in range(6)]
    assert eps == pytest.approx([0.4, 0.3, 0.2, 0.1, 0.0, 0.0], abs=1e-15)


# ----------------------------------------------------------------------------- rng


def test_rng_uniform_range_and_determinism():
    key = rng.stream_key(3, 0)
    u = np.array([rng.uniform(key, i) for i in range(5000)])
    assert (u >= 0).all() and (u < 1).all()
    assert u.mean() == pytest.approx(0.5, abs=0.02)
    assert rng.uniform(key, 17) == u[17]
    assert rng.decision_uniforms(key, 4) == (u[8], u[9])
    assert rng.stream_key(3, 0) != rng.stream_key(3, 1) != rng.stream_key(4, 1)
    assert rng.uniform(rng.stream_key(3, 1), 0) != u[0]
