"""Headless engine: a batch of independent runs, stepped in compiled code.

A run is one algorithm with one layout seed and one learning seed, going through all
training episodes and then the greedy evaluation episode.  A batch may mix
algorithms; its runs are spread over the CPU cores (numba ``prange``), and each run
steps with the same compiled functions (``world``, ``state``, ``qlearning``, ``rng``)
that the ROS 2 nodes call, so the distributed system reproduces these results
bit for bit.  Episodes are run in chunks so that callers can show progress.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import qlearning, rng, state, world
from .algorithms import get_spec
from .jit import njit, prange
from .params import ModelParams, constants

EPISODE_FIELDS = ("iterations", "rounds", "reached_goal", "return", "collisions")
MAX_ROBOTS = 3


def neighbor_matrix(contacts, neighbor_range: float) -> np.ndarray:
    """(R, R) bool: j is a cooperative neighbour of i (i != j, contacts within range)."""
    c = np.asarray(contacts, dtype=np.float64).reshape(-1, 2)
    d = np.hypot(c[:, None, 0] - c[None, :, 0], c[:, None, 1] - c[None, :, 1])
    return (d <= neighbor_range) & ~np.eye(len(c), dtype=bool)


def rounds_of(iterations: int, turn_taking: bool, n_robots: int) -> int:
    """Rounds (every robot acted once) in an episode of ``iterations`` box moves."""
    return -(-iterations // n_robots) if turn_taking else iterations


@dataclass
class BatchResult:
    algorithms: list          # algorithm of each run
    layout_seeds: np.ndarray
    learning_seeds: np.ndarray
    episodes: dict            # field -> (n_runs, n_episodes); the last is the greedy one
    q_tables: np.ndarray      # (n_runs, n_tables_max, 8192, 6)
    n_tables: np.ndarray      # tables used by each run
    env_steps: int            # box moves simulated
    paths: np.ndarray | None  # (n_runs, n_episodes, max_iterations + 1, 3) poses, or None
    train_episodes: int       # episode columns from this one on are greedy evaluations

    def is_eval(self) -> np.ndarray:
        """(n_episodes,) bool: which episode columns are the greedy evaluation."""
        return np.arange(self.episodes["iterations"].shape[1]) >= self.train_episodes


def run_batch(params: ModelParams, algorithms, layout_seeds, learning_seeds,
              progress=None, record_paths=False) -> BatchResult:
    """Train run k = (algorithms[k], layout_seeds[k], learning_seeds[k]) for every k.

    ``algorithms`` is one name for all runs or one per run.  ``progress(done, total)``
    is called after each chunk of episodes.  ``record_paths`` keeps every pose
    (memory: about 4 MB per run and 80 episodes).
    """
    p = params
    layout_seeds = np.atleast_1d(np.asarray(layout_seeds, dtype=np.int64))
    learning_seeds = np.atleast_1d(np.asarray(learning_seeds, dtype=np.int64))
    if isinstance(algorithms, str):
        algorithms = [algorithms] * len(layout_seeds)
    algorithms = list(algorithms)
    if not len(algorithms) == len(layout_seeds) == len(learning_seeds):
        raise ValueError("algorithms, layout_seeds and learning_seeds must have equal length")
    n_runs = len(algorithms)
    c = constants(p)
    specs = [get_spec(a) for a in algorithms]

    n_robots = np.array([s.n_robots for s in specs], dtype=np.int64)
    turn_taking = np.array([s.turn_taking for s in specs], dtype=np.bool_)
    cooperative = np.array([s.cooperative for s in specs], dtype=np.bool_)
    n_tables = np.array([s.n_tables for s in specs], dtype=np.int64)
    tables = np.zeros((n_runs, MAX_ROBOTS), dtype=np.int64)
    contacts = np.zeros((n_runs, MAX_ROBOTS, 2))
    neighbors = np.zeros((n_runs, MAX_ROBOTS, MAX_ROBOTS), dtype=np.bool_)
    keys = np.zeros((n_runs, MAX_ROBOTS), dtype=np.uint64)
    obstacles = np.zeros((n_runs, p.n_obstacles, 2))
    for k, (name, spec) in enumerate(zip(algorithms, specs)):
        r = spec.n_robots
        tables[k, :r] = spec.table_of_robot
        contacts[k, :r] = np.asarray(p.contacts(name), dtype=np.float64).reshape(r, 2)
        neighbors[k, :r, :r] = neighbor_matrix(contacts[k, :r], p.neighbor_range)
        keys[k, :r] = [rng.stream_key(np.uint64(learning_seeds[k]), np.uint64(i)) for i in range(r)]
        obstacles[k] = world.generate_obstacles(p, layout_seeds[k])
        world.check_start_pose(obstacles[k], p, c)

    n_eps = p.episodes + (1 if p.greedy_eval else 0)
    eps = np.array([qlearning.epsilon_for_episode(p, e) for e in range(n_eps)])
    learn = np.array([e < p.episodes or p.eval_learn for e in range(n_eps)], dtype=np.bool_)
    q = np.zeros((n_runs, int(n_tables.max(initial=1)), state.N_STATES, world.N_ACTIONS))
    decisions = np.zeros((n_runs, MAX_ROBOTS), dtype=np.uint64)
    latest_s = np.zeros((n_runs, MAX_ROBOTS), dtype=np.int64)
    latest_a = np.full((n_runs, MAX_ROBOTS), -1, dtype=np.int64)
    out = np.zeros((len(EPISODE_FIELDS), n_runs, n_eps))
    paths = (np.full((n_runs, n_eps, p.max_iterations + 1, 3), np.nan) if record_paths
             else np.zeros((n_runs, n_eps, 1, 3)))  # one unused pose per episode
    steps = np.zeros(n_runs, dtype=np.int64)
    start = np.array([p.start_x, p.start_y, np.radians(p.start_phi_deg)])
    effects = world.action_effects(p)

    chunk = max(1, n_eps // 20)
    for e0 in range(0, n_eps, chunk):
        e1 = min(n_eps, e0 + chunk)
        _run_chunk(e0, e1, n_robots, turn_taking, cooperative, tables, contacts, neighbors,
                   keys, obstacles, q, decisions, latest_s, latest_a, eps, learn, start,
                   effects, c, bool(p.coop_reset_each_episode), out, paths, record_paths,
                   steps)
        if progress is not None:
            progress(e1 * n_runs, n_eps * n_runs)

    episodes = {f: out[k].astype(np.float64 if f == "return" else np.int64)
                for k, f in enumerate(EPISODE_FIELDS)}
    for k, spec in enumerate(specs):
        episodes["rounds"][k] = [rounds_of(int(i), spec.turn_taking, spec.n_robots)
                                 for i in episodes["iterations"][k]]
    return BatchResult(algorithms, layout_seeds, learning_seeds, episodes, q, n_tables,
                       int(steps.sum()), paths if record_paths else None, p.episodes)


@njit(parallel=True)
def _run_chunk(e0, e1, n_robots, turn_taking, cooperative, tables, contacts, neighbors, keys,
               obstacles, q, decisions, latest_s, latest_a, eps, learn, start, effects, c,
               reset_latest, out, paths, record_paths, steps):
    for b in prange(n_robots.shape[0]):
        for ep in range(e0, e1):
            if reset_latest:
                latest_a[b, :] = -1
            path = paths[b, ep]
            it, ret, coll, reached = run_episode(
                n_robots[b], turn_taking[b], cooperative[b], tables[b], contacts[b],
                neighbors[b], keys[b], obstacles[b], q[b], decisions[b], latest_s[b],
                latest_a[b], eps[ep], learn[ep], start, effects, c, path, record_paths)
            out[0, b, ep] = it
            out[2, b, ep] = reached
            out[3, b, ep] = ret
            out[4, b, ep] = coll
            steps[b] += it


@njit
def run_episode(n_robots, turn_taking, cooperative, tables, contacts, neighbors, keys,
                obstacles, q, decisions, latest_s, latest_a, epsilon, learn, start, effects,
                c, path, record_path):
    """One episode of one run.  Returns (iterations, return, collisions, reached_goal).

    Updates ``q`` (the run's tables), ``decisions`` (per-robot draw counters) and the
    cooperative ``latest_s``/``latest_a`` in place.  This is the whole protocol that
    world_sim and the learner nodes carry out over topics.
    """
    x, y, phi = start[0], start[1], start[2]
    s = np.empty(MAX_ROBOTS, dtype=np.int64)
    s2 = np.empty(MAX_ROBOTS, dtype=np.int64)
    actions = np.zeros(MAX_ROBOTS, dtype=np.int64)
    acting = np.zeros(MAX_ROBOTS, dtype=np.bool_)
    for i in range(n_robots):
        s[i] = state.robot_state(x, y, phi, contacts[i, 0], contacts[i, 1], obstacles, c)
    it, ret, coll, reached = 0, 0.0, 0, False
    if record_path:
        path[0, 0], path[0, 1], path[0, 2] = x, y, phi
    while it < c.max_iterations and not reached:
        for i in range(n_robots):
            acting[i] = (i == it % n_robots) if turn_taking else True
            if acting[i]:
                u_explore, u_pick = rng.decision_uniforms(keys[i], decisions[i])
                decisions[i] += np.uint64(1)
                actions[i] = qlearning.select_action(q[tables[i], s[i]], u_explore, u_pick,
                                                     epsilon)
        tx, ty, rot = world.combined_effect(actions[:n_robots], acting[:n_robots], effects,
                                            c.combine_mean)
        x, y, phi, reward, collided, reached = world.step_world(x, y, phi, tx, ty, rot,
                                                                obstacles, c)
        for i in range(n_robots):
            s2[i] = state.robot_state(x, y, phi, contacts[i, 0], contacts[i, 1], obstacles, c)
        if learn:
            terminal = reached and c.terminal_at_goal
            for i in range(n_robots):  # robot order: matters when robots share a table
                if acting[i]:
                    t = tables[i]
                    target = qlearning.td_target(reward, q[t, s2[i]], c.gamma, terminal)
                    q[t, s[i], actions[i]] = qlearning.td_update(q[t, s[i], actions[i]],
                                                                 target, c.alpha)
            if cooperative:
                i = it % n_robots
                cooperative_step(i, s[i], actions[i], n_robots, tables, neighbors, q,
                                 latest_s, latest_a, c)
        for i in range(n_robots):
            s[i] = s2[i]
        it += 1
        ret += reward
        coll += collided
        if record_path:
            path[it, 0], path[it, 1], path[it, 2] = x, y, phi
    return it, ret, coll, reached


@njit
def cooperative_step(i, s_i, a_i, n_robots, tables, neighbors, q, latest_s, latest_a, c):
    """Eq. 4 for robot i right after its TD update, with its neighbours' latest pairs."""
    latest_s[i], latest_a[i] = s_i, a_i
    total, count = 0.0, 0
    for j in range(n_robots):  # robot order, as a learner node sums its neighbours
        if neighbors[i, j] and latest_a[j] >= 0:
            total += q[tables[j], latest_s[j], latest_a[j]]
            count += 1
    t = tables[i]
    q[t, s_i, a_i] = qlearning.cooperative_update(q[t, s_i, a_i], total, count, c.omega,
                                                  c.coop_normalize)
