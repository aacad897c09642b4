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
from typing import NamedTuple

import numpy as np

from . import qlearning, rng, schedule, state, world
from .algorithms import get_spec
from .jit import njit, prange
from .params import Constants, ModelParams, constants
from .schedule import EPISODE_MEASURES, rounds_of

MAX_ROBOTS = 3


def neighbor_matrix(contacts, neighbor_range: float) -> np.ndarray:
    """(R, R) bool: j is a cooperative neighbour of i (i != j, contacts within range)."""
    c = np.asarray(contacts, dtype=np.float64).reshape(-1, 2)
    d = np.hypot(c[:, None, 0] - c[None, :, 0], c[:, None, 1] - c[None, :, 1])
    return (d <= neighbor_range) & ~np.eye(len(c), dtype=bool)


class Team(NamedTuple):
    """One run's fixed setup.  Robot axes are padded to MAX_ROBOTS; robots
    ``n_robots..`` are unused."""
    n_robots: int
    turn_taking: bool        # one robot acts per move (schedule.acts)
    cooperative: bool        # Eq. 4 after each TD update
    tables: np.ndarray       # (MAX_ROBOTS,) int64: the table robot i reads and writes
    contacts: np.ndarray     # (MAX_ROBOTS, 2): contact points in the box frame
    neighbors: np.ndarray    # (MAX_ROBOTS, MAX_ROBOTS) bool: j is a neighbour of i
    keys: np.ndarray         # (MAX_ROBOTS,) uint64: each robot's random stream key
    obstacles: np.ndarray    # (n_obstacles, 2): obstacle centres of the run's layout


class Learning(NamedTuple):
    """One run's learning state, updated in place by ``run_episode``.  Together with the
    trial and episode index it is everything a run carries from one episode to the next."""
    q: np.ndarray            # (n_tables, 8192, 6) Q-tables
    decisions: np.ndarray    # (MAX_ROBOTS,) uint64: decisions drawn per robot
    latest_s: np.ndarray     # (MAX_ROBOTS,) int64: cooperative, each robot's latest state
    latest_a: np.ndarray     # (MAX_ROBOTS,) int64: ... and action; -1 = none yet


class Model(NamedTuple):
    """What every run of a batch shares: the model constants and the start pose."""
    c: Constants
    effects: np.ndarray      # (6, 3): world.action_effects
    start: np.ndarray        # (3,): start x, y, phi (radians)


@dataclass
class BatchResult:
    algorithms: list          # algorithm of each run
    layout_seeds: np.ndarray
    learning_seeds: np.ndarray
    episodes: dict            # field -> (n_runs, n_episodes); the last is the greedy one
    q_tables: np.ndarray      # (n_runs, n_tables_max, 8192, 6)
    n_tables: np.ndarray      # tables used by each run
    env_steps: int            # box moves simulated
    paths: np.ndarray | None  # (n_runs, n_episodes, max moves + 1, 3) poses, or None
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
    turn_taking = np.array([schedule.takes_turns(s, p) for s in specs], dtype=np.bool_)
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

    n_eps = schedule.n_episodes(p)
    eps = np.array([qlearning.epsilon_for_episode(p, e) for e in range(n_eps)])
    learn = np.array([schedule.learns_in_episode(p, e) for e in range(n_eps)], dtype=np.bool_)
    q = np.zeros((n_runs, int(n_tables.max(initial=1)), state.N_STATES, world.N_ACTIONS))
    decisions = np.zeros((n_runs, MAX_ROBOTS), dtype=np.uint64)
    latest_s = np.zeros((n_runs, MAX_ROBOTS), dtype=np.int64)
    latest_a = np.full((n_runs, MAX_ROBOTS), -1, dtype=np.int64)
    out = np.zeros((len(EPISODE_MEASURES), n_runs, n_eps))
    max_moves = max(schedule.move_cap(p.max_iterations, schedule.takes_turns(s, p),
                                      s.n_robots, c.round_unit) for s in specs)
    paths = (np.full((n_runs, n_eps, max_moves + 1, 3), np.nan) if record_paths
             else np.zeros((n_runs, n_eps, 1, 3)))  # one unused pose per episode
    steps = np.zeros(n_runs, dtype=np.int64)
    model = Model(c, world.action_effects(p), np.array([p.start_x, p.start_y,
                                                        np.radians(p.start_phi_deg)]))

    chunk = max(1, n_eps // 20)
    for e0 in range(0, n_eps, chunk):
        e1 = min(n_eps, e0 + chunk)
        _run_chunk(e0, e1, n_robots, turn_taking, cooperative, tables, contacts, neighbors,
                   keys, obstacles, q, decisions, latest_s, latest_a, eps, learn, model.c,
                   model.effects, model.start, bool(p.coop_reset_each_episode), out, paths,
                   record_paths, steps)
        if progress is not None:
            progress(e1 * n_runs, n_eps * n_runs)

    episodes = {f: out[k].astype(np.float64 if f == "return" else np.int64)
                for k, f in enumerate(EPISODE_MEASURES)}
    moves = episodes["iterations"].copy()   # the kernel counts box moves
    for k, spec in enumerate(specs):
        turns = bool(turn_taking[k])
        episodes["rounds"][k] = [rounds_of(int(m), turns, spec.n_robots) for m in moves[k]]
        episodes["iterations"][k] = [schedule.iterations_of(int(m), turns, spec.n_robots,
                                                            c.round_unit) for m in moves[k]]
    return BatchResult(algorithms, layout_seeds, learning_seeds, episodes, q, n_tables,
                       int(steps.sum()), paths if record_paths else None, p.episodes)


@njit(parallel=True)
def _run_chunk(e0, e1, n_robots, turn_taking, cooperative, tables, contacts, neighbors, keys,
               obstacles, q, decisions, latest_s, latest_a, eps, learn, c, effects, start,
               reset_latest, out, paths, record_paths, steps):
    """Episodes e0..e1-1 of every run b of the batch (arrays with a leading run axis).
    The bundles are built inside the parallel loop: numba's parallel loop cannot take
    a tuple holding arrays from outside."""
    for b in prange(n_robots.shape[0]):
        model = Model(c, effects, start)
        team = Team(n_robots[b], turn_taking[b], cooperative[b], tables[b], contacts[b],
                    neighbors[b], keys[b], obstacles[b])
        learning = Learning(q[b], decisions[b], latest_s[b], latest_a[b])
        for ep in range(e0, e1):
            if reset_latest:
                latest_a[b, :] = -1
            it, ret, coll, reached = run_episode(team, learning, model, eps[ep], learn[ep],
                                                 paths[b, ep], record_paths)
            out[0, b, ep] = it
            out[2, b, ep] = reached
            out[3, b, ep] = ret
            out[4, b, ep] = coll
            steps[b] += it


@njit
def run_episode(team, learning, model, epsilon, learn, path, record_path):
    """One episode of one run.  Returns (moves, return, collisions, reached_goal).

    ``team``: the run's :class:`Team`; ``learning``: its :class:`Learning` state, whose
    tables, decision counters and cooperative latest pairs are updated in place;
    ``model``: the batch's :class:`Model`; ``epsilon``: the episode's exploration rate;
    ``learn``: whether the tables are updated; ``path``: (max moves + 1, 3) poses,
    written when ``record_path``.  This is the whole protocol that world_sim and the
    learner nodes carry out over topics.
    """
    c = model.c
    n_robots, tables, q = team.n_robots, team.tables, learning.q
    x, y, phi = model.start[0], model.start[1], model.start[2]
    s = np.empty(MAX_ROBOTS, dtype=np.int64)
    s2 = np.empty(MAX_ROBOTS, dtype=np.int64)
    actions = np.zeros(MAX_ROBOTS, dtype=np.int64)
    acting = np.zeros(MAX_ROBOTS, dtype=np.bool_)
    values = np.zeros((MAX_ROBOTS, MAX_ROBOTS))   # Eq. 4 scratch: robot i's pooled values
    have = np.zeros((MAX_ROBOTS, MAX_ROBOTS), dtype=np.bool_)
    joint_coop = team.cooperative and not team.turn_taking
    for i in range(n_robots):
        s[i] = state.robot_state(x, y, phi, team.contacts[i, 0], team.contacts[i, 1],
                                 team.obstacles, c)
    it, ret, coll, reached = 0, 0.0, 0, False
    if record_path:
        path[0, 0], path[0, 1], path[0, 2] = x, y, phi
    max_moves = schedule.move_cap(c.max_iterations, team.turn_taking, n_robots, c.round_unit)
    while not schedule.episode_over(it, reached, max_moves):
        for i in range(n_robots):
            acting[i] = schedule.acts(i, it, n_robots, team.turn_taking)
            if acting[i]:
                u_explore, u_pick = rng.decision_uniforms(team.keys[i], learning.decisions[i])
                learning.decisions[i] += np.uint64(1)
                actions[i] = qlearning.select_action(q[tables[i], s[i]], u_explore, u_pick,
                                                     epsilon)
        tx, ty, rot = world.combined_effect(actions[:n_robots], acting[:n_robots],
                                            model.effects, c.combine_mean)
        x, y, phi, reward, collided, reached = world.step_world(x, y, phi, tx, ty, rot,
                                                                team.obstacles, c)
        for i in range(n_robots):
            s2[i] = state.robot_state(x, y, phi, team.contacts[i, 0], team.contacts[i, 1],
                                      team.obstacles, c)
        if learn:
            terminal = reached and c.terminal_at_goal
            if joint_coop:  # a simultaneous move: Eq. 4 reads the values from before it
                for i in range(n_robots):
                    neighbor_values(i, s[i], actions[i], team, learning, values[i], have[i], c)
            # robot order: matters when robots share a table
            qlearning.joint_td_learn(q, tables, s[:n_robots], actions[:n_robots],
                                     acting[:n_robots], reward, s2[:n_robots], terminal,
                                     c.alpha, c.gamma)
            if joint_coop:
                for i in range(n_robots):
                    qlearning.pooled_update(q, tables[i], s[i], actions[i],
                                            values[i, :n_robots], have[i, :n_robots],
                                            c.omega, c.coop_normalize)
                    learning.latest_s[i], learning.latest_a[i] = s[i], actions[i]
            elif team.cooperative:
                i = schedule.turn_of(it, n_robots)
                cooperative_step(i, s[i], actions[i], team, learning, values[0], have[0], c)
        for i in range(n_robots):
            s[i] = s2[i]
        it += 1
        ret += reward
        coll += collided
        if record_path:
            path[it, 0], path[it, 1], path[it, 2] = x, y, phi
    return it, ret, coll, reached


@njit
def cooperative_step(i, s_i, a_i, team, learning, values, have, c):
    """Eq. 4 for robot i right after its TD update, pooling each neighbour's value at its
    latest pair (coop_pool = neighbor_pairs: only neighbours that have acted) or at
    robot i's own pair (own_pair: every neighbour).  ``values``/``have``: scratch arrays
    of MAX_ROBOTS."""
    learning.latest_s[i], learning.latest_a[i] = s_i, a_i
    neighbor_values(i, s_i, a_i, team, learning, values, have, c)
    qlearning.pooled_update(learning.q, team.tables[i], s_i, a_i, values[:team.n_robots],
                            have[:team.n_robots], c.omega, c.coop_normalize)


@njit
def neighbor_values(i, s_i, a_i, team, learning, values, have, c):
    """Robot i's Eq. 4 inputs: ``values[j]``/``have[j]`` for every robot j (coop_pool)."""
    latest_s, latest_a = learning.latest_s, learning.latest_a
    for j in range(team.n_robots):
        if c.own_pair:
            have[j] = team.neighbors[i, j]
            if have[j]:
                values[j] = learning.q[team.tables[j], s_i, a_i]
        else:
            have[j] = team.neighbors[i, j] and latest_a[j] >= 0
            if have[j]:
                values[j] = learning.q[team.tables[j], latest_s[j], latest_a[j]]
