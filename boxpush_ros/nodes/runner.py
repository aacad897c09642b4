"""The ``main()`` idiom shared by the nodes: init, spin until finished, clean shutdown.

As in ros2/demos: create everything in the node's ``__init__``, spin, and on
Ctrl-C, SIGTERM or external shutdown destroy the node before the context.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import signal
import sys
import time

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException, \
    ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from ..util import one_line, startup_mark

SPIN_SLICE_S = 0.5      # the longest a node spins before its loop looks at its state again

# Raised while a node reads its parameters: a bad value stops it with one line.
PARAMETER_ERRORS = (ValueError, ParameterException, InvalidParameterTypeException,
                    InvalidParameterValueException)


def _in_main_thread() -> bool:
    import threading
    return threading.current_thread() is threading.main_thread()


def make_executor(kind: str = "events", context=None):  # kind: one of EXECUTORS
    """EventsExecutor (about twice as fast on lockstep traffic) or SingleThreadedExecutor."""
    if kind == "events":
        from rclpy.experimental.events_executor import EventsExecutor
        return EventsExecutor(context=context)
    if kind == "single":
        return SingleThreadedExecutor(context=context)
    raise ValueError(f"unknown executor '{kind}' (allowed: events, single)")


EXECUTORS = ("events", "single")


def node_arguments(argv, prog: str, description: str, params=(), executor="events"):
    """Parse the options before ``--ros-args``: ``--executor`` and ``--help`` (which
    lists the node's parameters without starting ROS).  Returns (executor, ROS args);
    raises SystemExit (0 after --help, 2 on a bad option)."""
    argv = list(argv)
    cut = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    from .ros_params import parameters_help
    parser = argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(parameters_help(params) + "\n\n" if params else "")
        + "Node options are ROS 2 parameters (see msg_docs/ and docs/ROS.md).")
    parser.add_argument("--executor", choices=EXECUTORS, default=executor,
                        help=f"rclpy executor: events (EventsExecutor, about twice as fast on "
                             f"lockstep traffic) or single (SingleThreadedExecutor); "
                             f"default {executor}")
    args = parser.parse_args(argv[:cut])
    return args.executor, argv[cut:]


def params_file_error(argv) -> str | None:
    """What is wrong with a ``--params-file`` argument (missing, unreadable, not YAML of
    node parameters), or None; rcl's own message is a multi-line traceback."""
    import yaml
    user = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    for k, arg in enumerate(user):
        if arg != "--params-file":
            continue
        if k + 1 >= len(user):
            return "--params-file needs a file name"
        path = user[k + 1]
        try:
            with open(path) as f:
                doc = yaml.safe_load(f)
        except OSError as e:
            return f"--params-file '{path}': {e.strerror}"
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            where = f" (line {mark.line + 1})" if mark is not None else ""
            return f"--params-file '{path}': not valid YAML{where}"
        if not isinstance(doc, dict) or not all(
                isinstance(v, dict) and isinstance(v.get("ros__parameters"), dict)
                for v in _node_entries(doc)):
            return (f"--params-file '{path}': expected 'node_name: {{ros__parameters: "
                    f"{{name: value, ...}}}}' entries")
    return None


def _node_entries(doc: dict):
    """The node entries of a parameter file (namespaces nest them: /ns: {node: {...}})."""
    for key, value in doc.items():
        if isinstance(value, dict) and "ros__parameters" not in value \
                and all(isinstance(v, dict) for v in value.values()) and value:
            yield from _node_entries(value)
        else:
            yield value


def rcl_error_line(error: Exception) -> str:
    """rcl's error text without its source locations (', at /project/src/...')."""
    return re.sub(r",? at /\S+:\d+", "", one_line(error))


class _Signals:
    """SIGINT/SIGTERM for a node's process: which one stopped it.  rclpy installs no
    handler of its own (``spin_node`` initialises it with ``SignalHandlerOptions.NO``),
    so a signal never shuts the context down behind the executor's back: before the
    node spins it raises KeyboardInterrupt; while it spins, the handler (run by Python
    in the main thread, between two callbacks' bytecodes) calls ``stop``, which ends the
    spin, and the node is then taken down in order with its context still valid."""

    def __init__(self):
        self.received = None
        self.spinning = False
        self.stop = None
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum, _frame):
        self.received = self.received or signum
        if not self.spinning:
            raise KeyboardInterrupt
        if self.stop is not None:
            self.stop()

    def exit_code(self, finite: bool) -> int:
        """128 + the signal for a finite run stopped early; 0 for a node whose normal stop
        is Ctrl-C (recorder, bridges) or when no signal was seen."""
        return 128 + self.received if finite and self.received else 0


def _clock() -> float:
    """Seconds of a clock that counts a stopped process's time and a suspended machine's
    (CLOCK_BOOTTIME where there is one): what the peers' DDS leases count."""
    return time.clock_gettime(_CLOCK)


_CLOCK = getattr(time, "CLOCK_BOOTTIME", time.CLOCK_MONOTONIC)


class StallWatch:
    """Notices that this process was stopped (SIGSTOP/SIGCONT, a frozen machine) for
    ``after`` seconds or more: a gap that long between two callbacks of its timer on
    ``node``.  Then ``gap`` is set and ``wake()`` is called (the runner's stop future)."""

    def __init__(self, node, after: float, wake):
        self.after, self.gap, self.wake = after, None, wake
        self.last = _clock()
        self.timer = node.create_timer(min(1.0, after / 10.0), self._tick)

    def _tick(self):
        now = _clock()
        gap, self.last = now - self.last, now
        if gap >= self.after and self.gap is None:
            self.gap = gap
            self.wake()


def spin_node(node_factory, argv, prog: str, description: str, executor="events", *,
              params=(), finite: bool = True) -> int:
    """Run one node until it reports finished (``node.finished`` future) or is stopped;
    or several, when the factory makes a container's group (nodes/container.py: its
    ``members`` on one executor, ``finished`` once they all are, or one failed).

    ``params`` (NodeParam entries) are what ``--help`` lists; ``executor`` is the default
    of the ``--executor`` option.  ``finite``: the node's run has an end (world_sim,
    learner), so Ctrl-C / SIGTERM before it is an error, exit 130 / 143 after the clean
    close; otherwise (recorder) a signal is the normal stop, exit 0.

    **Rejoin** (msg_docs/recovery.md, "Stalls"): a node with a ``handover()`` method
    that finds it was stopped for ``discovery.rejoin_after`` seconds (3/4 of the DDS
    participant lease) or more -- its peers may have dropped it from discovery, and Fast
    DDS does not always repair that -- is destroyed, and a new context (a new DDS
    participant, the same arguments) and node are made:
    ``node_factory(carry=node.handover(), context=...)``, which keeps what ``handover``
    returned (its identity, memory, open files) and makes every endpoint afresh; the old
    context goes after that, so that the new participant binds ports of its own."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        executor_kind, argv = node_arguments(argv, prog, description, params, executor)
    except SystemExit as e:
        return int(e.code or 0)
    problem = params_file_error(argv)
    if problem:
        print(f"{prog}: error: {problem}", file=sys.stderr)
        return 2
    from .discovery import LEASE_VAR, REJOIN_FRACTION, apply_discovery_defaults, rejoin_after
    try:
        apply_discovery_defaults(os.environ)
        rejoin_s = rejoin_after(os.environ)
    except ValueError as e:     # a bad BOXPUSH_DDS_LEASE
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    signals = _Signals() if _in_main_thread() else None
    try:
        # Our handlers, not rclpy's: on a signal, rclpy's shut the context down from a
        # thread of their own (rcl_shutdown) at any moment, also while the events
        # executor was registering the node's entities (its first spin), which then
        # failed half-way and left callbacks registered that no clean-up removes: the
        # executor aborts the process when it is freed ("Destroying callback manager
        # with callbacks remaining", exit -6; issue 9).  Here the order is fixed: stop
        # spinning, take the node off the executor and shut the executor down, destroy
        # the node, then shut rclpy down.
        init = lambda context=None: rclpy.init(  # noqa: E731
            args=[prog, *argv], context=context,
            signal_handler_options=SignalHandlerOptions.NO if signals else None)
        init()
    except KeyboardInterrupt:
        return signals.exit_code(finite) if signals else 130
    except Exception as e:  # noqa: BLE001 - rcl rejects the arguments: one line, exit 2
        print(f"{prog}: error: {rcl_error_line(e)}", file=sys.stderr)
        return 2
    node = spinner = None
    context = None      # the node's rclpy context (None: the default one; a rejoin's own)
    stop = Future()     # done when the node finishes or a signal comes
    if signals:
        # from here a signal is recorded, not raised: raised inside the node's __init__
        # it would lose the node (and, for the recorder, leave its bag unclosed); and it
        # stops the spin, whenever it comes (also before the spin begins)
        signals.spinning = True
        signals.stop = lambda: _complete(stop)
    try:
        try:
            node = node_factory()
        except PARAMETER_ERRORS as e:
            if signals and signals.received:
                return signals.exit_code(finite)
            print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
            return 2
        if signals and signals.received:
            return signals.exit_code(finite)
        startup_mark(f"{prog}: node created")
        spinner = make_executor(executor_kind)
        _add_nodes(spinner, node)
        rejoinable = hasattr(node, "handover")
        while True:
            # until the node finishes, a signal comes (signals.stop) or it was stopped
            # long enough to rejoin (watch)
            node.finished.add_done_callback(lambda _, stop=stop: _complete(stop))
            watch = StallWatch(node, rejoin_s, lambda stop=stop: _complete(stop)) \
                if rejoinable else None
            # EventsExecutor busy-waits without ever running callbacks when
            # spin_until_future_complete has no timeout: spin in bounded slices instead
            # (which also bound how long a signal waits for Python to run its handler).
            while rclpy.ok(context=context) and not stop.done():
                spinner.spin_until_future_complete(stop, timeout_sec=SPIN_SLICE_S)
            if watch is None or watch.gap is None or node.finished.done() \
                    or (signals and signals.received) or not rclpy.ok(context=context):
                break
            carry = node.handover()
            stop = Future()     # the next spin's (a signal from here on completes it)
            if signals:
                signals.stop = lambda stop=stop: _complete(stop)
            if carry is None:       # it is ending anyway: spin on, no rejoin
                rejoinable = False
                continue
            # a new participant: the old node goes first (its peers see its endpoints
            # leave), the new node takes what the old one handed over.  The old
            # participant (its context) goes only once the new one exists, so that the
            # new one binds ports of its own: made after the old one had left, it took
            # the same ones (the same participant id in this process, the same UDP and
            # shared-memory ports), and once nothing a peer sent reached the rejoined
            # world (it gave up after give_up_after; likely the peers' shared-memory
            # transport writing into the old port segment, which the new participant
            # had replaced: msg_docs/recovery.md, "Stalls")
            _stop_spinner(prog, node, spinner)
            spinner = None
            # (rmw destroys a context's participant with its last node: a hidden node
            # without endpoints of its own keeps the old one until the new one exists)
            keeper = rclpy.create_node("_rejoining", context=context, enable_rosout=False,
                                       start_parameter_services=False)
            node.destroy_node()
            node = None
            old, context = context, None
            try:
                if signals and signals.received:
                    return signals.exit_code(finite)
                context = rclpy.Context()
                init(context)
                node = node_factory(carry=carry, context=context)
            finally:
                keeper.destroy_node()
                rclpy.shutdown(context=old, uninstall_handlers=False)  # (ours: rclpy has none)
            node.get_logger().warn(
                f"this process was stopped for {watch.gap:.1f} s (rejoin after {rejoin_s:g} s: "
                f"{REJOIN_FRACTION:g} of the DDS participant lease, {LEASE_VAR}): rejoined "
                f"the team with a new DDS participant, its identity and memory kept")
            spinner = make_executor(executor_kind, context)
            _add_nodes(spinner, node)
        if node.finished.done():
            startup_mark(f"{prog}: finished")
            return int(node.finished.result() or 0)
        return signals.exit_code(finite) if signals else 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return signals.exit_code(finite) if signals else 0
    finally:
        for member in _members(node):
            report = getattr(member, "drop_report", None)
            if report is not None and not report.closed:   # stopped before its end
                who = prog if member is node else f"{prog}: {member.get_name()}"
                print(f"{who}: stopped; dropped: {report.close()}", file=sys.stderr, flush=True)
        if signals:
            signals.stop = None
        if spinner is not None:
            _stop_spinner(prog, node, spinner)
            spinner = None      # freed here, while the node and the context still exist
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        startup_mark(f"{prog}: rclpy shut down")


def _stop_spinner(prog: str, node, spinner) -> None:
    """Take ``node`` (or None) off ``spinner`` and shut the spinner down: the events
    executor aborts the process (SIGABRT, "Destroying callback manager with callbacks
    remaining") if it is freed while a node's callbacks are still registered with it."""
    steps = [lambda n=n: spinner.remove_node(n) for n in _members(node)] \
        + [lambda: spinner.shutdown(timeout_sec=1.0)]
    for step in steps:
        try:
            step()
        except Exception as e:  # noqa: BLE001 - said, then the clean-up goes on
            print(f"{prog}: executor clean-up: {one_line(e)}", file=sys.stderr, flush=True)


def _members(node) -> list:
    """The rclpy nodes of what ``spin_node`` spins: a node, or a container's group
    (nodes/container.py ``NodeGroup.members``); none for None."""
    if node is None:
        return []
    return list(getattr(node, "members", (node,)))


def _add_nodes(spinner, node) -> None:
    for member in _members(node):
        spinner.add_node(member)


def _complete(future) -> None:
    if not future.done():
        future.set_result(None)
