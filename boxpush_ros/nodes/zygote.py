"""Start a team's node processes fast: forks of a warm server instead of new interpreters.

Each node process started as ``ros2 run`` starts it pays ~0.9 CPU-s before its node
exists: the interpreter (and the ROS wheels' re-exec of it), rclpy, numba (0.4-0.5 s)
and numba's cache loads of the compiled kernels; a team of four pays it four times on
a 2-core machine.  A multiprocessing *forkserver* pays it once: it is started as a
fresh interpreter (no threads, no ROS context ever initialised), imports this module,
which imports rclpy, the node modules and loads every compiled kernel a node calls,
then forks one child per node.  A child sets its environment (ROS_DOMAIN_ID, the
discovery defaults, ...), sends its output to its log and runs the executable's
``main(argv)`` -- the same function the console script runs, with the same arguments
-- so the node, its parameters and its exit codes are those of ``ros2 run``.

:class:`ForkedProcess` has the part of ``subprocess.Popen``'s interface the launcher
uses.  ``nodes.launch.run_team_processes(spawn="exec")`` (or ``BOXPUSH_SPAWN=exec``)
starts real executables instead; so does a launch that wraps the commands (another
network namespace, another host).
"""

from __future__ import annotations

import contextlib
import importlib
import multiprocessing
import os
import signal
import subprocess
import sys
import threading

# executables a team launch may fork -> their module in this package, whose main(argv)
# the console script runs (boxpush_ros.executables; test_startup checks they agree)
FORKABLE = {"world_sim": "world_sim:main", "learner": "learner:main",
            "recorder": "recorder:main",
            # trial-batched teams (nodes/batch.py)
            "batch_world_sim": "batch:world_main", "batch_learner": "batch:learner_main",
            # several of the nodes above in one process (nodes/container.py)
            "container": "container:main"}


# experiment may start several teams at once, one thread each (cli/experiment.py)
_ONCE = threading.Lock()
_warmed = set()


def warm_kernels(batch: bool = False) -> None:
    """Load every compiled function a world or a learner calls (numba's cache loads
    happen on a function's first call, and a cold cache compiles): one tiny in-memory
    team per algorithm, single-trial (``batch`` False) or trial-batched (True).

    The forkserver warms the single-trial kernels only: every team's first tick waits
    for its preload, and the batched kernels would add ~0.5 CPU-s to it.  A batched
    team's launcher warms those itself (``run_team_processes``) before its nodes start,
    so that a cold cache is compiled once, not by each node at the same time."""
    with _ONCE:
        if batch not in _warmed:
            _warm(batch)
            _warmed.add(batch)


def _warm(batch: bool) -> None:
    from ..core.params import ALGORITHMS, ModelParams
    params = ModelParams(episodes=1, max_iterations=3)
    if batch:
        from ..team.batch import BatchLoopback
        for algorithm in ALGORITHMS:
            BatchLoopback(params, algorithm, 2).run()
    else:
        from ..team.loopback import run_loopback
        for algorithm in ALGORITHMS:
            run_loopback(params, algorithm)


def warm_node_creation() -> None:
    """What every node's construction would otherwise pay once per process (~0.13 CPU-s):
    the type support libraries of the messages and services a node uses (its parameter
    and type-description services, /parameter_events, the package's topics), and the
    module table of ``inspect`` that rclpy's logger fills on a process's first log call
    (it resolves the caller's module: ~0.1 CPU-s with numba's ~900 modules loaded)."""
    import inspect
    import re

    import rclpy.type_description_service  # noqa: F401 - the service every node has
    interface = re.compile(r"[\w.]+\.(msg|srv|action)\._\w+$")
    for name, module in list(sys.modules.items()):
        if module is None or not interface.match(name):
            continue
        for value in list(vars(module).values()):
            meta = type(value)
            if isinstance(value, type) and value.__module__ == name \
                    and getattr(meta, "_TYPE_SUPPORT", False) is None:
                meta.__import_type_support__()
    inspect.getframeinfo(sys._getframe())


def preload(batch: bool = False) -> None:
    """What the forkserver does once (boxpush_ros.nodes.zygote_preload imports it;
    zygote_preload_batch with ``batch``: the trial-batched kernels instead of the
    single-trial ones, for a command that starts batched teams)."""
    from ..util import startup_mark
    startup_mark("forkserver: preload")
    import rclpy  # noqa: F401
    import rclpy.node  # noqa: F401
    startup_mark("forkserver: rclpy imported")
    for name in FORKABLE:
        _main(name)
    startup_mark("forkserver: node modules imported")
    warm_kernels(batch)
    startup_mark("forkserver: kernels loaded")
    warm_node_creation()
    startup_mark("forkserver: node creation warm")


def exit_at_once() -> None:
    """The forkserver's exit (its caller has gone, so has its alive pipe): skip the
    interpreter's teardown of numba, LLVM and rclpy (~0.4 CPU-s); the server has nothing
    to flush (its stdio is /dev/null, the nodes leave through os._exit themselves).
    Not while coverage measures the server (it saves its data at exit)."""
    coverage = sys.modules.get("coverage")
    if coverage is not None and coverage.Coverage.current() is not None:
        return
    os._exit(0)


def _main(name: str):
    module, func = FORKABLE[name].split(":")
    return getattr(importlib.import_module(f"{__package__}.{module}"), func)


def run_node(name: str, argv: list, env: dict, log_path: str | None) -> None:
    """In the forked child: environment, output, then the executable's main(argv)."""
    os.environ.clear()
    os.environ.update(env)
    from ..util import startup_mark
    startup_mark(f"{name}: forked")
    # append: a respawned node (nodes.launch.Team.restart) continues its log
    fd = os.open(log_path or os.devnull, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    for std in (1, 2):
        os.dup2(fd, std)
    os.close(fd)
    sys.stdout = open(1, "w", buffering=1, closefd=False)
    sys.stderr = open(2, "w", buffering=1, closefd=False)
    # the forkserver ignores SIGINT; a node stops on it as a started executable does
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.argv = [name, *argv]
    code = _main(name)(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    sys.exit(int(code or 0))


_context = None


_server_batch = None      # the kind of kernels this process's forkserver preloads


def _forkserver(batch: bool = False):
    """The forkserver context; its preload is fixed by the first call (``batch``: the
    trial-batched kernels, else the single-trial ones)."""
    global _context, _server_batch
    if _context is None:
        _context = multiprocessing.get_context("forkserver")
        _server_batch = bool(batch)
        module = "zygote_preload_batch" if batch else "zygote_preload"
        _context.set_forkserver_preload([f"{__package__}.{module}"])
    return _context


def batched_command(argv) -> bool:
    """Whether an ``experiment`` command line will start trial-batched teams (``--trials``
    above 1, no ``--no-batch``: cli/experiment.py ``choose_batch``), read before the
    command is imported so that the forkserver started early preloads their kernels.  A
    wrong guess only costs time (the launcher then warms what the server did not)."""
    import argparse
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--trials", type=int, default=1)
    parser.add_argument("--no-batch", action="store_true")
    try:
        args, _ = parser.parse_known_args(list(argv))
    except SystemExit:          # a bad --trials: the command reports it
        return False
    return args.trials > 1 and not args.no_batch


_forked = False            # a node was forked from this process's server


def start_early(environ=os.environ, batch: bool = False) -> bool:
    """Start the forkserver now if the team's nodes will be forked from it
    (``BOXPUSH_SPAWN`` unset or ``fork``), so that its preload (~1 CPU-s) runs while the
    caller is still importing and setting up; True when started.  A server that has
    forked nothing by the time this process exits (bad arguments, an error before the
    team) is stopped then, rather than left to finish its preload."""
    if (environ.get("BOXPUSH_SPAWN") or "fork") != "fork":
        return False
    start_server(batch)
    import atexit
    atexit.register(_stop_if_unused)
    return True


def _stop_if_unused() -> None:
    from multiprocessing import forkserver
    pid = getattr(forkserver._forkserver, "_forkserver_pid", None)
    if pid and not _forked:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)


def start_server(batch: bool = False) -> bool:
    """Start the forkserver now (it preloads in the background), so that its start-up
    overlaps the caller's; the first fork waits for it.  ``batch``: a new server preloads
    the trial-batched kernels instead of the single-trial ones.  True when the running
    server preloads the batched kernels (whoever started it).  Thread-safe: the output
    redirection below must not interleave with another thread's."""
    with _ONCE:
        _start_server(batch)
        return bool(_server_batch)


_started = False           # this process started its forkserver (start_server)


def _start_server(batch: bool) -> None:
    global _started
    _forkserver(batch)
    if _started:
        # Running (a fork ensures it again): no second redirection of this process's
        # output, which would swallow what other threads print meanwhile (experiment's
        # teams side by side announce their domains from their threads).
        return
    from multiprocessing import forkserver
    # The server (and multiprocessing's resource tracker) would inherit this process's
    # stdout/stderr and hold a caller's pipe open until they exit, seconds after this
    # process; the nodes write to their logs (run_node), so the server gets /dev/null.
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        forkserver.ensure_running()
        _started = True
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


@contextlib.contextmanager
def _without_main_module():
    """multiprocessing re-imports the parent's ``__main__`` in every child (a script,
    pytest, ...); a node needs none of it."""
    from multiprocessing import spawn
    original = spawn.get_preparation_data

    def preparation_data(name):
        data = original(name)
        data.pop("init_main_from_name", None)
        data.pop("init_main_from_path", None)
        return data
    spawn.get_preparation_data = preparation_data
    try:
        yield
    finally:
        spawn.get_preparation_data = original


class ForkedProcess:
    """A node forked from the warm server: poll / wait / send_signal / kill /
    returncode as ``subprocess.Popen`` (a negative returncode is the killing signal)."""

    def __init__(self, name: str, argv: list, env: dict, log_path: str | None = None):
        if name not in FORKABLE:
            raise ValueError(f"'{name}' is not a forkable node executable ({', '.join(FORKABLE)})")
        self.args = [name, *argv]
        self._proc = _forkserver().Process(target=run_node, args=(name, list(argv), dict(env),
                                                                   log_path), name=name)
        start_server()
        global _forked
        _forked = True
        with _without_main_module():
            self._proc.start()
        self.pid = self._proc.pid

    @property
    def returncode(self):
        return self._proc.exitcode

    def poll(self):
        return self._proc.exitcode

    def wait(self, timeout=None):
        self._proc.join(timeout)
        if self._proc.exitcode is None:
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self._proc.exitcode

    def send_signal(self, sig):
        if self._proc.exitcode is None:
            # the forkserver reaps a child before its status reaches us: a child that
            # has just exited is gone (ESRCH) while exitcode is still None
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def kill(self):
        self.send_signal(signal.SIGKILL)

