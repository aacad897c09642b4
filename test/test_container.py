"""Team layouts (nodes/launch.py ``LAYOUTS``): a team's nodes composed in one ``container``
process (nodes/container.py) run the same protocol over the same topics, so a composed
team equals ``train`` bit for bit; killing the container loses all of its nodes at once
and the respawned container recovers exactly."""

import subprocess
import sys

import pytest
import yaml

from boxpush_ros.core.algorithms import get_spec
from boxpush_ros.core.params import ALGORITHMS, ModelParams
from boxpush_ros.nodes.container import parse_nodes
from boxpush_ros.nodes.launch import LAYOUTS, team_commands

SHORT = ModelParams().with_overrides(dict(episodes=3, max_iterations=250))


def test_parse_nodes_reads_kinds_and_names_and_refuses_bad_ones():
    assert parse_nodes("batch_learner:learner_0,batch_learner:learner_1,batch_world_sim") == [
        ("batch_learner", "learner_0"), ("batch_learner", "learner_1"),
        ("batch_world_sim", "world_sim")]
    assert parse_nodes("learner") == [("learner", "learner")]
    for bad, says in [("robot:learner_0", "unknown node kind 'robot'"),
                      ("batch_world_sim:world_2", "always named 'world_sim'"),
                      ("learner:a,learner:a", "appears twice"),
                      ("learner:0abc", "not a valid node name"),
                      ("learner:a-b", "not a valid node name"),
                      ("", "unknown node kind ''")]:
        with pytest.raises(ValueError, match=says):
            parse_nodes(bad)


@pytest.mark.parametrize("batch", [True, False], ids=["batched", "single-trial"])
def test_team_commands_of_each_layout(batch, tmp_path):
    """processes: one command per node (learners, extras, world last); learners: one
    container of the learners first, the world last; team: one container last.  Each
    container node's section of the parameter file holds what its own command's -p
    arguments hold, so the world's and the learners' ``observers`` stay apart."""
    extra = [["recorder", "--ros-args"]]
    cmds = {}
    for layout in LAYOUTS:
        (tmp_path / layout).mkdir()
        cmds[layout] = team_commands(SHORT, "cooperative", trials=2, batch=batch,
                                     world_extra={"record": "/x/bag"}, extra_commands=extra,
                                     layout=layout, params_dir=str(tmp_path / layout))
    kind = "batch_" if batch else ""
    names = {layout: [c[0].rsplit("/", 1)[-1] for c in cs] for layout, cs in cmds.items()}
    assert names["processes"] == [f"{kind}learner"] * 3 + ["recorder", f"{kind}world_sim"]
    assert names["learners"] == ["container", "recorder", f"{kind}world_sim"]
    assert names["team"] == ["recorder", "container"]
    assert cmds["learners"][-1] == cmds["processes"][-1]       # the same world command
    team = cmds["team"][-1]
    assert team[1:3] == ["--nodes", ",".join(
        [f"{kind}learner:learner_{i}" for i in range(3)] + [f"{kind}world_sim"])]
    doc = yaml.safe_load(open(team[team.index("--params-file") + 1]))
    assert list(doc) == ["learner_0", "learner_1", "learner_2", "world_sim"]

    def p_args(cmd):    # -p name:=value of a process command, as YAML reads the values
        return {a.split(":=")[0]: yaml.safe_load(a.split(":=", 1)[1])
                for a, prev in zip(cmd[1:], cmd) if prev == "-p"}
    for i in range(3):
        assert doc[f"learner_{i}"]["ros__parameters"] == p_args(cmds["processes"][i])
    assert doc["world_sim"]["ros__parameters"] == p_args(cmds["processes"][-1])
    assert doc["world_sim"]["ros__parameters"]["observers"] == 1
    assert doc["learner_1"]["ros__parameters"]["observers"] == (2 if batch else 1)
    assert doc["learner_1"]["ros__parameters"]["robot_id"] == 1
    with pytest.raises(ValueError, match="team layout must be one of"):
        team_commands(SHORT, "cooperative", layout="threads", params_dir=str(tmp_path))
    with pytest.raises(ValueError, match="needs a folder"):
        team_commands(SHORT, "cooperative", layout="team")


@pytest.mark.parametrize("args, says", [
    ([], "--nodes KIND[:NAME],... is required"),
    (["--nodes", "batch_learner:x,robot"], "unknown node kind 'robot'"),
    (["--nodes", "learner", "--ros-args", "--params-file", "/nonexistent/team.yaml"],
     "--params-file '/nonexistent/team.yaml'"),
])
def test_container_bad_input_is_one_line_and_exit_2(args, says):
    out = subprocess.run([sys.executable, "-m", "boxpush_ros", "container", *args],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and says in lines[0], out.stderr


# --- over ROS ---------------------------------------------------------------------------
@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("layout, algorithm, batch",
                         [("team", a, True) for a in ALGORITHMS]
                         + [("learners", "cooperative", True), ("team", "shared", False)])
def test_composed_team_equals_train(layout, algorithm, batch, tmp_path):
    """Every algorithm's batched team (K = 2) in one container, the learners in one
    container, and a single-trial team (two trials in sequence) in one container: every
    trial's episodes and final tables equal the headless engine's; nothing dropped."""
    from boxpush_ros.nodes.launch import run_team_processes
    from test_ros_team import assert_matches_engine
    run = run_team_processes(SHORT, algorithm, trials=2, timeout=240, batch=batch,
                             layout=layout, log_dir=str(tmp_path))
    assert_matches_engine(run, SHORT, algorithm, 2)
    assert all(not any(d.values()) for d in run.dropped.values()), run.dropped
    n = get_spec(algorithm).n_robots
    # every member's final report arrived: the container's nodes report one by one
    assert sorted(run.dropped) == sorted([f"learner_{i}" for i in range(n)] + ["world_sim"])


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("layout", ["team", "learners"])
def test_container_killed_and_respawned_equals_train(layout, tmp_path):
    """SIGKILL of a cooperative team's container mid-run (K = 2): with "team" the world
    and every learner are lost at once, with "learners" every learner.  The launcher's
    respawn starts the same command again; the learners take up their checkpoint
    journals, the world resumes (or, alive, replays for the restarted learners together
    and hands back the snapshots each needs: msg_docs/recovery.md, "Several batched
    learners lost at once"), and every trial equals train's."""
    from boxpush_ros.nodes.launch import run_team_processes
    from test_recovery import KillOnce
    from test_ros_team import assert_matches_engine
    which = -1 if layout == "team" else 0
    fault = KillOnce(which, after=3)
    run = run_team_processes(SHORT, "cooperative", trials=2, timeout=240, batch=True,
                             layout=layout, log_dir=str(tmp_path), fault=fault, respawn=1)
    assert fault.killed_at is not None, "the run ended before the fault"
    assert run.restarts == {"container_0": 1}   # (the container is command 0 either way)
    assert_matches_engine(run, SHORT, "cooperative", 2)


@pytest.mark.ros
@pytest.mark.slow
def test_experiment_with_composed_teams_writes_trains_episodes_csv(tmp_path, ros_env):
    """``experiment --layout team``: the teams side by side, each composed in one
    container process; run.json says the layout; episodes.csv is train's byte for byte."""
    import json
    from test_parallel_teams import _leasing_env, assert_csv_equals_train
    base = ["--algorithm", "separate,cooperative", "--trials", "2", "--episodes", "3",
            "--max-iterations", "120"]
    r = subprocess.run([sys.executable, "-m", "boxpush_ros", "experiment", *base, "--layout",
                        "team", "--quiet", "--out", str(tmp_path / "ros")],
                       env=_leasing_env(ros_env), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    run = json.loads((tmp_path / "ros" / "run.json").read_text())
    assert run["layout"] == "team" and run["status"] == "ok" and run["teams_at_once"] == 2
    assert_csv_equals_train(base, tmp_path, ros_env)
    bad = subprocess.run([sys.executable, "-m", "boxpush_ros", "experiment", *base,
                          "--layout", "team", "--in-process", "--quiet"], env=ros_env,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--layout is for teams in processes" in bad.stderr


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_container_stalled_past_the_lease_rejoins_every_node_and_recovers_exactly(tmp_path):
    """The learners' container (K = 2, cooperative) SIGSTOPped for 3 x a 5 s DDS
    participant lease: on SIGCONT it finds the gap, and every one of its nodes rejoins
    with one new DDS participant (nodes/runner.py "rejoin", for the container's group);
    the run equals train's."""
    import os
    from boxpush_ros.nodes.launch import run_team_processes
    from test_recovery import SHORT_LEASE_S, StopFor
    from test_ros_team import assert_matches_engine
    stall = StopFor(0, 3 * SHORT_LEASE_S, after=2)
    run = run_team_processes(SHORT, "cooperative", trials=2, timeout=240, batch=True,
                             layout="learners", log_dir=str(tmp_path), fault=stall,
                             env=dict(os.environ, BOXPUSH_DDS_LEASE=str(SHORT_LEASE_S)),
                             world_extra={"give_up_after": 60.0},
                             learner_extra={"world_timeout": 60.0})
    assert stall.resumed_at is not None, "the run ended before the stall was over"
    assert_matches_engine(run, SHORT, "cooperative", 2)
    log = (tmp_path / "container_0.log").read_text()
    assert log.count("rejoined the team with a new DDS participant") == 1, log[-3000:]
    for i in range(3):      # every node of the container came back as itself
        assert f"[learner_{i}]" in log.split("rejoined the team")[1], log[-3000:]
