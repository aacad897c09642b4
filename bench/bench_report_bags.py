"""How long the report takes to read and analyse a ROS 2 run's bags (issue 13: the default
run's bags, 30 trials x 4 algorithms, in <= 30 s).

Times the report's own steps (``cli/report.py``) on an ``experiment --record --out DIR``
run: reading the four bags into the bags' Study (``read_ros``: load_bag ->
study_from_bags), the claims from it (``Study.metrics`` -> ``evaluate_claims``), the
episode-by-episode comparison with the headless study (``compare_studies``; the headless
study itself is run first and not counted), the study figures and the bag figures
(``analyze``'s).  The total of these is what the report's timing line calls "reading and
analysing the bags".

    source scripts/env.sh
    python bench/bench_report_bags.py runs/<report>/ros        # a report's ROS 2 run
    python bench/bench_report_bags.py --trials 4 --episodes 20 # records a run first (ROS 2)
    python bench/bench_report_bags.py --build /tmp/rb --trials 30 --episodes 80   # no DDS

Without a directory it records one with ``experiment --trials N --record`` (trial-batched
when the installed experiment batches recorded teams) into a temporary directory.
``--build DIR`` makes the run without DDS instead (``testing/batch_bag.py``: the in-memory
batched team, K = trials, and the bags the batched world records with
``--record-tables last``; one process per algorithm, ``--jobs`` at a time), keeps it in DIR
and times the report on it; with an existing DIR/run.json it only times.  The repeat
(``--repeat``) prints the median.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from boxpush_ros.analysis import figures as F  # noqa: E402
from boxpush_ros.analysis.ablation import run_study  # noqa: E402
from boxpush_ros.analysis.bagstudy import compare_studies  # noqa: E402
from boxpush_ros.analysis.claims import evaluate_claims  # noqa: E402
from boxpush_ros.cli.analyze import run_analysis  # noqa: E402
from boxpush_ros.cli.report import read_ros, reuse_ros  # noqa: E402
from boxpush_ros.core.params import ModelParams  # noqa: E402


def record(out: str, trials: int, episodes: int, cap: int) -> float:
    cmd = [sys.executable, "-m", "boxpush_ros", "experiment", "--algorithm", "all",
           "--trials", str(trials), "--episodes", str(episodes), "--max-iterations", str(cap),
           "--record", "--quiet", "--out", out]
    print("$ " + " ".join(cmd[1:]), flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t0


def _build_one(job) -> tuple:
    from boxpush_ros.cli.experiment import bag_metadata
    from boxpush_ros.testing.batch_bag import record_batch_bag

    out, alg, trials, episodes, cap = job
    params = ModelParams().with_overrides({"episodes": episodes, "max_iterations": cap})
    if os.path.exists(os.path.join(out, "bags", alg, "metadata.yaml")):
        return alg, math.nan                # built before (a build that was interrupted)
    t0 = time.perf_counter()
    record_batch_bag(os.path.join(out, "bags", alg), params, alg, trials, 0,
                     metadata=bag_metadata(params, alg, trials, 0), record_tables="last")
    return alg, time.perf_counter() - t0


def build(out: str, trials: int, episodes: int, cap: int, jobs: int) -> None:
    """The ``experiment --record --record-tables last --out OUT`` directory of a K =
    ``trials`` run, made by the in-memory batched team (testing.batch_bag)."""
    import multiprocessing

    import numpy as np

    from boxpush_ros.analysis.bagdata import load_bag
    from boxpush_ros.core.params import ALGORITHMS
    from boxpush_ros.results import write_episodes_csv, write_run_json

    os.makedirs(os.path.join(out, "bags"), exist_ok=True)
    t0 = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(jobs) as pool:
        walls = dict(pool.map(_build_one, [(out, a, trials, episodes, cap) for a in ALGORITHMS]))
    for a, w in walls.items():
        print(f"built {a} in {w:.0f} s", flush=True)
    tables = [load_bag(os.path.join(out, "bags", a)).table for a in ALGORITHMS]
    write_episodes_csv(os.path.join(out, "episodes.csv"),
                       {c: np.concatenate([t[c] for t in tables]) for c in tables[0]})
    params = ModelParams().with_overrides({"episodes": episodes, "max_iterations": cap})
    write_run_json(os.path.join(out, "run.json"), params,
                   command=["bench_report_bags.py", "--build", out], mode="loopback (no DDS)",
                   algorithms=list(ALGORITHMS), trials=trials, trials_per_tick=trials,
                   base_seed=0, wall_time_s=time.perf_counter() - t0,
                   wall_time_per_algorithm_s=walls)


def _time_report(ros_dir, run, params, seed, n, headless, t_headless) -> float:
    """One timing of the report's steps on the run's bags; prints them, returns the total."""
    ros = reuse_ros(ros_dir, params)
    out = tempfile.mkdtemp(prefix="bench_report_out_")
    times = {}
    t0 = time.perf_counter()
    sources = read_ros(ros, ros_dir, params, seed, n)
    times["read the bags (load_bag, study_from_bags)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    claims = evaluate_claims(ros.study.metrics())
    times["claims (metrics, evaluate_claims)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    eq = compare_studies(ros.study, headless)
    times["compare with the headless study"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    F.study_figures(os.path.join(out, "figures"), ros.study, [])
    times["study figures"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_analysis([], os.path.join(out, "ros_analysis"), sources=sources, curves=False)
    times["bag figures (analyze)"] = time.perf_counter() - t0
    shutil.rmtree(out, ignore_errors=True)
    size = sum(ros.bag_bytes.values())
    moves = int(ros.study.table["iterations"].sum())
    print(f"{ros_dir}: {ros.study.n_trials} trials x 4 algorithms, {moves} box moves, "
          f"K = {run.get('trials_per_tick', 1)}, bags {size / 1e6:.1f} MB ("
          + ", ".join(f"{a} {b / 1e6:.1f}" for a, b in ros.bag_bytes.items()) + ")")
    print(f"headless study of the same trials (not counted): {t_headless:.1f} s")
    for name, t in times.items():
        print(f"  {name:45s} {t:7.2f} s")
    print(f"  {'reading and analysing the bags, total':45s} {sum(times.values()):7.2f} s "
          f"(target <= 30 s for the default run)")
    print(f"equivalence: {eq.summary()}; verdicts "
          + " ".join(f"{c['id']}:{c['verdict']}" for c in claims))
    print(f"load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return sum(times.values())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("ros_dir", nargs="?", help="an `experiment --record --out DIR` run")
    ap.add_argument("--trials", type=int, default=4, help="trials to record (no ros_dir)")
    ap.add_argument("--episodes", type=int, default=20, help="episodes to record (no ros_dir)")
    ap.add_argument("--max-iterations", type=int, default=2000)
    ap.add_argument("--build", metavar="DIR", help="make the run without DDS into DIR (kept)")
    ap.add_argument("--jobs", type=int, default=2, help="--build: algorithms built at once")
    ap.add_argument("--repeat", type=int, default=1, help="time the report this many times")
    args = ap.parse_args(argv)
    if args.build:
        if not os.path.exists(os.path.join(args.build, "run.json")):
            build(args.build, args.trials, args.episodes, args.max_iterations, args.jobs)
        args.ros_dir = args.build

    tmp = None
    ros_dir = args.ros_dir
    if ros_dir is None:
        tmp = tempfile.mkdtemp(prefix="bench_report_bags_")
        ros_dir = os.path.join(tmp, "ros")
        wall = record(ros_dir, args.trials, args.episodes, args.max_iterations)
        print(f"recorded in {wall:.1f} s")
    try:
        with open(os.path.join(ros_dir, "run.json")) as f:
            run = json.load(f)
        pr = run["parameters"]
        params = ModelParams().with_overrides({"episodes": str(pr["episodes"]),
                                               "max_iterations": str(pr["max_iterations"])})
        seed, n = int(run.get("base_seed", 0)), int(run.get("trials", 1))
        t0 = time.perf_counter()
        headless = run_study(params, n, seed)
        t_headless = time.perf_counter() - t0
        totals = []
        for rep in range(args.repeat):
            totals.append(_time_report(ros_dir, run, params, seed, n, headless, t_headless))
            print(f"repetition {rep + 1}: {totals[-1]:.2f} s", flush=True)
        if args.repeat > 1:
            print(f"median of {args.repeat}: {sorted(totals)[len(totals) // 2]:.2f} s "
                  f"(load average {' '.join(f'{x:.2f}' for x in os.getloadavg())})")
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
