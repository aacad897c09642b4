"""The paper's figures (Figs. 3-8) from analysis data, with matplotlib's Agg backend.

Every function takes data (episode tables, paths as (n, 3) x/y/phi arrays, obstacle
arrays, Q-tables), never a bag, so the same figures come from a bag
(:mod:`.bagdata`) and from an ``episodes.csv`` run.  Each returns a matplotlib
``Figure``; :func:`save` writes it as PNG and closes it.

* :func:`iterations_figure` -- iterations per episode of one algorithm (Figs. 3b-6b);
  several trials: thin lines per trial, the mean and its 95% CI band over trials.
* :func:`comparison_figure` -- the algorithms compared (Fig. 7).
* :func:`path_figure` -- final training path and greedy-evaluation path over the
  obstacles (red discs) and the goal (black ring), box outline every k moves (Figs. 3a-6a).
* :func:`all_paths_figure` -- every episode's path of one or more runs (Fig. 8).
* :func:`q_coverage_figure` -- share of visited states (nonzero Q rows) per robot and a
  heat map over goal-bearing bits x obstacle sector code.
* :func:`exploration_figure`, :func:`ablation_figure` -- a study's exploration and movement,
  and the ablation levels (mean and 95% CI over trials).

Figure sets (each writes its PNGs and returns ``[(file name, what it shows)]``):
:func:`run_figures` (``analyze``: one run's Figs. 3-8 from an episode table and bag
data) and :func:`study_figures` (``report``: the study and the ablations).
"""

from __future__ import annotations

import math
import os

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from matplotlib.patches import Circle, Wedge  # noqa: E402

from ..core.algorithms import get_spec  # noqa: E402
from ..core.params import ALGORITHMS  # noqa: E402
from ..core.state import N_SECTORS, N_THETA_BINS  # noqa: E402
from ..util import atomic_path  # noqa: E402
from .stats import mean_ci, mean_ci_curve  # noqa: E402
from .summary import algorithms_in, per_trial_matrix  # noqa: E402

__all__ = ["ALGORITHM_LABELS", "ALGORITHM_COLORS", "iterations_figure", "comparison_figure",
           "path_figure", "all_paths_figure", "q_coverage_figure", "exploration_figure",
           "ablation_figure", "run_figures", "study_figures", "save"]

ALGORITHM_LABELS = {
    "single": "Single-agent Q-learning",
    "separate": "Multi-agent Q-learning, separate Q-tables",
    "shared": "Multi-agent Q-learning, shared Q-table",
    "cooperative": "Cooperative Q-learning, frequent updates",
}
# Fig. 7 shows the cooperative algorithm in purple
ALGORITHM_COLORS = {"single": "tab:blue", "separate": "tab:orange", "shared": "tab:green",
                    "cooperative": "tab:purple"}


def _label(alg: str) -> str:
    return ALGORITHM_LABELS.get(alg, alg)


def save(fig: Figure, path: str, dpi: int = 110) -> str:
    """Write ``fig`` as a PNG (atomically) and return the path."""
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi)
    return path


def _episodes_axis(n: int) -> np.ndarray:
    return np.arange(1, n + 1)


def _cap_line(ax, cap) -> None:
    """The iteration cap as a labelled line (the legend names it)."""
    if cap:
        ax.axhline(cap, color="0.35", ls="--", lw=1.0, zorder=1,
                   label=f"iteration cap ({cap}): episode ended without the goal")


def _band(ax, x, lo, hi, cap, **kw) -> None:
    """A confidence band clipped to what iterations can be: 0 .. the cap."""
    lo, hi = np.maximum(lo, 0.0), hi if not cap else np.minimum(hi, cap)
    ax.fill_between(x, lo, hi, lw=0, **kw)


def _legend_outside(fig, ax, loc: str = "outside lower center", ncols: int = 1) -> None:
    """The axes' legend outside them (below the plot by default): it never covers a curve."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc=loc, ncols=ncols, fontsize=8, frameon=False)


def _iterations_axes(ax, n_eps, cap, top) -> None:
    ax.set_xlabel("episode")
    ax.set_ylabel("iterations to reach the goal")
    ax.set_xlim(0.5, max(n_eps, 1) + 0.5)
    ax.set_ylim(0, 1.06 * max(cap or 0, top, 1))
    ax.grid(alpha=0.3)


def iterations_figure(table: dict, algorithm: str, max_iterations: int | None = None) -> Figure:
    """Iterations per training episode of ``algorithm`` (paper Figs. 3b-6b); several trials:
    each trial thin, the mean and its 95% CI band (clipped at the cap)."""
    it = per_trial_matrix(table, algorithm)
    fig = Figure(figsize=(6.4, 4.6), layout="constrained")
    ax = fig.add_subplot()
    color = ALGORITHM_COLORS.get(algorithm, "tab:blue")
    n_trials, n_eps = it.shape
    x = _episodes_axis(n_eps)
    if n_trials == 1:
        ax.plot(x, it[0], color=color, marker="o", ms=2.5, lw=1.2, label="one trial")
    elif n_trials > 1:
        for k, row in enumerate(it):
            ax.plot(x, row, color=color, lw=0.5, alpha=0.25,
                    label="each trial" if k == 0 else None)
        mean, lo, hi = mean_ci_curve(it)
        _band(ax, x, lo, hi, max_iterations, color=color, alpha=0.25,
              label="95% CI of the mean")
        ax.plot(x, mean, color=color, lw=2.0, label=f"mean of {n_trials} trials")
    _cap_line(ax, max_iterations)
    _iterations_axes(ax, n_eps, max_iterations, float(it.max()) if it.size else 0.0)
    ax.set_title(_label(algorithm), fontsize=10)
    _legend_outside(fig, ax, ncols=2)
    return fig


def comparison_figure(table: dict, algorithms=None, max_iterations: int | None = None) -> Figure:
    """Mean iterations per training episode of each algorithm (paper Fig. 7), with 95% CI
    bands (clipped at the cap) when there are several trials."""
    fig = Figure(figsize=(7.2, 4.8), layout="constrained")
    ax = fig.add_subplot()
    n_max, top, trials = 1, 0.0, set()
    for alg in algorithms or algorithms_in(table):
        it = per_trial_matrix(table, alg)
        if not it.size:
            continue
        n_trials, n_eps = it.shape
        n_max = max(n_max, n_eps)
        trials.add(n_trials)
        x = _episodes_axis(n_eps)
        color = ALGORITHM_COLORS.get(alg)
        mean, lo, hi = mean_ci_curve(it)
        ax.plot(x, mean, color=color, lw=1.6, label=_label(alg))
        top = max(top, float(np.nanmax(mean)))
        if n_trials > 1:
            _band(ax, x, lo, hi, max_iterations, color=color, alpha=0.18)
            if not max_iterations:
                top = max(top, float(np.nanmax(hi)))
    _cap_line(ax, max_iterations)
    _iterations_axes(ax, n_max, max_iterations, top)
    n = max(trials) if trials else 1
    ax.set_title("Comparison of the algorithms" + (
        f": mean of {n} trials, bands = 95% CI of the mean" if n > 1 and len(trials) == 1 else
        ": mean over trials, bands = 95% CI of the mean" if n > 1 else ""), fontsize=10)
    _legend_outside(fig, ax, ncols=2)
    return fig


def box_corners(x: float, y: float, phi: float, length: float, width: float) -> np.ndarray:
    """(4, 2) corners of the box with centre (x, y), heading phi."""
    c, s = math.cos(phi), math.sin(phi)
    local = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]]) * (length, width)
    return local @ np.array([[c, s], [-s, c]]) + (x, y)


def draw_scene(ax, obstacles, goal, obstacle_radius, arena):
    """Draw the arena on ``ax``: its border (``arena`` = (width, height), or None), the
    obstacle discs ((N, 2) centres) and the goal doughnut (``goal`` = (x, y, radius))."""
    if arena is not None:
        w, h = arena
        ax.plot([0, w, w, 0, 0], [0, 0, h, h, 0], color="0.6", lw=0.8, ls="--")
    for ox, oy in np.asarray(obstacles if obstacles is not None else np.zeros((0, 2))).reshape(-1, 2):
        ax.add_patch(Circle((ox, oy), obstacle_radius, color="red", zorder=3))
    if goal is not None:
        gx, gy, gr = goal
        ax.add_patch(Wedge((gx, gy), gr, 0, 360, width=0.45 * gr, color="black", zorder=3))


def draw_path(ax, path, box, every, color, label):
    """Draw one episode's box path ((T, 3) poses x, y, phi) with its start marked, and
    the box outline (``box`` = (length, width)) at every ``every``-th pose and the last."""
    path = np.asarray(path, dtype=np.float64).reshape(-1, 3)
    if box is not None and every:
        length, width = box
        marks = list(range(0, len(path), max(int(every), 1)))
        if marks and marks[-1] != len(path) - 1:
            marks.append(len(path) - 1)
        # one collection of outlines (an artist per outline cost ~4 ms each to add)
        ax.add_collection(PolyCollection([box_corners(*path[k], length, width) for k in marks],
                                         closed=True, facecolors="none", edgecolors=color,
                                         linewidths=0.6, alpha=0.55, zorder=2))
    ax.plot(path[:, 0], path[:, 1], color=color, lw=1.4, zorder=4, label=label)
    ax.plot(path[0, 0], path[0, 1], "o", color=color, ms=4, zorder=5)


def finish_map(ax, points, arena, pad):
    """Equal-aspect limits that hold the origin, the arena and every array of (x, y)
    ``points``, with ``pad`` around them, and axis labels."""
    pts = np.vstack([p for p in points if len(p)]) if any(len(p) for p in points) else np.zeros((0, 2))
    xs = [0.0] + ([arena[0]] if arena else []) + pts[:, 0].tolist()
    ys = [0.0] + ([arena[1]] if arena else []) + pts[:, 1].tolist()
    ax.set_xlim(min(xs) - pad, max(xs) + pad)
    ax.set_ylim(min(ys) - pad, max(ys) + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")


def path_figure(train_path, eval_path, obstacles, goal, *, box=(120.0, 80.0), every=10,
                obstacle_radius=10.0, arena=(1000.0, 700.0), title=None,
                train_label="final training episode", eval_label="greedy evaluation",
                train_reached=None, eval_reached=None) -> Figure:
    """Final training path and greedy-evaluation path (paper Figs. 3a-6a): one panel each,
    box outline every ``every`` moves.  Either path may be None.  ``*_reached`` (bool):
    the panel's title says whether that episode reached the goal (red when it did not)."""
    panels = [(p, lab, r) for p, lab, r in ((train_path, train_label, train_reached),
                                            (eval_path, eval_label, eval_reached))
              if p is not None and len(p)]
    fig = Figure(figsize=(6.0 * max(len(panels), 1), 4.8), layout="constrained")
    goal_pts = [np.array([[goal[0], goal[1]]])] if goal is not None else []
    for k, (p, lab, reached) in enumerate(panels or [(None, "no path", None)]):
        ax = fig.add_subplot(1, max(len(panels), 1), k + 1)
        draw_scene(ax, obstacles, goal, obstacle_radius, arena)
        pts = list(goal_pts)
        if p is not None:
            draw_path(ax, p, box, every, "tab:blue", None)
            pts.append(np.asarray(p)[:, :2])
            lab = f"{lab}: {len(p) - 1} moves"
        if reached is not None:
            lab += ", goal reached" if reached else ", goal NOT reached"
        ax.set_title(lab, fontsize=9, color="black" if reached or reached is None else "tab:red")
        finish_map(ax, pts, arena, pad=max(box) if box else 50.0)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def all_paths_figure(runs, obstacle_radius=10.0, arena=(1000.0, 700.0)) -> Figure:
    """Every episode's path of each run, coloured by episode (paper Fig. 8).

    ``runs``: list of (title, [path, ...] in episode order, obstacles, goal)."""
    fig = Figure(figsize=(6.0 * max(len(runs), 1), 4.8), layout="constrained")
    for k, (title, paths, obstacles, goal) in enumerate(runs):
        ax = fig.add_subplot(1, max(len(runs), 1), k + 1)
        draw_scene(ax, obstacles, goal, obstacle_radius, arena)
        cmap = matplotlib.colormaps["viridis"]
        n = max(len(paths), 1)
        pts = [np.array([[goal[0], goal[1]]])] if goal is not None else []
        lines = [np.asarray(p)[:, :2] for p in paths]
        # one collection: an episode per line, coloured by episode
        ax.add_collection(LineCollection(lines, colors=[cmap(e / max(n - 1, 1))
                                                        for e in range(len(lines))],
                                         linewidths=0.7, alpha=0.8, zorder=2))
        pts += lines
        ax.set_title(f"{title}: all {len(paths)} episodes (dark = early, yellow = late)", fontsize=9)
        finish_map(ax, pts, arena, pad=60.0)
    return fig


def q_coverage_figure(q_tables: dict, title=None, table_of_robot=None) -> Figure:
    """Share of the states with a nonzero Q row (updated at least once) per Q-table (bars)
    and, as a heat map over theta bits (goal bearing, 32 bins) x obstacle sector code
    (8 bits), how many tables have a nonzero row for each state.

    ``q_tables``: robot -> its (8192, 6) table; ``table_of_robot`` (the algorithm's
    :attr:`AlgorithmSpec.table_of_robot`): robots holding copies of one table (``shared``)
    count as that one table, and the figure says so."""
    robots = sorted(q_tables)
    owner = dict(zip(range(len(table_of_robot)), table_of_robot)) if table_of_robot else {}
    groups = {}                                  # table -> the robots holding it
    for r in robots:
        groups.setdefault(owner.get(r, ("robot", r)), []).append(r)
    names = [f"robot {g[0]}" if len(g) == 1 else
             f"shared table\n(robots {', '.join(str(r) for r in g)})" for g in groups.values()]
    visited = np.array([np.any(np.asarray(q_tables[g[0]]) != 0, axis=1)
                        for g in groups.values()])
    shared = any(len(g) > 1 for g in groups.values())
    n_tables = len(groups)
    fig = Figure(figsize=(10.0, 4.6), layout="constrained")
    gs = fig.add_gridspec(1, 2, width_ratios=(1, 2.4))
    ax = fig.add_subplot(gs[0])
    shares = visited.mean(axis=1) if visited.size else np.zeros(0)
    ax.bar(names, 100 * shares, color="tab:gray")
    for k, s in enumerate(shares):
        ax.text(k, 100 * s, f"{100 * s:.2f}%\n({int(visited[k].sum())} states)", ha="center",
                va="bottom", fontsize=8)
    ax.set_ylabel("states with a nonzero Q row, %")
    ax.set_ylim(0, max(100 * shares.max() * 1.35 if shares.size else 1, 1))
    ax.set_title("one Q-table shared by all robots: counted once" if shared else
                 "states updated at least once, per robot's Q-table", fontsize=9)
    ax2 = fig.add_subplot(gs[1])
    counts = visited.sum(axis=0).reshape(2 ** N_SECTORS, N_THETA_BINS) if visited.size else \
        np.zeros((2 ** N_SECTORS, N_THETA_BINS))
    im = ax2.imshow(counts.T, aspect="auto", origin="lower", interpolation="nearest",
                    cmap="magma_r", vmin=0, vmax=max(n_tables, 1),
                    extent=(-0.5, 2 ** N_SECTORS - 0.5, -0.5, N_THETA_BINS - 0.5))
    ax2.set_xlabel("obstacle sector code (0 = no obstacle sensed)")
    ax2.set_ylabel("theta bits (goal bearing bin)")
    if n_tables == 1:
        ax2.set_title("states with a nonzero row in the " + ("shared " if shared else "")
                      + "Q-table (black = updated)", fontsize=9)
        fig.colorbar(im, ax=ax2, label="nonzero row", ticks=(0, 1))
    else:
        ax2.set_title(f"number of the {n_tables} robots' Q-tables with a nonzero row for "
                      f"each state", fontsize=9)
        fig.colorbar(im, ax=ax2, label="Q-tables", ticks=range(0, n_tables + 1))
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


# -- a study: exploration, movement, ablations ------------------------------------------

def _ci_bars(samples):
    """(means, yerr) of a list of per-trial value arrays, for bar/errorbar plots."""
    cis = [mean_ci(v) for v in samples]
    return [c[0] for c in cis], np.array([[c[0] - c[1] for c in cis], [c[2] - c[0] for c in cis]])


def exploration_figure(study, algorithms=ALGORITHMS) -> Figure:
    """Cells visited, displacement per move and moves without effect per algorithm (mean and
    95% CI over the study's trials)."""
    algorithms = list(algorithms)
    fig = Figure(figsize=(10.0, 3.8), layout="constrained")
    for k, (attr, label) in enumerate((("cells", "distinct 20x20 cells visited\n(all training "
                                        "episodes)"),
                                       ("displacement", "mean box-centre displacement\nper move"),
                                       ("still", "share of moves that leave\nthe pose unchanged"))):
        ax = fig.add_subplot(1, 3, k + 1)
        means, yerr = _ci_bars([getattr(study, attr)[a] for a in algorithms])
        ax.bar(range(len(algorithms)), means, color=[ALGORITHM_COLORS[a] for a in algorithms],
               yerr=yerr, capsize=4)
        ax.set_xticks(range(len(algorithms)), algorithms, fontsize=8)
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"Exploration and movement, mean and 95% CI over {study.n_trials} trials",
                 fontsize=10)
    return fig


def ablation_figure(rows, algorithms=ALGORITHMS, max_iterations: int | None = None) -> Figure:
    """Mean iterations over all training episodes per algorithm at each ablation level
    (``rows`` of :func:`analysis.ablation.run_ablations`); each parameter's default level
    is shaded and labelled "(default)"."""
    algorithms = list(algorithms)
    fig = Figure(figsize=(11.0, 4.8), layout="constrained")
    ax = fig.add_subplot()
    labels = [f"{r['parameter']}={r['level']}" + (" (default)" if r["default"] else "")
              for r in rows]
    x = np.arange(len(labels))
    for k, r in enumerate(rows):
        if r["default"]:
            ax.axvspan(k - 0.45, k + 0.45, color="0.92", lw=0, zorder=0,
                       label="default level" if not any(q["default"] for q in rows[:k]) else None)
    for j, alg in enumerate(algorithms):
        means, yerr = _ci_bars([r["metrics"][alg]["all"] for r in rows])
        ax.errorbar(x + (j - (len(algorithms) - 1) / 2) * 0.18, means, yerr=yerr, fmt="o", ms=4,
                    capsize=2, color=ALGORITHM_COLORS[alg], label=alg)
    ax.set_xticks(x, labels, rotation=35, ha="right", fontsize=8)
    for tick, r in zip(ax.get_xticklabels(), rows):
        if r["default"]:
            tick.set_fontweight("bold")
    _cap_line(ax, max_iterations)
    ax.set_xlim(-0.6, len(rows) - 0.4)
    ax.set_ylabel("mean iterations per training episode")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3, axis="y")
    _legend_outside(fig, ax, "outside right upper")
    ax.set_title("Ablations: mean iterations over all training episodes (95% CI); shaded = "
                 "each parameter's default", fontsize=10)
    return fig


def study_figures(fig_dir: str, study, ablation_rows) -> list:
    """The study's figures in ``fig_dir``: [(path relative to fig_dir's parent, what)]."""
    os.makedirs(fig_dir, exist_ok=True)
    out = []

    def put(fig, name, what):
        save(fig, os.path.join(fig_dir, name))
        out.append((f"{os.path.basename(fig_dir)}/{name}", what))

    t, cap = study.table, study.params.max_iterations
    put(comparison_figure(t, list(ALGORITHMS), cap), "study_comparison.png",
        f"mean iterations per episode with 95% CI bands, {study.n_trials} trials (Fig. 7 with "
        f"statistics)")
    for alg in ALGORITHMS:
        put(iterations_figure(t, alg, cap), f"study_iterations_{alg}.png",
            f"{alg}: every trial (thin) and the mean with its 95% CI (Figs. 3b-6b with statistics)")
    put(exploration_figure(study), "study_exploration.png", "claim 6 and the joint-move effect: "
        "cells visited, displacement per move, moves without effect (mean, 95% CI)")
    if ablation_rows:
        put(ablation_figure(ablation_rows, max_iterations=cap), "ablation_iterations.png",
            "mean iterations per algorithm at each ablation level")
    return out


# -- one run's figures (analyze) --------------------------------------------------------

def _final_episodes(table, trial):
    sel = table["trial"] == trial
    train = table["episode"][sel & (table["phase"] == "train")]
    ev = table["episode"][sel & (table["phase"] == "eval")]
    return (int(train.max()) if train.size else None), (int(ev.min()) if ev.size else None)


def _reached(table, trial, episode):
    """Whether (trial, episode) of an episode table reached the goal; None if absent."""
    sel = (table["trial"] == trial) & (table["episode"] == episode)
    return bool(table["reached_goal"][sel][0]) if episode is not None and sel.any() else None


def run_figures(out: str, table: dict, caps: dict, runs: dict, box_every: int = 10,
                notes: list | None = None, curves: bool = True) -> list:
    """Paper Figs. 3-8 of an episode table in ``out``: [(file name, what)].

    ``caps``: algorithm -> iteration cap; ``runs``: algorithm -> bag data
    (:class:`analysis.bagdata.BagRun` with paths) for the path and Q-table figures;
    algorithms without one get a note in ``notes``.  ``curves=False`` leaves out the
    iteration curves (Figs. 3b-7), e.g. when :func:`study_figures` draws them."""
    written = []
    notes = notes if notes is not None else []

    def put(fig, name, what):
        save(fig, os.path.join(out, name))
        written.append((name, what))

    algs = algorithms_in(table)
    for alg in algs if curves else ():
        put(iterations_figure(table, alg, caps.get(alg)), f"iterations_{alg}.png",
            f"iterations per episode, {alg} (paper Figs. 3b-6b)")
    cap_values = {caps.get(a) for a in algs}
    if curves:
        put(comparison_figure(table, algs, cap_values.pop() if len(cap_values) == 1 else None),
            "comparison.png",
            "mean iterations per episode, all algorithms (paper Fig. 7)")
    for alg in algs:
        if alg not in runs:
            notes.append(f"{alg}: path and Q-table figures skipped (no bag with step records; "
                         "episodes.csv has no paths)")
    for alg, run in runs.items():
        trial = run.trials()[0]
        tr_ep, ev_ep = _final_episodes(run.table, trial)
        p = run.params
        kw = dict(box=run.box_size, every=box_every, arena=run.arena,
                  obstacle_radius=float(p.obstacle_radius) if p else 10.0)
        put(path_figure(run.paths.get((trial, tr_ep)), run.paths.get((trial, ev_ep)),
                        run.obstacles.get(trial), run.goal,
                        title=f"{ALGORITHM_LABELS.get(alg, alg)}, trial {trial}",
                        train_reached=_reached(run.table, trial, tr_ep),
                        eval_reached=_reached(run.table, trial, ev_ep), **kw),
            f"path_{alg}.png", f"final training and greedy paths, {alg} (paper Figs. 3a-6a)")
        if run.q_tables:
            tables = get_spec(alg).table_of_robot if alg in ALGORITHMS else None
            one = tables is not None and len(tables) > 1 and len(set(tables)) == 1
            put(q_coverage_figure(run.q_tables, table_of_robot=tables,
                                  title=f"{alg}: Q-table coverage after trial "
                                  f"{int(max(h['trial'] for h in run.q_table_headers.values()))}"),
                f"q_coverage_{alg}.png", f"Q-table coverage, {alg}"
                + (" (one table shared by the robots)" if one else
                   " (per robot)" if len(run.q_tables) > 1 else ""))
    pick = [a for a in ("single",) if a in runs] + \
        [a for a in ("separate", "shared", "cooperative") if a in runs][:1]
    if not pick:
        pick = list(runs)[:2]
    if pick:
        panels = []
        for alg in pick:
            run = runs[alg]
            trial = run.trials()[0]
            eps = sorted(e for t, e in run.paths if t == trial)
            panels.append((f"{alg}, trial {trial}", [run.paths[(trial, e)] for e in eps],
                           run.obstacles.get(trial), run.goal))
        put(all_paths_figure(panels, arena=runs[pick[0]].arena), "all_paths.png",
            "every episode's path, single- vs multi-agent (paper Fig. 8)")
    return written
