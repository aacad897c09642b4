"""The main job: ``scripts/reproduce --quick`` end to end, and the claims' verdict rules.

The end-to-end test runs what CI runs on a fresh machine (after scripts/setup): the ROS 2
run (the quick study's 5 trials x four algorithms, trial-batched, recorded), the headless
study, the ablations and the report, and checks the report's structure and that its
statistics come from the bags and equal the engine's.  Tiny reports on loopback bags
(``--ros-dir``) check that the claims are the bags' (and that bags which differ from the
engine are flagged).  The verdict rules are checked on synthetic episode tables where each
claim clearly holds or clearly fails.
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


# -- the report's statistics come from the bags ---------------------------------------------

TINY = {"episodes": "4", "max_iterations": "60"}


def tiny_ros_dir(path, trials=2, changed=None):
    """An ``experiment --record --out`` directory without DDS: the loopback team's bags
    (testing.team_bag), episodes.csv and run.json.  ``changed``: {algorithm: overrides}
    whose bag is recorded with other parameters (a run that is not the engine's)."""
    from boxpush_ros.analysis.bagdata import load_bag
    from boxpush_ros.core.params import ModelParams
    from boxpush_ros.results import write_episodes_csv, write_run_json
    from boxpush_ros.testing.team_bag import record_team_bag

    params = ModelParams().with_overrides(TINY)
    os.makedirs(path / "bags")
    tables = []
    for alg in ALGS:
        p = params.with_overrides((changed or {}).get(alg, {}))
        record_team_bag(path / "bags" / alg, p, alg, trials=trials, base_seed=0)
        tables.append(load_bag(path / "bags" / alg).table)
    write_episodes_csv(path / "episodes.csv",
                       {c: np.concatenate([t[c] for t in tables]) for c in tables[0]})
    write_run_json(path / "run.json", params, command=["experiment", "--record"],
                   mode="loopback", algorithms=list(ALGS), trials=trials, base_seed=0,
                   wall_time_s=1.0, wall_time_per_algorithm_s={a: 0.25 for a in ALGS})
    return path


def tiny_report(tmp_path, ros_dir, trials):
    """``report --ros-dir`` (``--skip-ros`` when None) with tiny episodes, trials, ablation
    levels and explore design."""
    import json

    from boxpush_ros.cli.report import report

    design = tmp_path / "design.yaml"
    design.write_text("combine: [mean, sum]\n")
    out = tmp_path / "out"
    ros = ["--skip-ros"] if ros_dir is None else ["--ros-dir", str(ros_dir)]
    assert report([*ros, "--episodes", TINY["episodes"],
                   "--max-iterations", TINY["max_iterations"], "--trials", str(trials),
                   "--ablation-trials", "2", "--ablation-levels", "first",
                   "--explore-design", str(design), "--explore-workers", "0",
                   "--out", str(out)]) == 0
    load = lambda name: json.loads((out / name).read_text()) if (out / name).exists() else None
    return out, (out / "report.md").read_text(), load("claims.json"), \
        load("study/claims.json"), load("equivalence.json")


def bag_claims(ros_dir):
    """The claims computed here from the bags (load_bag -> study_from_bags -> metrics)."""
    from boxpush_ros.analysis.bagdata import load_bag
    from boxpush_ros.analysis.bagstudy import study_from_bags
    from boxpush_ros.core.params import ModelParams

    runs = {a: load_bag(ros_dir / "bags" / a) for a in ALGS}
    study = study_from_bags(runs, ModelParams().with_overrides(TINY))
    return {c["id"]: c["measured"] for c in evaluate_claims(study.metrics())}, study


@pytest.mark.slow   # bags, a tiny report with figures
@pytest.mark.timeout(600)
def test_report_on_equivalent_bags_takes_its_claims_from_them(tmp_path):
    ros_dir = tiny_ros_dir(tmp_path / "ros", trials=2)
    # the headless study has one trial more than the bags: the claims still come from
    # the bags' two trials, the headless verdicts (3 trials) are shown beside them
    out, text, claims, headless, eq = tiny_report(tmp_path, ros_dir, trials=3)
    assert eq["equal"] and eq["episodes_compared"] == 4 * 2 * 5, eq["summary"]
    assert "**every episode equal: all 40 recorded episodes" in text
    assert "**Source of the statistics**: the bags of the ROS 2 run" in text
    assert "not the reference" not in text
    measured, study = bag_claims(ros_dir)
    assert claims["source"] == "bags" and claims["trials"] == 2 == study.n_trials
    assert {c["id"]: c["measured"] for c in claims["claims"]} == measured
    # the headless study of 3 trials measures other numbers: the table is the bags'
    assert {c["id"]: c["measured"] for c in headless} != measured
    assert "| measured (the ROS 2 bags, 2 trials) |" in text
    assert "| headless study, 3 trials | verdict |" in text
    for c in claims["claims"]:
        assert c["measured"] in text
    assert (out / "figures" / "study_comparison.png").is_file()
    assert (out / "ros_analysis" / "all_paths.png").is_file()
    assert re.search(r"read into the episode table and path statistics in [\d.]+ s", text)


@pytest.mark.slow   # bags, a tiny report with figures
@pytest.mark.timeout(600)
def test_report_on_bags_that_differ_from_the_engine_flags_them(tmp_path):
    ros_dir = tiny_ros_dir(tmp_path / "ros", trials=2,
                           changed={"cooperative": {"step_length": "12"}})
    out, text, claims, headless, eq = tiny_report(tmp_path, ros_dir, trials=2)
    assert not eq["equal"]
    differing = {(d["algorithm"], d["trial"], d["episode"]) for d in eq["differences"]}
    assert differing and {a for a, _t, _e in differing} == {"cooperative"}
    assert "NOT equivalent: " in text and "The ROS 2 results are not the reference." in text
    d = eq["differences"][0]
    assert f"> * cooperative trial {d['trial']} episode {d['episode']}: " in text
    # the claims are the bags' (with the changed cooperative run), not the engine's
    measured, _study = bag_claims(ros_dir)
    assert {c["id"]: c["measured"] for c in claims["claims"]} == measured
    assert {c["id"]: c["measured"] for c in headless} != measured
    assert "| headless study, 2 trials | verdict |" in text


@pytest.mark.slow   # a tiny report with figures
@pytest.mark.timeout(600)
def test_report_with_skip_ros_says_its_statistics_are_the_headless_studys(tmp_path):
    out, text, claims, headless, eq = tiny_report(tmp_path, None, trials=2)
    assert eq is None and not (out / "ros").exists()
    assert "**Source of the statistics**: the headless study (2 trials x 4 algorithms, " \
           "`study/`): no ROS 2 run (`--skip-ros`)" in text
    assert claims["source"] == "headless" and claims["claims"] == headless
    assert "| measured (the headless study, 2 trials) |" in text


def test_report_refuses_more_ros_trials_than_trials_and_skip_ros_with_a_ros_dir(tmp_path,
                                                                                 capsys):
    from boxpush_ros.cli.report import main

    assert main(["--trials", "2", "--ros-trials", "3", "--out", str(tmp_path / "a")]) == 2
    assert "--ros-trials (3) must be at most --trials (2)" in capsys.readouterr().err
    assert main(["--skip-ros", "--ros-dir", str(tmp_path), "--out", str(tmp_path / "b")]) == 2
    assert "--skip-ros runs no ROS 2" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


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
    for name in ("all_paths.png", "path_single.png", "q_coverage_cooperative.png"):
        assert f"ros_analysis/{name}" in figs, name
    for name in ("study_comparison.png", "study_iterations_cooperative.png"):
        assert f"figures/{name}" in figs, name
    # the statistics come from the bags of the ROS 2 run (the quick study's 5 trials), and
    # the headless engine's rerun of them equals them episode by episode
    assert "**Source of the statistics**: the bags of the ROS 2 run" in text
    assert "| measured (the ROS 2 bags, 5 trials) |" in text
    assert "**every episode equal: all 220 recorded episodes" in text, text[:3000]
    import json
    eq = json.loads((out / "equivalence.json").read_text())
    assert eq["equal"] and eq["episodes_compared"] == 4 * 5 * 11
    claims = json.loads((out / "claims.json").read_text())
    assert claims["source"] == "bags" and claims["trials"] == 5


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
