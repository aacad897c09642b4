"""Figures a reader can trust at a glance: labelled cap line, bands clipped at the cap,
legends off the data, ablation defaults marked, greedy-path titles, shared-table coverage,
and the summary/report text that goes with them (versions line, short-run windows)."""

import os
import re

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection

from boxpush_ros.analysis import figures as F
from boxpush_ros.analysis.summary import FIRST_WINDOW, LAST_WINDOW, format_summary, \
    summary_markdown, summary_rows, window_note
from boxpush_ros.results import EPISODE_COLUMNS, ament_package_version, versions

ALGS = ("single", "separate", "shared", "cooperative")
CAP = 100


def episode_table(curves: dict) -> dict:
    """Episode table from {algorithm: (trials, episodes) iterations}, one eval episode each
    (reaching the goal unless at the cap)."""
    rows = []
    for alg, mat in curves.items():
        for t, row in enumerate(np.asarray(mat)):
            for e, it in enumerate(list(row) + [row[-1]]):
                rows.append((alg, t, t, t, e, "train" if e < len(row) else "eval", int(it),
                             int(it), int(it < CAP), 0.0, 0))
    cols = list(zip(*rows))
    return {c: np.array(v, dtype=object if c in ("algorithm", "phase") else None)
            for c, v in zip(EPISODE_COLUMNS, cols)}


def noisy_table(trials=3, episodes=12, seed=0):
    """Curves near the cap with a large spread: with 3 trials the t-interval exceeds it."""
    rng = np.random.default_rng(seed)
    return episode_table({a: np.clip(rng.normal(80, 25, (trials, episodes)), 5, CAP).round()
                          for a in ALGS})


def rendered(fig):
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


def legends(fig):
    return list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend()]


def data_points(ax):
    """Display coordinates of every plotted line vertex and band vertex."""
    pts = [ax.transData.transform(np.column_stack(l.get_data()).astype(float))
           for l in ax.lines if len(l.get_xdata())]
    for c in ax.collections:
        for p in c.get_paths():
            pts.append(ax.transData.transform(p.vertices))
    pts = np.concatenate(pts) if pts else np.zeros((0, 2))
    return pts[np.isfinite(pts).all(axis=1)]


def assert_legends_clear(fig):
    renderer = rendered(fig)
    figbox = fig.bbox
    legs = legends(fig)
    assert legs, "figure has no legend"
    for leg in legs:
        box = leg.get_window_extent(renderer)
        # not cut off by the figure's edge
        assert box.x0 >= figbox.x0 - 1 and box.x1 <= figbox.x1 + 1, (box, figbox)
        assert box.y0 >= figbox.y0 - 1 and box.y1 <= figbox.y1 + 1, (box, figbox)
        for ax in fig.axes:
            pts = data_points(ax)
            inside = ((pts[:, 0] > box.x0) & (pts[:, 0] < box.x1) &
                      (pts[:, 1] > box.y0) & (pts[:, 1] < box.y1))
            assert not inside.any(), f"legend covers {int(inside.sum())} data points"


def cap_lines(ax, cap):
    return [l for l in ax.lines if len(l.get_ydata()) and
            np.all(np.asarray(l.get_ydata(), dtype=float) == cap)]


def assert_cap_labelled(fig, cap):
    rendered(fig)
    ax = fig.axes[0]
    lines = cap_lines(ax, cap)
    assert len(lines) == 1, "one cap line"
    label = lines[0].get_label()
    assert "cap" in label and str(cap) in label and not label.startswith("_")
    texts = [t.get_text() for leg in legends(fig) for t in leg.get_texts()]
    assert label in texts, texts


def band_vertices(ax):
    v = [p.vertices for c in ax.collections if isinstance(c, PolyCollection)
         for p in c.get_paths()]
    return np.concatenate(v) if v else np.zeros((0, 2))


def test_bands_would_exceed_the_cap_without_clipping():
    # the premise of the clipping tests: this table's 95% CI goes above the cap
    from boxpush_ros.analysis.stats import mean_ci_curve
    from boxpush_ros.analysis.summary import per_trial_matrix
    _m, _lo, hi = mean_ci_curve(per_trial_matrix(noisy_table(), "separate"))
    assert np.nanmax(hi) > CAP


@pytest.mark.parametrize("make", [
    lambda t: F.iterations_figure(t, "separate", CAP),
    lambda t: F.comparison_figure(t, list(ALGS), CAP),
], ids=["iterations", "comparison"])
def test_iteration_figures_cap_label_clipped_bands_clear_legend(make):
    fig = make(noisy_table())
    assert_cap_labelled(fig, CAP)
    v = band_vertices(fig.axes[0])
    assert len(v) and v[:, 1].max() <= CAP and v[:, 1].min() >= 0
    assert_legends_clear(fig)


def test_single_trial_iterations_figure_labels_its_cap():
    fig = F.iterations_figure(noisy_table(trials=1), "single", CAP)
    assert_cap_labelled(fig, CAP)
    assert_legends_clear(fig)


def ablation_rows():
    rng = np.random.default_rng(1)
    rows = []
    for name, levels in (("combine", ("mean", "sum")), ("step_length", ("10", "5", "20"))):
        for k, level in enumerate(levels):
            rows.append({"parameter": name, "level": level, "default": k == 0,
                         "metrics": {a: {"all": rng.normal(50 + 10 * k, 5, 4)} for a in ALGS}})
    return rows


def test_ablation_figure_marks_each_default_and_keeps_the_legend_off_the_data():
    rows = ablation_rows()
    fig = F.ablation_figure(rows, max_iterations=CAP)
    rendered(fig)
    labels = [t.get_text() for t in fig.axes[0].get_xticklabels()]
    assert [l.endswith("(default)") for l in labels] == [r["default"] for r in rows], labels
    assert labels[:4] == ["combine=mean (default)", "combine=sum", "step_length=10 (default)",
                          "step_length=5"]
    assert_cap_labelled(fig, CAP)
    assert_legends_clear(fig)


def test_greedy_path_titles_say_whether_the_goal_was_reached():
    path = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [20.0, 5.0, 0.1]])
    fig = F.path_figure(path, path, np.zeros((0, 2)), (800.0, 700.0, 30.0),
                        train_reached=True, eval_reached=False)
    titles = [ax.get_title() for ax in fig.axes]
    assert titles[0].endswith("2 moves, goal reached"), titles
    assert titles[1].endswith("2 moves, goal NOT reached"), titles
    # the table decides: _reached reads reached_goal of (trial, episode)
    t = noisy_table(trials=1, episodes=4)
    sel = (t["algorithm"] == "single")
    t = {c: v[sel] for c, v in t.items()}
    for e in range(5):
        assert F._reached(t, 0, e) == bool(t["reached_goal"][e])
    assert F._reached(t, 0, None) is None and F._reached(t, 7, 0) is None


def test_path_figures_draw_each_outline_and_each_episode():
    """The box outline every ``every`` moves and at the last pose (one collection), the
    path line and its start; Fig. 8: one line per episode with that episode's vertices."""
    rng = np.random.default_rng(1)
    path = np.column_stack([np.cumsum(rng.random(26)), np.cumsum(rng.random(26)),
                            rng.random(26)])
    fig = F.path_figure(path, None, np.zeros((0, 2)), (800.0, 700.0, 30.0), box=(12.0, 8.0),
                        every=10)
    ax = fig.axes[0]
    outlines = [p.vertices[:4] for c in ax.collections if isinstance(c, PolyCollection)
                for p in c.get_paths()]
    assert len(outlines) == 4                            # poses 0, 10, 20 and the last, 25
    for got, k in zip(outlines, (0, 10, 20, 25)):
        assert np.allclose(got, F.box_corners(*path[k], 12.0, 8.0))
    assert any(np.array_equal(l.get_xydata(), path[:, :2]) for l in ax.lines)
    paths = [path[:n] for n in (5, 9, 26)]
    fig = F.all_paths_figure([("run", paths, np.zeros((0, 2)), (800.0, 700.0, 30.0))])
    (lines,) = [c for c in fig.axes[0].collections if not isinstance(c, PolyCollection)]
    segs = lines.get_segments()
    assert len(segs) == 3 and all(np.array_equal(s, p[:, :2]) for s, p in zip(segs, paths))
    colors = lines.get_colors()
    assert len(colors) == 3 and not np.allclose(colors[0], colors[-1])   # by episode
    assert fig.axes[0].get_title() == "run: all 3 episodes (dark = early, yellow = late)"


def test_shared_table_coverage_counts_one_table():
    rng = np.random.default_rng(2)
    q = np.zeros((8192, 6))
    q[rng.choice(8192, 300, replace=False)] = 1.0
    shared = F.q_coverage_figure({0: q, 1: q.copy(), 2: q.copy()}, table_of_robot=(0, 0, 0))
    bars = shared.axes[0]
    assert len(bars.patches) == 1
    label = bars.get_xticklabels()[0].get_text()
    assert "shared" in label and "0, 1, 2" in label
    assert bars.patches[0].get_height() == pytest.approx(100 * 300 / 8192)
    assert "shared" in bars.get_title() and "shared" in shared.axes[1].get_title()
    separate = F.q_coverage_figure({0: q, 1: np.zeros_like(q), 2: q}, table_of_robot=(0, 1, 2))
    assert len(separate.axes[0].patches) == 3
    assert "robots' Q-tables" in separate.axes[1].get_title()


def test_versions_name_the_installed_rclpy():
    v = versions()["rclpy"]
    assert v != "unknown" and re.match(r"^\d+\.\d+\.\d+", v), v
    xml = ament_package_version("rclpy")
    assert xml and v.startswith(xml)
    from importlib import metadata
    try:
        wheel = metadata.version("ros-jazzy-rclpy")
    except metadata.PackageNotFoundError:
        wheel = None
    if wheel:                                # the PyPI wheels: their release is named too
        assert wheel in v


def test_ament_package_version_reads_package_xml(tmp_path, monkeypatch):
    share = tmp_path / "share"
    (share / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
    (share / "ament_index" / "resource_index" / "packages" / "demo_pkg").write_text("")
    (share / "demo_pkg").mkdir()
    (share / "demo_pkg" / "package.xml").write_text(
        "<package format='3'><name>demo_pkg</name><version>1.2.3</version></package>")
    monkeypatch.setenv("AMENT_PREFIX_PATH", f"{tmp_path}{os.pathsep}/nonexistent")
    assert ament_package_version("demo_pkg") == "1.2.3"
    assert ament_package_version("not_a_pkg") is None


def test_short_run_summary_says_which_episodes_the_windows_cover():
    assert FIRST_WINDOW + LAST_WINDOW == 30
    short = summary_rows(noisy_table(trials=3, episodes=12), CAP)
    md = summary_markdown(short, ["synthetic"], [], [])
    want = "with 12 training episodes 'first 10' = episodes 1-10 and 'last 20' = episodes 1-12"
    assert want in md and "overlap" in md
    assert want in format_summary(short)
    long = summary_rows(noisy_table(trials=3, episodes=40), CAP)
    assert "overlap" not in summary_markdown(long, ["synthetic"], [], [])
    assert window_note([40]) is None
    assert window_note([25]).endswith("'last 20' = episodes 6-25.")
