"""``experiment`` runs its algorithms' teams side by side (``--parallel``, the default
when it leases the domains itself), each team in its own ROS domain and thread: the
episodes.csv is ``train``'s byte for byte, in the given algorithm order whichever team
finished first; a team that fails stops the others, and what they completed is kept."""

import json
import os
import re
import subprocess
import sys

import pytest

from boxpush_ros.cli.experiment import teams_at_once


def assert_csv_equals_train(base, tmp_path, env):
    """``train`` with the model arguments ``base`` writes tmp_path/headless/episodes.csv
    byte for byte equal to tmp_path/ros/episodes.csv (an experiment's)."""
    t = subprocess.run([sys.executable, "-m", "boxpush_ros", "train", *base, "--quiet",
                        "--out", str(tmp_path / "headless")], env=env, capture_output=True,
                       text=True, timeout=300)
    assert t.returncode == 0, t.stderr[-2000:]
    assert (tmp_path / "ros" / "episodes.csv").read_bytes() == \
        (tmp_path / "headless" / "episodes.csv").read_bytes()

pytestmark = [pytest.mark.ros, pytest.mark.slow]
EPISODES = "2000"     # far more than the single team runs before the other team fails


def test_teams_side_by_side_only_in_domains_of_their_own():
    assert teams_at_once(4, True, None, False) == 4
    assert teams_at_once(4, False, None, False) == 1
    assert teams_at_once(4, True, 42, False) == 1       # one domain: they would hear each other
    assert teams_at_once(4, True, None, True) == 1      # one process, one executor


def _leasing_env(ros_env):
    """The test's environment without ROS_DOMAIN_ID: experiment leases a domain per team
    (the same flock leases as the tests', so no other test shares one)."""
    env = dict(ros_env)
    env.pop("ROS_DOMAIN_ID")
    return env


def test_teams_side_by_side_write_trains_episodes_csv(tmp_path, ros_env):
    base = ["--algorithm", "cooperative,single,shared", "--trials", "2", "--episodes", "3",
            "--max-iterations", "120"]
    r = subprocess.run([sys.executable, "-m", "boxpush_ros", "experiment", *base, "--quiet",
                        "--out", str(tmp_path / "ros")], env=_leasing_env(ros_env),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    domains = re.findall(r"experiment: (\w+): ROS domain (\d+)", r.stderr)
    assert sorted(a for a, _ in domains) == ["cooperative", "shared", "single"], r.stderr
    assert len({d for _, d in domains}) == 3          # a domain per team
    run = json.loads((tmp_path / "ros" / "run.json").read_text())
    assert run["teams_at_once"] == 3 and run["status"] == "ok"
    assert list(run["wall_time_per_algorithm_s"]) == ["cooperative", "single", "shared"]
    assert_csv_equals_train(base, tmp_path, ros_env)


def test_a_failed_team_stops_the_others_and_keeps_what_completed(tmp_path, ros_env):
    """--respawn 0, a learner of the cooperative team SIGKILLed: the run fails naming
    cooperative (one line, exit 2); the single team, still running, is stopped; both
    teams' completed episodes are in episodes.csv, equal to train's first episodes."""
    from boxpush_ros.core.params import ModelParams
    from boxpush_ros.core.trials import run_comparison
    from boxpush_ros.results import read_episodes_csv
    from boxpush_ros.nodes.zygote import warm_kernels
    from test_recovery import kill_child_once_logged
    # numba's cache on disk warm first: on a cold cache (a fresh clone) each exec-started
    # cooperative node compiles its kernels itself, and the single team finished all its
    # episodes before the cooperative one ended its first (seen in CI)
    warm_kernels()
    out = tmp_path / "ros"
    p = subprocess.Popen([sys.executable, "-m", "boxpush_ros", "experiment", "--algorithm",
                          "single,cooperative", "--episodes", EPISODES, "--max-iterations", "400",
                          "--respawn", "0", "--quiet", "--out", str(out)],
                         env=dict(_leasing_env(ros_env), BOXPUSH_SPAWN="exec"),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = kill_child_once_logged(p, out / "logs" / "cooperative" / "world_sim_3.log",
                                 "episode 0:", "__node:=learner_1")
    assert p.returncode == 2, err[-2000:]
    errors = [line for line in err.splitlines() if "error" in line]
    assert len(errors) == 1 and "cooperative" in errors[0] and "kept in" in errors[0], err
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "failed" and run["reason"].startswith("cooperative:"), run["reason"]
    table = read_episodes_csv(out / "episodes.csv")
    ref = run_comparison(ModelParams().with_overrides(dict(episodes=int(EPISODES),
                                                           max_iterations=400)),
                         ["single", "cooperative"], 1, 0)
    algorithms = list(table["algorithm"])
    assert algorithms == sorted(algorithms, key=["single", "cooperative"].index)
    for k, alg in enumerate(["single", "cooperative"]):
        rows = [i for i, a in enumerate(algorithms) if a == alg]
        episodes = sorted(int(table["episode"][i]) for i in rows)
        assert episodes == list(range(len(episodes))) and len(episodes) <= int(EPISODES), alg
        got = {int(table["episode"][i]): int(table["iterations"][i]) for i in rows}
        assert all(got[e] == ref.episodes["iterations"][k, e] for e in got), alg
    assert "single" in algorithms, "the single team completed no episode before the stop"
    # the single team's processes were stopped with it
    assert not os.path.exists(out / "logs" / "single" / "world_sim_1.log") or \
        "Traceback" not in (out / "logs" / "single" / "world_sim_1.log").read_text()


def test_sigterm_stops_every_team_and_keeps_their_episodes(tmp_path, ros_env):
    """SIGTERM of an experiment whose two teams run side by side: exit 143 after the
    clean-up, run.json 'interrupted', and both teams' completed episodes in episodes.csv."""
    import signal
    import time

    from boxpush_ros.nodes.zygote import warm_kernels
    from boxpush_ros.results import read_episodes_csv
    warm_kernels()
    out = tmp_path / "ros"
    p = subprocess.Popen([sys.executable, "-m", "boxpush_ros", "experiment", "--algorithm",
                          "single,cooperative", "--episodes", EPISODES, "--max-iterations", "400",
                          "--quiet", "--out", str(out)], env=_leasing_env(ros_env),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    logs = [out / "logs" / "single" / "world_sim_1.log",
            out / "logs" / "cooperative" / "world_sim_3.log"]
    end = time.monotonic() + 180
    # both worlds have logged an episode end (their episode lines are throttled to one
    # a second); then a moment for the summaries to reach the launcher's monitors
    while p.poll() is None and time.monotonic() < end and not all(
            log.exists() and re.search(r"episode \d+:", log.read_text(errors="replace"))
            for log in logs):
        time.sleep(0.2)
    time.sleep(1.0)
    assert p.poll() is None, p.communicate()[1][-2000:]
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 143 and "Traceback" not in err, err[-2000:]
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "interrupted" and "SIGTERM" in run["reason"], run["reason"]
    table = read_episodes_csv(out / "episodes.csv")
    kept = list(table["algorithm"])
    assert kept.count("single") >= 1 and kept.count("cooperative") >= 1, kept
    assert kept == sorted(kept, key=["single", "cooperative"].index)
