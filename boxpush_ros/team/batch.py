"""Trial-batched lockstep, without rclpy: K independent worlds (trials) per tick.

The lockstep costs one round trip per tick whatever a message holds, so a team can
carry K trials at once (msg_docs/step_protocol.md, "Trial-batched lockstep"):

* :class:`BatchWorldSim` steps K :class:`~.world_sim.WorldSim` worlds together, world k
  running trial ``first_trial + k``.  One batched step record per tick holds the K
  worlds' rows, each the single-trial record with its own stamp, trial, episode and
  step; a world whose trial is finished stays in the record as an idle row (``done``).
  Every active world advances one of its own ticks per batched tick, so an active
  world's tick is the batch's tick.
* :class:`BatchLearnerCore` is one robot holding its K trials' learners; it takes a
  batched step record and batched Q-deltas and emits, per tick, one batched command
  (the K actions, ``NO_ACTION`` in rows where it does not act), one batched delta (the
  K transitions, NaN rows where it has none) and the per-trial snapshots.

The worlds and learners are the single-trial classes, so every rule (schedules, TD,
Eq. 4, the shared replica) keeps its one home and K = 1 is today's protocol.  Not done
yet: the learners' K updates are a Python loop over the K LearnerCores (one compiled
batch kernel per tick is the next step).  The nodes carrying it are nodes/batch.py.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass

from . import protocol as P
from .learner import Command, Delta, LearnerCore, Snapshot, introduce
from .world_sim import WorldSim


@dataclass
class BatchCommand:
    rows: list       # K rows of BATCH_COMMAND_FIELDS values


@dataclass
class BatchDelta:
    rows: list       # K rows of DELTA_FIELDS values; a row of NaN: no transition


class BatchWorldSim:
    """K worlds stepped together (see the module docstring)."""

    def __init__(self, params, algorithm, trials: int, first_trial: int = 0,
                 base_seed: int = 0, tick_ns: int = 100_000_000):
        if trials < 1:
            raise ValueError(f"trials must be >= 1, got {trials}")
        self.worlds = [WorldSim(params, algorithm, trials=1, first_trial=first_trial + k,
                                base_seed=base_seed, tick_ns=tick_ns) for k in range(trials)]
        self.spec = self.worlds[0].spec
        self.k = trials
        self.tick = 0
        self.row_length = P.step_length(self.spec.n_robots)
        self.layout = P.batched_layout(P.step_layout(self.spec.n_robots), trials)

    @property
    def done(self) -> bool:
        return all(w.done for w in self.worlds)

    def record(self) -> list:
        """The batched step record of this tick: the K worlds' rows."""
        data = []
        for w in self.worlds:
            o = w.observation()
            data += P.pack_step(o.step, o.ranges)
        return data

    def submit(self, robot: int, rows) -> list:
        """Robot's batched command (K rows of BATCH_COMMAND_FIELDS): per row 'ok', 'idle'
        (no action in that row) or why world k dropped it."""
        if len(rows) != self.k:
            return ["malformed"] * self.k
        out = []
        for w, row in zip(self.worlds, rows):
            f = dict(zip(P.BATCH_COMMAND_FIELDS, row))
            if f["action"] == P.NO_ACTION:
                out.append("idle")
                continue
            out.append(w.submit(robot, P.stamp_ns(int(f["stamp_sec"]), int(f["stamp_nanosec"])),
                                int(f["action"])))
        return out

    def ready(self) -> bool:
        """Every world whose robots act this tick has all their actions."""
        return all(w.ready() for w in self.worlds if w.acting_robots())

    def waits_for_commands(self) -> bool:
        return any(w.acting_robots() for w in self.worlds)

    def step(self, sink) -> None:
        """One batched tick once ``ready()``: every active world moves (or crosses its
        episode boundary); then the record, then the summaries of the episodes that
        ended.  Ticks in which no world waits for a command follow at once."""
        while True:
            summaries = []
            for k, w in enumerate(self.worlds):
                if w.done:
                    continue
                if w.over:
                    if w.end_episode():
                        sink.publish_scene(k)
                else:
                    summary = w.move()
                    if summary is not None:
                        summaries.append(summary)
            self.tick += 1
            sink.publish_record(self.record())
            for summary in summaries:
                sink.publish_episode(summary)
            if self.done or self.waits_for_commands():
                return


class _SummedCounts:
    """The K learners' dropped-message counts summed, read live (the mapping methods a
    node's drop report and ``dict()`` use)."""

    def __init__(self, cores):
        self.cores = cores

    def _sum(self) -> Counter:
        total = Counter()
        for c in self.cores:
            total.update(c.dropped)
        return total

    def items(self):
        return self._sum().items()

    def values(self):
        return self._sum().values()

    def keys(self):
        return self._sum().keys()

    def __getitem__(self, key):
        return self._sum()[key]

    def get(self, key, default=0):
        return self._sum().get(key, default)

    def __bool__(self):
        return any(self.values())


class BatchLearnerCore:
    """One robot's K trials (see the module docstring)."""

    def __init__(self, params, algorithm, robot_id: int, trials: int, base_seed: int = 0):
        # one identity for the robot's learner (msg_docs/recovery.md), shared by its cores
        self.identity = P.new_identity()
        self.cores = [LearnerCore(params, algorithm, robot_id, base_seed, self.identity)
                      for _ in range(trials)]
        self.robot_id = robot_id
        self.k = trials
        self.spec = self.cores[0].spec
        self.row_length = P.step_length(self.spec.n_robots)
        self._records = deque()      # batched step records not yet fed to the cores
        self._current = None         # (row ticks, per-core outputs) of the tick in progress
        self.dropped = _SummedCounts(self.cores)

    def set_peer_identity(self, robot: int, identity: float) -> None:
        for core in self.cores:
            core.set_peer_identity(robot, identity)

    @property
    def done(self) -> bool:
        return all(c.done for c in self.cores)

    def on_step(self, data):
        try:
            rows = P.batch_rows(data, self.k, self.row_length, "batched step")
        except P.MessageError:
            self.cores[0].dropped["malformed"] += 1     # counted once, in trial 0's
            return
        self._records.append(rows)

    def on_delta(self, topic_robot: int, data):
        n = len(P.DELTA_FIELDS)
        try:
            rows = P.batch_rows(data, self.k, n, "batched q_delta")
        except P.MessageError:
            self.cores[0].dropped["malformed"] += 1
            return
        robot = P.DELTA_FIELDS.index("robot")
        for core, row in zip(self.cores, rows):
            if not math.isnan(row[robot]):
                core.on_delta(topic_robot, row)

    def poll(self) -> list:
        """Feed each batched tick to the K learners; once all K have processed it, emit
        its batched command and delta (and the trials' snapshots)."""
        out = []
        while True:
            if self._current is None:
                if not self._records:
                    return out
                rows = self._records.popleft()
                ticks = {}
                for k, (core, row) in enumerate(zip(self.cores, rows)):
                    if not core.done:
                        core.on_step(row)
                        ticks[k] = row[P.STEP_FIELDS.index("tick")]
                self._current = (ticks, [[] for _ in self.cores])
            ticks, outs = self._current
            fresh = {}
            for k in ticks:
                msgs = self.cores[k].poll()
                fresh[k] = [m for m in msgs if isinstance(m, Delta)]
                outs[k] += [m for m in msgs if not isinstance(m, Delta)]
            # Deltas go out at once (peers may wait for them within this tick: a shared
            # replica's step needs every robot's transition), commands once all K are in.
            if any(fresh.values()):
                out.append(self._deltas(fresh))
            if any(self.cores[k].last_tick != t for k, t in ticks.items()):
                return out      # a learner waits for a peer's delta
            out += self._commands(outs)
            self._current = None

    def _deltas(self, fresh) -> BatchDelta:
        nan_row = [math.nan] * len(P.DELTA_FIELDS)
        rows = [nan_row] * self.k
        for k, deltas in fresh.items():
            if deltas:      # one transition per robot and tick
                rows[k] = P.pack(P.DELTA_FIELDS, deltas[0].fields)
        return BatchDelta(rows)

    def _commands(self, outs) -> list:
        commands, snapshots = [], []
        for core, msgs in zip(self.cores, outs):
            cmd = next((m for m in msgs if isinstance(m, Command)), None)
            if cmd is None:
                commands.append([0.0, 0.0, float(core.trial or 0), float(P.NO_ACTION)])
            else:
                sec, nsec = P.split_stamp(cmd.stamp_ns)
                commands.append([float(sec), float(nsec), float(core.trial), float(cmd.action)])
            snapshots += [m for m in msgs if isinstance(m, Snapshot)]
        acts = any(row[-1] != P.NO_ACTION for row in commands)
        return ([BatchCommand(commands)] if acts else []) + snapshots


class BatchLoopback:
    """A trial-batched team in memory (as :class:`~.loopback.Loopback`): messages are
    delivered in order.  ``run()`` returns (world, learners, {(robot, trial): table})."""

    def __init__(self, params, algorithm, trials: int, base_seed: int = 0):
        self.world = BatchWorldSim(params, algorithm, trials, base_seed=base_seed)
        n = self.world.spec.n_robots
        self.learners = [BatchLearnerCore(params, algorithm, i, trials, base_seed)
                         for i in range(n)]
        introduce(self.learners)
        self.queue = deque()
        self.episodes = []
        self.finals = {}

    def publish_record(self, data):
        for i in range(len(self.learners)):
            self.queue.append((i, "step", None, data))

    def publish_episode(self, summary):
        self.episodes.append(summary)

    def publish_scene(self, k):
        pass

    def run(self):
        self.publish_record(self.world.record())
        while self.queue:
            dest, kind, src, data = self.queue.popleft()
            learner = self.learners[dest]
            if kind == "step":
                learner.on_step(data)
            else:
                learner.on_delta(src, data)
            for msg in learner.poll():
                if isinstance(msg, BatchCommand):
                    status = self.world.submit(dest, msg.rows)
                    if any(s not in ("ok", "idle") for s in status):
                        raise RuntimeError(f"world rejected robot {dest}'s command: {status}")
                    if self.world.ready() and not self.world.done:
                        self.world.step(self)
                elif isinstance(msg, BatchDelta):
                    flat = [v for row in msg.rows for v in row]
                    for j in range(len(self.learners)):
                        if j != dest:
                            self.queue.append((j, "delta", dest, flat))
                elif isinstance(msg, Snapshot):
                    self.finals[(dest, int(msg.header["trial"]))] = msg.tables[0]
        return self.world, self.learners, self.finals
