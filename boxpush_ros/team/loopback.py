"""The team protocol run in memory, without DDS: WorldSim and LearnerCores exchanging
the same records the nodes put on topics.

Tests use it to check the protocol against the headless engine apart from any
middleware; ``interleave`` delivers messages in a random order that keeps each
(receiver, topic) stream in order, as a reliable DDS topic does.

:class:`Loopback` is the one in-memory team driver: it is the world's
:class:`~boxpush_ros.team.world_sim.WorldSink` (an observation is queued to every
learner) and routes each learner's outputs (commands to the world, deltas to the
peers, snapshots kept as the final tables).  Subclasses add what else should happen
to a message by overriding the ``publish_*`` and ``on_*`` hooks (the test-bag
builder ``boxpush_ros.testing.team_bag`` writes each one to a bag).
"""

from __future__ import annotations

import random
from collections import Counter, deque

from . import protocol as P
from .learner import Command, Delta, LearnerCore, Snapshot, introduce
from .world_sim import Observation, WorldSim


class Stalled(RuntimeError):
    """The team made no progress through ``max_timeouts`` re-sends in a row."""


class Loopback:
    """A whole team in memory.  ``run()`` returns (world, learners, {robot: last
    snapshot table}).

    ``tamper(receiver, kind, payload)`` may return extra (receiver, kind, payload)
    items to inject (duplicates, strays) next to each delivered message.

    When nothing is left to deliver and the world is not done, every participant is
    waiting: that is the world's ``step_timeout``, and it re-sends its last step records
    (:meth:`timeout`, as the node does), up to ``max_timeouts`` times in a row without
    progress, then raises :class:`Stalled` naming what each learner waits for.
    """

    def __init__(self, params, algorithm, trials=1, base_seed=0,
                 interleave: random.Random | None = None, tamper=None):
        self.world = WorldSim(params, algorithm, trials=trials, base_seed=base_seed)
        self.learners = [LearnerCore(params, algorithm, i, base_seed)
                         for i in range(self.world.spec.n_robots)]
        introduce(self.learners)
        self.interleave = interleave
        self.tamper = tamper
        self.finals = {}
        self.queue = []     # (receiver, kind, (key, payload)); kind 'step', 'delta' or
        #                     'restore' (a Snapshot)
        n = self.world.spec.n_robots
        self.recent = deque(maxlen=P.resend_window(n))  # (stamp, record): re-sent on timeout
        self.dropped = Counter()    # what the world dropped (re-sent commands)
        self.timeouts = 0
        self.max_timeouts = 3

    def send(self, dest: int, kind: str, payload):
        """Put a message in flight to learner ``dest``."""
        self.queue.append((dest, kind, payload))

    # --- the world's sink -------------------------------------------------------------
    def publish_observation(self, obs: Observation):
        record = P.pack_step(obs.step, obs.ranges)
        self.recent.append((obs.stamp_ns, record))
        for i in range(len(self.learners)):
            self.send(i, "step", (obs.stamp_ns, record))

    def timeout(self):
        """The world waited ``step_timeout``: its last step records again, in order."""
        self.timeouts += 1
        for stamp, record in self.recent:
            for i in range(len(self.learners)):
                self.send(i, "step", (stamp, record))

    def publish_episode(self, summary: dict):
        pass

    def publish_scene(self):
        pass

    # --- what the learners send ---------------------------------------------------------
    def on_command(self, robot: int, cmd: Command):
        status = self.world.submit(robot, cmd.stamp_ns, self.world.action_of_effect(*cmd.effect))
        if status in ("stale", "duplicate"):    # an answer sent again
            self.dropped[status] += 1
            return
        if status != "ok":
            raise RuntimeError(f"world rejected robot {robot}'s command: {status}")
        if self.world.ready():
            self.world.step(self)

    def on_delta(self, robot: int, delta: Delta):
        record = [delta.fields[f] for f in P.DELTA_FIELDS]
        for j in range(len(self.learners)):
            if j != robot:
                self.send(j, "delta", (robot, record))

    def on_snapshot(self, robot: int, snapshot: Snapshot):
        self.finals[robot] = snapshot.tables[0]

    # --- driving ------------------------------------------------------------------------
    def _take(self):
        if self.interleave is None:
            return self.queue.pop(0)
        heads = {}
        for k, (dest, kind, payload) in enumerate(self.queue):
            heads.setdefault((dest, kind, payload[0] if kind == "delta" else None), k)
        return self.queue.pop(self.interleave.choice(sorted(heads.values())))

    def run(self, max_ticks=None):
        """Run until every message is delivered (or the world reached ``max_ticks``)."""
        self.publish_scene()
        self.publish_observation(self.world.observation())
        routes = {Command: self.on_command, Delta: self.on_delta, Snapshot: self.on_snapshot}
        waited, seen = 0, None
        while self.queue or not self.world.done:
            if max_ticks is not None and self.world.tick >= max_ticks:
                break
            if not self.queue:      # everybody waits: the world's step_timeout
                now = self._progress()
                waited = waited + 1 if now == seen else 1
                seen = now
                if waited > self.max_timeouts:
                    raise Stalled(f"no progress at tick {self.world.tick} through "
                                  f"{self.max_timeouts} re-sends: " + "; ".join(
                                      f"robot {l.robot_id} waits for {l.waiting_for()}"
                                      for l in self.learners))
                self.timeout()
                continue
            item = self._take()
            deliveries = [item] + (list(self.tamper(*item) or []) if self.tamper else [])
            for dest, kind, (key, value) in deliveries:
                if kind == "step":
                    self.learners[dest].on_step(value)
                elif kind == "delta":
                    self.learners[dest].on_delta(key, value)
                elif kind == "restore":     # the world hands a restarted learner its snapshot
                    self.learners[dest].restore(value.header, value.tables[0],
                                                handed_back=True)
            learner = self.learners[item[0]]
            for msg in learner.poll():
                routes[type(msg)](learner.robot_id, msg)
        return self.world, self.learners, self.finals

    def _progress(self):
        w = self.world
        return (w.tick, sorted(w.actions), len(w.episodes_done),
                [(l.last_tick, l.stage) for l in self.learners])


def run_loopback(params, algorithm, trials=1, base_seed=0, interleave: random.Random | None = None,
                 tamper=None):
    """Run a whole team; returns (world, learners, {robot: last snapshot table})."""
    return Loopback(params, algorithm, trials, base_seed, interleave, tamper).run()
