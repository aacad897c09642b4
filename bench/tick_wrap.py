"""Run a team node executable with its tick's CPU broken down (bench, not a test).

    python bench/tick_wrap.py EXECUTABLE [ARGS...]     (with TICK_WRAP_OUT=PREFIX)

bench/bench_ticks.py starts each process of a team through this.  At exit it writes
``PREFIX.<pid>.json``: the process's kind, each thread's CPU (ns, /proc schedstat) from
the executor's creation to exit, and the CPU time (``time.thread_time``, inclusive) and
call count of the node's hot methods, the compiled kernels' entry points and rclpy's
``Publisher.publish``; what the main thread spent outside them is the executor's own
work (rclpy's callback dispatch, waking up).  With ``TICK_WRAP_PROFILE=1`` the main
thread also runs under cProfile from the executor's creation (``PREFIX.<pid>.prof``).
"""

import json
import os
import runpy
import sys
import time

import boxpush_ros.nodes.runner as runner

_spin = {}
_calls = {}          # name -> [ns, calls]


def _threads() -> dict:
    out = {}
    base = "/proc/self/task"
    for tid in os.listdir(base):
        try:
            with open(f"{base}/{tid}/schedstat") as f:
                ns = int(f.read().split()[0])
            with open(f"{base}/{tid}/comm") as f:
                name = f.read().strip()
        except OSError:
            continue
        out[tid] = (name, ns)
    return out


def _timed(name, fn):
    acc = _calls.setdefault(name, [0, 0])
    clock = time.thread_time_ns

    def wrapper(*args, **kwargs):
        t = clock()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[0] += clock() - t
            acc[1] += 1
    wrapper.__wrapped__ = fn
    return wrapper


def _patch(owner, names, prefix):
    for n in names:
        if hasattr(owner, n):
            setattr(owner, n, _timed(f"{prefix}.{n}", getattr(owner, n)))


def _instrument():
    from rclpy.publisher import Publisher
    from boxpush_ros.nodes import batch as B
    from boxpush_ros.team import batch as TB
    from boxpush_ros.team import batch_kernel as K
    from boxpush_ros.team import cdr
    _patch(Publisher, ["publish"], "rclpy.Publisher")
    _patch(B.BatchLearnerNode, ["on_step", "on_delta", "pump", "publish_progress", "on_table",
                                "check_ready", "check_world"], "learner")
    _patch(B.BatchWorldSimNode, ["on_cmd", "publish_record", "publish_episode", "on_table",
                                 "_record", "on_timer"], "world")
    _patch(TB.BatchLearnerCore, ["on_step", "on_delta", "poll", "_update_progress",
                                 "take_progress"], "core")
    _patch(TB.BatchWorldSim, ["submit_counts", "submit_ready", "ready", "step", "record",
                              "_summary", "waits_for_commands"], "wsim")
    _patch(cdr.Float64ArrayEncoder, ["encode", "view"], "cdr")
    # the kernels as the cores call them (module attributes looked up per call)
    _patch(K, ["accept_steps", "accept_deltas", "advance", "accept_advance", "world_record",
               "world_submit", "world_submit_ready", "world_ready", "world_tick", "world_step"],
           "kernel")


def _mark(*args, **kwargs):
    if os.environ.get("TICK_WRAP_PROFILE"):     # cProfile of the main thread, to exit
        import cProfile
        _spin["profile"] = cProfile.Profile()
        _spin["profile"].enable()
    _spin["threads"] = _threads()
    _spin["t"] = time.monotonic()
    for acc in _calls.values():
        acc[0] = acc[1] = 0
    return _make_executor(*args, **kwargs)


def _keep_world():
    from rclpy.node import Node
    from boxpush_ros.nodes import batch as B
    destroy = Node.destroy_node

    def snapshot_first(self):
        # the DDS threads end with the context: their CPU before that
        if "end" not in _spin:
            _spin["end"] = _threads()
        return destroy(self)
    Node.destroy_node = snapshot_first
    init = B.BatchWorldSimNode.__init__

    def keep(self, *args, **kwargs):
        _spin["node"] = self
        init(self, *args, **kwargs)
    B.BatchWorldSimNode.__init__ = keep


_make_executor = runner.make_executor


def _ticks() -> int:
    world = getattr(_spin.get("node"), "world", None)
    return int(world.tick) if world is not None else -1


def _report():
    if "profile" in _spin:
        _spin["profile"].disable()
        _spin["profile"].dump_stats(f"{os.environ['TICK_WRAP_OUT']}.{os.getpid()}.prof")
    end = _spin.get("end") or _threads()
    start = _spin.get("threads", {})
    threads = {tid: (name, ns - start.get(tid, (name, 0))[1]) for tid, (name, ns) in end.items()}
    main_tid = str(os.getpid())
    out = {"kind": os.path.basename(_argv0), "main_ns": threads.get(main_tid, ("", 0))[1],
           "threads": sorted(([n, ns] for t, (n, ns) in threads.items() if t != main_tid),
                             key=lambda x: -x[1]),
           "calls": _calls, "ticks": _ticks(), "wall": time.monotonic() - _spin.get("t", time.monotonic())}
    with open(f"{os.environ['TICK_WRAP_OUT']}.{os.getpid()}.json", "w") as f:
        json.dump(out, f)


if __name__ == "__main__":
    import atexit
    atexit.register(_report)
    runner.make_executor = _mark
    sys.argv = sys.argv[1:]
    _argv0 = sys.argv[0]
    if os.path.basename(sys.argv[0]).startswith("batch_"):
        from boxpush_ros.nodes.zygote import warm_kernels
        warm_kernels(batch=True)
    _keep_world()
    if os.environ.get("TICK_WRAP_CALLS", "1") == "1":
        _instrument()
    runpy.run_path(sys.argv[0], run_name="__main__")
