"""LearnerCore: one robot's side of the distributed run, without rclpy.

It is fed the world's step records (each with the box pose and the robots' sector
ranges: one message per observation) and its peers' Q-deltas, in any order and with
duplicates or strays, and emits what the robot sends: push commands, Q-deltas and
Q-table snapshots.  Observations are processed strictly in tick order, and an update
waits until the peer values it depends on have arrived, which keeps the run
deterministic and equal to the headless engine.

Processing one observation is a small state machine (:class:`Stage`, one handler per
stage, diagram in msg_docs/step_protocol.md §10): a handler either moves on to the
next stage or reports that it waits for a peer's delta; the next ``poll`` resumes at
the stage where it stopped.  What a learner carries from one episode into the next is
one object, :class:`Memory` (``LearnerCore.memory``), so that an episode's start can be
saved with ``memory.copy()`` and returned to with ``LearnerCore.restore_memory``.

Recovery (msg_docs/recovery.md): the learner keeps the memory at the start of its
current and its previous episode; when the world replays one of them (a team member
restarted), the replay's first observation takes the learner back to that start.
Deltas and commands carry the learner's identity; a peer's deltas count only with
the identity that peer announced.

Per algorithm:

* ``single``/``separate``: own table; peers' deltas are ignored.
* ``shared``: a replica of the one table; every robot's transition of a step is
  applied in robot order once all of them have arrived.
* ``cooperative``: own table; after its TD update a robot averages with its
  neighbours' latest published (state, action, value), Eq. 4 (``coop_pool`` =
  ``own_pair``: with replicas of the neighbours' tables at its own pair;
  ``coop_schedule`` = ``joint``: all robots act every step).
"""

from __future__ import annotations

import enum
from collections import Counter, deque
from dataclasses import dataclass, field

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


class Stage(enum.Enum):
    """Where the learner is in processing the oldest unprocessed observation."""
    IDLE = "idle"          # no observation in progress: take the next one in tick order
    OBSERVE = "observe"    # roll trial/episode over, encode my state
    TD = "td"              # own table: TD update of my pending action
    POOL = "pool"          # cooperative: Eq. 4 once the neighbours' deltas are in (waits)
    SHARE = "share"        # shared: publish my transition to the replicas
    SYNC = "sync"          # shared: apply every robot's transition of the step (waits)
    DECIDE = "decide"      # act (command) if it is my turn, or end the episode (snapshot)
    DONE = "done"          # the world said done: nothing more to do


@dataclass
class Memory:
    """What a learner carries from one episode into the next.

    At an episode's first observation it is the whole episode-start state of the
    learner (with the trial's stream key, derived from ``trial``): a copy taken there
    and given back to :meth:`LearnerCore.restore_memory` replays the episode exactly.
    ``tables`` has a leading table axis (one table today) as the compiled rules take it.
    """
    tables: np.ndarray                      # (1, 8192, 6)
    trial: int | None = None
    episode: int | None = None
    decisions: int = 0                      # decisions drawn in this trial
    latest: dict = field(default_factory=dict)  # cooperative: robot -> (state, action, value)
    prev_len: tuple | None = None           # (trial, episode, moves) of the previous episode
    applied: tuple | None = None            # shared: last (trial, episode, step) in the replica
    replicas: dict = field(default_factory=dict)  # own_pair: neighbour -> its table (8192, 6)

    def copy(self) -> "Memory":
        return Memory(self.tables.copy(), self.trial, self.episode, self.decisions,
                      dict(self.latest), self.prev_len, self.applied,
                      {j: r.copy() for j, r in self.replicas.items()})


def introduce(learners) -> None:
    """Tell every learner of a team its peers' identities (what their progress records
    announce over DDS): the in-memory drivers' handshake."""
    for a in learners:
        for b in learners:
            if a is not b:
                a.set_peer_identity(b.robot_id, b.identity)


def snapshot_gap(params: ModelParams, algorithm: str, episode: int) -> str | None:
    """Why a learner restored from a snapshot (its table and decision counter: what
    ``q_table``, ``restore`` and a checkpoint hold) cannot replay ``episode`` of a trial
    exactly, or None when it can (msg_docs/recovery.md).  A trial's first episode always
    can: a trial starts from nothing."""
    if episode == 0 or not get_spec(algorithm).cooperative:
        return None
    if params.coop_pool == "own_pair":
        return ("coop_pool=own_pair carries replicas of the neighbours' tables from episode "
                "to episode, which a snapshot does not hold")
    if not params.coop_reset_each_episode:
        return ("coop_reset_each_episode=false carries the neighbours' last values from "
                "episode to episode, which a snapshot does not hold")
    return None


def progress_of(identity, start, memory, n_episodes: int) -> dict:
    """PROGRESS_FIELDS of a learner, or of one row of a batched learner (one rule,
    msg_docs/recovery.md): ``start`` = (trial, episode, tick) of the newest episode start
    it kept, or None; ``memory`` = the (trial, episode) its memory is at when it kept no
    start (restored from a snapshot: the episode that ended), or None.  It reports the
    newest episode it can return to: a kept start with its tick; the episode after a
    snapshot, tick -1; else -1, -1, -1."""
    if start is not None:
        trial, episode, tick = start
    elif memory is not None:
        trial, episode = episode_after(*memory, n_episodes)
        tick = -1
    else:
        trial = episode = tick = -1
    return {"identity": identity, "trial": trial, "episode": episode, "tick": tick}


def episode_after(trial: int, episode: int, n_episodes: int):
    """The (trial, episode) a learner plays after ``episode`` of ``trial``."""
    if episode + 1 < n_episodes:
        return trial, episode + 1
    return trial + 1, 0


class LearnerCore:
    def __init__(self, params: ModelParams, algorithm: str, robot_id: int, base_seed: int = 0,
                 identity: int | None = None):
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
        self.memory = Memory(qlearning.new_q_table(1))
        n = self.spec.n_robots
        self._values, self._have = np.zeros(n), np.zeros(n, dtype=np.bool_)  # Eq. 4 scratch
        self.key = 0
        self.last_stamp = -1
        self.last_tick = None   # ticks are consecutive: a gap means a message is late
        self._obs = {}          # stamp -> (step fields, own ranges)
        self._deltas = {}       # (trial, episode, step) -> {robot: fields}
        self._pending = None    # (stamp, step, s, a) of my last action, until its delta
        self.stage = Stage.IDLE
        self.shared = self.spec.table_of_robot.count(0) > 1
        self.turn_taking = schedule.takes_turns(self.spec, params)
        # coop_pool = own_pair: Eq. 4 reads the neighbours' values at my pair, so the
        # learner keeps a replica of each neighbour's table, fed by its deltas in order
        self.own_pair = self.spec.cooperative and params.coop_pool == "own_pair"
        self._replica_queue = {j: deque() for j in self.neighbors} if self.own_pair else {}
        if self.own_pair:
            self.memory.replicas = {j: np.zeros((state.N_STATES, N_ACTIONS))
                                    for j in self.neighbors}
        self._handlers = {Stage.OBSERVE: self._observe, Stage.TD: self._td,
                          Stage.POOL: self._pool, Stage.SHARE: self._share,
                          Stage.SYNC: self._sync, Stage.DECIDE: self._decide}
        # Identity: carried by my deltas and commands; a peer's deltas count only when
        # they carry the identity that peer announced last.
        self.identity = P.new_identity() if identity is None else int(identity)
        self.peer_identity = {}     # robot -> identity from its progress record
        # Recovery: (trial, episode) -> (Memory at its start, tick of its first
        # observation) for the current and the previous episode; the stamp at which the
        # current attempt of each started (older deltas of it are a rewound attempt's).
        self._starts = {}
        self._epoch = {}
        # the last rewind: (trial, episode), stamp of the replay; a delta of that episode
        # or a later one with an older stamp is the abandoned attempt's
        self._floor = ((-1, -1), -1)
        self.newest_stamp = -1      # newest step stamp received
        # Stalls (msg_docs/recovery.md): my last commands and deltas, sent again by the
        # next poll when the world re-sends a step record I already had
        self._recent = deque(maxlen=P.resend_window(self.spec.n_robots))
        self._resend = False
        self.rewinds = 0
        # Beginnings besides the kept starts (msg_docs/recovery.md): the memory this
        # learner was created or restored with, and the world's hand-back of its
        # snapshot when it came after the learner had begun (on an abandoned attempt's
        # re-sent records)
        self._origin = self.memory.copy()
        self._fresh = self.memory.copy()    # a trial's first episode can begin from it
        self._handed = None

    # --- the carried state, by name ---------------------------------------------------
    q = property(lambda self: self.memory.tables[0], doc="my table (8192, 6), a view")
    trial = property(lambda self: self.memory.trial)
    episode = property(lambda self: self.memory.episode)
    decisions = property(lambda self: self.memory.decisions)

    @property
    def done(self) -> bool:
        return self.stage is Stage.DONE

    # --- inputs -------------------------------------------------------------------
    def on_step(self, data):
        """A step record: the observation of one tick."""
        try:
            f, ranges = P.unpack_step(data, self.spec.n_robots, self.robot_id)
            stamp = P.stamp_ns(P.as_int(f, "stamp_sec"), P.as_int(f, "stamp_nanosec"))
        except P.MessageError:
            self.dropped["malformed"] += 1
            return
        if stamp <= self.last_stamp or stamp in self._obs:
            # The world re-sends the step it waits on: my answers may have been lost.
            self._resend = self._resend or stamp == self.newest_stamp
            self.dropped["stale" if stamp <= self.last_stamp else "duplicate"] += 1
        else:
            self._obs[stamp] = (f, ranges)
            self.newest_stamp = max(self.newest_stamp, stamp)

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
        if robot != topic_robot or robot == self.robot_id \
                or f["sender"] != self.peer_identity.get(robot):
            self.dropped["foreign"] += 1
            return
        if not (0 <= s < state.N_STATES and 0 <= s2 < state.N_STATES and 0 <= a < N_ACTIONS):
            self.dropped["malformed"] += 1
            return
        if self.spec.cooperative and not np.isfinite(f["value"]):
            self.dropped["malformed"] += 1
            return
        stamp = P.stamp_ns(P.as_int(f, "stamp_sec"), P.as_int(f, "stamp_nanosec"))
        if self._is_stale(key) or stamp < self._epoch.get(key[:2], -1) \
                or (key[:2] >= self._floor[0] and stamp < self._floor[1]):
            self.dropped["stale"] += 1     # an older trial, or a rewound attempt's
            return
        slot = self._deltas.setdefault(key, {})
        if robot in slot:
            old = P.stamp_ns(slot[robot]["stamp_sec"], slot[robot]["stamp_nanosec"])
            if stamp <= old:
                self.dropped["duplicate" if stamp == old else "stale"] += 1
                return
        slot[robot] = f   # a newer attempt of the step (after a rewind) replaces the older
        if robot in self._replica_queue:   # own_pair: a neighbour's table changed
            self._replica_queue[robot].append((key, f))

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

    def restore(self, header: dict, table: np.ndarray, handed_back: bool = False) -> bool:
        """Continue from a snapshot of this robot (a restarted or late-joining learner:
        its checkpoint, or the world's hand-back on ``restore``: ``handed_back``).  Only
        a learner that has processed no observation takes it (a snapshot sent again, or
        its own ``q_table`` coming back, changes nothing); False when ignored.  A
        hand-back that comes after the learner began (it began on records of an attempt
        the world abandoned, re-sent before the world saw its ``ready``) is kept: the
        world replays the episode after it, and the learner begins that replay there
        (:meth:`_beginning`)."""
        if int(header["robot"]) != self.robot_id:
            return False
        if self.last_tick is not None or self.rewinds:
            if handed_back:
                m = self._origin.copy()
                m.tables[0] = table
                m.trial, m.episode = int(header["trial"]), int(header["episode"])
                m.decisions = int(header["decisions"])
                self._handed = m
            return False
        m = self.memory
        m.tables[0] = table
        m.trial, m.episode = int(header["trial"]), int(header["episode"])
        m.decisions = int(header["decisions"])
        self.key = self._stream_key(m.trial)
        self._starts.clear()
        self._origin = m.copy()
        return True

    def restore_memory(self, memory: Memory):
        """Return to a copy of :attr:`memory` taken at an episode's start.  Observations
        and deltas already buffered stay; the caller decides which to drop or replay."""
        self.memory = memory.copy()
        self.key = self._stream_key(memory.trial) if memory.trial is not None else 0
        self._pending = None
        self.stage = Stage.IDLE

    # --- identity and recovery (msg_docs/recovery.md) -------------------------------------
    def set_peer_identity(self, robot: int, identity: float) -> bool:
        """A peer's progress record announced its identity; False if it is not one."""
        if not (0 <= robot < self.spec.n_robots and robot != self.robot_id
                and P.valid_identity(identity)):
            self.dropped["foreign"] += 1
            return False
        self.peer_identity[robot] = float(identity)
        return True

    def progress(self) -> dict:
        """PROGRESS_FIELDS: the newest episode whose start I can return to (-1: none)."""
        identity, start, tick, trial, episode = self.progress_key()
        return progress_of(identity, None if start is None else (*start, tick),
                           None if trial is None or episode is None else (trial, episode),
                           schedule.n_episodes(self.params))

    def progress_key(self) -> tuple:
        """What :meth:`progress` is computed from: while it is the same, so is the
        progress (a node asks after every message, and publishes only a change)."""
        start = max(self._starts) if self._starts else None
        return (self.identity, start, None if start is None else self._starts[start][1],
                self.trial, self.episode)

    def waiting_for(self) -> str:
        """What this learner waits for, in words (its waiting and give-up log lines)."""
        if self.done:
            return "nothing (done)"
        buffered = sorted(int(f["tick"]) for f, _ in self._obs.values())
        have = f" (buffered ticks: {', '.join(map(str, buffered))})" if buffered else ""
        if not self._obs:
            return ("the first step record" if self.last_tick is None
                    else f"the step record of tick {int(self.last_tick) + 1}")
        f = self._obs[min(self._obs)][0]
        if self.stage is Stage.IDLE:
            point = self._restart_point(f)
            if point == "wait":
                return f"its episode-start snapshot (restore){have}"
            if point == "lost":
                return (f"nothing it can follow: the world replays trial {int(f['trial'])} "
                        f"episode {int(f['episode'])}, whose start it no longer keeps{have}")
            if self.last_tick is not None and f["tick"] != self.last_tick + 1:
                return f"the step record of tick {int(self.last_tick) + 1}{have}"
            return f"nothing: tick {int(f['tick'])} can be processed{have}"
        if self.stage is Stage.POOL and self._pending is not None:
            missing = self._missing_neighbor(self._pending[1])
            if missing is not None:
                j, key = missing
                return (f"robot {j}'s delta of trial {key[0]} episode {key[1]} step {key[2]} "
                        f"(tick {int(f['tick'])}){have}")
        if self.stage is Stage.SYNC:
            step = int(f["step"]) - 1
            slot = self._deltas.get((self.memory.trial, self.memory.episode, step), {})
            robots = [r for r in range(self.spec.n_robots) if r not in slot]
            return (f"robot(s) {robots}' deltas of trial {self.memory.trial} episode "
                    f"{self.memory.episode} step {step} (tick {int(f['tick'])}){have}")
        return f"tick {int(f['tick'])} at stage {self.stage.value}{have}"

    def _episode_after(self, trial, episode):
        return episode_after(trial, episode, schedule.n_episodes(self.params))

    def _save_start(self, stamp, tick):
        key = (self.memory.trial, self.memory.episode)
        self._starts[key] = (self.memory.copy(), tick)
        self._epoch[key] = stamp
        for k in sorted(self._starts)[:-2]:
            del self._starts[k]
        for k in [k for k in self._epoch if k not in self._starts]:
            del self._epoch[k]

    def _rewind(self, stamp, f):
        """Back to the start of f's episode: the world replays it from ``stamp``."""
        key = (int(f["trial"]), int(f["episode"]))
        memory = self._starts[key][0] if key in self._starts else self._beginning(key)
        self._handed = None
        self.restore_memory(memory)
        self._starts = {k: v for k, v in self._starts.items() if k <= key}
        self._starts[key] = (memory, int(f["tick"]))
        self._epoch[key] = stamp
        self._floor = (key, stamp)
        # what the abandoned attempt left behind: its observations, its deltas
        self._obs = {s: o for s, o in self._obs.items() if s >= stamp}
        for k, slot in list(self._deltas.items()):
            if k[:2] >= key:
                for r in [r for r, d in slot.items()
                          if P.stamp_ns(d["stamp_sec"], d["stamp_nanosec"]) < stamp]:
                    del slot[r]
        self._deltas = {k: v for k, v in self._deltas.items() if v}
        if self.own_pair:
            # the replicas are back at the episode start; their queues hold the
            # abandoned attempt's deltas. Again in step order: every delta kept of the
            # previous and this episode (re-applying one the replica already took sets
            # the value it holds), the replay's as they come.
            for j in self.neighbors:
                self._replica_queue[j] = deque(sorted(
                    ((k, slot[j]) for k, slot in self._deltas.items()
                     if j in slot and k[0] == key[0] and k[1] >= key[1] - 1),
                    key=lambda item: item[0]))
        self.last_tick = int(f["tick"]) - 1   # the replay need not follow the last tick
        self.rewinds += 1

    def _drop_superseded(self):
        """A learner that has processed nothing starts at the newest episode start it
        holds: the world publishes in stamp order and replays from a fresh stamp, so an
        older record (one the waiting world re-sent before it saw this learner's
        ``ready``) belongs to an attempt the world abandoned.  Without this, a restarted
        learner that first got such a record of a later episode's start waited for a
        restore that a world holding no snapshot of it never sends, in front of the
        replay's records (msg_docs/recovery.md)."""
        starts = [st for st, (f, _) in self._obs.items() if P.episode_start(f)]
        if not starts:
            return
        newest = max(starts)
        for stamp in [st for st in self._obs if st < newest]:
            del self._obs[stamp]
            self.dropped["before_start"] += 1

    def _restart_point(self, f) -> str:
        """How an observation stands to recovery: 'rewind' (a new attempt of an episode
        whose start I kept, or can begin from :meth:`_beginning`), 'wait' (an episode
        start I cannot take before a restore), 'lost' (a replay of an earlier episode I
        cannot return to: not followed), 'skip' (a restarted learner ignores everything
        before an episode start), or ''."""
        if not P.episode_start(f):
            return "skip" if self.last_tick is None and not f["done"] else ""
        key = (int(f["trial"]), int(f["episode"]))
        if key in self._starts:
            return "rewind" if self._epoch.get(key, -1) < P.stamp_ns(
                int(f["stamp_sec"]), int(f["stamp_nanosec"])) else ""
        if self.last_tick is None:
            return "" if self._can_begin(self.memory, key) else "wait"
        if self._handed is not None and self._beginning(key) is self._handed:
            return "rewind"     # the replay the world handed my snapshot back for
        if self.trial is not None and key < (self.trial, self.episode):
            # an earlier episode than mine, at a later stamp: the world went back to an
            # episode whose start I no longer keep
            return "rewind" if self._beginning(key) is not None else "lost"
        return ""

    def _can_begin(self, memory: Memory, key) -> bool:
        """Whether a learner with ``memory`` and nothing processed since can begin at the
        start of episode ``key``: a fresh one a trial's first episode, a restored one
        the episode after its snapshot (or another trial's first)."""
        if memory.trial is None or memory.episode is None:
            return key[1] == 0
        return key == self._episode_after(memory.trial, memory.episode) \
            or (key[0] != memory.trial and key[1] == 0)

    def _beginning(self, key):
        """A memory to begin a replay of episode ``key`` from when I kept no start of it
        (msg_docs/recovery.md): the world's hand-back of my snapshot (it came after I had
        begun on an abandoned attempt's re-sent records), else the memory I was created
        or restored with, if that can begin there exactly, else a fresh memory for a
        trial's first episode (a replay of it that I began from a snapshot of that trial:
        as the batch kernel's POINT_AFRESH); else None."""
        if snapshot_gap(self.params, self.algorithm, key[1]):
            return None
        for m in (self._handed, self._origin, self._fresh):
            if m is not None and self._can_begin(m, key):
                return m
        return None

    # --- processing: the state machine -------------------------------------------------
    def poll(self) -> list:
        """Process every observation that can be processed now; return outgoing messages."""
        out = []
        if self._resend:    # the world asks again: my answers may have been lost
            self._resend = False
            out.extend(self._recent)
        first = len(out)
        self._process(out)
        if len(out) > first:
            self._recent.extend(m for m in out[first:] if isinstance(m, (Command, Delta)))
        return out

    def _process(self, out):
        # The world replays an episode from its start (a member restarted): whatever
        # this learner is doing, it goes back to that start.
        rewind = [st for st, (f, _) in self._obs.items() if self._restart_point(f) == "rewind"]
        if rewind:
            self._rewind(max(rewind), self._obs[max(rewind)][0])
        if self.last_tick is None and self.stage is Stage.IDLE:
            self._drop_superseded()
        while self.stage is not Stage.DONE and self._obs:
            stamp = min(self._obs)
            f, ranges = self._obs[stamp]
            if self.stage is Stage.IDLE:
                point = self._restart_point(f)
                if point == "skip":
                    del self._obs[stamp]
                    self.dropped["before_start"] += 1
                    continue
                if point in ("wait", "lost"):
                    # a restarted learner waits for its episode-start snapshot; a replay
                    # of an episode I cannot return to is not followed (the team gives up)
                    break
                if self.last_tick is not None and f["tick"] != self.last_tick + 1:
                    break  # an earlier tick is still on its way
                self.stage = Stage.OBSERVE
            while self.stage not in (Stage.IDLE, Stage.DONE):
                nxt = self._handlers[self.stage](stamp, f, ranges, out)
                if nxt is None:
                    return  # waiting for peers' deltas: resume here next poll
                self.stage = nxt
            del self._obs[stamp]
            self.last_stamp = stamp
            self.last_tick = f["tick"]

    def _learning(self) -> bool:
        return schedule.learns_in_episode(self.params, self.memory.episode)

    def _observe(self, stamp, f, ranges, out):
        """A new observation: trial/episode roll-over, my state; what comes next."""
        if f["done"]:
            return Stage.DONE
        trial, episode = int(f["trial"]), int(f["episode"])
        if trial != self.memory.trial:
            self._new_trial(trial)
        if episode != self.memory.episode:
            self._new_episode(episode)
        if f["step"] == 0 and (trial, episode) not in self._starts:
            self._save_start(stamp, int(f["tick"]))
        theta = state.theta_bits(f["x"], f["y"], f["qz"], f["qw"], self.c.goal_x, self.c.goal_y)
        self._s_now = state.encode_state(theta, state.sector_code_from_ranges(ranges))
        if self._pending is None or not self._learning():
            self._pending = None
            return Stage.DECIDE
        return Stage.SHARE if self.shared else Stage.TD

    def _td(self, stamp, f, ranges, out):
        """TD update of my pending action on my own table (its result is observed)."""
        _, _, s, a = self._pending
        qlearning.td_learn(self.memory.tables, 0, s, a, f["reward"], self._s_now,
                           self._terminal(f), self.c.alpha, self.c.gamma)
        if self.spec.cooperative:
            return Stage.POOL
        self._send_delta(f, out)
        return Stage.DECIDE

    def _pool(self, stamp, f, ranges, out):
        """Eq. 4 with the neighbours' latest values; waits until their deltas are in."""
        _, step, s, a = self._pending
        if not self._collect_neighbors(step):
            return None  # Eq. 4 needs the neighbours' values of the steps before
        latest = self.memory.latest
        latest[self.robot_id] = (s, a, None)
        if self.own_pair:
            self._pool_own_pair(step, s, a)
        else:
            for j in range(self.spec.n_robots):
                self._have[j] = j in self.neighbors and j in latest
                if self._have[j]:
                    self._values[j] = latest[j][2]
        qlearning.pooled_update(self.memory.tables, 0, s, a, self._values, self._have,
                                self.c.omega, self.c.coop_normalize)
        self._send_delta(f, out)
        return Stage.DECIDE

    def _pool_own_pair(self, step, s, a):
        """coop_pool = own_pair: bring each neighbour's replica up to its last turn before
        my step (its deltas, in order: a delta's value is its table's new Q(s_j, a_j), the
        only entry that turn changed), then pool the replicas at my (s, a)."""
        m = self.memory
        mine = (m.trial, m.episode, step)
        self._have[:] = False
        for j in self.neighbors:
            queue, replica = self._replica_queue[j], m.replicas[j]
            while queue and queue[0][0] < mine:
                key, d = queue.popleft()
                if key[0] == m.trial:
                    replica[int(d["state"]), int(d["action"])] = d["value"]
            self._have[j] = True
            self._values[j] = replica[s, a]

    def _share(self, stamp, f, ranges, out):
        """Shared: publish my transition; the replica takes every robot's transition of
        the step, in robot order, before the next action (or the episode's snapshot)."""
        step = self._pending[1]
        d = self._send_delta(f, out, value=float("nan"))
        self._deltas.setdefault((self.memory.trial, self.memory.episode, step), {})[
            self.robot_id] = d.fields
        return Stage.SYNC if f["episode_over"] else Stage.DECIDE

    def _sync(self, stamp, f, ranges, out):
        """Shared: the replica applies step - 1 (the step just observed) once every
        robot's transition of it is in."""
        if not self._apply_shared(self.memory.trial, self.memory.episode, int(f["step"]) - 1):
            return None
        return Stage.DECIDE

    def _decide(self, stamp, f, ranges, out):
        """My action if I act in this step, or the episode's end (my table's snapshot)."""
        m = self.memory
        step = int(f["step"])
        if f["episode_over"]:
            m.prev_len = (m.trial, m.episode, step)
            out.append(Snapshot(self._snapshot_header(), m.tables.copy()))
            return Stage.IDLE
        acting = int(f["acting_robot"])
        if acting in (P.ALL_ROBOTS, self.robot_id):
            if self.shared and self._learning() and step > 0 \
                    and m.applied != (m.trial, m.episode, step - 1):
                return Stage.SYNC
            out.append(self._act(stamp, step, m.episode))
        return Stage.IDLE

    # --- helpers ------------------------------------------------------------------------
    def _terminal(self, f) -> bool:
        return bool(f["reached_goal"]) and self.c.terminal_at_goal

    def _new_trial(self, trial):
        m = self.memory
        m.trial = trial
        m.tables[...] = 0.0
        m.decisions = 0
        self.key = self._stream_key(trial)
        m.episode = None
        m.latest.clear()
        m.prev_len = None
        m.applied = None
        self._deltas = {k: v for k, v in self._deltas.items() if k[0] >= trial}
        for j, replica in m.replicas.items():
            replica[...] = 0.0
            queue = self._replica_queue[j]
            while queue and queue[0][0][0] < trial:
                queue.popleft()

    def _stream_key(self, trial) -> np.uint64:
        seed = trial_seeds(self.base_seed, trial)[1]
        return np.uint64(rng.stream_key(np.uint64(seed), np.uint64(self.robot_id)))

    def _new_episode(self, episode):
        self.memory.episode = episode
        self._pending = None
        if self.params.coop_reset_each_episode:
            self.memory.latest.clear()
        self._deltas = {k: v for k, v in self._deltas.items() if not self._is_stale(k)}

    def _act(self, stamp, step, episode) -> Command:
        m = self.memory
        eps = qlearning.epsilon_for_episode(self.params, episode)
        u_explore, u_pick = rng.decision_uniforms(np.uint64(self.key), np.uint64(m.decisions))
        m.decisions += 1
        a = int(qlearning.select_action(m.tables[0, self._s_now], u_explore, u_pick, eps))
        self._pending = (stamp, step, self._s_now, a)
        return Command(stamp, a, tuple(float(v) for v in self.effects[a]))

    def _collect_neighbors(self, my_step) -> bool:
        """Take in each neighbour's delta of its latest turn before ``my_step``.

        Without the per-episode reset that turn may be the previous episode's last.
        Returns False while one is still missing.
        """
        return self._missing_neighbor(my_step) is None

    def _missing_neighbor(self, my_step):
        """(robot, (trial, episode, step)) of the first neighbour delta Eq. 4 still needs
        for ``my_step``, or None once every one is in (and taken into ``latest``)."""
        m, n = self.memory, self.spec.n_robots
        for j in self.neighbors:
            last_turn = schedule.last_turn_before(j, my_step, n, self.turn_taking)
            key = (m.trial, m.episode, last_turn)
            if last_turn < 0:
                # j has not acted yet in this episode: its last turn of the previous one
                # counts without the per-episode reset, and for own_pair's replica always
                if (self.params.coop_reset_each_episode and not self.own_pair) \
                        or m.prev_len is None \
                        or m.prev_len[:2] != (m.trial, m.episode - 1):
                    continue
                last_turn = schedule.last_turn_before(j, m.prev_len[2], n, self.turn_taking)
                if last_turn < 0:
                    continue
                key = (m.trial, m.episode - 1, last_turn)
            fields = self._deltas.get(key, {}).get(j)
            if fields is None:
                return j, key
            m.latest[j] = (int(fields["state"]), int(fields["action"]), fields["value"])
        return None

    def _apply_shared(self, trial, episode, step) -> bool:
        """Apply every robot's transition of ``step`` to the replica, in robot order."""
        m = self.memory
        if m.applied == (trial, episode, step):
            return True
        slot = self._deltas.get((trial, episode, step), {})
        if len(slot) < self.spec.n_robots:
            return False
        n = self.spec.n_robots
        column = lambda name: np.array([slot[r][name] for r in range(n)], dtype=np.int64)
        # the joint reward and terminal flag: every robot's delta carries the same
        qlearning.joint_td_learn(m.tables, np.zeros(n, dtype=np.int64), column("state"),
                                 column("action"), np.ones(n, dtype=np.bool_),
                                 slot[0]["reward"], column("next_state"),
                                 bool(slot[0]["terminal"]), self.c.alpha, self.c.gamma)
        m.applied = (trial, episode, step)
        del self._deltas[(trial, episode, step)]
        return True

    def _send_delta(self, f, out, value=None) -> Delta:
        """My pending transition's delta (``value``: my table's new Q(s, a) unless
        given); the pending action is then complete."""
        stamp, step, s, a = self._pending
        if value is None:
            value = self.memory.tables[0, s, a]
        sec, nsec = P.split_stamp(stamp)
        d = Delta({"stamp_sec": sec, "stamp_nanosec": nsec, "trial": self.memory.trial,
                   "episode": self.memory.episode, "step": step, "robot": self.robot_id,
                   "state": s, "action": a, "next_state": self._s_now, "reward": f["reward"],
                   "terminal": int(self._terminal(f)), "value": value,
                   "sender": self.identity})
        out.append(d)
        self._pending = None
        return d

    def _snapshot_header(self) -> dict:
        m = self.memory
        return {"trial": m.trial, "episode": m.episode, "robot": self.robot_id,
                "decisions": m.decisions, "n_tables": 1}
