"""The main job: ``scripts/reproduce --quick`` end to end, and the claims' verdict rules.

The end-to-end test runs what CI runs on a fresh machine (after scripts/setup): the ROS 2
run (four algorithms, recorded), the headless study, the ablations and the report, and
checks the report's structure.  The verdict rules are checked on synthetic episode tables
where each claim clearly holds or clearly fails.
"""

import os
import re
import subprocess

import numpy as np
import pytest

from boxpush_ros.analysis.claims import (FAILS, HOLDS, NA, PARTLY, evaluate_claims, move_stats,
                                         path_cells, trial_metrics, verdict, windows)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ALGS = ("single", "separate", "shared", "cooperative")


# -- synthetic tables -------------------------------------------------------------------

def make_table(curves: dict) -> dict:
    """Episode table from {algorithm: (trials, episodes) iterations}; one eval episode each."""
    cols = {c: [] for c in ("algorithm", "trial", "layout_seed", "learning_seed", "episode",
                            "phase", "iterations", "rounds", "reached_goal", "return",
                            "collisions")}
    for alg, mat in curves.items():
        mat = np.asarray(mat)
        for t, row in enumerate(mat):
            for e, it in enumerate(list(row) + [row[-1]]):
                cols["algorithm"].append(alg)
                cols["trial"].append(t)
                cols["layout_seed"].append(t)
                cols["learning_seed"].append(t)
                cols["episode"].append(e)
                cols["phase"].append("train" if e < len(row) else "eval")
                cols["iterations"].append(int(it))
                cols["rounds"].append(int(it))
                cols["reached_goal"].append(1)
                cols["return"].append(0.0)
                cols["collisions"].append(0)
    out = {k: np.array(v, dtype=object if k in ("algorithm", "phase") else None)
           for k, v in cols.items()}
    return out


def curve(start, floor, settle_ep, n=80, trials=30, noise=0.03, seed=0, slope_end=None):
    """Exponential-ish decay from ``start`` to ``floor`` by ``settle_ep``, then flat (or a
    linear decline to ``slope_end`` when given), multiplicative noise."""
    rng = np.random.default_rng(seed)
    e = np.arange(n)
    if slope_end is not None:
        base = start + (slope_end - start) * e / (n - 1)
    else:
        base = np.where(e < settle_ep, start + (floor - start) * e / settle_ep, floor)
    return np.maximum(1, base[None, :] * (1 + noise * rng.standard_normal((trials, n))))


def holding_data():
    curves = {"single": curve(700, 120, 15, seed=1),
              "separate": curve(1600, None, None, seed=2, slope_end=500),
              "shared": curve(900, 300, 15, seed=3),
              "cooperative": curve(300, 80, 8, seed=4)}
    rng = np.random.default_rng(5)
    cells = {"single": 200 + rng.normal(0, 5, 30), "separate": 600 + rng.normal(0, 5, 30),
             "shared": 500 + rng.normal(0, 5, 30), "cooperative": 400 + rng.normal(0, 5, 30)}
    return make_table(curves), cells


def failing_data():
    # reversed: single gets worse, separate settles at once and is the best, shared is worse
    # than separate and unsettled, cooperative is the slowest; the single agent explores most
    curves = {"single": curve(150, None, None, seed=1, slope_end=900),
              "separate": curve(100, 100, 1, seed=2),
              "shared": curve(150, None, None, seed=3, slope_end=400),
              "cooperative": curve(300, None, None, seed=4, slope_end=1900)}
    rng = np.random.default_rng(6)
    cells = {"single": 900 + rng.normal(0, 5, 30), "separate": 300 + rng.normal(0, 5, 30),
             "shared": 300 + rng.normal(0, 5, 30), "cooperative": 300 + rng.normal(0, 5, 30)}
    return make_table(curves), cells


def test_verdict_rules_hold_on_a_table_where_the_claims_hold():
    table, cells = holding_data()
    rows = evaluate_claims(trial_metrics(table, explore=cells, max_iterations=2000))
    assert [r["id"] for r in rows] == [1, 2, 3, 4, 5, 6]
    for r in rows:
        assert r["verdict"] == HOLDS, (r["id"], r["measured"], r["conditions"])


def test_verdict_rules_fail_on_a_table_where_the_claims_fail():
    table, cells = failing_data()
    rows = evaluate_claims(trial_metrics(table, explore=cells, max_iterations=2000))
    for r in rows:
        assert r["verdict"] == FAILS, (r["id"], r["measured"], r["conditions"])


def test_partly_and_undecidable():
    assert verdict([("a", True), ("b", False)]) == PARTLY
    assert verdict([("a", True), ("b", None)]) == NA
    assert verdict([("a", True), ("b", True)]) == HOLDS
    assert verdict([("a", False)]) == FAILS
    # one trial: no confidence interval, nothing can be decided
    table, cells = holding_data()
    one = {k: v[table["trial"] == 0] for k, v in table.items()}
    rows = evaluate_claims(trial_metrics(one, explore={a: c[:1] for a, c in cells.items()}))
    assert all(r["verdict"] == NA for r in rows)


def test_claim6_is_na_without_paths():
    table, _cells = holding_data()
    rows = evaluate_claims(trial_metrics(table))
    assert rows[5]["verdict"] == NA and rows[0]["verdict"] == HOLDS


def test_windows_scale_with_the_number_of_episodes():
    assert windows(80) == {"n": 80, "first": 10, "last": 20, "mid": (40, 60), "end": (60, 80),
                           "settle_max": 30}
    w = windows(10)
    assert w["first"] == 2 and w["last"] == 2 and w["settle_max"] == 4


def test_path_cells_and_move_stats():
    p = np.array([[0, 0, 0], [10, 0, 0], [10, 0, 0.2], [10, 0, 0.2], [45, 0, 0],
                  [np.nan, np.nan, np.nan]])
    assert path_cells([p], 20.0) == 2        # cells (0,0) and (2,0)
    d, still = move_stats([p])
    assert d == pytest.approx(45 / 4) and still == pytest.approx(1 / 4)


# -- end to end ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "run"
    proc = subprocess.run([os.path.join(REPO, "scripts", "reproduce"), "--quick", "--out",
                           str(out)], cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return out, proc


# the first test also pays for the fixture (scripts/reproduce --quick: ROS 2 team runs)
@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_quick_reproduce_writes_the_report(quick_run):
    out, proc = quick_run
    report = out / "report.md"
    assert report.is_file()
    assert str(report) in proc.stdout
    assert "[reproduce] ros2" in proc.stderr or "experiment:" in proc.stderr  # progress shown
    text = report.read_text()
    # the claims table: six rows, each with a verdict
    rows = re.findall(r"^\| (\d) \| (.+) \| \*\*(holds|partly|does not hold)\*\* \|$", text, re.M)
    na_rows = re.findall(r"^\| (\d) \| .+ \| n/a \|$", text, re.M)
    ids = sorted([int(r[0]) for r in rows] + [int(r) for r in na_rows])
    assert ids == [1, 2, 3, 4, 5, 6], text[:3000]
    assert "### Verdict rules" in text
    # the ablation table covers every choice
    assert "## Ablation" in text
    for name in ("combine", "coop_normalize", "neighbor_range", "step_length",
                 "rotation_step_deg", "sensing_radius", "epsilon_schedule", "eval_learn"):
        assert re.search(rf"^\| `{name}` \| ", text, re.M), name
    assert "## Exactly what was run" in text and "Versions:" in text and "Seeds:" in text
    # the claims under every reading, the paper's figures, the explore map
    assert "| verdict under each reading | verdict |" in text and "the paper's numbers" in text
    assert "**Where each claim holds**: claim 1 under " in text
    assert "### The closest reading beside the paper's figures" in text
    assert "## The claims over the space of readings (`explore`)" in text
    assert "explore/explore.png" in text and (out / "explore" / "explore.csv").is_file()
    # every referenced figure exists
    figs = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert len(figs) >= 10
    for f in figs:
        assert (out / f).is_file(), f
    for name in ("comparison.png", "all_paths.png", "path_single.png", "iterations_cooperative.png"):
        assert f"ros_analysis/{name}" in figs, name


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_quick_reproduce_recorded_one_bag_per_algorithm(quick_run):
    out, _proc = quick_run
    for alg in ALGS:
        bag = out / "ros" / "bags" / alg
        assert bag.is_dir(), bag
        assert any(p.suffix == ".mcap" for p in bag.iterdir())
    assert (out / "study" / "episodes.csv").is_file()
    assert (out / "ablations.json").is_file()
