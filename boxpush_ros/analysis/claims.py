"""The paper's claims as testable rules, evaluated on an episode table (many trials).

    from boxpush_ros.analysis.claims import trial_metrics, evaluate_claims
    m = trial_metrics(table, explore={"single": cells, ...})   # per algorithm, per trial
    rows = evaluate_claims(m)                                   # one dict per claim

Every number is computed per trial (one value per trial and algorithm) and compared
across algorithms **paired by trial** (every algorithm of a trial has the same layout and
learning seed): "A is significantly lower than B" means the 95% Student-t interval of the
mean of the per-trial differences A - B lies entirely below 0.  A claim is a list of
conditions; its verdict is

* **holds** when every condition is met,
* **partly** when some but not all are met,
* **does not hold** when none is met,
* **n/a** when a condition cannot be decided (fewer than 2 trials, or data missing).

Nothing here knows which result the paper reports; the thresholds are fixed below and
stated in the report (:func:`rules_text`).
"""

from __future__ import annotations

import math

import numpy as np

from .stats import format_ci, mean_ci
from .summary import per_trial_matrix, settling_episode

HOLDS, PARTLY, FAILS, NA = "holds", "partly", "does not hold", "n/a"
TEAM = ("separate", "shared", "cooperative")
MULTI = ("separate", "shared")           # the paper's "multi-agent Q-learning algorithms"
CELL_SIZE = 20.0                         # exploration grid (claim 6), arena units
SETTLE_FRACTION = 0.375                  # "about 20 episodes" of 80: settled by episode 30
HALF = 0.5                               # claim 4: "less than half the iterations"


def windows(n_episodes: int) -> dict:
    """Episode windows (0-based slices) used by the metrics, scaled for short runs.

    80 episodes: first 10, last 20, "middle" 41-60 and "end" 61-80, settled-by = 30."""
    n = int(n_episodes)
    first = min(10, max(2, n // 4))
    last = min(20, max(2, n // 4))
    q = max(1, n // 4)
    return {"n": n, "first": first, "last": last, "mid": (n - 2 * q, n - q), "end": (n - q, n),
            "settle_max": max(1, int(round(SETTLE_FRACTION * n)))}


def _stuck(row, cap, w) -> bool:
    """A trial whose last window mostly hits the cap has not converged to a path, even if
    its curve is flat (at the cap): its settling episode counts as the last episode."""
    return cap is not None and bool(np.mean(np.asarray(row[-w["last"]:]) >= cap) >= 0.5)


def _row_mean(m: np.ndarray, lo: int, hi: int) -> np.ndarray:
    return m[:, lo:hi].mean(axis=1) if m.size else np.zeros(0)


def trial_metrics(table: dict, explore: dict | None = None, extra: dict | None = None,
                  max_iterations: int | None = None) -> dict:
    """{algorithm: {metric: (trials,) array}} plus ``"_windows"``.

    Metrics: ``first`` / ``last`` (mean iterations of the first / last window), ``all`` (mean
    over all training episodes), ``settle`` (settling episode, :func:`summary.settling_episode`),
    ``peak_early`` (max iterations in the first quarter + 10 episodes, i.e. 1-20 of 80),
    ``late_drop`` (mean of the "mid" window minus the "end" window: > 0 = still improving),
    ``capped``, ``collisions``, ``eval_reached``, ``eval_collisions``, and from ``explore``
    ``cells`` (distinct grid cells, claim 6); ``extra`` adds more per-trial arrays."""
    out = {}
    algs = [a for a in ("single", "separate", "shared", "cooperative")
            if a in set(table["algorithm"].tolist())]
    n_eps = None
    for alg in algs:
        it = per_trial_matrix(table, alg)
        n_eps = it.shape[1] if n_eps is None else min(n_eps, it.shape[1])
    w = windows(n_eps or 0)
    for alg in algs:
        it = per_trial_matrix(table, alg)[:, :w["n"]]
        cap = max_iterations
        coll = per_trial_matrix(table, alg, "collisions")[:, :w["n"]]
        ev_goal = per_trial_matrix(table, alg, "reached_goal", "eval")
        ev_coll = per_trial_matrix(table, alg, "collisions", "eval")
        peak_n = min(w["n"], max(w["first"], w["n"] // 4))
        d = {
            "first": _row_mean(it, 0, w["first"]),
            "last": _row_mean(it, w["n"] - w["last"], w["n"]),
            "all": _row_mean(it, 0, w["n"]),
            "settle": np.array([settling_episode(r) if not _stuck(r, cap, w) else float(w["n"])
                                for r in it]),
            "peak_early": it[:, :peak_n].max(axis=1) if it.size else np.zeros(0),
            "late_drop": _row_mean(it, *w["mid"]) - _row_mean(it, *w["end"]),
            "collisions": coll.mean(axis=1) if coll.size else np.zeros(0),
            "eval_reached": ev_goal[:, 0] if ev_goal.size else np.full(len(it), np.nan),
            "eval_collisions": ev_coll[:, 0] if ev_coll.size else np.full(len(it), np.nan),
        }
        if cap is not None:
            d["capped"] = (it >= cap).mean(axis=1)
        if explore and alg in explore:
            d["cells"] = np.asarray(explore[alg], dtype=np.float64)
        for name, per_alg in (extra or {}).items():
            if alg in per_alg:
                d[name] = np.asarray(per_alg[alg], dtype=np.float64)
        out[alg] = d
    out["_windows"] = w
    return out


# -- comparisons ----------------------------------------------------------------------

def paired_diff(a, b):
    """(mean, lo, hi) of the per-trial differences a - b (95% t-interval)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.size == 0:
        return (math.nan,) * 3
    return mean_ci(a - b)


def sig_lower(a, b):
    """True / False / None (undecidable): a is significantly lower than b (paired)."""
    _m, lo, hi = paired_diff(a, b)
    return None if math.isnan(hi) else bool(hi < 0)


def sig_higher(a, b):
    _m, lo, hi = paired_diff(a, b)
    return None if math.isnan(lo) else bool(lo > 0)


def ci_below(values, bound):
    """The upper end of the 95% CI of the mean of ``values`` is below ``bound``."""
    _m, _lo, hi = mean_ci(values)
    return None if math.isnan(hi) else bool(hi < bound)


def ci_above(values, bound):
    _m, lo, _hi = mean_ci(values)
    return None if math.isnan(lo) else bool(lo > bound)


def verdict(conditions) -> str:
    """holds / partly / does not hold / n/a from [(text, True|False|None), ...]."""
    vals = [v for _t, v in conditions]
    if not vals or any(v is None for v in vals):
        return NA
    if all(vals):
        return HOLDS
    if any(vals):
        return PARTLY
    return FAILS


def _ci(v, digits=0):
    return format_ci(*mean_ci(v), digits=digits)


def _d(a, b, digits=0):
    return format_ci(*paired_diff(a, b), digits=digits)


def _ratio(a, b):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return a / b


# -- the claims -------------------------------------------------------------------------

CLAIMS = (
    (1, "Single-agent Q-learning learns its path after about 20 episodes; early on it needs "
        "many iterations (up to about 700).", "Sec. 3.2, Fig. 3b"),
    (2, "Multi-agent Q-learning with separate Q-tables has not converged after 80 episodes "
        "(still decreasing) and needs noticeably many iterations.", "Sec. 3.3, Fig. 4b"),
    (3, "A shared Q-table converges after about 20 episodes and is significantly better than "
        "separate Q-tables.", "Sec. 3.4, Fig. 5b"),
    (4, "Cooperative Q-learning with frequent updates needs the fewest iterations, converges "
        "fastest, and needs less than half the iterations of the multi-agent algorithms.",
        "Sec. 3.5, Figs. 6b, 7; Conclusion"),
    (5, "Single-agent Q-learning performs better than both multi-agent algorithms (separate, "
        "shared).", "Sec. 3.6, Fig. 7; Conclusion"),
    (6, "The single agent examines significantly fewer paths than the multi-agent team.",
        "Sec. 3.6, Fig. 8"),
)


# The paper's own figure-level numbers of each claim (quoted; the paper reports one run).
PAPER_FIGURES = {
    1: "early on 'up to 700' iterations at one point; 'finds the shortest path (in this case, "
       "after 20 episodes)' (Sec. 3.2, Fig. 3b)",
    2: "'does not converge to a line even after 80 episodes although the number of iterations "
       "is certainly decreasing'; iterations 'noticeably high' (Sec. 3.3, Fig. 4b)",
    3: "'a convergence ... after about 20 episodes'; 'significantly better performance than "
       "using separate Q-tables' (Sec. 3.4, Fig. 5b)",
    4: "'converges to the best path after only 20 episodes'; iterations 'less than half of the "
       "same in the multi-agent Q-learning algorithms' (Sec. 3.5, Figs. 6b, 7)",
    5: "the multi-agent algorithms 'did not perform as well as the single-agent Q-learning "
       "algorithm' (Conclusion, Sec. 4; Fig. 7)",
    6: "'the number of examined paths before selecting the final path is significantly less "
       "than the multi-agent' (Sec. 3.6, Fig. 8)",
}


def rules_text(w: dict) -> list:
    """The verdict rules, as stated in the report (with this run's windows)."""
    n, f, l = w["n"], w["first"], w["last"]
    mid = f"{w['mid'][0] + 1}-{w['mid'][1]}"
    end = f"{w['end'][0] + 1}-{w['end'][1]}"
    s = w["settle_max"]
    return [
        f"Per trial: *first* = mean iterations of training episodes 1-{f}, *last* = of episodes "
        f"{n - l + 1}-{n}, *all* = of all {n} training episodes, *settle* = settling episode "
        f"(definition below), *late drop* = mean of episodes {mid} minus mean of {end}.",
        "'A < B' = the 95% t-interval of the mean per-trial difference A - B (trials paired: same "
        "layout and learning seed) lies entirely below 0; 'A > B' likewise above 0. "
        "'CI(x) < c' = the upper end of the 95% t-interval of the mean of x is below c.",
        "A trial with at least half of its last-window episodes at the iteration cap has not "
        "converged to a path: its settling episode is set to the last episode.",
        f"'About 20 episodes' is read as settled by episode {s} ({SETTLE_FRACTION:.1%} of the "
        f"{n} training episodes): CI(settle) < {s + 0.5:g}.",
        "Claim 1: (a) CI(single settle) within 'about 20 episodes'; (b) single last < single first.",
        f"Claim 2: (a) separate has not settled: CI lower bound of its settling episode > {s}; "
        f"(b) it is still decreasing: late drop > 0 ({mid} -> {end}); (c) separate last > "
        f"single last ('noticeably many iterations').",
        "Claim 3: (a) CI(shared settle) within 'about 20 episodes'; (b) shared all < separate all.",
        f"Claim 4: (a) cooperative all < single, separate and shared all; (b) cooperative settle < "
        f"single, separate and shared settle; (c) CI(cooperative all / separate all) < {HALF} and "
        f"CI(cooperative all / shared all) < {HALF} (per-trial ratios).",
        "Claim 5: (a) single all < separate all; (b) single all < shared all.",
        f"Claim 6: *cells* = distinct {CELL_SIZE:g} x {CELL_SIZE:g} grid cells that the box "
        f"centre entered over all training episodes of a trial (the region of the arena the "
        f"examined paths cover, Fig. 8); (a)-(c) single cells < separate, shared, cooperative cells.",
        "Verdict: holds = all conditions met; partly = some; does not hold = none; n/a = a "
        "condition cannot be decided (fewer than 2 trials or missing data).",
    ]


def evaluate_claims(m: dict) -> list:
    """One dict per claim: id, claim, source, measured (markdown), conditions, verdict."""
    w = m["_windows"]
    s_max = w["settle_max"] + 0.5
    get = lambda alg, k: m.get(alg, {}).get(k)
    rows = []

    def add(cid, measured, conditions):
        text, source = next((c, s) for i, c, s in CLAIMS if i == cid)
        rows.append({"id": cid, "claim": text, "source": source, "measured": measured,
                     "conditions": conditions, "verdict": verdict(conditions)})

    def have(*pairs):
        return all(get(a, k) is not None and len(get(a, k)) for a, k in pairs)

    # 1
    if have(("single", "first"), ("single", "settle")):
        s = m["single"]
        add(1, f"single: settling episode {_ci(s['settle'], 1)}; first {_ci(s['first'])}, last "
               f"{_ci(s['last'])} iterations (last - first {_d(s['last'], s['first'])}); peak in "
               f"the early episodes {_ci(s['peak_early'])}",
            [("(a) settled within about 20 episodes", ci_below(s["settle"], s_max)),
             ("(b) last < first", sig_lower(s["last"], s["first"]))])
    else:
        add(1, "no single-agent data", [("data", None)])
    # 2
    if have(("separate", "late_drop"), ("single", "last")):
        sp, sg = m["separate"], m["single"]
        add(2, f"separate: settling episode {_ci(sp['settle'], 1)}; late drop "
               f"{_ci(sp['late_drop'])} iterations; last {_ci(sp['last'])} vs single "
               f"{_ci(sg['last'])} (difference {_d(sp['last'], sg['last'])})",
            [("(a) not settled", ci_above(sp["settle"], w["settle_max"])),
             ("(b) still decreasing at the end",
              sig_higher(sp["late_drop"], np.zeros_like(sp["late_drop"]))),
             ("(c) separate last > single last", sig_higher(sp["last"], sg["last"]))])
    else:
        add(2, "no separate/single data", [("data", None)])
    # 3
    if have(("shared", "settle"), ("separate", "all")):
        sh, sp = m["shared"], m["separate"]
        add(3, f"shared: settling episode {_ci(sh['settle'], 1)}; all {_ci(sh['all'])} vs "
               f"separate {_ci(sp['all'])} (shared - separate {_d(sh['all'], sp['all'])})",
            [("(a) shared settled within about 20 episodes", ci_below(sh["settle"], s_max)),
             ("(b) shared all < separate all", sig_lower(sh["all"], sp["all"]))])
    else:
        add(3, "no shared/separate data", [("data", None)])
    # 4
    others = [a for a in ("single", "separate", "shared") if a in m]
    if have(("cooperative", "all")) and others:
        c = m["cooperative"]
        parts = [f"cooperative all {_ci(c['all'])}, settling episode {_ci(c['settle'], 1)}"]
        fewest, fastest = [], []
        for a in others:
            parts.append(f"{a}: all {_ci(m[a]['all'])} (coop - {a} {_d(c['all'], m[a]['all'])}), "
                         f"settle {_ci(m[a]['settle'], 1)}")
            fewest.append(sig_lower(c["all"], m[a]["all"]))
            fastest.append(sig_lower(c["settle"], m[a]["settle"]))
        half = []
        for a in MULTI:
            if a in m:
                r = _ratio(c["all"], m[a]["all"])
                parts.append(f"coop/{a} ratio {_ci(r, 2)}")
                half.append(ci_below(r, HALF))
        agg = lambda xs: None if any(x is None for x in xs) else all(xs)
        add(4, "; ".join(parts),
            [("(a) fewest iterations", agg(fewest)), ("(b) converges fastest", agg(fastest)),
             ("(c) less than half of separate and shared", agg(half) if half else None)])
    else:
        add(4, "no cooperative data", [("data", None)])
    # 5
    if have(("single", "all"), ("separate", "all"), ("shared", "all")):
        sg = m["single"]
        add(5, f"single all {_ci(sg['all'])}; single - separate {_d(sg['all'], m['separate']['all'])}; "
               f"single - shared {_d(sg['all'], m['shared']['all'])}",
            [("(a) single all < separate all", sig_lower(sg["all"], m["separate"]["all"])),
             ("(b) single all < shared all", sig_lower(sg["all"], m["shared"]["all"]))])
    else:
        add(5, "no single/separate/shared data", [("data", None)])
    # 6
    if have(("single", "cells")) and all(get(a, "cells") is not None for a in TEAM if a in m):
        sg = m["single"]
        parts = [f"single {_ci(sg['cells'])} cells"]
        conds = []
        for a in TEAM:
            if a in m:
                parts.append(f"{a} {_ci(m[a]['cells'])} (single - {a} "
                             f"{_d(sg['cells'], m[a]['cells'])})")
                conds.append((f"single cells < {a} cells", sig_lower(sg["cells"], m[a]["cells"])))
        add(6, "; ".join(parts), conds)
    else:
        add(6, "no exploration data (paths)", [("data", None)])
    return rows


# -- exploration and movement from paths ------------------------------------------------

def path_cells(paths, cell: float = CELL_SIZE) -> int:
    """Distinct grid cells entered by the box centre over ``paths`` (a (episodes, steps, 3)
    NaN-padded array or a list of (n, >=2) arrays; NaN rows ignored)."""
    if isinstance(paths, np.ndarray) and paths.ndim == 3:
        pts = paths[..., :2].reshape(-1, 2)
    else:
        pts = [np.asarray(p, dtype=np.float64).reshape(len(p), -1)[:, :2] for p in paths]
        pts = np.concatenate(pts) if pts else np.zeros((0, 2))
    pts = pts[np.isfinite(pts).all(axis=1)]
    if not len(pts):
        return 0
    ij = np.floor(pts / cell).astype(np.int64)
    return int(np.unique(ij[:, 0] * 1_000_003 + ij[:, 1]).size)


def compact_paths(paths: np.ndarray):
    """A NaN-padded (episodes, steps, 3) array as [one (n, 3) array]: each episode's poses
    followed by one NaN row.  :func:`path_cells` and :func:`move_stats` give the same
    values (bit for bit: the same finite rows and moves, in the same order) on it, and
    scan only the poses, not the padding."""
    p = np.asarray(paths, dtype=np.float64)
    valid = np.isfinite(p[..., 0])
    n = valid.sum(axis=1)
    if not np.array_equal(valid, np.arange(p.shape[1])[None, :] < n[:, None]):
        return p                               # poses not a prefix of each episode: as is
    return join_paths([p[e, :n[e]] for e in range(p.shape[0])])


def join_paths(episodes) -> list:
    """Episodes' poses (a list of (n, 3) arrays, in episode order) in the form of
    :func:`compact_paths`: [one array, each episode followed by one NaN row]."""
    eps = [np.asarray(e, dtype=np.float64).reshape(len(e), -1) for e in episodes]
    if not eps:
        return []
    sep = np.full((1, eps[0].shape[-1]), np.nan)
    return [np.concatenate([x for e in eps for x in (e, sep)])]


def trial_path_stats(train_paths, cell: float = CELL_SIZE) -> tuple[int, float, float]:
    """(cells, displacement, still) of one trial's training episodes (:func:`compact_paths`
    or :func:`join_paths` form): the study's and the bags' path statistics, one rule."""
    d, s = move_stats(train_paths)
    return path_cells(train_paths, cell), d, s


def table_states(tables) -> float:
    """Visited states per Q-table (a state with any nonzero value), averaged over the
    distinct tables of a trial ((n_tables, 8192, 6))."""
    q = np.asarray(tables)
    return float(np.any(q != 0, axis=2).sum(axis=1).mean())


def move_stats(paths) -> tuple[float, float]:
    """(mean centre displacement per move, share of moves that left the pose unchanged)
    over ``paths`` (as :func:`path_cells`, poses x, y, phi)."""
    eps = list(paths) if not (isinstance(paths, np.ndarray) and paths.ndim == 3) else [paths]
    disp, still, total = 0.0, 0, 0
    for p in eps:
        p = np.asarray(p, dtype=np.float64)
        d = np.diff(p, axis=-2).reshape(-1, 3)
        d = d[np.isfinite(d).all(axis=1)]
        if not len(d):
            continue
        step = np.hypot(d[:, 0], d[:, 1])
        disp += float(step.sum())
        still += int(((step == 0) & (d[:, 2] == 0)).sum())
        total += len(d)
    return (disp / total, still / total) if total else (math.nan, math.nan)
