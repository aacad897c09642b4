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

Without a directory it records one with ``experiment --trials N --record`` (trial-batched
when the installed experiment batches recorded teams) into a temporary directory.
"""

from __future__ import annotations

import argparse
import json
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("ros_dir", nargs="?", help="an `experiment --record --out DIR` run")
    ap.add_argument("--trials", type=int, default=4, help="trials to record (no ros_dir)")
    ap.add_argument("--episodes", type=int, default=20, help="episodes to record (no ros_dir)")
    ap.add_argument("--max-iterations", type=int, default=2000)
    args = ap.parse_args(argv)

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
        ros = reuse_ros(ros_dir, params)
        t0 = time.perf_counter()
        headless = run_study(params, n, seed)
        t_headless = time.perf_counter() - t0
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
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
