"""The team protocol run in memory, without DDS: WorldSim and LearnerCores exchanging
the same records the nodes put on topics.

Tests use it to check the protocol against the headless engine apart from any
middleware; ``interleave`` delivers messages in a random order that keeps each
(receiver, topic) stream in order, as a reliable DDS topic does.
"""

from __future__ import annotations

import random

from . import protocol as P
from .learner import Command, Delta, LearnerCore, Snapshot
from .world_sim import WorldSim


def run_loopback(params, algorithm, trials=1, base_seed=0, interleave: random.Random | None = None,
                 tamper=None):
    """Run a whole team; returns (world, learners, {robot: last snapshot table}).

    ``tamper(receiver, kind, payload)`` may return extra (receiver, kind, payload)
    items to inject (duplicates, strays) next to each delivered message.
    """
    world = WorldSim(params, algorithm, trials=trials, base_seed=base_seed)
    learners = [LearnerCore(params, algorithm, i, base_seed) for i in range(world.spec.n_robots)]
    finals = {}
    queue = []

    def publish_observation():
        o = world.observation()
        for i in range(len(learners)):
            queue.append((i, "step", (o.stamp_ns, P.pack_step(o.step, o.ranges))))

    def take():
        if interleave is None:
            return queue.pop(0)
        heads = {}
        for k, (dest, kind, payload) in enumerate(queue):
            heads.setdefault((dest, kind, payload[0] if kind == "delta" else None), k)
        return queue.pop(interleave.choice(sorted(heads.values())))

    publish_observation()
    while queue:
        item = take()
        deliveries = [item] + (list(tamper(*item) or []) if tamper else [])
        for dest, kind, (key, value) in deliveries:
            learner = learners[dest]
            if kind == "step":
                learner.on_step(value)
            elif kind == "delta":
                learner.on_delta(key, value)
        learner = learners[item[0]]
        for msg in learner.poll():
            if isinstance(msg, Command):
                status = world.submit(learner.robot_id, msg.stamp_ns, world.action_of_effect(*msg.effect))
                if status != "ok":
                    raise RuntimeError(f"world rejected robot {learner.robot_id}'s command: {status}")
                if world.ready():
                    world.advance()
                    publish_observation()
                    if world.over:
                        world.advance()
                        publish_observation()
            elif isinstance(msg, Delta):
                record = [msg.fields[f] for f in P.DELTA_FIELDS]
                for j in range(len(learners)):
                    if j != learner.robot_id:
                        queue.append((j, "delta", (learner.robot_id, record)))
            elif isinstance(msg, Snapshot):
                finals[learner.robot_id] = msg.tables[0]
    return world, learners, finals
