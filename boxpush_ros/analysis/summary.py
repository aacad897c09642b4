"""Per-algorithm summary of an episode table: the numbers every front-end prints, and
``analyze``'s ``summary.csv`` / ``summary.md``.

Trial-level statistics: each trial contributes one value (e.g. its mean iterations
over the last 20 training episodes) and the interval is a 95% t-interval over trials.
Numbers:

* mean iterations over the first 10 and the last 20 training episodes;
* settling episode (:func:`settling_episode`);
* share of capped episodes (iterations = max_iterations), collisions per episode;
* greedy evaluation episode: iterations and the share of trials reaching the goal.
"""

from __future__ import annotations

import csv
import math

import numpy as np

from ..core.params import ALGORITHMS
from ..util import atomic_open
from .stats import format_ci, mean_ci

FIRST_WINDOW = 10
LAST_WINDOW = 20


def per_trial_matrix(table: dict, algorithm: str, column: str = "iterations",
                     phase: str = "train") -> np.ndarray:
    """(trials, episodes) matrix of ``column`` for one algorithm and phase."""
    sel = (table["algorithm"] == algorithm) & (table["phase"] == phase)
    trials = np.unique(table["trial"][sel])
    rows = []
    for t in trials:
        m = sel & (table["trial"] == t)
        order = np.argsort(table["episode"][m], kind="stable")
        rows.append(np.asarray(table[column][m], dtype=np.float64)[order])
    if not rows:
        return np.zeros((0, 0))
    width = min(len(r) for r in rows)
    return np.array([r[:width] for r in rows])


def algorithms_in(table: dict) -> list:
    present = set(table["algorithm"].tolist())
    return [a for a in ALGORITHMS if a in present] + sorted(present - set(ALGORITHMS))


def summarize(table: dict, max_iterations: int) -> list:
    """One dict per algorithm with trial-level means and 95% CIs."""
    out = []
    for alg in algorithms_in(table):
        it = per_trial_matrix(table, alg)
        n_trials, n_eps = it.shape
        first = it[:, :FIRST_WINDOW].mean(axis=1) if n_eps else np.array([])
        last = it[:, -LAST_WINDOW:].mean(axis=1) if n_eps else np.array([])
        capped = (it >= max_iterations).mean(axis=1) if n_eps else np.array([])
        coll = per_trial_matrix(table, alg, "collisions")
        ev_it = per_trial_matrix(table, alg, "iterations", "eval")
        ev_goal = per_trial_matrix(table, alg, "reached_goal", "eval")
        out.append({
            "algorithm": alg, "trials": n_trials, "episodes": n_eps,
            "first10": mean_ci(first), "last20": mean_ci(last),
            "capped_share": mean_ci(capped),
            "collisions_per_episode": mean_ci(coll.mean(axis=1) if coll.size else []),
            "eval_iterations": mean_ci(ev_it[:, 0] if ev_it.size else []),
            "eval_reached": mean_ci(ev_goal[:, 0] if ev_goal.size else []),
        })
    return out


def window_note(n_episodes: list) -> str | None:
    """For runs shorter than the two windows together, which episodes 'first 10' and
    'last 20' cover (they overlap); None when every run is long enough."""
    ns = sorted({int(n) for n in n_episodes if 0 < int(n) < FIRST_WINDOW + LAST_WINDOW})
    if not ns:
        return None
    return "Short run, the windows overlap: " + "; ".join(
        f"with {n} training episodes 'first {FIRST_WINDOW}' = episodes "
        f"1-{min(FIRST_WINDOW, n)} and 'last {LAST_WINDOW}' = episodes "
        f"{max(1, n - LAST_WINDOW + 1)}-{n}" for n in ns) + "."


def format_summary(rows: list) -> str:
    """Plain-text table for the terminal."""
    head = (f"{'algorithm':<12} {'trials':>6}  {'iterations, first 10 (95% CI)':<30} "
            f"{'iterations, last 20 (95% CI)':<30} {'capped':>7}  {'greedy reaches goal':>19}")
    lines = [head, "-" * len(head)]
    for r in rows:
        cap = r["capped_share"][0]
        reach = r["eval_reached"][0]
        lines.append(f"{r['algorithm']:<12} {r['trials']:>6}  {format_ci(*r['first10']):<30} "
                     f"{format_ci(*r['last20']):<30} {cap:>7.1%}  "
                     f"{'n/a' if np.isnan(reach) else f'{reach:.0%}':>19}")
    note = window_note([r["episodes"] for r in rows])
    return "\n".join(lines + ([note] if note else []))


# -- analyze's summary.csv / summary.md -------------------------------------------

SETTLE_WINDOW = 5
SETTLE_TOLERANCE = 0.20

SETTLING_DEFINITION = (
    f"**Settling episode**: per trial, the first training episode e (1-based) such that the "
    f"trailing {SETTLE_WINDOW}-episode moving average of iterations (over episodes "
    f"max(1, k-{SETTLE_WINDOW - 1})..k) stays within ±{SETTLE_TOLERANCE:.0%} of the trial's mean "
    f"over its last {LAST_WINDOW} training episodes for every episode k ≥ e. A curve that is "
    f"settled from the first episode gives 1; the last episode always qualifies, so the value "
    f"is at most the number of training episodes.")

METRICS = (("first10", "iterations, first 10"), ("last20", "iterations, last 20"),
           ("settle_episode", "settling episode"), ("capped_share", "capped share"),
           ("collisions_per_episode", "collisions / episode"),
           ("eval_iterations", "greedy eval iterations"), ("eval_reached", "greedy eval reach rate"))

CSV_COLUMNS = ("algorithm", "trials", "episodes", "max_iterations") + tuple(
    f"{m}_{s}" for m, _ in METRICS for s in ("mean", "lo", "hi"))


def settling_episode(curve) -> float:
    """1-based settling episode of one trial's iteration curve (see SETTLING_DEFINITION)."""
    c = np.asarray(curve, dtype=np.float64)
    n = c.size
    if n == 0:
        return math.nan
    final = c[-LAST_WINDOW:].mean()
    csum = np.concatenate([[0.0], np.cumsum(c)])
    k = np.arange(n)
    lo = np.maximum(k - (SETTLE_WINDOW - 1), 0)
    ma = (csum[k + 1] - csum[lo]) / (k + 1 - lo)
    ok = np.abs(ma - final) <= SETTLE_TOLERANCE * final
    bad = np.flatnonzero(~ok)
    return float(bad[-1] + 2) if bad.size else 1.0


def summary_rows(table: dict, max_iterations) -> list:
    """One dict per algorithm: summarize()'s numbers plus the settling episode.

    ``max_iterations``: an int, a dict algorithm -> int (sources may differ), or None
    (capped share unknown: NaN)."""
    rows = []
    for alg in algorithms_in(table):
        cap = max_iterations.get(alg) if isinstance(max_iterations, dict) else max_iterations
        sub = {c: v[table["algorithm"] == alg] for c, v in table.items()}
        r = summarize(sub, cap if cap else math.inf)[0]
        if not cap:
            r["capped_share"] = (math.nan,) * 3
        r["settle_episode"] = mean_ci([settling_episode(row) for row in per_trial_matrix(sub, alg)])
        r["max_iterations"] = cap
        rows.append(r)
    return rows


def write_summary_csv(path: str, rows: list) -> None:
    with atomic_open(path, newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            cells = [r["algorithm"], r["trials"], r["episodes"],
                     "" if r["max_iterations"] is None else r["max_iterations"]]
            for m, _ in METRICS:
                cells += ["" if math.isnan(v) else repr(float(v)) for v in r[m]]
            w.writerow(cells)


def _pct(ci) -> str:
    m, lo, hi = ci
    if math.isnan(m):
        return "n/a"
    if math.isnan(lo):
        return f"{m:.0%}"
    return f"{m:.0%} [{lo:.0%}, {hi:.0%}]"


def summary_markdown(rows: list, sources: list, figures: list, notes: list) -> str:
    out = ["# boxpush_ros analysis", "", "## Inputs", ""]
    out += [f"* `{s}`" for s in sources]
    out += ["", "## Summary (mean [95% CI over trials])", "",
            "| algorithm | trials | episodes | iterations, first 10 | iterations, last 20 | "
            "settling episode | capped | collisions / episode | greedy eval iterations | "
            "greedy reaches goal |",
            "|---|---:|---:|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['algorithm']} | {r['trials']} | {r['episodes']} | "
                   f"{format_ci(*r['first10'])} | {format_ci(*r['last20'])} | "
                   f"{format_ci(*r['settle_episode'], digits=1)} | {_pct(r['capped_share'])} | "
                   f"{format_ci(*r['collisions_per_episode'], digits=2)} | "
                   f"{format_ci(*r['eval_iterations'])} | {_pct(r['eval_reached'])} |")
    caps = sorted({str(r['max_iterations']) for r in rows})
    note = window_note([r["episodes"] for r in rows])
    if note:
        out += ["", f"> {note}"]
    out += ["", "## Definitions", "",
            f"* Each trial contributes one value per metric; intervals are 95% Student-t "
            f"intervals over trials (none with a single trial).",
            f"* Iterations, first {FIRST_WINDOW} / last {LAST_WINDOW}: mean box moves per "
            f"training episode over the trial's first {FIRST_WINDOW} / last {LAST_WINDOW} "
            f"training episodes.",
            f"* {SETTLING_DEFINITION}",
            f"* Capped: share of training episodes that hit the iteration cap "
            f"(max_iterations = {', '.join(caps)}).",
            "* Collisions / episode: colliding (not applied) moves per training episode.",
            "* Greedy evaluation: the episode after training with epsilon = 0; reach rate = "
            "share of trials whose greedy episode reached the goal.", ""]
    if figures:
        out += ["## Figures", ""] + [f"* [{f}]({f}) — {d}" for f, d in figures] + [""]
    if notes:
        out += ["## Notes", ""] + [f"* {n}" for n in notes] + [""]
    return "\n".join(out)

