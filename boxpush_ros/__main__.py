"""``python -m boxpush_ros <executable> [args...]``: run a package executable.

The same executables are installed as console scripts (``ros2 run
boxpush_ros <executable>``); see :mod:`boxpush_ros.executables`.
"""
import importlib
import os
import sys

from boxpush_ros.executables import EXECUTABLES

PROG = "python -m boxpush_ros"
# executables whose run forks a team's nodes (nodes/zygote.py)
FORKING = ("experiment",)


def usage():
    lines = ["usage: %s <executable> [args...]" % PROG, "",
             "executables:"]
    lines += ["  %-12s %s" % (name, target)
              for name, target in sorted(EXECUTABLES.items())]
    lines += ["", "Run '%s <executable> --help' for its options." % PROG]
    share = share_directory()
    if share:
        lines += ["", "share directory: %s" % share,
                  "parameters file: %s" % os.path.join(share, "config", "paper.yaml")]
    return "\n".join(lines)


def share_directory():
    """share/boxpush_ros of the installed package (as ament_index finds it), or None."""
    try:
        from ament_index_python.packages import get_package_share_directory
        return get_package_share_directory("boxpush_ros")
    except Exception:  # noqa: BLE001 (not installed as a ROS package: nothing to show)
        return None


def resolve(name):
    """Return the main function of executable ``name`` (imported lazily)."""
    module_name, _, func_name = EXECUTABLES[name].partition(":")
    return getattr(importlib.import_module(module_name), func_name)


def main(argv=None):
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    name, rest = args[0], args[1:]
    if name not in EXECUTABLES:
        print("%s: unknown executable %r (known: %s)"
              % (PROG, name, ", ".join(sorted(EXECUTABLES))), file=sys.stderr)
        return 2
    import atexit

    from boxpush_ros.util import STARTUP_TRACE, startup_mark
    startup_mark(f"{name}: interpreter up")
    if os.environ.get(STARTUP_TRACE):     # registered first: runs last
        atexit.register(startup_mark, f"{name}: exit handlers run")
    if name in FORKING and not {"-h", "--help", "--in-process"} & set(rest):
        # the team's nodes fork from the forkserver: its preload (~1 CPU-s) overlaps the
        # import of the command (the command starts it too, for its console script)
        from boxpush_ros.nodes.zygote import batched_command, start_early
        start_early(batch=batched_command(rest))
    func = resolve(name)
    startup_mark(f"{name}: imported")
    # argparse derives its prog from argv[0]: make usage name the executable,
    # as it does when run as a console script / via `ros2 run`.
    sys.argv = [name] + rest
    rc = func(rest)
    startup_mark(f"{name}: returned")
    return 0 if rc is None else rc


if __name__ == "__main__":
    sys.exit(main())
