"""Tests of the analysis front-end: bag -> analysis data, figures, the ``analyze`` CLI.

Bags are made without DDS by ``boxpush_ros.testing.team_bag.record_team_bag`` (the loopback team,
writing what world_sim and the learners publish).  Small runs: 3 episodes of <= 200 moves.
"""

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from boxpush_ros.analysis.bagdata import load_bag
from boxpush_ros.analysis.summary import settling_episode, summary_rows
from boxpush_ros.testing.team_bag import record_team_bag
from boxpush_ros.bag import BagError, BagWriter
from boxpush_ros.cli.analyze import main as analyze_main
from boxpush_ros.core.params import ModelParams
from boxpush_ros.core.trials import trial_seeds
from boxpush_ros.core.world import generate_obstacles
from boxpush_ros.results import (EPISODE_COLUMNS, read_episodes_csv, table_from_summaries,
                                 write_episodes_csv, write_run_json)
from boxpush_ros.team.loopback import run_loopback

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PARAMS = ModelParams(episodes=3, max_iterations=200)


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """{algorithm: (bag dir, world, finals)}: single with 2 trials, cooperative with 1."""
    root = tmp_path_factory.mktemp("bags")
    out = {}
    for alg, trials in (("single", 2), ("cooperative", 1)):
        path = root / "bags" / alg
        path.parent.mkdir(exist_ok=True)
        world, _learners, finals = record_team_bag(path, PARAMS, alg, trials=trials)
        out[alg] = (str(path), world, finals)
    return out


def _mcap(bag_dir):
    return next(os.path.join(bag_dir, n) for n in os.listdir(bag_dir) if n.endswith(".mcap"))


def _assert_tables_equal(a, b):
    for c in EPISODE_COLUMNS:
        assert a[c].dtype == b[c].dtype, c
        assert np.array_equal(a[c], b[c]), c


# -- bag -> data ----------------------------------------------------------------------

@pytest.mark.parametrize("alg", ["single", "cooperative"])
def test_bag_table_equals_loopback_summaries(bags, alg):
    path, world, finals = bags[alg]
    trials = len({s["trial"] for s in world.episodes_done})
    ref_world, _l, ref_finals = run_loopback(PARAMS, alg, trials=trials)
    ref = table_from_summaries({alg: ref_world.episodes_done}, PARAMS.episodes)
    run = load_bag(path)
    assert run.algorithm == alg and run.algorithm_source == "custom_data"
    assert run.params == PARAMS and run.warnings == []
    _assert_tables_equal(run.table, ref)
    assert sorted(run.q_tables) == sorted(ref_finals)
    for r, q in ref_finals.items():
        assert np.array_equal(run.q_tables[r], q)
    # a bare .mcap reads the same
    _assert_tables_equal(load_bag(_mcap(path)).table, ref)


@pytest.mark.parametrize("alg", ["single", "cooperative"])
def test_paths_start_pose_and_length(bags, alg):
    run = load_bag(bags[alg][0])
    t = run.table
    assert len(run.paths) == len(t["episode"])
    for k in range(len(t["episode"])):
        p = run.paths[(int(t["trial"][k]), int(t["episode"][k]))]
        assert p.shape == (t["iterations"][k] + 1, 3)
        assert tuple(p[0]) == (PARAMS.start_x, PARAMS.start_y, math.radians(PARAMS.start_phi_deg))
        assert np.all(np.isfinite(p))


def test_scene_obstacles_and_goal(bags):
    run = load_bag(bags["single"][0])
    assert sorted(run.obstacles) == [0, 1]
    for trial in (0, 1):
        expected = generate_obstacles(PARAMS, trial_seeds(0, trial)[0])
        assert np.array_equal(run.obstacles[trial], expected)
    assert run.goal == (PARAMS.goal_x, PARAMS.goal_y, PARAMS.goal_radius)


@pytest.mark.parametrize("alg", ["separate", "shared", "cooperative", "single"])
def test_algorithm_inferred_without_custom_data(tmp_path, alg):
    p = ModelParams(episodes=1, max_iterations=30)
    record_team_bag(tmp_path / "x", p, alg, custom_data=False, robot_topics=False)
    run = load_bag(tmp_path / "x")
    assert (run.algorithm, run.algorithm_source, run.params) == (alg, "inferred", None)


def test_legacy_step_records_take_pose_from_box_pose(tmp_path):
    p = ModelParams(episodes=2, max_iterations=40)
    record_team_bag(tmp_path / "new", p, "shared", robot_topics=False)
    record_team_bag(tmp_path / "old", p, "shared", robot_topics=False, legacy_step=True)
    new, old = load_bag(tmp_path / "new"), load_bag(tmp_path / "old")
    _assert_tables_equal(new.table, old.table)
    assert new.paths.keys() == old.paths.keys()
    for k in new.paths:
        assert np.array_equal(new.paths[k], old.paths[k])


def test_settling_episode_definition():
    assert settling_episode([100.0] * 30) == 1.0
    curve = [1000.0] * 10 + [100.0] * 30
    # MA over 5 episodes is within 20% of 100 only once all 5 are 100s: episode 15
    assert settling_episode(curve) == 15.0
    assert math.isnan(settling_episode([]))


# -- bag vs episodes.csv ------------------------------------------------------------

@pytest.fixture(scope="module")
def csv_run(bags, tmp_path_factory):
    """The same runs as an experiment-style run directory: episodes.csv + run.json."""
    d = tmp_path_factory.mktemp("csvrun")
    runs = {alg: bags[alg][1].episodes_done for alg in ("single", "cooperative")}
    write_episodes_csv(str(d / "episodes.csv"), table_from_summaries(runs, PARAMS.episodes))
    write_run_json(str(d / "run.json"), PARAMS)
    return d


def test_bag_and_csv_give_same_summary(bags, csv_run):
    csv_table = read_episodes_csv(str(csv_run / "episodes.csv"))
    for alg in ("single", "cooperative"):
        bag_table = load_bag(bags[alg][0]).table
        sub = {c: v[csv_table["algorithm"] == alg] for c, v in csv_table.items()}
        _assert_tables_equal(bag_table, sub)
        a = summary_rows(bag_table, PARAMS.max_iterations)
        b = summary_rows(sub, PARAMS.max_iterations)
        assert repr(a) == repr(b)   # repr: NaN == NaN


@pytest.mark.slow   # figures
def test_cli_bag_and_csv_write_identical_summary_csv(bags, csv_run, tmp_path, capsys):
    bag_dir = os.path.dirname(bags["single"][0])      # directory containing bags/<alg>/
    assert analyze_main([bag_dir, "--out", str(tmp_path / "a"), "--quiet"]) == 0
    assert analyze_main([str(csv_run), "--out", str(tmp_path / "b"), "--quiet"]) == 0
    a = (tmp_path / "a" / "summary.csv").read_text()
    assert a == (tmp_path / "b" / "summary.csv").read_text()
    assert "single" in a and "cooperative" in a
    md = (tmp_path / "b" / "summary.md").read_text()
    assert "skipped" in md and "Settling episode" in md


@pytest.mark.slow   # figures
def test_cli_on_bags_writes_pngs_and_summaries(bags, tmp_path, capsys):
    out = tmp_path / "out"
    args = [bags["single"][0], _mcap(bags["cooperative"][0]), "--out", str(out)]
    assert analyze_main(args) == 0
    names = set(os.listdir(out))
    expected = {"summary.md", "summary.csv", "comparison.png", "all_paths.png"}
    for alg in ("single", "cooperative"):
        expected |= {f"iterations_{alg}.png", f"path_{alg}.png", f"q_coverage_{alg}.png"}
    assert expected <= names
    for n in names:
        if n.endswith(".png"):
            assert (out / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [n for n in names if "partial" in n]
    # an existing analysis is not overwritten without --force
    before = (out / "summary.md").read_bytes()
    capsys.readouterr()
    assert analyze_main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--force" in err
    assert (out / "summary.md").read_bytes() == before
    assert analyze_main(args + ["--force", "--quiet"]) == 0


def test_run_analysis_returns_what_it_wrote(bags, tmp_path):
    """The report takes the figure list and bag data as values (no summary.md parsing)."""
    from boxpush_ros.cli.analyze import run_analysis
    out = tmp_path / "values"
    res = run_analysis([os.path.dirname(bags["single"][0])], str(out))
    md = (out / "summary.md").read_text()
    assert res.figures
    assert {n for n, _ in res.figures} == {n for n in os.listdir(out) if n.endswith(".png")}
    for name, what in res.figures:
        assert (out / name).is_file() and f"* [{name}]({name}) — {what}" in md
    assert set(res.bag_runs) == {"single", "cooperative"}
    assert res.bag_runs["single"].paths and res.caps == {"single": 200, "cooperative": 200}
    assert [r["algorithm"] for r in res.rows] == ["single", "cooperative"]


# -- bad input ------------------------------------------------------------------------

def _snapshot(d):
    return {os.path.join(r, f): open(os.path.join(r, f), "rb").read()
            for r, _ds, fs in os.walk(d) for f in fs}


def _bad_inputs(root, bags):
    root.mkdir()
    text = root / "notes.txt"
    text.write_text("not a bag\n")
    garbage = root / "garbage.mcap"
    garbage.write_bytes(os.urandom(5000))
    magic_garbage = root / "magic.mcap"
    magic_garbage.write_bytes(b"\x89MCAP0\r\n" + os.urandom(5000))
    data = open(_mcap(bags["single"][0]), "rb").read()
    header_only = root / "header_only.mcap"
    header_only.write_bytes(data[:60])
    foreign = root / "foreign"
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String
    with BagWriter(foreign) as w:
        w.add_topic("/chatter", "std_msgs/msg/String")
        w.write("/chatter", serialize_message(String(data="hi")), 1)
    empty_dir = root / "empty_dir"
    empty_dir.mkdir()
    return {"text file": str(text), "missing": str(root / "nope"), "garbage mcap": str(garbage),
            "magic + garbage": str(magic_garbage), "truncated to its header": str(header_only),
            "no boxpush topics": str(foreign), "empty directory": str(empty_dir)}


def test_bad_inputs_exit_2_one_line_out_untouched(bags, tmp_path, capsys):
    inputs = _bad_inputs(tmp_path / "bad", bags)
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    before = _snapshot(out)
    for what, path in inputs.items():
        capsys.readouterr()
        # a good input first: nothing may be written before every input is checked
        rc = analyze_main([bags["single"][0], path, "--out", str(out)])
        err = capsys.readouterr().err
        assert rc == 2, what
        assert err.count("\n") == 1 and "Traceback" not in err, (what, err)
        assert path in err or os.path.basename(path) in err, (what, err)
        assert _snapshot(out) == before, what
    assert not (tmp_path / "fresh").exists()
    assert analyze_main([inputs["garbage mcap"], "--out", str(tmp_path / "fresh")]) == 2
    assert not (tmp_path / "fresh").exists()


def test_bad_input_subprocess_no_traceback(bags, tmp_path):
    inputs = _bad_inputs(tmp_path / "bad", bags)
    r = subprocess.run([sys.executable, "-m", "boxpush_ros", "analyze", inputs["magic + garbage"],
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("fraction", [pytest.param(0.3, marks=pytest.mark.slow), 0.6,
                                      pytest.param(0.9, marks=pytest.mark.slow)])
def test_truncated_mcap_reads_complete_part_or_fails_in_one_line(bags, tmp_path, capsys, fraction):
    path, world, _finals = bags["single"]
    data = open(_mcap(path), "rb").read()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * fraction)])
    whole = load_bag(path)
    full = whole.table
    try:
        run = load_bag(cut)
    except BagError as e:
        assert "\n" not in str(e) and str(cut) in str(e)
    else:
        n = len(run.table["episode"])
        assert run.truncated and n <= len(full["episode"])
        for c in EPISODE_COLUMNS:     # the complete part, exactly
            assert np.array_equal(run.table[c], full[c][:n]), c
        for k, p in run.paths.items():
            ref = whole.paths[k]
            assert np.array_equal(p, ref[:len(p)])
    out = tmp_path / "out"
    rc = analyze_main([str(cut), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc in (0, 2)
    if rc == 2:
        assert err.count("\n") == 1 and not out.exists()
    else:
        assert (out / "summary.csv").exists()
