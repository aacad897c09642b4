"""Several of the package's nodes in one process: ROS 2 composition for a team.

    ros2 run boxpush_ros container --nodes batch_learner:learner_0,batch_learner:learner_1,batch_world_sim \\
        --ros-args --params-file team.yaml

As rclcpp's ``component_container`` runs components, this runs the nodes named by
``--nodes`` (``KIND[:NAME]``; KIND an executable of :data:`COMPOSABLE`, NAME the node's
name, default the kind's own) on one executor in one process.  Each node is the same
``Node`` subclass its own executable runs and takes its parameters from the params file's
section of its name (``learner_0: {ros__parameters: {...}}``), so parameters that the
world and the learners both declare (``observers``) keep their own values.  The nodes talk
over their topics as ever: the messages go through rmw and DDS (Fast DDS delivers them
within the process), so the lockstep, the team key, the recorder and every outside reader
(Foxglove, ``ros2 topic echo``) see what they see from separate processes.  What composing
saves is the wake-ups of separate processes and their message copies: a team's nodes in one
container take about half the CPU per tick of one process per node (BENCHMARKS.md, "Team
layouts").

The process ends when every node has finished (0) or when one of them finishes with an
error (its code): a world that gave up ends its learners too.  Ctrl-C / SIGTERM, the
stall rejoin (every node gets a new DDS participant) and the exit codes are those of
``nodes/runner.py``'s ``spin_node``.  A container is one process: killing it loses all
of its nodes at once, and the team recovers as from the loss of each of them
(msg_docs/recovery.md).  ``nodes/launch.py`` (``layout``) starts teams this way.
"""

from __future__ import annotations

import argparse
import importlib

from rclpy.task import Future

from .runner import spin_node

# kind -> (module in this package, Node subclass, its default node name); the classes take
# ``name`` unless they are a world (one world per team: always "world_sim")
COMPOSABLE = {
    "world_sim": ("world_sim", "WorldSimNode", "world_sim"),
    "learner": ("learner", "LearnerNode", "learner"),
    "batch_world_sim": ("batch", "BatchWorldSimNode", "world_sim"),
    "batch_learner": ("batch", "BatchLearnerNode", "learner"),
}
WORLDS = ("world_sim", "batch_world_sim")

DESCRIPTION = ("Several of the package's nodes (--nodes KIND[:NAME],...) on one executor in "
               "one process; each takes the params file's section of its name.")


def parse_nodes(text: str) -> list[tuple[str, str]]:
    """``KIND[:NAME],...`` as [(kind, name)]; ValueError with one line naming what is wrong."""
    out = []
    for item in (s.strip() for s in text.split(",")):
        kind, _, name = item.partition(":")
        if kind not in COMPOSABLE:
            raise ValueError(f"--nodes: unknown node kind '{kind}' (allowed: "
                             f"{', '.join(COMPOSABLE)})")
        default = COMPOSABLE[kind][2]
        name = name or default
        if kind in WORLDS and name != default:
            raise ValueError(f"--nodes: a world is always named '{default}', not '{name}'")
        if not name.replace("_", "a").isalnum() or name[0].isdigit():
            raise ValueError(f"--nodes: '{name}' is not a valid node name")
        out.append((kind, name))
    names = [n for _k, n in out]
    if len(set(names)) != len(names):
        raise ValueError(f"--nodes: a node name appears twice ({', '.join(names)})")
    return out


def node_class(kind: str):
    module, cls, _name = COMPOSABLE[kind]
    return getattr(importlib.import_module(f"{__package__}.{module}"), cls)


class NodeGroup:
    """The nodes of a container, as ``spin_node`` spins one node: ``members`` (each added
    to the executor), ``finished`` (every member finished with 0, or the first that
    finished with an error code), and ``handover`` / ``destroy_node`` for all of them."""

    def __init__(self, nodes: list):
        self.members = list(nodes)
        self.finished = Future()
        for node in self.members:
            node.finished.add_done_callback(self._member_finished)

    def _member_finished(self, _future):
        if self.finished.done():
            return
        codes = [int(n.finished.result() or 0) for n in self.members if n.finished.done()]
        failed = [c for c in codes if c]
        if failed:
            self.finished.set_result(failed[0])
        elif len(codes) == len(self.members):
            self.finished.set_result(0)

    def get_logger(self):
        return self.members[0].get_logger()

    def create_timer(self, *args, **kwargs):
        return self.members[0].create_timer(*args, **kwargs)

    def handover(self):
        """Every member's carry (a rejoin makes each afresh), or None if one of them is
        ending anyway."""
        carries = [n.handover() for n in self.members]
        return None if any(c is None for c in carries) else carries

    def destroy_node(self):
        for node in reversed(self.members):    # the world (given last) first
            node.destroy_node()


def group_factory(nodes: list[tuple[str, str]]):
    """``factory(carry=None, context=None)`` making the group (``carry``: the carries of a
    rejoin, in the same order)."""
    classes = [(node_class(kind), kind, name) for kind, name in nodes]

    def factory(carry=None, context=None):
        made = []
        try:
            for k, (cls, kind, name) in enumerate(classes):
                kwargs = {"carry": carry[k] if carry else None, "context": context}
                made.append(cls(**kwargs) if kind in WORLDS else cls(name, **kwargs))
        except BaseException:
            for node in made:
                node.destroy_node()
            raise
        return NodeGroup(made)
    return factory


def main(argv=None) -> int:
    import sys
    argv = list(sys.argv[1:] if argv is None else argv)
    cut = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    parser = argparse.ArgumentParser(prog="container", description=DESCRIPTION, add_help=False)
    parser.add_argument("--nodes", metavar="KIND[:NAME],...")
    own, rest = parser.parse_known_args(argv[:cut])
    if "-h" in rest or "--help" in rest:
        print(f"usage: container --nodes KIND[:NAME],... [--executor {{events,single}}] "
              f"--ros-args --params-file FILE\n\n{DESCRIPTION}\nKinds: {', '.join(COMPOSABLE)}")
        return 0
    if not own.nodes:
        print("container: error: --nodes KIND[:NAME],... is required", file=sys.stderr)
        return 2
    try:
        nodes = parse_nodes(own.nodes)
    except ValueError as e:
        print(f"container: error: {e}", file=sys.stderr)
        return 2
    return spin_node(group_factory(nodes), rest + argv[cut:], "container", DESCRIPTION)
