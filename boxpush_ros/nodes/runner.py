"""The ``main()`` idiom shared by the nodes: init, spin until finished, clean shutdown.

As in ros2/demos: create everything in the node's ``__init__``, spin, and on
Ctrl-C, SIGTERM or external shutdown destroy the node before the context.
"""

from __future__ import annotations

import argparse
import sys

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException, \
    ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from ..util import one_line

# Raised while a node reads its parameters: a bad value stops it with one line.
PARAMETER_ERRORS = (ValueError, ParameterException, InvalidParameterTypeException,
                    InvalidParameterValueException)


def make_executor(kind: str = "events", context=None):
    """EventsExecutor (about twice as fast on lockstep traffic) or SingleThreadedExecutor."""
    if kind == "events":
        from rclpy.experimental.events_executor import EventsExecutor
        return EventsExecutor(context=context)
    if kind == "single":
        return SingleThreadedExecutor(context=context)
    raise ValueError(f"unknown executor '{kind}' (allowed: events, single)")


def help_requested(argv, prog: str, description: str) -> bool:
    """Print usage for --help without starting ROS (node options are ROS parameters)."""
    user = argv[: argv.index("--ros-args")] if "--ros-args" in argv else argv
    if "-h" in user or "--help" in user:
        parser = argparse.ArgumentParser(
            prog=prog, description=description,
            epilog="Parameters are ROS 2 parameters: --ros-args -p name:=value, or "
                   "--ros-args --params-file config/paper.yaml. See msg_docs/.")
        parser.print_help()
        return True
    return False


def spin_node(node_factory, argv, prog: str, description: str, executor_kind="events") -> int:
    """Run one node until it reports finished (``node.finished`` future) or is stopped."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if help_requested(argv, prog, description):
        return 0
    rclpy.init(args=[prog, *argv])
    node = None
    try:
        try:
            node = node_factory()
        except PARAMETER_ERRORS as e:
            print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
            return 2
        executor = make_executor(executor_kind)
        executor.add_node(node)
        # EventsExecutor busy-waits without ever running callbacks when
        # spin_until_future_complete has no timeout: spin in bounded slices instead.
        while rclpy.ok() and not node.finished.done():
            executor.spin_until_future_complete(node.finished, timeout_sec=1.0)
        return int(node.finished.result() or 0) if node.finished.done() else 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
