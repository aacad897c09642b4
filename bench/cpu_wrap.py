"""Run a node executable and write its CPU seconds once it spins (bench, not a test).

    python bench/cpu_wrap.py EXECUTABLE [ARGS...]     (with CPU_WRAP_OUT=PREFIX)

bench/bench_batch.py --cpu starts each team process through this (``run_team_processes``'
``wrap``): at exit it writes ``PREFIX.<pid>`` with the process's CPU seconds (user +
system, all threads: rclpy, Fast DDS, numba) in total and when its executor was made
(after imports and node construction), so the difference is what the running team cost.
A batched node loads its compiled kernels first (numba's cache loads happen on a
kernel's first call, ~0.8 CPU-s: start-up, not the running team).
"""

import os
import runpy
import sys

import boxpush_ros.nodes.runner as runner

_at_spin = []
_make_executor = runner.make_executor


def _mark(*args, **kwargs):
    _at_spin.append(sum(os.times()[:2]))
    return _make_executor(*args, **kwargs)


def _report():
    with open(f"{os.environ['CPU_WRAP_OUT']}.{os.getpid()}", "w") as f:
        f.write(f"{sum(os.times()[:2])} {_at_spin[0] if _at_spin else 'nan'}\n")


if __name__ == "__main__":
    import atexit
    atexit.register(_report)
    runner.make_executor = _mark
    sys.argv = sys.argv[1:]
    if os.path.basename(sys.argv[0]).startswith("batch_"):
        from boxpush_ros.nodes.zygote import warm_kernels
        warm_kernels(batch=True)
    runpy.run_path(sys.argv[0], run_name="__main__")
