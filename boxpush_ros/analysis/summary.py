"""Per-algorithm summary of an episode table: the numbers every front-end prints.

Trial-level statistics: each trial contributes one value (e.g. its mean iterations
over the last 20 training episodes) and the interval is a 95% t-interval over trials.
"""

from __future__ import annotations

import numpy as np

from ..core.params import ALGORITHMS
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
    return "\n".join(lines)
