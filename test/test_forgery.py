"""A forger that copies the learners' identities (issue 9 s3; msg_docs/recovery.md,
"Team key"): over ROS, separate processes, a K = 1 and a trial-batched cooperative
team with a third process (boxpush_ros/testing/thief.py) that reads robot 0's and 1's
identities from their ``progress`` and sends well-formed commands and deltas with them,
before the real ones.  With the team key (the launchers' default) every forgery is
dropped as ``forged`` and the results equal train's; without it the same forger
changes them."""

import glob
import re
import sys

import numpy as np
import pytest

from boxpush_ros.core.params import ModelParams
from boxpush_ros.core.trials import run_comparison
from boxpush_ros.nodes.launch import run_team_processes
from test_ros_team import assert_matches_engine

RUN = ModelParams().with_overrides(dict(episodes=6, max_iterations=250))


def run_with_thief(tmp_path, batch: bool, team_key: bool):
    thief = [sys.executable, "-m", "boxpush_ros.testing.thief", "--robots", "3"] \
        + (["--batch"] if batch else [])
    trials = 2 if batch else 1
    # (without a key the forged deltas of a batched team hold it up, and the world's
    # re-sends every step_timeout get it going again: a short one)
    run = run_team_processes(RUN, "cooperative", trials=trials, timeout=400, batch=batch,
                             log_dir=str(tmp_path), extra_commands=[thief],
                             team_key=team_key, step_timeout=5.0 if team_key else 0.5)
    (log,) = [p for p in glob.glob(str(tmp_path / "*_3.log")) if "thief:" in open(p).read()]
    line = [ln for ln in open(log).read().splitlines() if ln.startswith("thief:")][0]
    print(line)
    got = re.match(r"thief: copied identities \[0, 1\]; sent (\d+) command\(s\), (\d+) "
                   r"delta\(s\), (\d+) replay", line)
    assert got, line
    run.replays = int(got.group(3))
    return run, trials, int(got.group(1)), int(got.group(2))


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("batch", [False, True], ids=["k1", "batched"])
def test_identity_thief_is_dropped_with_a_team_key(tmp_path, batch):
    run, trials, commands, deltas = run_with_thief(tmp_path, batch, team_key=True)
    assert_matches_engine(run, RUN, "cooperative", trials)
    assert commands > 20 and deltas > 10
    world = run.dropped["world_sim"].get("forged", 0)
    peers = [run.dropped[f"learner_{i}"].get("forged", 0) for i in (0, 2)]
    # (the thief goes on after the world's end with what it has not answered yet)
    assert world > 20 and min(peers) > 20, run.dropped
    assert not any(d.get("foreign") for d in run.dropped.values()), run.dropped
    # replays of genuine messages (valid MACs) are dropped by their step ids
    assert run.replays > 40
    assert run.dropped["world_sim"].get("stale", 0) + \
        run.dropped["world_sim"].get("duplicate", 0) > 10, run.dropped
    assert sum(run.dropped[f"learner_{i}"].get(c, 0) for i in range(3)
               for c in ("stale", "duplicate")) > 10, run.dropped


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("batch", [False, True], ids=["k1", "batched"])
def test_identity_thief_changes_results_without_a_team_key(tmp_path, batch):
    run, trials, commands, _deltas = run_with_thief(tmp_path, batch, team_key=False)
    assert commands > 20
    ref = run_comparison(RUN, ["cooperative"], trials, 0)
    got = sorted(run.episodes, key=lambda e: (e["trial"], e["episode"]))
    iterations = np.array([e["iterations"] for e in got]).reshape(trials, -1)
    returns = np.array([e["return"] for e in got]).reshape(trials, -1)
    assert not (np.array_equal(iterations, ref.episodes["iterations"])
                and np.array_equal(returns, ref.episodes["return"]))
    assert not any(d.get("forged") for d in run.dropped.values()), run.dropped


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("flag", [[], ["--no-team-key"]], ids=["key", "no_key"])
def test_experiment_gives_each_team_a_key_unless_told_not_to(flag, tmp_path, ros_env):
    """``experiment`` (the CLI): a team key by default, none with --no-team-key; run.json
    says which; the episodes are train's either way."""
    import json
    import subprocess

    from boxpush_ros.results import read_episodes_csv
    out = tmp_path / "ros"
    p = subprocess.run([sys.executable, "-m", "boxpush_ros", "experiment", "--algorithm",
                        "single", "--episodes", "2", "--max-iterations", "60", "--quiet",
                        "--out", str(out), *flag], env=ros_env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    run = json.loads((out / "run.json").read_text())
    assert run["team_key"] is (not flag) and run["forged_traffic"] == {}
    ref = run_comparison(ModelParams().with_overrides(dict(episodes=2, max_iterations=60)),
                         ["single"], 1, 0)
    assert list(read_episodes_csv(out / "episodes.csv")["iterations"]) == \
        list(ref.episodes["iterations"][0])
