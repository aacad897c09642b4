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
from .claims import (CLAIMS, PAPER_FIGURES, evaluate_claims, move_stats, path_cells,
                     point_values, rules_text, trial_metrics)
from .stats import format_ci, mean_ci
from .summary import SETTLING_DEFINITION

MARK = {"holds": "**holds**", "partly": "**partly**", "does not hold": "**does not hold**",
        "n/a": "n/a"}


@dataclass
class RosResult:
    """The recorded ROS 2 run (one trial per algorithm) as the report uses it."""
    run: dict                       # run.json of the experiment
    command: list                   # the experiment's command line
    wall_time_s: float              # with start-up and recording
    table: dict | None = None       # its episode table
    points: dict = field(default_factory=dict)   # claim id -> point values (trial 0)
    figures: list = field(default_factory=list)  # [(path relative to OUT, what)]
    equivalence: str = "not checked"
    reused: str | None = None       # the directory of an earlier run, when reused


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
    study: object                   # analysis.ablation.Study
    ablations: list                 # rows of analysis.ablation.run_ablations
    metrics: dict                   # study.metrics()
    claims: list                    # claims.evaluate_claims(metrics)
    figures: list                   # study figures [(path relative to OUT, what)]
    walls: dict                     # step -> seconds ("study", "ablations", "total", ...)
    ros: RosResult | None = None
    exploration: object = None      # analysis.explore.Exploration of the explore step
    explore_dir: str = "explore"    # its outputs, relative to OUT
    explore_design: str = ""        # its design file


def ros_metrics(table: dict, runs: dict, params: ModelParams) -> dict:
    """Claims metrics (incl. cells and movement from the recorded paths) of the ROS 2 run:
    ``table`` its episode table, ``runs`` algorithm -> bag data."""
    cells, disp, still = {}, {}, {}
    for alg in ALGS:
        run = runs.get(alg)
        if run is None:
            continue
        n_train = run.train_episodes if run.train_episodes is not None else params.episodes
        paths = [p for (t, e), p in sorted(run.paths.items()) if e < n_train]
        cells[alg] = np.array([path_cells(paths)])
        d, s = move_stats(paths)
        disp[alg], still[alg] = np.array([d]), np.array([s])
    return trial_metrics(table, explore=cells, extra={"displacement": disp, "still": still},
                         max_iterations=params.max_iterations)


def ros_points(table: dict, runs: dict, params: ModelParams) -> dict:
    """Claim id -> the ROS 2 run's point values (its one trial)."""
    return point_values(ros_metrics(table, runs, params))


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


def report_markdown(rep: Reproduction) -> str:
    """The Markdown of ``report.md``."""
    L = []
    params, study, claims, ros = rep.params, rep.study, rep.claims, rep.ros
    n = study.n_trials
    walls = rep.walls
    w = rep.metrics["_windows"]
    diag_lines, notes = diagnostics(rep.metrics, dict(w, cap=params.max_iterations))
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
          f"**Verdicts** ({rep.mode} run, {params.episodes} episodes, cap "
          f"{params.max_iterations}, {n} trials): " +
          ", ".join(f"{k} {v}" for k, v in counts.items() if v) + ". "
          "Nothing was tuned: the paper's parameters and our documented defaults "
          "(docs/MODEL.md), with the numbers as they came out.", ""]
    readings = reading_verdicts(rep.ablations, rep.exploration)
    where = where_claims_hold(claims, readings, rep.exploration)
    L += ["**Where each claim holds**: " + "; ".join(f"claim {cid} {where[cid]}"
                                                   for cid in CLAIM_IDS) + ".", ""]
    if rep.mode == "quick":
        L += ["> This is a `--quick` smoke run (few episodes, trials and ablation levels); its "
              "verdicts say nothing about the paper. The reference run is "
              "`docs/reference/report.md`.", ""]
    L += ["## The paper's claims", "",
          f"Measured = the headless study, mean [95% CI] over {n} trials (per-trial values; "
          f"differences paired by trial). ROS 2 run = the one recorded trial (seed "
          f"{rep.seed}, trial 0), point values. Iterations are box moves. Under each reading = "
          f"the claim's verdict at each level of every reading that changes it, one reading "
          f"changed at a time ({rep.ablation_trials}-trial studies: the ablation below, and "
          f"the explore design's other parameters with the whole design's counts); the last "
          f"column is the verdict under our defaults.", "",
          "| # | claim (paper) | the paper's numbers | measured (study) | ROS 2 run, trial 0 | "
          "conditions | verdict under each reading | verdict |",
          "|---|---|---|---|---|---|---|---|"]
    for c in claims:
        rv = ros.points.get(c["id"], "") if ros else "not run"
        L.append(f"| {c['id']} | {c['claim']} ({c['source']}) | {PAPER_FIGURES[c['id']]} | "
                 f"{c['measured']} | {rv} | {_cond_text(c['conditions'])} | "
                 f"{reading_cell(readings[c['id']])} | {MARK[c['verdict']]} |")
    if rep.exploration is not None:
        L += ["", "### The closest reading beside the paper's figures", ""] + \
            closest_reading_lines(rep.exploration)
    L += ["", "### Verdict rules", ""] + [f"* {r}" for r in rules_text(w)] + \
         [f"* {SETTLING_DEFINITION}", ""]
    L += ["### Why: what the data shows", "",
          f"Per algorithm, mean [95% CI] over {n} trials (training episodes unless "
          f"'greedy'; displacement and cells from the recorded poses):", ""] + diag_lines + [""]
    L += [f"* {x}" for x in notes] + [""]
    if ros:
        L += ["## Figures from the ROS 2 bags (paper Figs. 3-8, one trial)", ""]
        for f, what in ros.figures:
            L += [f"**{what}** (`{f}`)", "", f"![{what}]({f})", ""]
    L += ["## Figures from the study (mean and 95% CI)", ""]
    for f, what in rep.figures:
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
          f"shared by all four algorithms; trial 0 = "
          f"{study.seeds[0]}" + (", the trial of the ROS 2 run" if ros else "") + ".",
          f"* Study: {n} trials x 4 algorithms, {study.env_steps} box moves, "
          f"{walls['study']:.1f} s; ablations: {len(rep.ablations)} levels x "
          f"{rep.ablation_trials} trials, {walls['ablations']:.1f} s."]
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
        per = ros.run.get("wall_time_per_algorithm_s", {})
        moves = {a: int(ros.table["iterations"][ros.table["algorithm"] == a].sum())
                 for a in ALGS}
        L += [f"* ROS 2 run: {ros.run.get('mode')}, "
              + ", ".join(f"{a} {moves[a]} box moves in {per.get(a, math.nan):.0f} s" for a in ALGS)
              + f"; {ros.wall_time_s:.0f} s in total with start-up and recording. "
              f"Equivalence with the headless engine: {ros.equivalence}."
              + (f" (Reused from `{ros.reused}`, not rerun by this report.)"
                 if ros.reused else ""),
              f"* ROS 2 command: `{' '.join(shlex.quote(c) for c in ros.command)}`"]
    L += [f"* Wall time of this report: {walls['total']:.0f} s"
          + (f" ({walls['reproduce']:.0f} s for scripts/reproduce including set-up)"
             if walls.get("reproduce") else ""), "",
          "Rerun:", "", "```",
          f"scripts/reproduce{' --quick' if rep.mode == 'quick' else ''}",
          f"python -m boxpush_ros train --algorithm all --trials {n} --seed {rep.seed} "
          f"--episodes {params.episodes} --max-iterations {params.max_iterations}"
          f"   # the study's episode table",
          f"python -m boxpush_ros analyze {rep.out}/ros --out {rep.out}/ros_analysis"
          f"   # bag figures", "```", "",
          "## Files", "",
          "* `study/episodes.csv`, `study/run.json`, `study/claims.json` -- the study;",
          "* `ablations.json` -- every ablation level's verdicts and numbers;"]
    if rep.exploration is not None:
        L += [f"* `{rep.explore_dir}/` -- the explore map (explore.csv, explore.md, explore.png, "
              f"explore_run.json, cache/);"]
    if ros:
        L += ["* `ros/bags/<algorithm>/` (MCAP), `ros/episodes.csv`, `ros/run.json`, `ros/logs/` "
              "-- the ROS 2 run; `ros_analysis/` -- its figures, summary.md and summary.csv."]
    L.append("")
    return "\n".join(L)
