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
4. Figures (paper Figs. 3-8 from the bags; mean + 95% CI from the study), claims
   (:mod:`analysis.claims`), and OUT/report.md.
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
import shlex
import subprocess
import sys
import time
from datetime import datetime, timezone

import numpy as np

from .common import CliError, Parser, run_cli
from .progress import Progress

PROG = "report"
ALGS = ("single", "separate", "shared", "cooperative")
MARK = {"holds": "**holds**", "partly": "**partly**", "does not hold": "**does not hold**",
        "n/a": "n/a"}


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Reproduce the paper end to end (ROS 2 run, headless "
               "study, ablations) and write OUT/report.md.")
    p.add_argument("--out", metavar="DIR", help="output directory (default: runs/<UTC timestamp>)")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: 10 episodes, cap 500, 5 trials, one level per ablation")
    p.add_argument("--episodes", type=int, help="training episodes (default 80; quick 10)")
    p.add_argument("--max-iterations", type=int, help="iteration cap (default 2000; quick 500)")
    p.add_argument("--trials", type=int, help="trials of the study (default 30; quick 5)")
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
    p.add_argument("--ros-timeout", type=float, default=3600.0,
                   help="seconds allowed per algorithm in the ROS 2 run (default 3600)")
    return p


def log(msg: str) -> None:
    print(f"[reproduce] {msg}", file=sys.stderr, flush=True)


# -- 1. the ROS 2 run -------------------------------------------------------------------

def run_ros(out: str, episodes: int, max_iterations: int, seed: int, timeout: float) -> dict:
    cmd = [sys.executable, "-m", "boxpush_ros", "experiment", "--algorithm", "all",
           "--episodes", str(episodes), "--max-iterations", str(max_iterations),
           "--seeds", "1", "--seed", str(seed), "--record", "--timeout", str(timeout),
           "--out", out]
    log(f"step 1/4: the paper's protocol through ROS 2 ({episodes} episodes, cap "
        f"{max_iterations}, seed {seed}, all four algorithms one after another, recorded)")
    log("  $ " + " ".join(shlex.quote(c) for c in ["python", *cmd[1:]]))
    t0 = time.monotonic()
    # experiment reports its progress on stderr (a bar on a terminal, lines in a log)
    rc = subprocess.call(cmd, stdout=subprocess.DEVNULL)
    wall = time.monotonic() - t0
    if rc != 0:
        raise CliError(f"the ROS 2 run failed (experiment exit code {rc}); logs in {out}/logs")
    with open(os.path.join(out, "run.json")) as f:
        run = json.load(f)
    log(f"  ROS 2 run done in {wall:.0f} s")
    return {"wall_time_s": wall, "run": run, "command": ["python", *cmd[1:]]}


def ros_metrics(ros_dir: str, params):
    """(episode table, claims metrics incl. cells, bag runs) of the recorded ROS 2 run."""
    from ..analysis.bagdata import load_bag
    from ..analysis.claims import move_stats, path_cells, trial_metrics
    from ..results import read_episodes_csv

    table = read_episodes_csv(os.path.join(ros_dir, "episodes.csv"))
    cells, disp, still, runs = {}, {}, {}, {}
    for alg in ALGS:
        bag = os.path.join(ros_dir, "bags", alg)
        if not os.path.isdir(bag):
            continue
        run = load_bag(bag)
        runs[alg] = run
        n_train = run.train_episodes if run.train_episodes is not None else params.episodes
        paths = [p for (t, e), p in sorted(run.paths.items()) if e < n_train]
        cells[alg] = np.array([path_cells(paths)])
        d, s = move_stats(paths)
        disp[alg], still[alg] = np.array([d]), np.array([s])
    m = trial_metrics(table, explore=cells, extra={"displacement": disp, "still": still},
                      max_iterations=params.max_iterations)
    return table, m, runs


# -- figures of the study -------------------------------------------------------------

def study_figures(fig_dir: str, study, ablation_rows) -> list:
    from ..analysis import figures as F
    from ..analysis.stats import mean_ci
    from matplotlib.figure import Figure

    os.makedirs(fig_dir, exist_ok=True)
    out = []

    def put(fig, name, what):
        F.save(fig, os.path.join(fig_dir, name))
        out.append((f"{os.path.basename(fig_dir)}/{name}", what))

    t, cap = study.table, study.params.max_iterations
    put(F.comparison_figure(t, list(ALGS)), "study_comparison.png",
        f"mean iterations per episode with 95% CI bands, {study.n_trials} trials (Fig. 7 with "
        f"statistics)")
    for alg in ALGS:
        put(F.iterations_figure(t, alg, cap), f"study_iterations_{alg}.png",
            f"{alg}: every trial (thin) and the mean with its 95% CI (Figs. 3b-6b with statistics)")
    # exploration and movement
    fig = Figure(figsize=(10.0, 3.8), layout="constrained")
    for k, (attr, label) in enumerate((("cells", "distinct 20x20 cells visited\n(all training "
                                        "episodes)"),
                                       ("displacement", "mean box-centre displacement\nper move"),
                                       ("still", "share of moves that leave\nthe pose unchanged"))):
        ax = fig.add_subplot(1, 3, k + 1)
        d = getattr(study, attr)
        cis = [mean_ci(d[a]) for a in ALGS]
        ax.bar(range(4), [c[0] for c in cis], color=[F.ALGORITHM_COLORS[a] for a in ALGS],
               yerr=np.array([[c[0] - c[1] for c in cis], [c[2] - c[0] for c in cis]]),
               capsize=4)
        ax.set_xticks(range(4), ALGS, fontsize=8)
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"Exploration and movement, mean and 95% CI over {study.n_trials} trials",
                 fontsize=10)
    put(fig, "study_exploration.png", "claim 6 and the joint-move effect: cells visited, "
        "displacement per move, moves without effect (mean, 95% CI)")
    # ablation overview: mean iterations (all training episodes) per level
    if ablation_rows:
        fig = Figure(figsize=(11.0, 4.4), layout="constrained")
        ax = fig.add_subplot()
        labels = [f"{r['parameter']}={r['level']}" for r in ablation_rows]
        x = np.arange(len(labels))
        for j, alg in enumerate(ALGS):
            cis = [mean_ci(r["metrics"][alg]["all"]) for r in ablation_rows]
            ax.errorbar(x + (j - 1.5) * 0.18, [c[0] for c in cis],
                        yerr=np.array([[c[0] - c[1] for c in cis], [c[2] - c[0] for c in cis]]),
                        fmt="o", ms=4, capsize=2, color=F.ALGORITHM_COLORS[alg], label=alg)
        ax.set_xticks(x, labels, rotation=35, ha="right", fontsize=8)
        ax.set_ylabel("mean iterations per training episode")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, ncols=4)
        ax.set_title("Ablations: mean iterations over all training episodes (95% CI)", fontsize=10)
        put(fig, "ablation_iterations.png", "mean iterations per algorithm at each ablation level")
    return out


# -- report.md ------------------------------------------------------------------------

def _cond_text(conditions) -> str:
    sym = {True: "yes", False: "no", None: "?"}
    return "; ".join(f"{t}: {sym[v]}" for t, v in conditions)


def _fmt(v, digits=0):
    from ..analysis.stats import format_ci, mean_ci
    return format_ci(*mean_ci(v), digits=digits)


def diagnostics(m: dict, w: dict) -> tuple[list, list]:
    """(markdown table lines, notes) explaining the numbers -- only what the data shows."""
    lines = ["| algorithm | first | last | all | settling episode | early peak | capped | "
             "collisions / episode | displacement / move | no-effect moves | cells | "
             "states / Q-table | greedy reaches goal | greedy collisions |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for a in ALGS:
        d = m[a]
        lines.append(f"| {a} | {_fmt(d['first'])} | {_fmt(d['last'])} | {_fmt(d['all'])} | "
                     f"{_fmt(d['settle'], 1)} | {_fmt(d['peak_early'])} | "
                     f"{_fmt(100 * d['capped'], 1)}% | {_fmt(d['collisions'], 1)} | "
                     f"{_fmt(d['displacement'], 2)} | {_fmt(100 * d['still'], 1)}% | "
                     f"{_fmt(d['cells'])} | {_fmt(d['states'])} | "
                     f"{_fmt(100 * d['eval_reached'])}% | {_fmt(d['eval_collisions'])} |")
    notes = []
    mean = lambda a, k: float(np.nanmean(m[a][k]))
    sd = mean("single", "displacement")
    td = {a: mean(a, "displacement") for a in ("separate", "shared", "cooperative")}
    shorter = [a for a, v in td.items() if v < sd]
    notes.append(
        f"Joint move: the box centre moves {sd:.2f} per move on average with the single robot, "
        + ", ".join(f"{a} {v:.2f}" for a, v in td.items())
        + " (rotations and blocked moves move it 0). "
        + (f"The {', '.join(shorter)} team{'s' if len(shorter) > 1 else ''} move{'' if len(shorter) > 1 else 's'} "
           f"the box less per iteration: with combine=mean a joint move is the mean of the three "
           f"robots' action vectors, so disagreeing robots shrink it (opposite pushes cancel, one "
           f"push with two rotations gives l/3), so more iterations are needed per distance and "
           f"less of the arena is covered per episode (claims 5 and 6; see the combine=sum rows "
           f"of the ablation)." if shorter else "No team moves the box less per iteration than "
           f"the single robot."))
    w_s = w["settle_max"]
    settled = {a: float(np.mean(m[a]["settle"] <= w_s)) for a in ALGS}
    notes.append(
        f"Learning curves: the paper's epsilon = {0.3} is constant, so about 30% of the actions "
        f"stay random in every episode. Last-window means: "
        + ", ".join(f"{a} {mean(a, 'last'):.0f}" for a in ALGS)
        + f" iterations (a straight push is about 104 moves with l = 10). Share of trials "
          f"settled by episode {w_s}: "
        + ", ".join(f"{a} {100 * v:.0f}%" for a, v in settled.items())
        + " (see the epsilon_schedule=linear rows of the ablation).")
    drop = {a: mean(a, "first") - mean(a, "last") for a in ALGS}
    most = max(drop, key=drop.get)
    cap_min = min(ALGS, key=lambda a: mean(a, "capped"))
    notes.append(
        f"Cooperative acts one robot per iteration (turn-taking), so an iteration is one robot's "
        f"move. First-window means: " + ", ".join(f"{a} {mean(a, 'first'):.0f}" for a in ALGS)
        + f"; improvement first - last: " + ", ".join(f"{a} {v:.0f}" for a, v in drop.items())
        + f" (largest: {most}); capped episodes: "
        + ", ".join(f"{a} {100 * mean(a, 'capped'):.1f}%" for a in ALGS)
        + f" (fewest: {cap_min}).")
    fails = {a: ~(m[a]["eval_reached"] > 0) for a in ALGS}
    cap = w.get("cap")
    trapped = {}
    for a in ALGS:
        f = fails[a]
        if f.any() and cap:
            trapped[a] = f"{int((m[a]['eval_collisions'][f] >= cap / 2).sum())}/{int(f.sum())}"
    notes.append(
        "Greedy evaluation (epsilon = 0, no learning, the 'final selected path' of Figs. 3a-6a): "
        "reaches the goal in " + ", ".join(f"{a} {100 * mean(a, 'eval_reached'):.0f}%" for a in ALGS)
        + " of the trials"
        + (("; failed evaluations with at least half the cap in collisions: "
            + ", ".join(f"{a} {v}" for a, v in trapped.items())
            + " -- a greedy policy that collides repeats the blocked action (a blocked move "
              "changes neither the state nor, without learning, Q): a collision trap; see the "
              "eval_learn=true rows of the ablation.") if trapped else "."))
    return lines, notes


def ablation_table(rows) -> list:
    lines = ["| parameter | level | claim 1 | claim 2 | claim 3 | claim 4 | claim 5 | claim 6 | "
             "mean iterations, all training episodes: single / separate / shared / cooperative | "
             "greedy reaches goal: single / separate / shared / cooperative |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        v = {c["id"]: c["verdict"] for c in r["claims"]}
        m = r["metrics"]
        its = " / ".join(f"{np.nanmean(m[a]['all']):.0f}" for a in ALGS)
        ev = " / ".join(f"{100 * np.nanmean(m[a]['eval_reached']):.0f}%" for a in ALGS)
        lvl = f"{r['level']}{' (default)' if r['default'] else ''}"
        lines.append(f"| `{r['parameter']}` | {lvl} | " + " | ".join(v.get(k, "?") for k in
                                                                       range(1, 7))
                     + f" | {its} | {ev} |")
    return lines


def survival(rows) -> list:
    """Per claim: the levels under which it holds / partly holds."""
    out = []
    for cid in range(1, 7):
        holds = [f"{r['parameter']}={r['level']}" for r in rows
                 if any(c["id"] == cid and c["verdict"] == "holds" for c in r["claims"])]
        part = [f"{r['parameter']}={r['level']}" for r in rows
                if any(c["id"] == cid and c["verdict"] == "partly" for c in r["claims"])]
        out.append(f"* Claim {cid}: holds under {', '.join(holds) if holds else 'no level'}; "
                   f"partly under {', '.join(part) if part else 'no level'}.")
    return out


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


def write_report(path, *, cfg, params, claims, ros, study, ablation_rows, ros_figs, study_figs,
                 walls, reproduce_cmd, rules, diag_lines, notes, equivalence) -> None:
    from ..analysis.report import SETTLING_DEFINITION, write_text
    from ..core.params import ModelParams
    from ..results import versions

    L = []
    n = study.n_trials
    counts = {v: sum(1 for c in claims if c["verdict"] == v) for v in
              ("holds", "partly", "does not hold", "n/a")}
    L += ["# Reproduction report: multi-robot box pushing with Q-learning", "",
          "Rahimi, Gibb, Shen, La, *A Comparison of Various Approaches to Reinforcement "
          "Learning Algorithms for Multi-robot Box Pushing*: the paper's four algorithms "
          "(single-agent, multi-agent with separate Q-tables, with a shared Q-table, "
          "cooperative with frequent updates) on the paper's task, " +
          ("through the ROS 2 graph (one trial, as in the paper) and " if ros else "") +
          f"headless over {n} trials with 95% confidence intervals, plus an ablation of every "
          "modelling choice the paper leaves open.", "",
          f"**Verdicts** ({cfg['mode']} run, {params.episodes} episodes, cap "
          f"{params.max_iterations}, {n} trials): " +
          ", ".join(f"{k} {v}" for k, v in counts.items() if v) + ". "
          "Nothing was tuned: the paper's parameters and our documented defaults "
          "(docs/MODEL.md), with the numbers as they came out.", ""]
    if cfg["mode"] == "quick":
        L += ["> This is a `--quick` smoke run (few episodes, trials and ablation levels); its "
              "verdicts say nothing about the paper. The reference run is "
              "`docs/reference/report.md`.", ""]
    L += ["## The paper's claims", "",
          f"Measured = the headless study, mean [95% CI] over {n} trials (per-trial values; "
          f"differences paired by trial). ROS 2 run = the one recorded trial (seed "
          f"{cfg['seed']}, trial 0), point values. Iterations are box moves.", "",
          "| # | claim (paper) | measured (study) | ROS 2 run, trial 0 | conditions | verdict |",
          "|---|---|---|---|---|---|"]
    for c in claims:
        rv = ros["points"].get(c["id"], "") if ros else "not run"
        L.append(f"| {c['id']} | {c['claim']} ({c['source']}) | {c['measured']} | {rv} | "
                 f"{_cond_text(c['conditions'])} | {MARK[c['verdict']]} |")
    L += ["", "### Verdict rules", ""] + [f"* {r}" for r in rules] + \
         [f"* {SETTLING_DEFINITION}", ""]
    L += ["### Why: what the data shows", "",
          f"Per algorithm, mean [95% CI] over {n} trials (training episodes unless "
          f"'greedy'; displacement and cells from the recorded poses):", ""] + diag_lines + [""]
    L += [f"* {x}" for x in notes] + [""]
    if ros:
        L += ["## Figures from the ROS 2 bags (paper Figs. 3-8, one trial)", ""]
        for f, what in ros_figs:
            L += [f"**{what}** (`{f}`)", "", f"![{what}]({f})", ""]
    L += ["## Figures from the study (mean and 95% CI)", ""]
    for f, what in study_figs:
        L += [f"**{what}** (`{f}`)", "", f"![{what}]({f})", ""]
    L += ["## Ablation: which claims survive which choice", "",
          f"Each level is a {cfg['ablation_trials']}-trial headless study (same seeds as the "
          f"main study), everything else at its default; verdicts by the rules above. "
          f"`eval_learn` changes only the greedy evaluation episode, so its training verdicts "
          f"equal the default's.", ""] + ablation_table(ablation_rows) + [""] + \
        survival(ablation_rows) + [""]
    # what was run
    v = versions()
    try:
        import rclpy  # noqa: F401
        v = versions()
    except ImportError:
        pass
    defaults = ModelParams()
    changed = {k: val for k, val in params.to_dict().items() if getattr(defaults, k) != val}
    L += ["## Exactly what was run", "",
          f"* Command: `{reproduce_cmd}`",
          f"* Started {cfg['started']} (UTC), code {cfg['commit']}",
          f"* Machine: {platform.platform()}, {os.cpu_count()} "
          f"CPU(s), {cpu_model()}",
          "* Versions: " + ", ".join(f"{k} {val}" for k, val in v.items()
                                     if k not in ("platform", "machine", "cpu_count")),
          f"* Parameters: the paper's values and our defaults (config/paper.yaml, "
          f"docs/MODEL.md)" + (f", changed: {changed}" if changed else "") +
          f"; all values in `study/run.json`" + (" and `ros/run.json`" if ros else "") + ".",
          f"* Seeds: base seed {cfg['seed']}; trial k uses (layout_seed, learning_seed) = "
          f"`trial_seeds({cfg['seed']}, k)` (numpy SeedSequence({cfg['seed']}, spawn_key=(k,))), "
          f"shared by all four algorithms; trial 0 = "
          f"{study.seeds[0]}" + (", the trial of the ROS 2 run" if ros else "") + ".",
          f"* Study: {n} trials x 4 algorithms, {study.env_steps} box moves, "
          f"{walls['study']:.1f} s; ablations: {len(ablation_rows)} levels x "
          f"{cfg['ablation_trials']} trials, {walls['ablations']:.1f} s."]
    if ros:
        per = ros["run"].get("wall_time_per_algorithm_s", {})
        moves = {a: int(ros["table"]["iterations"][ros["table"]["algorithm"] == a].sum())
                 for a in ALGS}
        L += [f"* ROS 2 run: {ros['run'].get('mode')}, "
              + ", ".join(f"{a} {moves[a]} box moves in {per.get(a, math.nan):.0f} s" for a in ALGS)
              + f"; {ros['wall_time_s']:.0f} s in total with start-up and recording. "
              f"Equivalence with the headless engine: {equivalence}."
              + (f" (Reused from `{ros['reused']}`, not rerun by this report.)"
                 if ros.get("reused") else ""),
              f"* ROS 2 command: `{' '.join(shlex.quote(c) for c in ros['command'])}`"]
    L += [f"* Wall time of this report: {walls['total']:.0f} s"
          + (f" ({walls['reproduce']:.0f} s for scripts/reproduce including set-up)"
             if walls.get("reproduce") else ""), "",
          "Rerun:", "", "```",
          f"scripts/reproduce{' --quick' if cfg['mode'] == 'quick' else ''}",
          f"python -m boxpush_ros train --algorithm all --seeds {n} --seed {cfg['seed']} "
          f"--episodes {params.episodes} --max-iterations {params.max_iterations}"
          f"   # the study's episode table",
          f"python -m boxpush_ros analyze {cfg['out']}/ros --out {cfg['out']}/ros_analysis"
          f"   # bag figures", "```", "",
          "## Files", "",
          "* `study/episodes.csv`, `study/run.json`, `study/claims.json` -- the study;",
          "* `ablations.json` -- every ablation level's verdicts and numbers;"]
    if ros:
        L += ["* `ros/bags/<algorithm>/` (MCAP), `ros/episodes.csv`, `ros/run.json`, `ros/logs/` "
              "-- the ROS 2 run; `ros_analysis/` -- its figures, summary.md and summary.csv."]
    L.append("")
    write_text(path, "\n".join(L))


# -- main -------------------------------------------------------------------------------

def report(argv=None) -> int:
    args = build_parser().parse_args(argv)
    q = args.quick
    episodes = args.episodes or (10 if q else 80)
    cap = args.max_iterations or (500 if q else 2000)
    trials = args.trials or (5 if q else 30)
    ab_trials = args.ablation_trials or (5 if q else 30)
    levels = args.ablation_levels or ("first" if q else "all")
    if min(episodes, cap, trials, ab_trials) < 1 or args.seed < 0:
        raise CliError("--episodes, --max-iterations, --trials, --ablation-trials must be >= 1 "
                       "and --seed >= 0")
    t_start = time.monotonic()
    started = datetime.now(timezone.utc)
    out = args.out or os.path.join("runs", started.strftime("%Y%m%dT%H%M%SZ"))
    if os.path.exists(os.path.join(out, "report.md")):
        raise CliError(f"'{out}/report.md' exists; choose another --out")
    os.makedirs(out, exist_ok=True)

    from ..analysis.ablation import ABLATIONS, run_ablations, run_study
    from ..analysis.claims import evaluate_claims, point_values, rules_text
    from ..analysis.report import write_text
    from ..core.params import ModelParams
    from ..results import _json_safe, write_episodes_csv, write_run_json

    params = ModelParams().with_overrides({"episodes": str(episodes),
                                           "max_iterations": str(cap)})
    walls = {}
    ros = None
    ros_dir = os.path.join(out, "ros")
    if args.ros_dir:
        ros_dir = args.ros_dir
        with open(os.path.join(ros_dir, "run.json")) as f:
            run = json.load(f)
        pr = run.get("parameters", {})
        if int(pr.get("episodes", -1)) != episodes or int(pr.get("max_iterations", -1)) != cap:
            raise CliError(f"--ros-dir {ros_dir}: episodes/max_iterations differ from this report")
        ros = {"wall_time_s": float(run.get("wall_time_s", math.nan)), "run": run,
               "command": ["python", "-m", "boxpush_ros", *run.get("command", [])],
               "reused": ros_dir}
        log(f"step 1/4: reusing the ROS 2 run in {ros_dir}")
    elif not args.skip_ros:
        ros = run_ros(ros_dir, episodes, cap, args.seed, args.ros_timeout)
        walls["ros"] = ros["wall_time_s"]

    log(f"step 2/4: headless study, {trials} trials x 4 algorithms")
    t0 = time.monotonic()
    with Progress("[reproduce]   study", unit="trials", delay=0.0) as progress:
        study = run_study(params, trials, args.seed, progress=progress)
    walls["study"] = time.monotonic() - t0
    os.makedirs(os.path.join(out, "study"), exist_ok=True)
    write_episodes_csv(os.path.join(out, "study", "episodes.csv"), study.table)
    write_run_json(os.path.join(out, "study", "run.json"), params,
                   command=["report", *(argv if argv is not None else sys.argv[1:])],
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

    log("step 4/4: analysis, figures, report")
    m = study.metrics()
    claims = evaluate_claims(m)
    ros_figs, equivalence = [], "not checked"
    if ros:
        from .analyze import main as analyze_main
        rc = analyze_main([ros_dir, "--out", os.path.join(out, "ros_analysis"),
                           "--quiet"])
        if rc:
            raise CliError(f"analyze of the bags failed (exit {rc})")
        with open(os.path.join(out, "ros_analysis", "summary.md")) as f:
            figs = re.findall(r"^\* \[([^\]]+)\]\([^)]+\) — (.*)$", f.read(), re.M)
        ros_figs = [(f"ros_analysis/{name}", what) for name, what in figs]
        table, rm, _runs = ros_metrics(ros_dir, params)
        ros.update(table=table, points=point_values(rm))
        equivalence = equivalence_text(table, study.table)
    study_figs = study_figures(os.path.join(out, "figures"), study, ab)
    d_lines, notes = diagnostics(m, dict(m["_windows"], cap=params.max_iterations))
    walls["total"] = time.monotonic() - t_start
    t_rep = os.environ.get("BOXPUSH_REPRODUCE_T0")
    if t_rep:
        try:
            walls["reproduce"] = time.time() - float(t_rep)
        except ValueError:
            pass
    cfg = {"mode": "quick" if q else "default", "seed": args.seed, "out": out,
           "ablation_trials": ab_trials, "started": started.strftime("%Y-%m-%d %H:%M:%S"),
           "commit": git_commit(os.path.dirname(os.path.dirname(os.path.dirname(
               os.path.abspath(__file__)))))}
    cmd = os.environ.get("BOXPUSH_REPRODUCE_CMD") or \
        "python -m boxpush_ros report " + " ".join(shlex.quote(a) for a in
                                                  (argv if argv is not None else sys.argv[1:]))
    with open(os.path.join(out, "study", "claims.json"), "w") as f:
        json.dump([{k: c[k] for k in ("id", "claim", "source", "measured", "verdict")} |
                   {"conditions": [[t, v] for t, v in c["conditions"]]} for c in claims], f,
                  indent=2)
    with open(os.path.join(out, "ablations.json"), "w") as f:
        json.dump([{"parameter": r["parameter"], "level": r["level"], "default": r["default"],
                    "trials": r["trials"], "wall_time_s": r["wall_time_s"],
                    "verdicts": {str(c["id"]): c["verdict"] for c in r["claims"]},
                    "mean_iterations_all": {a: _json_safe(float(np.nanmean(r["metrics"][a]["all"])))
                                            for a in ALGS}} for r in ab], f, indent=2)
    write_report(os.path.join(out, "report.md"), cfg=cfg, params=params, claims=claims, ros=ros,
                 study=study, ablation_rows=ab, ros_figs=ros_figs, study_figs=study_figs,
                 walls=walls, reproduce_cmd=cmd, rules=rules_text(m["_windows"]),
                 diag_lines=d_lines, notes=notes, equivalence=equivalence)
    for c in claims:
        log(f"  claim {c['id']}: {c['verdict']}")
    log(f"report: {os.path.abspath(os.path.join(out, 'report.md'))} "
        f"({walls['total']:.0f} s)")
    print(os.path.join(out, "report.md"))
    return 0


def equivalence_text(ros_table: dict, study_table: dict) -> str:
    """Does the ROS 2 run equal the headless study's trial 0, episode by episode?"""
    bad = []
    for alg in ALGS:
        r = ros_table["algorithm"] == alg
        s = (study_table["algorithm"] == alg) & (study_table["trial"] == 0)
        a = ros_table["iterations"][r][np.argsort(ros_table["episode"][r], kind="stable")]
        b = study_table["iterations"][s][np.argsort(study_table["episode"][s], kind="stable")]
        if a.shape != b.shape or not np.array_equal(a, b):
            bad.append(alg)
    if bad:
        return f"the ROS 2 episodes differ from headless trial 0 for {', '.join(bad)}"
    return ("every episode's iteration count of all four ROS 2 runs equals the headless "
            "study's trial 0")


def main(argv=None) -> int:
    return run_cli(report, argv, PROG)


if __name__ == "__main__":
    sys.exit(main())
