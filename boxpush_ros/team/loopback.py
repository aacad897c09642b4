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

from . import protocol as P
from .learner import Command, Delta, LearnerCore, Snapshot, introduce
from .world_sim import Observation, WorldSim


class Loopback:
    """A whole team in memory.  ``run()`` returns (world, learners, {robot: last
    snapshot table}).

    ``tamper(receiver, kind, payload)`` may return extra (receiver, kind, payload)
    items to inject (duplicates, strays) next to each delivered message.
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
        self.queue = []     # (receiver, kind, (key, payload)); kind 'step' or 'delta'

    # --- the world's sink -------------------------------------------------------------
    def publish_observation(self, obs: Observation):
        record = P.pack_step(obs.step, obs.ranges)
        for i in range(len(self.learners)):
            self.queue.append((i, "step", (obs.stamp_ns, record)))

    def publish_episode(self, summary: dict):
        pass

    def publish_scene(self):
        pass

    # --- what the learners send ---------------------------------------------------------
    def on_command(self, robot: int, cmd: Command):
        status = self.world.submit(robot, cmd.stamp_ns, self.world.action_of_effect(*cmd.effect))
        if status != "ok":
            raise RuntimeError(f"world rejected robot {robot}'s command: {status}")
        if self.world.ready():
            self.world.step(self)

    def on_delta(self, robot: int, delta: Delta):
        record = [delta.fields[f] for f in P.DELTA_FIELDS]
        for j in range(len(self.learners)):
            if j != robot:
                self.queue.append((j, "delta", (robot, record)))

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
        while self.queue:
            if max_ticks is not None and self.world.tick >= max_ticks:
                break
            item = self._take()
            deliveries = [item] + (list(self.tamper(*item) or []) if self.tamper else [])
            for dest, kind, (key, value) in deliveries:
                if kind == "step":
                    self.learners[dest].on_step(value)
                elif kind == "delta":
                    self.learners[dest].on_delta(key, value)
            learner = self.learners[item[0]]
            for msg in learner.poll():
                routes[type(msg)](learner.robot_id, msg)
        return self.world, self.learners, self.finals


def run_loopback(params, algorithm, trials=1, base_seed=0, interleave: random.Random | None = None,
                 tamper=None):
    """Run a whole team; returns (world, learners, {robot: last snapshot table})."""
    return Loopback(params, algorithm, trials, base_seed, interleave, tamper).run()
