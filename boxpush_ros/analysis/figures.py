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
from matplotlib.patches import Circle, Polygon, Wedge  # noqa: E402

from ..core.params import ALGORITHMS  # noqa: E402
from ..core.state import N_SECTORS, N_THETA_BINS  # noqa: E402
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
    tmp = f"{path}.partial.png"
    fig.savefig(tmp, dpi=dpi)
    os.replace(tmp, path)
    return path


def _episodes_axis(n: int) -> np.ndarray:
    return np.arange(1, n + 1)


def iterations_figure(table: dict, algorithm: str, max_iterations: int | None = None) -> Figure:
    """Iterations per training episode of ``algorithm`` (paper Figs. 3b-6b)."""
    it = per_trial_matrix(table, algorithm)
    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    ax = fig.add_subplot()
    color = ALGORITHM_COLORS.get(algorithm, "tab:blue")
    n_trials, n_eps = it.shape
    x = _episodes_axis(n_eps)
    if n_trials == 1:
        ax.plot(x, it[0], color=color, marker="o", ms=2.5, lw=1.2)
    elif n_trials > 1:
        for row in it:
            ax.plot(x, row, color=color, lw=0.5, alpha=0.25)
        mean, lo, hi = mean_ci_curve(it)
        ax.fill_between(x, lo, hi, color=color, alpha=0.25, lw=0, label="95% CI of the mean")
        ax.plot(x, mean, color=color, lw=2.0, label=f"mean of {n_trials} trials")
        ax.legend(loc="upper right", fontsize=8)
    if max_iterations:
        ax.axhline(max_iterations, color="0.5", ls=":", lw=1)
    ax.set_xlabel("episode")
    ax.set_ylabel("iterations to reach the goal")
    ax.set_title(_label(algorithm), fontsize=10)
    ax.set_xlim(0.5, max(n_eps, 1) + 0.5)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    return fig


def comparison_figure(table: dict, algorithms=None) -> Figure:
    """Mean iterations per training episode of each algorithm (paper Fig. 7)."""
    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    ax = fig.add_subplot()
    n_max = 1
    for alg in algorithms or algorithms_in(table):
        it = per_trial_matrix(table, alg)
        if not it.size:
            continue
        n_trials, n_eps = it.shape
        n_max = max(n_max, n_eps)
        x = _episodes_axis(n_eps)
        color = ALGORITHM_COLORS.get(alg)
        mean, lo, hi = mean_ci_curve(it)
        label = _label(alg) + (f" (mean of {n_trials})" if n_trials > 1 else "")
        ax.plot(x, mean, color=color, lw=1.6, label=label)
        if n_trials > 1:
            ax.fill_between(x, lo, hi, color=color, alpha=0.18, lw=0)
    ax.set_xlabel("episode")
    ax.set_ylabel("iterations to reach the goal")
    ax.set_title("Comparison of the algorithms", fontsize=10)
    ax.set_xlim(0.5, n_max + 0.5)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    return fig


def box_corners(x: float, y: float, phi: float, length: float, width: float) -> np.ndarray:
    """(4, 2) corners of the box with centre (x, y), heading phi."""
    c, s = math.cos(phi), math.sin(phi)
    local = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]]) * (length, width)
    return local @ np.array([[c, s], [-s, c]]) + (x, y)


def _draw_scene(ax, obstacles, goal, obstacle_radius, arena):
    if arena is not None:
        w, h = arena
        ax.plot([0, w, w, 0, 0], [0, 0, h, h, 0], color="0.6", lw=0.8, ls="--")
    for ox, oy in np.asarray(obstacles if obstacles is not None else np.zeros((0, 2))).reshape(-1, 2):
        ax.add_patch(Circle((ox, oy), obstacle_radius, color="red", zorder=3))
    if goal is not None:
        gx, gy, gr = goal
        ax.add_patch(Wedge((gx, gy), gr, 0, 360, width=0.45 * gr, color="black", zorder=3))


def _draw_path(ax, path, box, every, color, label):
    path = np.asarray(path, dtype=np.float64).reshape(-1, 3)
    if box is not None and every:
        length, width = box
        marks = list(range(0, len(path), max(int(every), 1)))
        if marks and marks[-1] != len(path) - 1:
            marks.append(len(path) - 1)
        for k in marks:
            ax.add_patch(Polygon(box_corners(*path[k], length, width), closed=True, fill=False,
                                 ec=color, lw=0.6, alpha=0.55, zorder=2))
    ax.plot(path[:, 0], path[:, 1], color=color, lw=1.4, zorder=4, label=label)
    ax.plot(path[0, 0], path[0, 1], "o", color=color, ms=4, zorder=5)


def _finish_map(ax, points, arena, pad):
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
                train_label="final training episode", eval_label="greedy evaluation") -> Figure:
    """Final training path and greedy-evaluation path (paper Figs. 3a-6a): one panel each,
    box outline every ``every`` moves.  Either path may be None."""
    panels = [(p, lab) for p, lab in ((train_path, train_label), (eval_path, eval_label))
              if p is not None and len(p)]
    fig = Figure(figsize=(6.0 * max(len(panels), 1), 4.8), layout="constrained")
    goal_pts = [np.array([[goal[0], goal[1]]])] if goal is not None else []
    for k, (p, lab) in enumerate(panels or [(None, "no path")]):
        ax = fig.add_subplot(1, max(len(panels), 1), k + 1)
        _draw_scene(ax, obstacles, goal, obstacle_radius, arena)
        pts = list(goal_pts)
        if p is not None:
            _draw_path(ax, p, box, every, "tab:blue", None)
            pts.append(np.asarray(p)[:, :2])
            lab = f"{lab}: {len(p) - 1} moves"
        ax.set_title(lab, fontsize=9)
        _finish_map(ax, pts, arena, pad=max(box) if box else 50.0)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def all_paths_figure(runs, obstacle_radius=10.0, arena=(1000.0, 700.0)) -> Figure:
    """Every episode's path of each run, coloured by episode (paper Fig. 8).

    ``runs``: list of (title, [path, ...] in episode order, obstacles, goal)."""
    fig = Figure(figsize=(6.0 * max(len(runs), 1), 4.8), layout="constrained")
    for k, (title, paths, obstacles, goal) in enumerate(runs):
        ax = fig.add_subplot(1, max(len(runs), 1), k + 1)
        _draw_scene(ax, obstacles, goal, obstacle_radius, arena)
        cmap = matplotlib.colormaps["viridis"]
        n = max(len(paths), 1)
        pts = [np.array([[goal[0], goal[1]]])] if goal is not None else []
        for e, p in enumerate(paths):
            p = np.asarray(p)
            ax.plot(p[:, 0], p[:, 1], color=cmap(e / max(n - 1, 1)), lw=0.7, alpha=0.8, zorder=2)
            pts.append(p[:, :2])
        ax.set_title(f"{title}: all {len(paths)} episodes (dark = early, yellow = late)", fontsize=9)
        _finish_map(ax, pts, arena, pad=60.0)
    return fig


def q_coverage(q_tables: dict) -> dict:
    """robot -> share of states whose Q row is not all zero (visited at least once)."""
    return {r: float(np.any(np.asarray(q) != 0, axis=1).mean()) for r, q in sorted(q_tables.items())}


def q_coverage_figure(q_tables: dict, title=None) -> Figure:
    """Share of visited states per robot (bars) and the robots visiting each state as a heat
    map over theta bits (goal bearing, 32 bins) x obstacle sector code (8 bits)."""
    robots = sorted(q_tables)
    visited = np.array([np.any(np.asarray(q_tables[r]) != 0, axis=1) for r in robots])
    fig = Figure(figsize=(10.0, 4.6), layout="constrained")
    gs = fig.add_gridspec(1, 2, width_ratios=(1, 2.4))
    ax = fig.add_subplot(gs[0])
    shares = visited.mean(axis=1) if visited.size else np.zeros(0)
    ax.bar([f"robot {r}" for r in robots], 100 * shares, color="tab:gray")
    for k, s in enumerate(shares):
        ax.text(k, 100 * s, f"{100 * s:.2f}%\n({int(visited[k].sum())})", ha="center",
                va="bottom", fontsize=8)
    ax.set_ylabel("states visited (nonzero Q row), %")
    ax.set_ylim(0, max(100 * shares.max() * 1.35 if shares.size else 1, 1))
    ax.set_title("Q-table coverage", fontsize=9)
    ax2 = fig.add_subplot(gs[1])
    counts = visited.sum(axis=0).reshape(2 ** N_SECTORS, N_THETA_BINS) if visited.size else \
        np.zeros((2 ** N_SECTORS, N_THETA_BINS))
    im = ax2.imshow(counts.T, aspect="auto", origin="lower", interpolation="nearest",
                    cmap="magma_r", vmin=0, vmax=max(len(robots), 1),
                    extent=(-0.5, 2 ** N_SECTORS - 0.5, -0.5, N_THETA_BINS - 0.5))
    ax2.set_xlabel("obstacle sector code (0 = no obstacle sensed)")
    ax2.set_ylabel("theta bits (goal bearing bin)")
    ax2.set_title("robots that visited each state", fontsize=9)
    fig.colorbar(im, ax=ax2, label="robots", ticks=range(0, max(len(robots), 1) + 1))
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


def ablation_figure(rows, algorithms=ALGORITHMS) -> Figure:
    """Mean iterations over all training episodes per algorithm at each ablation level
    (``rows`` of :func:`analysis.ablation.run_ablations`)."""
    algorithms = list(algorithms)
    fig = Figure(figsize=(11.0, 4.4), layout="constrained")
    ax = fig.add_subplot()
    labels = [f"{r['parameter']}={r['level']}" for r in rows]
    x = np.arange(len(labels))
    for j, alg in enumerate(algorithms):
        means, yerr = _ci_bars([r["metrics"][alg]["all"] for r in rows])
        ax.errorbar(x + (j - 1.5) * 0.18, means, yerr=yerr, fmt="o", ms=4, capsize=2,
                    color=ALGORITHM_COLORS[alg], label=alg)
    ax.set_xticks(x, labels, rotation=35, ha="right", fontsize=8)
    ax.set_ylabel("mean iterations per training episode")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncols=4)
    ax.set_title("Ablations: mean iterations over all training episodes (95% CI)", fontsize=10)
    return fig


def study_figures(fig_dir: str, study, ablation_rows) -> list:
    """The study's figures in ``fig_dir``: [(path relative to fig_dir's parent, what)]."""
    os.makedirs(fig_dir, exist_ok=True)
    out = []

    def put(fig, name, what):
        save(fig, os.path.join(fig_dir, name))
        out.append((f"{os.path.basename(fig_dir)}/{name}", what))

    t, cap = study.table, study.params.max_iterations
    put(comparison_figure(t, list(ALGORITHMS)), "study_comparison.png",
        f"mean iterations per episode with 95% CI bands, {study.n_trials} trials (Fig. 7 with "
        f"statistics)")
    for alg in ALGORITHMS:
        put(iterations_figure(t, alg, cap), f"study_iterations_{alg}.png",
            f"{alg}: every trial (thin) and the mean with its 95% CI (Figs. 3b-6b with statistics)")
    put(exploration_figure(study), "study_exploration.png", "claim 6 and the joint-move effect: "
        "cells visited, displacement per move, moves without effect (mean, 95% CI)")
    if ablation_rows:
        put(ablation_figure(ablation_rows), "ablation_iterations.png",
            "mean iterations per algorithm at each ablation level")
    return out


# -- one run's figures (analyze) --------------------------------------------------------

def _final_episodes(table, trial):
    sel = table["trial"] == trial
    train = table["episode"][sel & (table["phase"] == "train")]
    ev = table["episode"][sel & (table["phase"] == "eval")]
    return (int(train.max()) if train.size else None), (int(ev.min()) if ev.size else None)


def run_figures(out: str, table: dict, caps: dict, runs: dict, box_every: int = 10,
                notes: list | None = None) -> list:
    """Paper Figs. 3-8 of an episode table in ``out``: [(file name, what)].

    ``caps``: algorithm -> iteration cap; ``runs``: algorithm -> bag data
    (:class:`analysis.bagdata.BagRun` with paths) for the path and Q-table figures;
    algorithms without one get a note in ``notes``."""
    written = []
    notes = notes if notes is not None else []

    def put(fig, name, what):
        save(fig, os.path.join(out, name))
        written.append((name, what))

    algs = algorithms_in(table)
    for alg in algs:
        put(iterations_figure(table, alg, caps.get(alg)), f"iterations_{alg}.png",
            f"iterations per episode, {alg} (paper Figs. 3b-6b)")
    put(comparison_figure(table, algs), "comparison.png",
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
                        title=f"{ALGORITHM_LABELS.get(alg, alg)}, trial {trial}", **kw),
            f"path_{alg}.png", f"final training and greedy paths, {alg} (paper Figs. 3a-6a)")
        if run.q_tables:
            put(q_coverage_figure(run.q_tables, title=f"{alg}: Q-table coverage after "
                                  f"trial {int(max(h['trial'] for h in run.q_table_headers.values()))}"),
                f"q_coverage_{alg}.png", f"Q-table coverage per robot, {alg}")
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
