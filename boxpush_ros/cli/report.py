"""``report``: the main job -- the paper's comparison over ROS 2, the statistical study, the
ablation of our choices, and ``report.md`` with the claims table.  ``scripts/reproduce``
runs it.

    python -m boxpush_ros report                    # -> runs/<UTC timestamp>/report.md
    python -m boxpush_ros report --quick --out /tmp/r

1. The paper's protocol (80 episodes, cap 2000, config/paper.yaml values) for all four
   algorithms through the ROS 2 graph (``experiment --record``: world_sim + one learner
   process per robot), one trial, seed 0 -- one bag per algorithm in OUT/ros/bags/.
2. The statistical study, headless: ``--trials`` trials of base seed ``--seed`` (each
   trial's layout and learning seed shared by all four algorithms).
3. Ablations: every *our choice* that could change a conclusion, each level a
   ``--ablation-trials`` study (:data:`analysis.ablation.ABLATIONS`).
   Explore: the claims over a factorial design of readings (``--ablation-trials`` trials
   per configuration; the reduced design config/explore_reduced.yaml, or
   ``--explore-full``: config/explore.yaml), in OUT/explore/ (:mod:`analysis.explore`).
4. Figures (paper Figs. 3-8 from the bags; mean + 95% CI from the study), claims
   (:mod:`analysis.claims`), and OUT/report.md.
"""

from __future__ import annotations

import json
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from datetime import datetime, timezone

from ..core.params import ALGORITHMS
from .common import CliError, Parser, add_trials_argument, positive_argument, run_cli, \
    seed_argument, writable_dir
from .progress import Progress

PROG = "report"
ALGS = ALGORITHMS


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Reproduce the paper end to end (ROS 2 run, headless "
               "study, ablations) and write OUT/report.md.")
    p.add_argument("--out", metavar="DIR", help="output directory (default: runs/<UTC timestamp>)")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: 10 episodes, cap 500, 5 trials, one level per ablation")
    p.add_argument("--episodes", type=int, help="training episodes (default 80; quick 10)")
    p.add_argument("--max-iterations", type=int, help="iteration cap (default 2000; quick 500)")
    add_trials_argument(p, None, "trials of the study (default 30; quick 5)")
    p.add_argument("--ablation-trials", type=int, help="trials per ablation level (default 30; "
                   "quick 5)")
    p.add_argument("--ablation-levels", choices=("all", "first"),
                   help="all levels, or only the first non-default one (default all; quick first)")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--skip-ros", action="store_true",
                   help="no ROS 2 run (the report then has no bag figures)")
    p.add_argument("--ros-dir", metavar="DIR",
                   help="use an earlier `experiment --record --out DIR` run instead of running "
                        "ROS 2 again (its episodes/cap must match)")
    p.add_argument("--explore-full", action="store_true",
                   help="explore the full default design (config/explore.yaml) instead of the "
                        "reduced one (config/explore_reduced.yaml)")
    p.add_argument("--explore-design", metavar="FILE", help="explore this design instead")
    p.add_argument("--explore-workers", type=int, metavar="N",
                   help="explore's LocalCluster workers (default: one per core; 0 = no Dask)")
    p.add_argument("--ros-timeout", type=float, default=3600.0,
                   help="seconds allowed per algorithm in the ROS 2 run (default 3600)")
    return p


def log(msg: str) -> None:
    print(f"[reproduce] {msg}", file=sys.stderr, flush=True)


# -- 1. the ROS 2 run -------------------------------------------------------------------

def run_ros(out: str, params, seed: int, timeout: float):
    """The paper's protocol through ROS 2, recorded: an :class:`analysis.report.RosResult`."""
    from ..analysis.report import RosResult
    from .experiment import run_experiment
    from .train import prepare_out_dir

    argv = ["--algorithm", "all", "--episodes", str(params.episodes), "--max-iterations",
            str(params.max_iterations), "--trials", "1", "--seed", str(seed), "--record",
            "--timeout", str(timeout), "--out", out]
    log(f"step 1/4: the paper's protocol through ROS 2 ({params.episodes} episodes, cap "
        f"{params.max_iterations}, seed {seed}, all four algorithms one after another, recorded)")
    log("  $ " + " ".join(shlex.quote(c) for c in ["python", "-m", "boxpush_ros",
                                                    "experiment", *argv]))
    t0 = time.monotonic()
    result = run_experiment(params, list(ALGS), 1, seed, out=prepare_out_dir(out, False),
                            record=True, timeout=timeout, command=["experiment", *argv],
                            log=lambda line: log(f"ros2 {line}"),
                            progress=lambda alg: Progress(f"[reproduce] ros2 {alg}",
                                                          unit="episodes"))
    wall = time.monotonic() - t0
    log(f"  ROS 2 run done in {wall:.0f} s")
    return RosResult(run=result.run_json, command=["python", "-m", "boxpush_ros", "experiment",
                                                   *argv], wall_time_s=wall, table=result.table)


def reuse_ros(ros_dir: str, params):
    """An earlier ``experiment --record --out ROS_DIR`` run (its episodes/cap must match)."""
    from ..analysis.report import RosResult
    from ..results import read_episodes_csv

    try:
        with open(os.path.join(ros_dir, "run.json")) as f:
            run = json.load(f)
        table = read_episodes_csv(os.path.join(ros_dir, "episodes.csv"))
    except (OSError, ValueError) as e:
        raise CliError(f"--ros-dir {ros_dir}: {e}") from None
    pr = run.get("parameters", {})
    if int(pr.get("episodes", -1)) != params.episodes or \
            int(pr.get("max_iterations", -1)) != params.max_iterations:
        raise CliError(f"--ros-dir {ros_dir}: episodes/max_iterations differ from this report")
    log(f"step 1/4: reusing the ROS 2 run in {ros_dir}")
    return RosResult(run=run, command=["python", "-m", "boxpush_ros", *run.get("command", [])],
                     wall_time_s=float(run.get("wall_time_s", math.nan)), table=table,
                     reused=ros_dir)


# -- what was run ---------------------------------------------------------------------

def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def git_commit(root: str) -> str:
    try:
        c = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True,
                           text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", root, "status", "--porcelain"], capture_output=True,
                               text=True, timeout=10).stdout.strip()
        return f"{c}{' (working tree has uncommitted changes)' if dirty else ''}" if c else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


# -- main -------------------------------------------------------------------------------

def report(argv=None) -> int:
    args = build_parser().parse_args(argv)
    argv = argv if argv is not None else sys.argv[1:]
    q = args.quick
    # an explicit 0 is an error, not "the default" (positive_argument)
    episodes = positive_argument(args.episodes, "--episodes", 10 if q else 80)
    cap = positive_argument(args.max_iterations, "--max-iterations", 500 if q else 2000)
    trials = positive_argument(args.trials, "--trials", 5 if q else 30)
    ab_trials = positive_argument(args.ablation_trials, "--ablation-trials", 5 if q else 30)
    levels = args.ablation_levels or ("first" if q else "all")
    seed_argument(args.seed)
    if not (args.ros_timeout > 0):
        raise CliError(f"--ros-timeout must be > 0, got {args.ros_timeout}")
    if args.ros_dir:
        run_json = os.path.join(args.ros_dir, "run.json")
        if not os.path.isfile(run_json):
            raise CliError(f"--ros-dir '{args.ros_dir}': no run.json there (an `experiment "
                           f"--record --out DIR` run)")
    t_start = time.monotonic()
    started = datetime.now(timezone.utc)
    out = args.out or os.path.join("runs", started.strftime("%Y%m%dT%H%M%SZ"))
    writable_dir(out, create=False)
    if os.path.exists(os.path.join(out, "report.md")):
        raise CliError(f"'{out}/report.md' exists; choose another --out")
    from ..core.params import ModelParams
    params = ModelParams().with_overrides({"episodes": str(episodes),
                                           "max_iterations": str(cap)})
    # an unusable --ros-dir stops the run before the output folder exists
    ros = reuse_ros(args.ros_dir, params) if args.ros_dir else None
    writable_dir(out)

    from ..analysis import figures as F
    from ..analysis.ablation import ABLATIONS, run_ablations, run_study
    from ..analysis.claims import evaluate_claims
    from ..analysis.report import (Reproduction, ablation_records, claims_records,
                                   equivalence_text, report_markdown, ros_points)
    from ..results import versions, write_episodes_csv, write_run_json, write_text

    from ..analysis import explore as X
    design_path = args.explore_design or X.shipped_design(
        "explore.yaml" if args.explore_full else "explore_reduced.yaml")
    try:
        design = X.load_design(design_path, params)
    except X.DesignError as e:
        raise CliError(str(e)) from None
    if args.explore_workers is not None and args.explore_workers < 0:
        raise CliError(f"--explore-workers must be >= 0, got {args.explore_workers}")
    walls = {}
    ros_dir = args.ros_dir or os.path.join(out, "ros")
    if not args.ros_dir and not args.skip_ros:
        ros = run_ros(ros_dir, params, args.seed, args.ros_timeout)
        walls["ros"] = ros.wall_time_s

    log(f"step 2/4: headless study, {trials} trials x 4 algorithms")
    t0 = time.monotonic()
    with Progress("[reproduce]   study", unit="trials", delay=0.0) as progress:
        study = run_study(params, trials, args.seed, progress=progress)
    walls["study"] = time.monotonic() - t0
    os.makedirs(os.path.join(out, "study"), exist_ok=True)
    write_episodes_csv(os.path.join(out, "study", "episodes.csv"), study.table)
    write_run_json(os.path.join(out, "study", "run.json"), params, command=[PROG, *argv],
                   mode="headless", algorithms=list(ALGS), trials=trials, base_seed=args.seed,
                   env_steps=study.env_steps, wall_time_s=walls["study"])
    log(f"  study done: {study.env_steps} box moves in {walls['study']:.1f} s")

    n_levels = sum(len(l) if levels == "all" else 2 for _p, _w, l in ABLATIONS)
    log(f"step 3/4: ablations, {n_levels} levels x {ab_trials} trials")
    t0 = time.monotonic()
    ab = run_ablations(params, ab_trials, args.seed, ABLATIONS,
                       baseline=study if ab_trials == trials else None,
                       all_levels=levels == "all", log=lambda s: log("  " + s))
    walls["ablations"] = time.monotonic() - t0

    n_cfg = len(X.configurations(design))
    log(f"step 3/4: explore {os.path.relpath(design_path)}, {n_cfg} configurations x "
        f"{ab_trials} trials")
    t0 = time.monotonic()
    client, engine, threads = None, "in this process (no Dask)", None
    if args.explore_workers != 0:
        client, engine, threads = X.make_client(workers=args.explore_workers)
    try:
        with Progress("[reproduce]   explore", unit="configurations", delay=0.0) as progress:
            exploration = X.run_design(design, params, ab_trials, args.seed,
                                       cache_dir=os.path.join(out, "explore", "cache"),
                                       client=client, engine=engine, numba_threads=threads,
                                       progress=progress)
    finally:
        if client is not None:
            cluster = client.cluster
            client.close()
            cluster.close()
    walls["explore"] = time.monotonic() - t0
    X.write_outputs(exploration, os.path.join(out, "explore"),
                    {"command": [PROG, *argv], "wall_time_total_s": walls["explore"]})
    log(f"  explore done: {exploration.record['units_run']} algorithm-studies in "
        f"{walls['explore']:.1f} s")

    log("step 4/4: analysis, figures, report")
    m = study.metrics()
    claims = evaluate_claims(m)
    if ros:
        from .analyze import run_analysis
        analysis = run_analysis([ros_dir], os.path.join(out, "ros_analysis"))
        ros.figures = [(f"ros_analysis/{name}", what) for name, what in analysis.figures]
        ros.points = ros_points(ros.table, analysis.bag_runs, params)
        ros.equivalence = equivalence_text(ros.table, study.table)
    study_figs = F.study_figures(os.path.join(out, "figures"), study, ab)
    walls["total"] = time.monotonic() - t_start
    t_rep = os.environ.get("BOXPUSH_REPRODUCE_T0")
    if t_rep:
        try:
            walls["reproduce"] = time.time() - float(t_rep)
        except ValueError:
            pass
    cmd = os.environ.get("BOXPUSH_REPRODUCE_CMD") or \
        "python -m boxpush_ros report " + " ".join(shlex.quote(a) for a in argv)
    rep = Reproduction(
        mode="quick" if q else "default", seed=args.seed, out=out, ablation_trials=ab_trials,
        started=started.strftime("%Y-%m-%d %H:%M:%S"),
        commit=git_commit(os.path.dirname(os.path.dirname(os.path.dirname(
            os.path.abspath(__file__))))),
        command=cmd, machine=f"{platform.platform()}, {os.cpu_count()} CPU(s), {cpu_model()}",
        versions=versions(), params=params, study=study, ablations=ab, metrics=m,
        claims=claims, figures=study_figs, walls=walls, ros=ros, exploration=exploration,
        explore_design=os.path.relpath(design_path))
    write_text(os.path.join(out, "study", "claims.json"),
               json.dumps(claims_records(claims), indent=2))
    write_text(os.path.join(out, "ablations.json"), json.dumps(ablation_records(ab), indent=2))
    write_text(os.path.join(out, "report.md"), report_markdown(rep))
    for c in claims:
        log(f"  claim {c['id']}: {c['verdict']}")
    log(f"report: {os.path.abspath(os.path.join(out, 'report.md'))} "
        f"({walls['total']:.0f} s)")
    print(os.path.join(out, "report.md"))
    return 0


def main(argv=None) -> int:
    return run_cli(report, argv, PROG)


if __name__ == "__main__":
    sys.exit(main())
