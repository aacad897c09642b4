"""``report``: the main job -- the paper's comparison over ROS 2, its statistics from the
bags, the headless engine's check of equivalence, the ablation of our choices, and
``report.md`` with the claims table.  ``scripts/reproduce`` runs it.

    python -m boxpush_ros report                    # -> runs/<UTC timestamp>/report.md
    python -m boxpush_ros report --quick --out /tmp/r

1. The paper's protocol (80 episodes, cap 2000, config/paper.yaml values) for all four
   algorithms through the ROS 2 graph, recorded (``experiment --trials N --batch
   --record --record-tables last``: one trial-batched team per algorithm, world_sim + one
   learner process per robot, K = N trials per tick, each trial's final Q-tables in the
   bag), N = ``--ros-trials`` (default: the study's ``--trials``)
   -- one bag per algorithm in OUT/ros/bags/.  ``--ros-dir`` reuses an earlier run,
   ``--skip-ros`` runs none.
2. The headless study of ``--trials`` trials of base seed ``--seed`` (each trial's layout
   and learning seed shared by all four algorithms): the reference.
3. The bags read back (:func:`analysis.bagdata.load_bag`) into a Study
   (:func:`analysis.bagstudy.study_from_bags`) and compared with the headless study
   episode by episode (:func:`analysis.bagstudy.compare_studies`).  The claims, figures
   and CIs of the report come from the bags' Study (the headless study's with
   ``--skip-ros``), by the functions the headless study uses.
4. Ablations: every *our choice* that could change a conclusion, each level a
   ``--ablation-trials`` headless study (:data:`analysis.ablation.ABLATIONS`).
   Explore: the claims over a factorial design of readings (``--ablation-trials`` trials
   per configuration; the reduced design config/explore_reduced.yaml, or
   ``--explore-full``: config/explore.yaml), in OUT/explore/ (:mod:`analysis.explore`).
5. Figures (paper Figs. 3-8 from the bags; mean + 95% CI from the statistics' study),
   claims (:mod:`analysis.claims`), and OUT/report.md.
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
from ..nodes.launch import LAYOUTS
from .common import CliError, Parser, add_trials_argument, positive_argument, run_cli, \
    say_line, seed_argument, writable_dir
from .progress import Progress

PROG = "report"
ALGS = ALGORITHMS
# the ROS 2 run's team layout (nodes/launch.py LAYOUTS): each team composed in one
# container process, its nodes talking over their topics (BENCHMARKS.md, "Team layouts")
ROS_LAYOUT = "team"
LAYOUT_WORDS = {"team": "each team's nodes composed in one container process",
                "learners": "each team's learners in one container process, its world in "
                            "another",
                "processes": "one process per node"}


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Reproduce the paper end to end (ROS 2 run, headless "
               "study, ablations) and write OUT/report.md.")
    p.add_argument("--out", metavar="DIR", help="output directory (default: runs/<UTC timestamp>)")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: 10 episodes, cap 500, 5 trials, one level per ablation")
    p.add_argument("--episodes", type=int, help="training episodes (default 80; quick 10)")
    p.add_argument("--max-iterations", type=int, help="iteration cap (default 2000; quick 500)")
    add_trials_argument(p, None, "trials of the study (default 30; quick 5)")
    p.add_argument("--ros-trials", type=int, metavar="N",
                   help="trials through ROS 2 (default: --trials; at most --trials): the "
                        "report's statistics come from their bags")
    p.add_argument("--ros-unbatched", action="store_true",
                   help="run the ROS 2 trials one after another in K = 1 teams instead of one "
                        "trial-batched team per algorithm (slow: for comparison)")
    p.add_argument("--ros-layout", choices=LAYOUTS, default=ROS_LAYOUT,
                   help=f"how each team's nodes map to processes in the ROS 2 run (default "
                        f"{ROS_LAYOUT}: each team's world and learners composed in one "
                        f"container process, every message through the ROS 2 graph, about "
                        f"half the CPU per tick; processes: one process per node, as ros2 run "
                        f"starts them; learners: the learners in one container)")
    p.add_argument("--ablation-trials", type=int, help="trials per ablation level (default 30; "
                   "quick 5)")
    p.add_argument("--ablation-levels", choices=("all", "first"),
                   help="all levels, or only the first non-default one (default all; quick first)")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--skip-ros", action="store_true",
                   help="no ROS 2 run: the statistics come from the headless study (and the "
                        "report says so; no bag figures)")
    p.add_argument("--ros-dir", metavar="DIR",
                   help="use an earlier `experiment --record --out DIR` run instead of running "
                        "ROS 2 again (its episodes/cap must match; its bags are read)")
    p.add_argument("--explore-full", action="store_true",
                   help="explore the full default design (config/explore.yaml) instead of the "
                        "reduced one (config/explore_reduced.yaml)")
    p.add_argument("--explore-design", metavar="FILE", help="explore this design instead")
    p.add_argument("--explore-workers", type=int, metavar="N",
                   help="explore's LocalCluster workers (default: one per core; 0 = no Dask)")
    p.add_argument("--ros-timeout", type=float, default=10800.0,
                   help="seconds allowed per algorithm in the ROS 2 run (default 10800: a "
                        "30-trial team of the default run would take ~65 min at the rates "
                        "measured under load in December 2026)")
    return p


def log(msg: str) -> None:
    say_line(f"[reproduce] {msg}")


# -- 1. the ROS 2 run -------------------------------------------------------------------

def run_ros(out: str, params, trials: int, seed: int, timeout: float, batch: bool,
            layout: str = ROS_LAYOUT):
    """The paper's protocol through ROS 2, recorded: an :class:`analysis.report.RosResult`
    (its bags not read yet: :func:`read_ros`)."""
    from ..analysis.report import RosResult
    from .experiment import run_experiment
    from .train import prepare_out_dir

    batch = batch and trials > 1
    argv = ["--algorithm", "all", "--episodes", str(params.episodes), "--max-iterations",
            str(params.max_iterations), "--trials", str(trials), "--seed", str(seed),
            "--batch" if batch else "--no-batch", "--record",
            *(["--record-tables", "last"] if batch else []), "--timeout", str(timeout),
            "--layout", layout, "--out", out]
    log(f"step 1/5: the paper's protocol through ROS 2 ({params.episodes} episodes, cap "
        f"{params.max_iterations}, {trials} trial(s) of seed {seed}, "
        + (f"one trial-batched team per algorithm, K = {trials}" if batch else
           "K = 1 teams, trial after trial") + ", the four algorithms' teams side by side, "
        f"each in its own ROS domain, {LAYOUT_WORDS[layout]}, recorded)")
    log("  $ " + " ".join(shlex.quote(c) for c in ["python", "-m", "boxpush_ros",
                                                    "experiment", *argv]))
    t0 = time.monotonic()
    result = run_experiment(params, list(ALGS), trials, seed, out=prepare_out_dir(out, False),
                            record=True, timeout=timeout, command=["experiment", *argv],
                            log=lambda line: log(f"ros2 {line}"), batch=batch,
                            layout=layout,
                            # each trial's final snapshot (the states); not every episode's
                            record_tables="last",
                            progress=lambda alg: Progress(f"[reproduce] ros2 {alg}",
                                                          unit="episodes"))
    wall = time.monotonic() - t0
    log(f"  ROS 2 run done in {wall:.0f} s")
    return RosResult(run=result.run_json, command=["python", "-m", "boxpush_ros", "experiment",
                                                   *argv], wall_time_s=wall)


def reuse_ros(ros_dir: str, params):
    """An earlier ``experiment --record --out ROS_DIR`` run (its episodes/cap must match)."""
    from ..analysis.report import RosResult

    try:
        with open(os.path.join(ros_dir, "run.json")) as f:
            run = json.load(f)
    except (OSError, ValueError) as e:
        raise CliError(f"--ros-dir {ros_dir}: {e}") from None
    pr = run.get("parameters", {}) if isinstance(run, dict) else {}
    if int(pr.get("episodes", -1)) != params.episodes or \
            int(pr.get("max_iterations", -1)) != params.max_iterations:
        raise CliError(f"--ros-dir {ros_dir}: episodes/max_iterations differ from this report")
    missing = [a for a in ALGS if not os.path.isdir(os.path.join(ros_dir, "bags", a))]
    if missing:
        raise CliError(f"--ros-dir {ros_dir}: no bag for {', '.join(missing)} in "
                       f"{os.path.join(ros_dir, 'bags')} (run `experiment --record`)")
    return RosResult(run=run, command=["python", "-m", "boxpush_ros", *run.get("command", [])],
                     wall_time_s=float(run.get("wall_time_s", math.nan)), reused=ros_dir)


def read_ros(ros, ros_dir: str, params, seed: int, max_trials: int):
    """Read the run's bags (one per algorithm) into ``ros.study``; the bags' sizes.
    Returns the loaded :class:`cli.analyze.Source` list (for the bag figures)."""
    from ..analysis.bagstudy import study_from_bags
    from .analyze import load_sources

    t0 = time.monotonic()
    notes = []
    sources = load_sources([os.path.join(ros_dir, "bags", a) for a in ALGS], notes)
    runs = {s.run.algorithm: s.run for s in sources}
    missing = [a for a in ALGS if a not in runs]
    if missing:
        raise CliError(f"{ros_dir}: the bags hold no {', '.join(missing)} run")
    ros.study = study_from_bags(runs, params, seed)
    ros.read_s = time.monotonic() - t0
    if ros.study.n_trials > max_trials:
        raise CliError(f"{ros_dir}: its bags hold {ros.study.n_trials} trials, more than the "
                       f"headless study's --trials {max_trials}")
    for a in ALGS:
        d = os.path.join(ros_dir, "bags", a)
        ros.bag_bytes[a] = sum(os.path.getsize(os.path.join(d, f)) for f in os.listdir(d)
                               if os.path.isfile(os.path.join(d, f)))
    for n in notes:
        log(f"  note: {n}")
    log(f"  bags read: {ros.study.n_trials} trial(s) x 4 algorithms, "
        f"{len(ros.study.table['episode'])} episodes, "
        f"{sum(ros.bag_bytes.values()) / 1e6:.1f} MB in {ros.read_s:.1f} s")
    return sources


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
    ros_trials = positive_argument(args.ros_trials, "--ros-trials", trials)
    ab_trials = positive_argument(args.ablation_trials, "--ablation-trials", 5 if q else 30)
    levels = args.ablation_levels or ("first" if q else "all")
    seed_argument(args.seed)
    if ros_trials > trials:
        raise CliError(f"--ros-trials ({ros_trials}) must be at most --trials ({trials}): the "
                       f"headless study reruns the ROS 2 trials as the check")
    if args.skip_ros and (args.ros_dir or args.ros_trials is not None):
        raise CliError("--skip-ros runs no ROS 2: drop --ros-dir / --ros-trials")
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
    from ..analysis.bagstudy import compare_studies
    from ..analysis.claims import evaluate_claims
    from ..analysis.report import Reproduction, ablation_records, claims_records, report_markdown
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
        ros = run_ros(ros_dir, params, ros_trials, args.seed, args.ros_timeout,
                      batch=not args.ros_unbatched, layout=args.ros_layout)
        walls["ros"] = ros.wall_time_s
    elif ros is not None:
        log(f"step 1/5: reusing the ROS 2 run in {ros_dir}")
    else:
        log("step 1/5: no ROS 2 run (--skip-ros): the statistics come from the headless study")

    log(f"step 2/5: headless study, {trials} trials x 4 algorithms (the reference)")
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

    main_study, sources = study, []
    if ros is not None:
        log(f"step 3/5: reading the bags of {ros_dir} and comparing them with the headless "
            f"study episode by episode")
        sources = read_ros(ros, ros_dir, params, args.seed, trials)
        t0 = time.monotonic()
        ros.equivalence = compare_studies(ros.study, study)
        write_text(os.path.join(out, "equivalence.json"),
                   json.dumps(equivalence_record(ros.equivalence), indent=2))
        log(f"  equivalence: {ros.equivalence.summary()}")
        for line in ros.equivalence.lines(5):
            log(f"    {line}")
        main_study = ros.study
        ros.analysis_s = time.monotonic() - t0

    n_levels = sum(len(l) if levels == "all" else 2 for _p, _w, l in ABLATIONS)
    log(f"step 4/5: ablations, {n_levels} levels x {ab_trials} trials (headless)")
    t0 = time.monotonic()
    ab = run_ablations(params, ab_trials, args.seed, ABLATIONS,
                       baseline=study if ab_trials == trials else None,
                       all_levels=levels == "all", log=lambda s: log("  " + s))
    walls["ablations"] = time.monotonic() - t0

    n_cfg = len(X.configurations(design))
    log(f"step 4/5: explore {os.path.relpath(design_path)}, {n_cfg} configurations x "
        f"{ab_trials} trials (headless)")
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

    log("step 5/5: claims, figures, report "
        + ("(from the bags)" if ros is not None else "(from the headless study)"))
    t0 = time.monotonic()
    m = main_study.metrics()
    claims = evaluate_claims(m)
    headless_claims = evaluate_claims(study.metrics()) if main_study is not study else claims
    if ros is not None:
        from .analyze import run_analysis
        t1 = time.monotonic()
        # the iteration curves of the bags are the study figures (figures/study_*.png)
        analysis = run_analysis([], os.path.join(out, "ros_analysis"), sources=sources,
                                curves=False)
        ros.figures = [(f"ros_analysis/{name}", what) for name, what in analysis.figures]
        ros.analysis_s += time.monotonic() - t1
    t1 = time.monotonic()
    study_figs = F.study_figures(os.path.join(out, "figures"), main_study, ab)
    if ros is not None:
        ros.analysis_s += time.monotonic() - t1
        walls["bags"] = ros.read_s + ros.analysis_s
    walls["figures"] = time.monotonic() - t0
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
        versions=versions(), params=params, study=main_study, ablations=ab, metrics=m,
        claims=claims, headless=study, headless_claims=headless_claims, figures=study_figs,
        walls=walls, ros=ros, skip_ros=args.skip_ros, exploration=exploration,
        # the default run: its ROS 2 part, bags and wall time have targets (issue 13)
        default_run=(not q and (episodes, cap, trials, ros_trials, ab_trials) ==
                     (80, 2000, 30, 30, 30) and not args.ros_dir and not args.skip_ros),
        explore_design=os.path.relpath(design_path))
    write_text(os.path.join(out, "study", "claims.json"),
               json.dumps(claims_records(headless_claims), indent=2))
    write_text(os.path.join(out, "claims.json"), json.dumps(
        {"source": "bags" if ros is not None else "headless",
         "trials": main_study.n_trials, "claims": claims_records(claims)}, indent=2))
    write_text(os.path.join(out, "ablations.json"), json.dumps(ablation_records(ab), indent=2))
    write_text(os.path.join(out, "report.md"), report_markdown(rep))
    for c in claims:
        log(f"  claim {c['id']}: {c['verdict']}")
    if ros is not None and not ros.equivalence.equal:
        log("  warning: the ROS 2 run is NOT equivalent to the headless engine (see report.md)")
    log(f"report: {os.path.abspath(os.path.join(out, 'report.md'))} "
        f"({walls['total']:.0f} s)")
    print(os.path.join(out, "report.md"))
    return 0


def equivalence_record(eq) -> dict:
    """``equivalence.json``: the comparison of the bags with the headless study."""
    from ..results import _json_safe
    val = lambda x: _json_safe(x.item() if hasattr(x, "item") else x)
    return {"equal": eq.equal, "summary": eq.summary(), "episodes_compared": eq.episodes,
            "trials": eq.trials,
            "differences": [{"algorithm": a, "trial": t, "episode": e,
                             "columns": {c: {"ros": val(r), "headless": val(h)}
                                         for c, (r, h) in cols.items()}}
                            for a, t, e, cols in eq.differences],
            "missing": [{"algorithm": a, "trial": t, "episode": e, "where": w}
                        for a, t, e, w in eq.missing],
            "statistics": [{"algorithm": a, "trial": t, "statistic": n, "ros": val(r),
                            "headless": val(h)} for a, t, n, r, h in eq.stat_differences]}


def main(argv=None) -> int:
    return run_cli(report, argv, PROG)


if __name__ == "__main__":
    sys.exit(main())
