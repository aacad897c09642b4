"""``render_mode="rgb_array"``: the arena drawn as the path figures draw it.

The scene (arena outline, red obstacle discs, black goal ring) and the path so far with a
box outline every ``every`` moves come from :mod:`boxpush_ros.analysis.figures`; on top
of them the box at its current pose and each robot's contact point with its sensing disc.
matplotlib's Agg canvas renders the figure into an (H, W, 3) uint8 array.
"""

from __future__ import annotations

import numpy as np


def arena_frame(arena, title: str | None = None, every: int = 10, size=(6.0, 4.4),
                dpi: int = 80) -> np.ndarray:
    """(H, W, 3) uint8 image of ``arena`` (an :class:`~boxpush_ros.envs.arena.Arena`)."""
    # matplotlib is imported here: an env that never renders does not load it
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Polygon

    from ..analysis import figures
    from ..core import state

    p = arena.params
    fig = Figure(figsize=size, dpi=dpi, layout="constrained")
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    goal = (p.goal_x, p.goal_y, p.goal_radius)
    figures.draw_scene(ax, arena.obstacles, goal, p.obstacle_radius,
                        (p.arena_width, p.arena_height))
    path = np.asarray(arena.path, dtype=np.float64)
    figures.draw_path(ax, path, (p.box_length, p.box_width), every, "tab:blue", None)
    x, y, phi = arena.pose
    ax.add_patch(Polygon(figures.box_corners(x, y, phi, p.box_length, p.box_width),
                         closed=True, fc="tab:blue", ec="navy", alpha=0.35, zorder=4))
    for i in range(arena.n_robots):
        px, py = state.contact_point(x, y, phi, *arena.contacts[i])
        ax.add_patch(Circle((px, py), p.sensing_radius, fill=False, ec="tab:green", lw=0.6,
                            ls="--", zorder=4))
        ax.plot(px, py, "o", color="tab:green", ms=4, zorder=6)
    figures.finish_map(ax, [path[:, :2], np.array([[p.goal_x, p.goal_y]])],
                        (p.arena_width, p.arena_height), pad=max(p.box_length, p.box_width))
    ax.set_title(title or f"layout seed {arena.layout_seed}: move {arena.moves}"
                 + (", goal reached" if arena.reached else ""), fontsize=9)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()
