"""``explore``: the design loader, the map's reading (flips, interactions, closest reading),
and a tiny design end to end -- in this process and on a real Dask LocalCluster of two
workers (byte-identical explore.csv), with the cache resuming an interrupted run."""

import os
import subprocess
import sys

import pytest

from boxpush_ros.analysis import explore as X
from boxpush_ros.analysis.ablation import run_study
from boxpush_ros.analysis.claims import FAILS, HOLDS, PARTLY
from boxpush_ros.cli.explore import main as explore_main
from boxpush_ros.core.params import ModelParams

TINY = "combine: [mean, sum]\nstep_length: [10, 20]\n"
BASE_ARGS = ["--seeds", "3", "--episodes", "4", "--max-iterations", "150", "--quiet"]


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize("text, message", [
    ("no_such_parameter: [1, 2]\n", "unknown parameter 'no_such_parameter'"),
    ("step_length: [10, abc]\n", "parameter 'step_length' level 'abc'"),
    ("step_length: [10, -5]\n", "parameter 'step_length' level '-5'"),
    ("combine: [mean, product]\n", "parameter 'combine' level 'product'"),
    ("combine: []\n", "needs a non-empty list"),
    ("step_length: [10, 10.0]\n", "given twice"),
    ("- combine\n", "expected a mapping"),
    ("combine: [mean\n", "not valid YAML"),
])
def test_design_errors_name_the_problem(tmp_path, text, message):
    path = write(tmp_path, "d.yaml", text)
    with pytest.raises(X.DesignError) as e:
        X.load_design(path)
    assert message in str(e.value) and path in str(e.value) and "\n" not in str(e.value)


def test_design_levels_and_order(tmp_path):
    path = write(tmp_path, "d.yaml", "neighbor_range: [.inf, 75]\neval_learn: [false, true]\n")
    d = X.load_design(path)
    assert d == {"neighbor_range": ["inf", "75"], "eval_learn": ["false", "true"]}
    assert X.configurations(d) == [
        {"neighbor_range": "inf", "eval_learn": "false"},
        {"neighbor_range": "inf", "eval_learn": "true"},
        {"neighbor_range": "75", "eval_learn": "false"},
        {"neighbor_range": "75", "eval_learn": "true"}]


def test_shipped_designs_load():
    for name in ("explore.yaml", "explore_reduced.yaml"):
        d = X.load_design(X.shipped_design(name))
        assert len(X.configurations(d)) >= 4


def test_cli_bad_input_exits_2(tmp_path, capsys):
    bad = write(tmp_path, "bad.yaml", "stepp_length: [1, 2]\n")
    out = str(tmp_path / "out")
    for argv in (["--design", bad, "--out", out],
                 ["--design", write(tmp_path, "ok.yaml", TINY), "--seeds", "0", "--out", out],
                 ["--design", write(tmp_path, "ok2.yaml", TINY), "--workers", "-1",
                  "--out", out],
                 ["--design", str(tmp_path / "missing.yaml"), "--out", out],
                 ["--out", out, "--set", "step_length=-1"]):
        assert explore_main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("explore: error: ") and "\n" not in err, err
    assert not os.path.exists(os.path.join(out, "explore.csv"))


@pytest.mark.slow
def test_help_exits_0():
    r = subprocess.run([sys.executable, "-m", "boxpush_ros", "explore", "--help"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "--scheduler" in r.stdout and "--design" in r.stdout


def fake(design, verdicts):
    """An Exploration with given verdicts (per config: list of 6) and no numbers."""
    configs = X.configurations(design)
    claims = [[{"id": i + 1, "verdict": v} for i, v in enumerate(vs)] for vs in verdicts]
    return X.Exploration(design, ModelParams(), 2, 0, "test", configs, [{}] * len(configs),
                         claims)


def test_flips_interactions_and_closest_reading():
    design = {"a": ["x", "y"], "b": ["u", "v"], "c": ["p", "q"]}
    # claim 1 holds only where a=y and b=v (an interaction); claim 2 is flipped by c alone
    vs = []
    for cfg in X.configurations(design):
        v1 = HOLDS if (cfg["a"], cfg["b"]) == ("y", "v") else FAILS
        v2 = PARTLY if cfg["c"] == "q" else FAILS
        vs.append([v1, v2, FAILS, FAILS, FAILS, FAILS])
    ex = fake(design, vs)
    eff = {r["parameter"]: r for r in X.main_effects(ex)}
    assert eff["a"]["comparisons"] == 4 * 6 and eff["a"]["flips"] == 2
    assert eff["a"]["per_claim"][1] == 2 and eff["b"]["per_claim"][1] == 2
    assert eff["c"]["flips"] == 4 and eff["c"]["per_claim"] == {1: 0, 2: 4, 3: 0, 4: 0, 5: 0,
                                                                 6: 0}
    assert X.main_effects(ex)[0]["parameter"] == "c"
    inter = {r["parameters"]: r for r in X.interactions(ex)}
    assert inter[("a", "b")]["interactions"] == 2 and inter[("a", "b")]["per_claim"][1] == 2
    assert inter[("a", "c")]["interactions"] == 0 and inter[("b", "c")]["interactions"] == 0
    best = X.closest(ex)
    assert [ex.configs[i] for i in best] == [{"a": "y", "b": "v", "c": "q"}]
    readings = X.claim_readings(ex)
    assert [name for name, _ in readings[1]] == ["a", "b"]
    assert dict(readings[1])["a"] == {"x": {FAILS: 4}, "y": {HOLDS: 2, FAILS: 2}}
    assert [name for name, _ in readings[2]] == ["c"]
    md = "\n".join(X.markdown(ex, figure=None))
    assert "**1 of 6**" in md and "a=y, b=v, c=q" in md


@pytest.mark.slow
def test_tiny_design_end_to_end_dask_equals_in_process_and_resumes(tmp_path):
    design = write(tmp_path, "tiny.yaml", TINY)
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    assert explore_main(["--design", design, "--out", a, "--workers", "0", *BASE_ARGS]) == 0
    csv_a = open(os.path.join(a, "explore.csv"), "rb").read()
    lines = csv_a.decode().splitlines()
    assert len(lines) == 1 + 4
    header = lines[0].split(",")
    assert header[:2] == ["combine", "step_length"]
    assert header[-6:] == [f"claim_{i}" for i in range(1, 7)]
    assert "cooperative_all_mean" in header and "separate_settle_hi" in header
    for line in lines[1:]:
        assert all(v in (HOLDS, PARTLY, FAILS) for v in line.split(",")[-6:]), line
    for name in ("explore.md", "explore.png", "explore_run.json"):
        assert os.path.getsize(os.path.join(a, name)) > 0

    # the same verdicts as the report's own study of that configuration
    params = ModelParams().with_overrides({"episodes": "4", "max_iterations": "150",
                                           "combine": "sum", "step_length": "20"})
    direct = [c["verdict"] for c in run_study(params, 3, 0).claims()]
    assert lines[4].split(",")[-6:] == direct

    # a real LocalCluster of two worker processes gives the same bytes
    assert explore_main(["--design", design, "--out", b, "--workers", "2", *BASE_ARGS]) == 0
    assert open(os.path.join(b, "explore.csv"), "rb").read() == csv_a

    # resume: a lost unit and a half-written one are recomputed, nothing else
    cache = os.path.join(a, "cache")
    files = sorted(f for f in os.listdir(cache) if f.endswith(".json"))
    # 16 units less those combine cannot change: single and (turn-taking) cooperative
    assert len(files) == 4 * 4 - 2 - 2
    os.remove(os.path.join(cache, files[0]))
    with open(os.path.join(cache, files[1]), "w") as f:
        f.write('{"key": "trunc')
    os.remove(os.path.join(a, "explore.csv"))
    assert explore_main(["--design", design, "--out", a, "--workers", "2", *BASE_ARGS]) == 0
    import json
    run = json.load(open(os.path.join(a, "explore_run.json")))
    assert run["units_run"] == 2 and run["configurations_cached_at_start"] <= 3
    assert open(os.path.join(a, "explore.csv"), "rb").read() == csv_a
    assert explore_main(["--design", design, "--out", a, "--workers", "0", *BASE_ARGS]) == 0
    run = json.load(open(os.path.join(a, "explore_run.json")))
    assert run["units_run"] == 0 and run["configurations_cached_at_start"] == 4
    assert open(os.path.join(a, "explore.csv"), "rb").read() == csv_a


def test_cache_key_follows_parameters_trials_seed_and_code():
    p = ModelParams()
    k = X.unit_key("single", p, 3, 0, "c1")
    assert k == X.unit_key("single", ModelParams(), 3, 0, "c1")
    others = {X.unit_key("shared", p, 3, 0, "c1"), X.unit_key("single", p, 4, 0, "c1"),
              X.unit_key("single", p, 3, 1, "c1"), X.unit_key("single", p, 3, 0, "c2"),
              X.unit_key("single", p.with_overrides({"omega": "0.5"}), 3, 0, "c1")}
    assert k not in others and len(others) == 5


ALTERNATIVE = {"omega": "0.7", "coop_normalize": "false", "neighbor_range": "50",
               "coop_reset_each_episode": "false", "combine": "sum",
               "team_contacts": "-60,0;0,-30;0,30", "single_contact": "-60,10"}


def _levels(name):
    """Non-default levels of a parameter to try: its other choices, or ALTERNATIVE."""
    import dataclasses
    f = {f.name: f for f in dataclasses.fields(ModelParams)}[name]
    if f.metadata.get("choices"):
        return [c for c in f.metadata["choices"] if c != f.default]
    return [ALTERNATIVE[name]]


def test_unread_parameters_change_nothing():
    """Every parameter explore keys at its default for an algorithm leaves that
    algorithm's results unchanged (tiny runs, every non-default level)."""
    base = ModelParams().with_overrides({"episodes": "3", "max_iterations": "120"})
    checked = 0
    for alg in ("single", "separate", "shared", "cooperative"):
        ref = run_study(base, 2, 0, algorithms=[alg]).metrics()[alg]
        for name in X.unread_parameters(alg, base):
            for level in _levels(name):
                p = base.with_overrides({name: level})
                assert name in X.unread_parameters(alg, p) or name == "coop_schedule"
                got = run_study(p, 2, 0, algorithms=[alg]).metrics()[alg]
                for k in ref:
                    assert (got[k] == ref[k]).all() or (
                        (got[k] != got[k]) & (ref[k] != ref[k])).all(), (alg, name, level, k)
                assert X.canonical(alg, p) == X.canonical(alg, base)
                checked += 1
    assert checked >= 18
    # and what an algorithm does read is never dropped
    assert "combine" not in X.unread_parameters("separate", base)
    assert "omega" not in X.unread_parameters("cooperative", base)
    assert "step_length" not in X.unread_parameters("single", base)


def test_claims_table_readings_and_where_each_claim_holds():
    """report.md's per-reading verdicts: ablation levels, explore's one-at-a-time slice
    (with the design's counts), and the reading named under which each claim holds."""
    from boxpush_ros.analysis.report import reading_cell, reading_verdicts, where_claims_hold

    def row(param, level, default, v):
        return {"parameter": param, "level": level, "default": default,
                "claims": [{"id": i + 1, "verdict": x} for i, x in enumerate(v)]}
    ablations = [row("combine", "mean", True, [FAILS] * 6),
                 row("combine", "sum", False, [HOLDS] + [FAILS] * 5)]
    design = {"iteration_unit": ["move", "round"], "combine": ["mean", "sum"]}
    vs = []
    for cfg in X.configurations(design):
        v4 = HOLDS if cfg == {"iteration_unit": "round", "combine": "sum"} else \
            PARTLY if cfg["iteration_unit"] == "round" else FAILS
        vs.append([FAILS, FAILS, FAILS, v4, FAILS, HOLDS])
    ex = fake(design, vs)
    ex.base = ModelParams()          # iteration_unit may not exist yet: default = first level
    readings = reading_verdicts(ablations, ex)
    assert [n for n, _lv, _c in readings[1]] == ["combine"]        # from the ablation
    assert readings[1][0][1] == [("mean", FAILS, True), ("sum", HOLDS, False)]
    # combine is ablated, so claim 4 lists only iteration_unit (from explore, with counts)
    assert [n for n, _lv, _c in readings[4]] == ["iteration_unit"]
    name, lv, counts = readings[4][0]
    assert lv == [("move", FAILS, True), ("round", PARTLY, False)]
    assert counts == {"move": (0, 2), "round": (1, 2)}
    assert readings[2] == [] and readings[6] == []
    cell = reading_cell(readings[4])
    assert "`iteration_unit` move (default): does not hold" in cell and \
        "round: partly, holds in 1/2 configurations" in cell
    assert reading_cell([]) == "no reading tried changes it"
    claims = [{"id": i, "verdict": HOLDS if i == 6 else FAILS} for i in range(1, 7)]
    where = where_claims_hold(claims, readings, ex)
    assert where[1] == "under combine=sum (one reading changed at a time)"
    assert where[4] == "under iteration_unit=round, combine=sum (1 of 4 explored configurations)"
    assert where[6] == "under our defaults" and where[2] == "under no reading tried"


def test_compact_paths_give_identical_statistics():
    """run_study's compacted poses give path_cells/move_stats bit for bit (capped episodes,
    which fill every row, included)."""
    import numpy as np

    from boxpush_ros.analysis.claims import compact_paths, move_stats, path_cells
    from boxpush_ros.core.trials import run_comparison
    p = ModelParams().with_overrides({"episodes": "5", "max_iterations": "60"})
    res = run_comparison(p, ["single", "cooperative"], 2, 0, record_paths=True)
    full_rows = 0
    for r in range(len(res.algorithms)):
        paths = res.paths[r, :res.train_episodes]
        full_rows += int(np.isfinite(paths[:, -1, 0]).sum())
        c = compact_paths(paths)
        assert isinstance(c, list) and len(c) == 1
        assert path_cells(c) == path_cells(paths)
        a, b = move_stats(c), move_stats(paths)
        assert a[0] == b[0] and a[1] == b[1]
    assert full_rows > 0          # some episodes hit the cap: no padding row at all
    odd = res.paths[0, :2].copy()
    odd[0, 3] = np.nan            # a hole inside an episode: returned as it is
    assert compact_paths(odd) is not None and compact_paths(odd).shape == odd.shape


@pytest.mark.slow
def test_scheduler_address_of_a_running_cluster(tmp_path):
    """--scheduler tcp://HOST:PORT uses a cluster started elsewhere (here: a LocalCluster
    of this test), with the same results as the in-process run."""
    import logging

    from distributed import LocalCluster
    design = write(tmp_path, "d.yaml", "combine: [mean, sum]\n")
    args = ["--design", design, "--seeds", "2", "--episodes", "3", "--max-iterations", "100",
            "--quiet"]
    assert explore_main([*args, "--out", str(tmp_path / "a"), "--workers", "0"]) == 0
    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=":0",
                      silence_logs=logging.ERROR) as cluster:
        assert explore_main([*args, "--out", str(tmp_path / "b"), "--scheduler",
                             cluster.scheduler_address]) == 0
        assert explore_main([*args, "--out", str(tmp_path / "c"), "--scheduler",
                             cluster.scheduler_address, "--workers", "2"]) == 2
    a = (tmp_path / "a" / "explore.csv").read_bytes()
    assert a == (tmp_path / "b" / "explore.csv").read_bytes()
    import json
    run = json.loads((tmp_path / "b" / "explore_run.json").read_text())
    assert run["engine"].startswith("Dask scheduler tcp://")
