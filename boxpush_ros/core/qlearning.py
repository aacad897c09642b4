"""Tabular Q-learning rules (Section 2.1), shared by the headless engine and the nodes.

Every rule is a compiled scalar function, so a learner node holding one table and the
engine holding many perform the same floating-point operations in the same order.
"""

from __future__ import annotations

import numpy as np

from .jit import njit
from .state import N_STATES
from .world import N_ACTIONS


def new_q_table(n_tables: int = 1) -> np.ndarray:
    """Zero-initialised Q-tables, shape (n_tables, 8192, 6), float64."""
    return np.zeros((n_tables, N_STATES, N_ACTIONS))


@njit
def select_action(q_row, u_explore, u_pick, epsilon):
    """Epsilon-greedy choice from one Q row (6,).

    With probability epsilon a uniformly random action; otherwise a greedy one, ties
    broken uniformly at random.  ``u_pick`` serves both cases (they exclude each
    other), so every decision consumes exactly two draws.
    """
    n = q_row.shape[0]
    if u_explore < epsilon:
        return int(u_pick * n)
    best = q_row[0]
    for k in range(1, n):
        if q_row[k] > best:
            best = q_row[k]
    n_best = 0
    for k in range(n):
        if q_row[k] == best:
            n_best += 1
    pick = int(u_pick * n_best)
    for k in range(n):
        if q_row[k] == best:
            if pick == 0:
                return k
            pick -= 1
    return n - 1  # only with NaN in the row (the paper's literal-sum Eq. 4 diverges to NaN)


@njit
def row_max(q_row):
    best = q_row[0]
    for k in range(1, q_row.shape[0]):
        if q_row[k] > best:
            best = q_row[k]
    return best


@njit
def td_target(reward, next_q_row, gamma, terminal):
    """r + gamma max_a' Q(s', a'), or r alone for a terminal transition."""
    if terminal:
        return reward
    return reward + gamma * row_max(next_q_row)


@njit
def td_update(q_sa, target, alpha):
    """Q(s, a) + alpha (target - Q(s, a)): Eq. 1, and Eqs. 2-3 rearranged."""
    return q_sa + alpha * (target - q_sa)


@njit
def td_learn(q, t, s, a, reward, s2, terminal, alpha, gamma):
    """The TD step of one transition on table ``t`` of ``q`` (n_tables, 8192, 6):
    Q_t(s, a) <- Q_t(s, a) + alpha (r + gamma max_a' Q_t(s', a') - Q_t(s, a)).
    Returns the new value."""
    value = td_update(q[t, s, a], td_target(reward, q[t, s2], gamma, terminal), alpha)
    q[t, s, a] = value
    return value


@njit
def joint_td_learn(q, tables, states, actions, acting, reward, next_states, terminal, alpha,
                   gamma):
    """One move's TD steps: each acting robot i's transition (``states[i]``,
    ``actions[i]``, the team ``reward``, ``next_states[i]``) on its table ``tables[i]``,
    in robot order.  Robots that share a table (``shared``) update it in turn, each
    target reading the table as the lower-numbered robots left it: the order the engine
    and every replica of a shared table follow (msg_docs/step_protocol.md section 4)."""
    for i in range(states.shape[0]):
        if acting[i]:
            td_learn(q, tables[i], states[i], actions[i], reward, next_states[i], terminal,
                     alpha, gamma)


@njit
def cooperative_update(q_own, neighbor_sum, n_neighbors, omega, normalize):
    """Eq. 4: omega Q_i(s_i, a_i) + (1 - omega) * (mean, or sum, of Q_j(s_j, a_j)).

    ``neighbor_sum`` is accumulated in robot order.  Without neighbours the value is
    unchanged.  ``normalize=False`` is the paper's literal sum.
    """
    if n_neighbors == 0:
        return q_own
    pooled = neighbor_sum / n_neighbors if normalize else neighbor_sum
    return omega * q_own + (1.0 - omega) * pooled


@njit
def pooled_update(q, t, s, a, values, have, omega, normalize):
    """Eq. 4 on table ``t`` at (s, a), pooling ``values[j]`` of every robot j with
    ``have[j]``, summed in robot order.  Returns the new value.

    What a value is (the neighbour's Q at its own latest pair, or at robot i's pair) is
    the caller's choice; the engine reads it from the neighbours' tables, a learner
    node from their Q-deltas.
    """
    total, count = 0.0, 0
    for j in range(values.shape[0]):
        if have[j]:
            total += values[j]
            count += 1
    value = cooperative_update(q[t, s, a], total, count, omega, normalize)
    q[t, s, a] = value
    return value


def epsilon_for_episode(params, episode: int, evaluating: bool = False) -> float:
    """Exploration rate of an episode (0-based); 0 in the greedy evaluation."""
    if evaluating or episode >= params.episodes:
        return 0.0
    if params.epsilon_schedule == "constant" or params.episodes == 1:
        return float(params.epsilon)
    frac = episode / (params.episodes - 1)
    return float(params.epsilon + (params.epsilon_final - params.epsilon) * frac)
