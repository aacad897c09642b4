"""Benchmark of boxpush_ros.envs: env-steps/s through the public step() APIs.

Prints, per configuration, the env-steps (one box move of one world) per second of
wall time, best of ``--repeats`` timed runs after a warm-up (numba compilation
excluded), and per second of this process's CPU time (which other processes on a
shared machine affect much less than the wall time).  Actions are drawn up front (uniform over the 6 actions), so the figure is
the environment's cost, not the policy's.

    python bench/bench_envs.py                    # vector env at B = 1, 64, 1024, 4096
    python bench/bench_envs.py --batches 1024 --steps 2000
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np


def bench_vector(num_envs: int, steps: int, repeats: int, overrides: dict
                 ) -> tuple[float, float, int]:
    from boxpush_ros.envs import BoxPushVectorEnv

    env = BoxPushVectorEnv(num_envs=num_envs, **overrides)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 6, size=(steps, num_envs))
    env.step(actions[0])  # compile / warm up
    best, best_cpu, episodes = float("inf"), float("inf"), 0
    for _ in range(repeats):
        env.reset(seed=0)
        done = 0
        t0, c0 = time.perf_counter(), time.process_time()
        for k in range(steps):
            _, _, term, trunc, _ = env.step(actions[k])
            done += int(term.sum() + trunc.sum())
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
        episodes = done
    return num_envs * steps / best, num_envs * steps / max(best_cpu, 1e-9), episodes


def bench_single(steps: int, repeats: int) -> float:
    import gymnasium as gym

    import boxpush_ros.envs  # noqa: F401  (registers the env)

    env = gym.make("boxpush_ros/BoxPush-v0").unwrapped  # the raw env, no checker wrappers
    actions = np.random.default_rng(0).integers(0, 6, size=steps)
    env.reset(seed=0)
    env.step(0)
    best = float("inf")
    for _ in range(repeats):
        env.reset(seed=0)
        t0 = time.perf_counter()
        for a in actions:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()
        best = min(best, time.perf_counter() - t0)
    return steps / best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1,64,1024,4096",
                    help="comma list of num_envs for BoxPushVectorEnv")
    ap.add_argument("--steps", type=int, default=1000, help="step() calls per timed run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--single-steps", type=int, default=20000,
                    help="steps of BoxPushEnv (0 to skip)")
    ap.add_argument("--max-iterations", type=int, default=None,
                    help="episode cap (default the paper's 2000; smaller exercises autoreset)")
    args = ap.parse_args(argv)
    try:
        batches = [int(b) for b in args.batches.split(",")]
    except ValueError:
        ap.error(f"--batches: expected a comma list of integers, got {args.batches!r}")
    if args.steps < 1 or args.repeats < 1 or min(batches) < 1:
        ap.error("--steps, --repeats and every batch must be >= 1")
    overrides = {} if args.max_iterations is None else {"max_iterations": args.max_iterations}
    if args.max_iterations is not None and args.max_iterations < 1:
        ap.error("--max-iterations must be >= 1")
    import numba
    print(f"machine: nproc={os.cpu_count()}, {platform.processor() or platform.machine()}, "
          f"python {platform.python_version()}, numpy {np.__version__}, "
          f"numba {numba.__version__}, load average {os.getloadavg()[0]:.1f}")
    print(f"BoxPushVectorEnv.step(), {args.steps} calls, best of {args.repeats}:")
    print(f"{'num_envs':>9} {'env-steps/s':>14} {'per CPU-second':>15} {'episodes ended':>15}")
    for b in batches:
        rate, cpu_rate, episodes = bench_vector(b, args.steps, args.repeats, overrides)
        print(f"{b:>9} {rate:>14,.0f} {cpu_rate:>15,.0f} {episodes:>15,}")
    if args.single_steps:
        rate = bench_single(args.single_steps, args.repeats)
        print(f"BoxPushEnv.step() (gym.make(...).unwrapped), {args.single_steps} steps: "
              f"{rate:,.0f} env-steps/s")
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
