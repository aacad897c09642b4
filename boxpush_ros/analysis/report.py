"""``report.md``: the reproduction report's text, from values.

    rep = Reproduction(...)                 # the study, ablations, claims, ROS 2 run, figures
    text = report_markdown(rep)             # the Markdown of OUT/report.md

``cli/report.py`` runs the steps (ROS 2 run, study, ablations, figures) and passes what
they return here; nothing in this module runs anything, reads a file or parses text.
Claims and their verdict rules are :mod:`.claims`, figures :mod:`.figures`.
"""

from __future__ import annotations

import math
import shlex
from dataclasses import dataclass, field

import numpy as np

from ..core.params import ALGORITHMS as ALGS
from ..core.params import ModelParams
from .claims import CLAIMS, PAPER_FIGURES, evaluate_claims, rules_text
from .stats import format_ci, mean_ci
from .summary import SETTLING_DEFINITION

MARK = {"holds": "**holds**", "partly": "**partly**", "does not hold": "**does not hold**",
        "n/a": "n/a"}


@dataclass
class RosResult:
    """The recorded ROS 2 run (the study's trials, or ``--ros-trials`` of them, for each
    algorithm) as the report uses it."""
    run: dict                       # run.json of the experiment
    command: list                   # the experiment's command line
    wall_time_s: float              # with start-up and recording
    study: object = None            # analysis.ablation.Study read from its bags
    equivalence: object = None      # analysis.bagstudy.Equivalence with the headless study
    figures: list = field(default_factory=list)  # [(path relative to OUT, what)]
    bag_bytes: dict = field(default_factory=dict)   # algorithm -> bytes of its bag
    read_s: float = math.nan        # reading the bags into the study, seconds
    analysis_s: float = math.nan    # its claims, figures and bag figures, seconds
    reused: str | None = None       # the directory of an earlier run, when reused

    @property
    def trials(self) -> int:
        return self.study.n_trials if self.study is not None else 0

    @property
    def trials_per_tick(self) -> int:
        return int(self.run.get("trials_per_tick", 1) or 1)


@dataclass
class Reproduction:
    """Everything ``report.md`` says, as values."""
    mode: str                       # "quick" or "default"
    seed: int
    out: str
    ablation_trials: int
    started: str                    # UTC, "%Y-%m-%d %H:%M:%S"
    commit: str
    command: str                    # how the report was started
    machine: str                    # platform, CPUs, CPU model
    versions: dict
    params: ModelParams
    study: object                   # analysis.ablation.Study the statistics come from:
                                    # the bags' (ros.study) or, without ROS 2, the headless
    ablations: list                 # rows of analysis.ablation.run_ablations
    metrics: dict                   # study.metrics()
    claims: list                    # claims.evaluate_claims(metrics)
    figures: list                   # study figures [(path relative to OUT, what)]
    walls: dict                     # step -> seconds ("study", "ablations", "total", ...)
    headless: object = None         # the headless Study (the reference), when not `study`
    headless_claims: list = field(default_factory=list)   # its claims
    ros: RosResult | None = None
    skip_ros: bool = False          # --skip-ros: no ROS 2 run asked for
    default_run: bool = False       # the default run (issue 13's timing targets apply)
    exploration: object = None      # analysis.explore.Exploration of the explore step
    explore_dir: str = "explore"    # its outputs, relative to OUT
    explore_design: str = ""        # its design file


def claims_records(claims: list) -> list:
    """``study/claims.json``: the claims without their internal fields."""
    return [{k: c[k] for k in ("id", "claim", "source", "measured", "verdict")} |
            {"conditions": [[t, v] for t, v in c["conditions"]]} for c in claims]


def ablation_records(rows: list) -> list:
    """``ablations.json``: every level's verdicts and mean iterations (NaN as a string)."""
    from ..results import _json_safe
    return [{"parameter": r["parameter"], "level": r["level"], "default": r["default"],
             "trials": r["trials"], "wall_time_s": r["wall_time_s"],
             "verdicts": {str(c["id"]): c["verdict"] for c in r["claims"]},
             "mean_iterations_all": {a: _json_safe(float(np.nanmean(r["metrics"][a]["all"])))
                                     for a in ALGS}} for r in rows]


def _cond_text(conditions) -> str:
    sym = {True: "yes", False: "no", None: "?"}
    return "; ".join(f"{t}: {sym[v]}" for t, v in conditions)


def _fmt(v, digits=0):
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


# -- the claims under every reading -------------------------------------------------------

CLAIM_IDS = tuple(c[0] for c in CLAIMS)


def reading_verdicts(ablations: list, exploration=None) -> dict:
    """{claim id: [(parameter, [(level, verdict, is default)], counts)]}: every reading whose
    levels give the claim different verdicts, one reading changed at a time (everything
    else at its default): the ablation's levels, and the explore design's parameters not
    ablated (``counts``: {level: (configurations where it holds, configurations)} over
    the whole design, None for ablations)."""
    out = {cid: [] for cid in CLAIM_IDS}
    by_param = {}
    for r in ablations:
        by_param.setdefault(r["parameter"], []).append(r)
    for name, rows in by_param.items():
        for cid in CLAIM_IDS:
            lv = [(r["level"], next(c["verdict"] for c in r["claims"] if c["id"] == cid),
                   r["default"]) for r in rows]
            if len({v for _l, v, _d in lv}) > 1:
                out[cid].append((name, lv, None))
    if exploration is not None:
        from . import explore as X
        ex = exploration
        flips = {r["parameter"]: r["per_claim"] for r in X.main_effects(ex)}
        ver = ex.verdicts()
        for name in ex.design:
            if name in by_param:
                continue
            slice_ = X.one_factor(ex, name)
            d = X.default_level(ex, name)
            for cid in CLAIM_IDS:
                if not flips[name][cid]:
                    continue
                lv = [(level, slice_[level][cid], level == d) for level in ex.design[name]]
                counts = {}
                for level in ex.design[name]:
                    idx = [i for i, c in enumerate(ex.configs) if c[name] == level]
                    counts[level] = (sum(ver[i][cid] == "holds" for i in idx), len(idx))
                out[cid].append((name, lv, counts))
    return out


def reading_cell(readings: list) -> str:
    """One claims-table cell: the verdict under each level of each flipping reading."""
    if not readings:
        return "no reading tried changes it"
    parts = []
    for name, lv, counts in readings:
        levels = []
        for level, v, d in lv:
            extra = f", holds in {counts[level][0]}/{counts[level][1]} configurations" \
                if counts else ""
            levels.append(f"{level}{' (default)' if d else ''}: {v}{extra}")
        parts.append(f"`{name}` " + "; ".join(levels))
    return " / ".join(parts)


def where_claims_hold(claims: list, readings: dict, exploration=None) -> dict:
    """{claim id: 'under ...'}: the reading(s) under which each claim holds."""
    out = {}
    for c in claims:
        cid = c["id"]
        if c["verdict"] == "holds":
            out[cid] = "under our defaults"
            continue
        one = [f"{name}={level}" for name, lv, _c in readings.get(cid, [])
               for level, v, _d in lv if v == "holds"]
        if one:
            out[cid] = "under " + ", ".join(one) + " (one reading changed at a time)"
            continue
        if exploration is not None:
            from . import explore as X
            hits = X.holding_configs(exploration, cid)
            if hits:
                levels = X.non_default(exploration, hits[0])
                out[cid] = ("under " + (X.config_label(levels) or "the explored defaults")
                            + f" ({len(hits)} of {len(exploration.configs)} explored "
                              f"configurations)")
                continue
        out[cid] = "under no reading tried"
    return out


def closest_reading_lines(exploration) -> list:
    """The closest reading (most claims hold) beside the paper's figure-level numbers."""
    from . import explore as X
    ex = exploration
    i = X.closest(ex)[0]
    rows = evaluate_claims(ex.metrics[i])
    levels = X.non_default(ex, i)
    L = [f"The closest reading explored (the configuration under which the most claims hold; "
         f"{ex.n_trials} trials): **{X.config_label(levels) or 'the defaults'}**"
         f"{' (everything else at its default)' if levels else ''}. The paper reports one run "
         f"per algorithm; measured = mean [95% CI] over the trials.", "",
         "| # | the paper's figure-level numbers | measured under the closest reading | "
         "verdict there |", "|---|---|---|---|"]
    for c in rows:
        L.append(f"| {c['id']} | {PAPER_FIGURES[c['id']]} | {c['measured']} | "
                 f"{c['verdict']} |")
    return L


def explore_lines(exploration, explore_dir: str) -> list:
    """explore.md as a section of report.md (headings one level down, figure path)."""
    from . import explore as X
    md = X.markdown(exploration, figure=f"{explore_dir}/explore.png")
    return [("#" + line if line.startswith("## ") else line) for line in md[1:]]


def source_lines(rep: "Reproduction") -> list:
    """Where the statistics come from, and the equivalence check, as report lines."""
    ros, n = rep.ros, rep.study.n_trials
    if ros is None or ros.study is None:
        return [f"**Source of the statistics**: the headless study ({n} trials x 4 "
                f"algorithms, `study/`){': no ROS 2 run (`--skip-ros`)' if rep.skip_ros else ''}"
                f". The claims, figures and CIs below are the headless engine's.", ""]
    eq = ros.equivalence
    k = ros.trials_per_tick
    bags = f"{ros.reused}/bags" if ros.reused else "ros/bags"
    L = [f"**Source of the statistics**: the bags of the ROS 2 run (`{bags}/`, {n} trials "
         f"x 4 algorithms through the ROS 2 graph, "
         + (f"one trial-batched team per algorithm, K = {k} trials per tick"
            if k > 1 else "one team per algorithm, the trials one after another")
         + f"{', reused: not rerun by this report' if ros.reused else ''}); the claims table, "
           f"figures and CIs below are computed from the episodes and paths read back from "
           f"those bags. The headless engine reran the same trials as the check: "
           f"**{eq.summary()}**."]
    if not eq.equal:
        L += ["", "> **The ROS 2 results are not the reference.** The headless engine is "
              "(`study/`): every distributed run must equal it bit for bit, and this one "
              "does not, so the verdicts below (from the bags) are not the reproduction's "
              "result; the headless study's verdicts are in the last column of the claims "
              "table. What differs:", ">"] + [f"> * {x}" for x in eq.lines()]
    return L + [""]


def _mb(n: float) -> str:
    return f"{n / 1e6:.1f} MB"


def ros_lines(ros: RosResult, walls: dict) -> list:
    """'Exactly what was run': the ROS 2 run, its bags and the equivalence check."""
    per = ros.run.get("wall_time_per_algorithm_s", {})
    t = ros.study.table
    moves = {a: int(t["iterations"][t["algorithm"] == a].sum()) for a in ALGS}
    k = ros.trials_per_tick
    total = sum(ros.bag_bytes.values())
    layout = ros.run.get("layout")     # (run.json of runs before team layouts: none)
    L = [f"* ROS 2 run: {ros.run.get('mode')}"
         + (f" (team layout: {layout}, nodes/launch.py LAYOUTS)" if layout else "")
         + f", {ros.trials} trials x 4 algorithms, "
         + (f"one trial-batched team per algorithm (K = {k} trials per tick)" if k > 1 else
            "K = 1 teams (one trial after another)") + "; "
         + ", ".join(f"{a} {moves[a]} box moves in {per.get(a, math.nan):.0f} s" for a in ALGS)
         + f"; {ros.wall_time_s:.0f} s in total with start-up and recording"
         + (f" (reused from `{ros.reused}`, not rerun by this report)" if ros.reused else "")
         + ".",
         f"* ROS 2 command: `{' '.join(shlex.quote(c) for c in ros.command)}`",
         f"* Bags: {_mb(total)} in total (" + ", ".join(
             f"{a} {_mb(b)}" for a, b in ros.bag_bytes.items()) + "; MCAP, zstd chunks); "
         f"read into the episode table and path statistics in {ros.read_s:.1f} s, claims, "
         f"figures and bag figures from them in {ros.analysis_s:.1f} s.",
         f"* Equivalence with the headless engine: {ros.equivalence.summary()} "
         f"(`equivalence.json`)."]
    return L


# issue 13's targets for the default run (seconds): its ROS 2 part, reading and analysing
# its bags, and scripts/reproduce with set-up
TARGETS = {"ros": 300.0, "bags": 30.0, "reproduce": 600.0}


def timing_lines(walls: dict, ros, default_run: bool = False) -> list:
    """The wall times of the report's steps (seconds, this machine), and for the default
    run each against its target."""
    names = (("ros", "ROS 2 run"), ("study", "headless study"),
             ("bags", "reading and analysing the bags"), ("ablations", "ablations"),
             ("explore", "explore"), ("figures", "figures and report"))
    parts = [f"{label} {walls[k]:.0f} s" for k, label in names if k in walls]
    L = [f"* Wall time of this report: {walls['total']:.0f} s"
         + (f" ({walls['reproduce']:.0f} s for scripts/reproduce including set-up)"
            if walls.get("reproduce") else "")
         + (f": {', '.join(parts)}" if parts else "") + "."]
    if default_run:
        label = {"ros": "ROS 2 part", "bags": "reading and analysing the bags",
                 "reproduce": "scripts/reproduce including set-up"}
        got = [f"{label[k]} {walls[k]:.0f} s <= {t:.0f} s: "
               f"{'met' if walls[k] <= t else '**not met**'}"
               for k, t in TARGETS.items() if k in walls]
        if got:
            L.append("* Targets of the default run (issue 13): " + "; ".join(got) + ".")
    return L


def report_markdown(rep: Reproduction) -> str:
    """The Markdown of ``report.md``."""
    L = []
    params, study, claims, ros = rep.params, rep.study, rep.claims, rep.ros
    hs = rep.headless or study
    n = study.n_trials
    walls = rep.walls
    from_bags = ros is not None and ros.study is study
    # the headless verdicts beside the bags' when they may differ (not equivalent, or
    # fewer ROS 2 trials than the headless study)
    hl = rep.headless
    show_headless = from_bags and hl is not None and bool(rep.headless_claims) and (
        not ros.equivalence.equal or hl.n_trials != n)
    w = rep.metrics["_windows"]
    diag_lines, notes = diagnostics(rep.metrics, dict(w, cap=params.max_iterations))
    counts = {v: sum(1 for c in claims if c["verdict"] == v) for v in
              ("holds", "partly", "does not hold", "n/a")}
    L += ["# Reproduction report: multi-robot box pushing with Q-learning", "",
          "Rahimi, Gibb, Shen, La, *A Comparison of Various Approaches to Reinforcement "
          "Learning Algorithms for Multi-robot Box Pushing*: the paper's four algorithms "
          "(single-agent, multi-agent with separate Q-tables, with a shared Q-table, "
          "cooperative with frequent updates) on the paper's task, " +
          (f"{n} trials through the ROS 2 graph, recorded, with 95% confidence intervals "
           f"computed from the bags and the headless engine rerunning the same trials as the "
           f"check of equivalence, " if from_bags else
           f"headless over {n} trials with 95% confidence intervals, ") +
          "plus an ablation of every modelling choice the paper leaves open.", "",
          f"**Verdicts** ({rep.mode} run, {params.episodes} episodes, cap "
          f"{params.max_iterations}, {n} trials): " +
          ", ".join(f"{k} {v}" for k, v in counts.items() if v) + ". "
          "Nothing was tuned: the paper's parameters and our documented defaults "
          "(docs/MODEL.md), with the numbers as they came out.", ""] + source_lines(rep)
    readings = reading_verdicts(rep.ablations, rep.exploration)
    where = where_claims_hold(claims, readings, rep.exploration)
    L += ["**Where each claim holds**: " + "; ".join(f"claim {cid} {where[cid]}"
                                                   for cid in CLAIM_IDS) + ".", ""]
    if rep.mode == "quick":
        L += ["> This is a `--quick` smoke run (few episodes, trials and ablation levels); its "
              "verdicts say nothing about the paper. The reference run is "
              "`docs/reference/report.md`.", ""]
    source = "the ROS 2 bags" if from_bags else "the headless study"
    L += ["## The paper's claims", "",
          f"Measured = {source}, mean [95% CI] over {n} trials (per-trial values; "
          f"differences paired by trial). Iterations are box moves. Under each reading = "
          f"the claim's verdict at each level of every reading that changes it, one reading "
          f"changed at a time ({rep.ablation_trials}-trial headless studies: the ablation "
          f"below, and the explore design's other parameters with the whole design's counts); "
          f"the last column is the verdict under our defaults"
          + (f", from {source}; the column before it the headless study's "
             f"({hl.n_trials} trials), the reference" if show_headless else "") + ".", "",
          f"| # | claim (paper) | the paper's numbers | measured ({source}, {n} trials) | "
          "conditions | verdict under each reading | "
          + (f"headless study, {hl.n_trials} trials | " if show_headless else "") + "verdict |",
          "|---|---|---|---|---|---|---|" + ("---|" if show_headless else "")]
    h_verdict = {c["id"]: c["verdict"] for c in rep.headless_claims}
    for c in claims:
        hv = f"{h_verdict.get(c['id'], 'n/a')} | " if show_headless else ""
        L.append(f"| {c['id']} | {c['claim']} ({c['source']}) | {PAPER_FIGURES[c['id']]} | "
                 f"{c['measured']} | {_cond_text(c['conditions'])} | "
                 f"{reading_cell(readings[c['id']])} | {hv}{MARK[c['verdict']]} |")
    if rep.exploration is not None:
        L += ["", "### The closest reading beside the paper's figures", ""] + \
            closest_reading_lines(rep.exploration)
    L += ["", "### Verdict rules", ""] + [f"* {r}" for r in rules_text(w)] + \
         [f"* {SETTLING_DEFINITION}", ""]
    L += ["### Why: what the data shows", "",
          f"Per algorithm, mean [95% CI] over {n} trials (training episodes unless "
          f"'greedy'; displacement and cells from the {'recorded' if from_bags else 'simulated'} "
          f"poses, states from the {'recorded last Q-table snapshot' if from_bags else 'final Q-table'} "
          f"of each trial; {source}):", ""] + diag_lines + [""]
    L += [f"* {x}" for x in notes] + [""]
    L += [f"## Figures from {source} (mean and 95% CI over {n} trials)", ""]
    for f, what in rep.figures:
        L += [f"**{what}** (`{f}`)", "", f"![{what}]({f})", ""]
    if ros:
        L += ["## Paths and Q-tables from the ROS 2 bags (paper Figs. 3a-6a and 8; trial "
              f"{min(ros.study.table['trial'].tolist()) if ros.study is not None else 0})", ""]
        for f, what in ros.figures:
            L += [f"**{what}** (`{f}`)", "", f"![{what}]({f})", ""]
    L += ["## Ablation: which claims survive which choice", "",
          f"Each level is a {rep.ablation_trials}-trial headless study (same seeds as the "
          f"main study), everything else at its default; verdicts by the rules above. "
          f"`eval_learn` changes only the greedy evaluation episode, so its training verdicts "
          f"equal the default's.", ""] + ablation_table(rep.ablations) + [""] + \
        survival(rep.ablations) + [""]
    if rep.exploration is not None:
        L += ["## The claims over the space of readings (`explore`)", "",
              f"The files are in `{rep.explore_dir}/` (explore.csv, explore.md, explore.png, "
              f"explore_run.json).", ""] + explore_lines(rep.exploration, rep.explore_dir) + [""]
    # what was run
    defaults = ModelParams()
    changed = {k: val for k, val in params.to_dict().items() if getattr(defaults, k) != val}
    L += ["## Exactly what was run", "",
          f"* Command: `{rep.command}`",
          f"* Started {rep.started} (UTC), code {rep.commit}",
          f"* Machine: {rep.machine}",
          "* Versions: " + ", ".join(f"{k} {val}" for k, val in rep.versions.items()
                                     if k not in ("platform", "machine", "cpu_count")),
          f"* Parameters: the paper's values and our defaults (config/paper.yaml, "
          f"docs/MODEL.md)" + (f", changed: {changed}" if changed else "") +
          f"; all values in `study/run.json`" + (" and `ros/run.json`" if ros else "") + ".",
          f"* Seeds: base seed {rep.seed}; trial k uses (layout_seed, learning_seed) = "
          f"`trial_seeds({rep.seed}, k)` (numpy SeedSequence({rep.seed}, spawn_key=(k,))), "
          f"shared by all four algorithms (in the ROS 2 run and the headless study alike); "
          f"trial 0 = {hs.seeds[0]}.",
          f"* Headless study: {hs.n_trials} trials x 4 algorithms, {hs.env_steps} box moves, "
          f"{walls['study']:.1f} s"
          + (" (the statistics' source)" if not from_bags else
             " (the check of equivalence and the reference)") +
          f"; ablations: {len(rep.ablations)} levels x {rep.ablation_trials} trials, "
          f"{walls['ablations']:.1f} s."]
    if rep.exploration is not None:
        ex = rep.exploration
        L += [f"* Explore: {len(ex.configs)} configurations x {ex.n_trials} trials "
              f"(design: {', '.join(f'{k} {len(v)}' for k, v in ex.design.items())} levels), "
              f"{ex.record.get('engine', '?')}, {ex.record.get('units_run', '?')} "
              f"algorithm-studies computed, {walls.get('explore', math.nan):.1f} s; "
              f"`python -m boxpush_ros explore --design {rep.explore_design} --trials "
              f"{ex.n_trials} --seed {rep.seed} --episodes {params.episodes} --max-iterations "
              f"{params.max_iterations} --out {rep.out}/{rep.explore_dir}` reruns it (from its "
              f"cache)."]
    if ros:
        L += ros_lines(ros, walls)
    L += timing_lines(walls, ros, rep.default_run) + ["",
          
          "Rerun:", "", "```",
          f"scripts/reproduce{' --quick' if rep.mode == 'quick' else ''}",
          f"python -m boxpush_ros train --algorithm all --trials {hs.n_trials} --seed "
          f"{rep.seed} --episodes {params.episodes} --max-iterations {params.max_iterations}"
          f"   # the headless study's episode table",
          f"python -m boxpush_ros analyze {(ros.reused if ros and ros.reused else rep.out + '/ros')}"
          f" --out {rep.out}/ros_analysis"
          f"   # bag figures", "```", "",
          "## Files", "",
          "* `study/episodes.csv`, `study/run.json`, `study/claims.json` -- the headless "
          "study and its claims;" + (" `claims.json` -- the claims of the report (from the "
                                    "bags)" if from_bags else ""),
          "* `ablations.json` -- every ablation level's verdicts and numbers;"]
    if rep.exploration is not None:
        L += [f"* `{rep.explore_dir}/` -- the explore map (explore.csv, explore.md, explore.png, "
              f"explore_run.json, cache/);"]
    if ros:
        L += ["* `ros/bags/<algorithm>/` (MCAP), `ros/episodes.csv`, `ros/run.json`, `ros/logs/` "
              "-- the ROS 2 run; `equivalence.json` -- its episode-by-episode comparison "
              "with the headless study; `ros_analysis/` -- its bag figures, summary.md and "
              "summary.csv."]
    L.append("")
    return "\n".join(L)
