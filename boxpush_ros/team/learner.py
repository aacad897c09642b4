"""LearnerCore: one robot's side of the distributed run, without rclpy.

It is fed the world's step records (each with the box pose and the robots' sector
ranges: one message per observation) and its peers' Q-deltas, in any order and with
duplicates or strays, and emits what the robot sends: push commands, Q-deltas and
Q-table snapshots.  Observations are processed strictly in tick order, and an update
waits until the peer values it depends on have arrived, which keeps the run
deterministic and equal to the headless engine:

* ``single``/``separate``: own table; peers' deltas are ignored.
* ``shared``: a replica of the one table; every robot's transition of a step is
  applied in robot order once all of them have arrived.
* ``cooperative``: own table; after its TD update a robot averages with its
  neighbours' latest published (state, action, value), Eq. 4.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..core import qlearning, rng, schedule, state
from ..core.algorithms import get_spec
from ..core.engine import neighbor_matrix
from ..core.params import ModelParams, constants
from ..core.trials import trial_seeds
from ..core.world import N_ACTIONS, action_effects
from . import protocol as P


@dataclass
class Command:
    stamp_ns: int
    action: int
    effect: tuple  # (tx, ty, rot) in the box frame


@dataclass
class Delta:
    fields: dict   # DELTA_FIELDS values


@dataclass
class Snapshot:
    header: dict
    tables: np.ndarray


class LearnerCore:
    def __init__(self, params: ModelParams, algorithm: str, robot_id: int, base_seed: int = 0):
        self.params = params
        self.spec = get_spec(algorithm)
        if not 0 <= robot_id < self.spec.n_robots:
            raise ValueError(f"parameter 'robot_id' = {robot_id} is outside [0, "
                             f"{self.spec.n_robots - 1}] for algorithm '{algorithm}'")
        self.algorithm = algorithm
        self.robot_id = robot_id
        self.base_seed = base_seed
        self.c = constants(params)
        self.effects = action_effects(params)
        contacts = np.asarray(params.contacts(algorithm), dtype=np.float64).reshape(-1, 2)
        self.neighbors = [j for j in range(self.spec.n_robots)
                          if neighbor_matrix(contacts, params.neighbor_range)[robot_id, j]]
        self.dropped = Counter()
        self.tables = qlearning.new_q_table(1)   # (1, 8192, 6): the compiled rules' shape
        self.q = self.tables[0]                   # my table (a view)
        n = self.spec.n_robots
        self._values, self._have = np.zeros(n), np.zeros(n, dtype=np.bool_)  # Eq. 4 scratch
        self.trial = None
        self.episode = None
        self.decisions = 0
        self.key = 0
        self.last_stamp = -1
        self.last_tick = None   # ticks are consecutive: a gap means a message is late
        self._obs = {}          # stamp -> (step fields, own ranges)
        self._deltas = {}       # (trial, episode, step) -> {robot: fields}
        self._pending = None    # (stamp, step, s, a) of my last action
        self._stage = None      # progress through the observation being processed
        self._sub = None        # progress through the pending transition's update
        self._latest = {}       # cooperative: robot -> (state, action, value)
        self._applied = None    # shared: the last step whose transitions are in the replica
        self._prev_len = None   # (trial, episode, iterations) of the previous episode
        self.shared = self.spec.table_of_robot.count(0) > 1
        self.done = False

    # --- inputs -------------------------------------------------------------------
    def on_step(self, data):
        """A step record: the observation of one tick."""
        try:
            f, ranges = P.unpack_step(data, self.spec.n_robots, self.robot_id)
            stamp = P.stamp_ns(P.as_int(f, "stamp_sec"), P.as_int(f, "stamp_nanosec"))
        except P.MessageError:
            self.dropped["malformed"] += 1
            return
        if stamp <= self.last_stamp:
            self.dropped["stale"] += 1
        elif stamp in self._obs:
            self.dropped["duplicate"] += 1
        else:
            self._obs[stamp] = (f, ranges)

    def on_delta(self, topic_robot: int, data):
        """A peer's Q-delta, received on robot ``topic_robot``'s topic."""
        try:
            f = P.unpack(P.DELTA_FIELDS, data, "q_delta")
            robot = P.as_int(f, "robot")
            key = (P.as_int(f, "trial"), P.as_int(f, "episode"), P.as_int(f, "step"))
            s, a, s2 = P.as_int(f, "state"), P.as_int(f, "action"), P.as_int(f, "next_state")
        except P.MessageError:
            self.dropped["malformed"] += 1
            return
        if not 0 <= robot < self.spec.n_robots:
            self.dropped["unknown_robot"] += 1
            return
        if robot != topic_robot or robot == self.robot_id:
            self.dropped["foreign"] += 1
            return
        if not (0 <= s < state.N_STATES and 0 <= s2 < state.N_STATES and 0 <= a < N_ACTIONS):
            self.dropped["malformed"] += 1
            return
        if self.spec.cooperative and not np.isfinite(f["value"]):
            self.dropped["malformed"] += 1
            return
        if self._is_stale(key):
            self.dropped["stale"] += 1
            return
        slot = self._deltas.setdefault(key, {})
        if robot in slot:
            self.dropped["duplicate"] += 1
            return
        slot[robot] = f

    def _is_stale(self, key) -> bool:
        """Deltas older than the previous episode can no longer be needed."""
        if self.trial is None or self.episode is None:
            return False
        return key[:2] < (self.trial, self.episode - 1)

    def on_snapshot(self, data):
        """A Q-table snapshot (own, after a restart, or a peer's shared replica)."""
        try:
            header, tables = P.unpack_snapshot(data, expected_tables=1)
        except P.MessageError:
            self.dropped["bad_table"] += 1
            return None
        return header, tables

    def restore(self, header: dict, table: np.ndarray):
        """Continue from a snapshot (a restarted or late-joining learner)."""
        self.q[...] = table
        self.trial = int(header["trial"])
        self.episode = int(header["episode"])
        self.decisions = int(header["decisions"])
        self.key = self._stream_key(self.trial)

    # --- processing -----------------------------------------------------------------
    def poll(self) -> list:
        """Process every observation that can be processed now; return outgoing messages."""
        out = []
        while not self.done and self._obs:
            stamp = min(self._obs)
            obs = self._obs[stamp]
            if self.last_tick is not None and obs[0]["tick"] != self.last_tick + 1:
                break  # an earlier tick is still on its way
            if not self._process(stamp, obs, out):
                break  # waiting for peers' deltas
            del self._obs[stamp]
            self.last_stamp = stamp
            self.last_tick = obs[0]["tick"]
            self._stage = None
        return out

    def _process(self, stamp, obs, out) -> bool:
        f, ranges = obs
        if f["done"]:
            self.done = True
            return True
        trial, episode, step = int(f["trial"]), int(f["episode"]), int(f["step"])
        if self._stage is None:
            if trial != self.trial:
                self._new_trial(trial)
            if episode != self.episode:
                self._new_episode(episode)
            self._step = step
            x, y, qz, qw = f["x"], f["y"], f["qz"], f["qw"]
            theta = state.theta_bits(x, y, qz, qw, self.c.goal_x, self.c.goal_y)
            self._s_now = state.encode_state(theta, state.sector_code_from_ranges(ranges))
            self._stage = "transition"
        learning = schedule.learns_in_episode(self.params, episode)
        if self._stage == "transition":
            if self._pending is not None and learning:
                if not self._finish_transition(f, out):
                    return False
            self._pending = None
            self._stage, self._sub = "act", None
        if self._stage == "act":
            if f["episode_over"]:
                self._prev_len = (trial, episode, step)
                out.append(Snapshot(self._snapshot_header(), self.q[None].copy()))
                return True
            acting = int(f["acting_robot"])
            if acting in (P.ALL_ROBOTS, self.robot_id):
                if self.shared and learning and step > 0 \
                        and not self._apply_shared(trial, episode, step - 1):
                    return False
                out.append(self._act(stamp, step, episode))
        return True

    def _new_trial(self, trial):
        self.trial = trial
        self.q[...] = 0.0
        self.decisions = 0
        self.key = self._stream_key(trial)
        self.episode = None
        self._latest.clear()
        self._prev_len = None
        self._applied = None
        self._deltas = {k: v for k, v in self._deltas.items() if k[0] >= trial}

    def _stream_key(self, trial) -> np.uint64:
        seed = trial_seeds(self.base_seed, trial)[1]
        return np.uint64(rng.stream_key(np.uint64(seed), np.uint64(self.robot_id)))

    def _new_episode(self, episode):
        self.episode = episode
        self._pending = None
        if self.params.coop_reset_each_episode:
            self._latest.clear()
        self._deltas = {k: v for k, v in self._deltas.items() if not self._is_stale(k)}

    def _act(self, stamp, step, episode) -> Command:
        eps = qlearning.epsilon_for_episode(self.params, episode)
        u_explore, u_pick = rng.decision_uniforms(np.uint64(self.key), np.uint64(self.decisions))
        self.decisions += 1
        a = int(qlearning.select_action(self.q[self._s_now], u_explore, u_pick, eps))
        self._pending = (stamp, step, self._s_now, a)
        return Command(stamp, a, tuple(float(v) for v in self.effects[a]))

    def _finish_transition(self, f, out) -> bool:
        """TD update (and Eq. 4) for my pending action, once its result is known."""
        _, step, s, a = self._pending
        reward = f["reward"]
        terminal = bool(f["reached_goal"]) and self.c.terminal_at_goal
        s2 = self._s_now
        if self.shared:
            # Publish my transition; the replica takes every robot's transition of the
            # step, in robot order, before the next action (or the episode's snapshot).
            if self._sub != "sent":
                d = self._delta(step, s, a, s2, reward, terminal, float("nan"))
                self._deltas.setdefault((self.trial, self.episode, step), {})[self.robot_id] = d.fields
                out.append(d)
                self._sub = "sent"
            return not f["episode_over"] or self._apply_shared(self.trial, self.episode, step)
        if self._sub != "td_done":
            qlearning.td_learn(self.tables, 0, s, a, reward, s2, terminal, self.c.alpha,
                               self.c.gamma)
            self._sub = "td_done"
        if self.spec.cooperative:
            if not self._collect_neighbors(step):
                return False  # Eq. 4 needs the neighbours' values of the steps before
            self._latest[self.robot_id] = (s, a, None)
            for j in range(self.spec.n_robots):
                self._have[j] = j in self.neighbors and j in self._latest
                if self._have[j]:
                    self._values[j] = self._latest[j][2]
            qlearning.pooled_update(self.tables, 0, s, a, self._values, self._have,
                                    self.c.omega, self.c.coop_normalize)
        out.append(self._delta(step, s, a, s2, reward, terminal, self.q[s, a]))
        return True

    def _collect_neighbors(self, my_step) -> bool:
        """Take in each neighbour's delta of its latest turn before ``my_step``.

        Without the per-episode reset that turn may be the previous episode's last.
        Returns False while one is still missing.
        """
        n = self.spec.n_robots
        for j in self.neighbors:
            last_turn = schedule.last_turn_before(j, my_step, n)
            key = (self.trial, self.episode, last_turn)
            if last_turn < 0:
                if self.params.coop_reset_each_episode or self._prev_len is None \
                        or self._prev_len[:2] != (self.trial, self.episode - 1):
                    continue
                last_turn = schedule.last_turn_before(j, self._prev_len[2], n)
                if last_turn < 0:
                    continue
                key = (self.trial, self.episode - 1, last_turn)
            fields = self._deltas.get(key, {}).get(j)
            if fields is None:
                return False
            self._latest[j] = (int(fields["state"]), int(fields["action"]), fields["value"])
        return True

    def _apply_shared(self, trial, episode, step) -> bool:
        """Apply every robot's transition of ``step`` to the replica, in robot order."""
        if self._applied == (trial, episode, step):
            return True
        slot = self._deltas.get((trial, episode, step), {})
        if len(slot) < self.spec.n_robots:
            return False
        for r in range(self.spec.n_robots):
            d = slot[r]
            qlearning.td_learn(self.tables, 0, int(d["state"]), int(d["action"]), d["reward"],
                               int(d["next_state"]), bool(d["terminal"]), self.c.alpha,
                               self.c.gamma)
        self._applied = (trial, episode, step)
        del self._deltas[(trial, episode, step)]
        return True

    def _delta(self, step, s, a, s2, reward, terminal, value) -> Delta:
        sec, nsec = P.split_stamp(self._pending[0])
        return Delta({"stamp_sec": sec, "stamp_nanosec": nsec, "trial": self.trial,
                      "episode": self.episode, "step": step, "robot": self.robot_id,
                      "state": s, "action": a, "next_state": s2, "reward": reward,
                      "terminal": int(terminal), "value": value})

    def _snapshot_header(self) -> dict:
        return {"trial": self.trial, "episode": self.episode, "robot": self.robot_id,
                "decisions": self.decisions, "n_tables": 1}
