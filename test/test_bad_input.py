"""Bad input to every executable: one line naming what is wrong, exit 2, nothing lost.

(issue 9 section 5.)  Each case runs the real executable as a user would; none of
them gets as far as starting a team.
"""
import os
import subprocess
import sys

import pytest

from boxpush_ros.core.trials import SEED_MAX, check_seed

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--episodes", "1", "--max-iterations", "5", "--quiet"]


def run(args, env=None, timeout=90, cwd=None):
    return subprocess.run([sys.executable, "-m", "boxpush_ros", *args], capture_output=True,
                          text=True, timeout=timeout, env=env or dict(os.environ), cwd=cwd)


class Result:
    def __init__(self, returncode, stderr):
        self.returncode, self.stderr = returncode, stderr


@pytest.fixture
def cli(capsys, monkeypatch, ros_env):
    """Run ``python -m boxpush_ros <args>`` in this process (argument checks come before
    any ROS start-up, so no subprocess is needed), in the test's leased domain."""
    from boxpush_ros.__main__ import main
    monkeypatch.setenv("ROS_DOMAIN_ID", ros_env["ROS_DOMAIN_ID"])

    def call(args):
        capsys.readouterr()
        try:
            rc = main(list(args))
        except SystemExit as e:     # argparse
            rc = e.code
        return Result(rc, capsys.readouterr().err)
    return call


def assert_one_line_error(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr[-1500:])
    lines = [l for l in r.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1, r.stderr[-1500:]
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.fixture
def a_file(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("precious\n")
    return f


@pytest.mark.parametrize("exe", ["train", "experiment"])
def test_out_under_a_file_or_unwritable(exe, a_file, tmp_path, cli):
    assert_one_line_error(cli([exe, *TINY, "--out", str(a_file / "x")]), "--out",
                          "not a directory")
    assert_one_line_error(cli([exe, *TINY, "--out", str(a_file)]), "--out", "not a directory")
    assert a_file.read_text() == "precious\n"
    assert_one_line_error(cli([exe, *TINY, "--out", "/proc/boxpush_nope/x"]), "--out")
    if os.geteuid() != 0:       # root writes anywhere: a read-only folder means nothing
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        assert_one_line_error(cli([exe, *TINY, "--out", str(ro / "x")]), "not writable")


@pytest.mark.slow
def test_reproduce_rejects_bad_out_and_ros_dir_without_leaving_folders(a_file, tmp_path):
    reproduce = os.path.join(ROOT, "scripts", "reproduce")
    r = subprocess.run([reproduce, "--out", str(a_file)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "--out" in r.stderr and "Traceback" not in r.stderr
    out = tmp_path / "never"
    r = subprocess.run([reproduce, "--ros-dir", "/nonexistent", "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--ros-dir" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()


@pytest.mark.parametrize("flag", ["--trials", "--episodes", "--max-iterations",
                                  "--ablation-trials"])
def test_reproduce_zero_counts_are_errors_not_defaults(flag, tmp_path, cli):
    out = tmp_path / "r"
    r = cli(["report", flag, "0", "--out", str(out)])
    assert_one_line_error(r, flag, ">= 1")
    assert not out.exists()


def test_one_seed_range_for_every_front_end(ros_env, tmp_path, cli):
    big = str(SEED_MAX + 1)
    for args in (["train", *TINY, "--seed", big], ["experiment", *TINY, "--seed", big],
                 ["report", "--quick", "--seed", big, "--out", str(tmp_path / "r")]):
        assert_one_line_error(cli(args), "--seed", str(SEED_MAX))
    assert check_seed(SEED_MAX) == SEED_MAX
    with pytest.raises(ValueError):
        check_seed(-1)
    # the nodes' seed parameter has the same range (ROS parameter descriptor)
    from boxpush_ros.nodes.launch import executable_path
    r = subprocess.run([executable_path("world_sim"), "--ros-args", "-p", f"seed:={big}"],
                       env=ros_env, capture_output=True, text=True, timeout=60)
    assert_one_line_error(r, "seed", str(SEED_MAX))
    assert cli(["train", *TINY, "--seed", str(SEED_MAX)]).returncode == 0


@pytest.mark.parametrize("args, needle", [
    (["--rate", "nan"], "--rate"), (["--rate", "inf"], "--rate"), (["--rate", "0"], "--rate"),
    (["--wait-subscribers", "-1"], "--wait-subscribers"),
    (["--wait-timeout", "-5"], "--wait-timeout"), (["--wait-timeout", "nan"], "--wait-timeout"),
])
def test_replay_rejects_bad_numbers(args, needle, tmp_path, cli):
    assert_one_line_error(cli(["replay", str(tmp_path), *args]), needle)


@pytest.mark.parametrize("exe", ["world_sim", "learner", "recorder"])
def test_missing_or_malformed_params_file(exe, tmp_path, ros_env):
    from boxpush_ros.nodes.launch import executable_path
    from boxpush_ros.nodes.runner import params_file_error
    bad = tmp_path / "bad.yaml"
    bad.write_text("world_sim:\n  ros__parameters: [1, 2\n")
    flat = tmp_path / "flat.yaml"
    flat.write_text("alpha: 0.3\n")
    cases = ((tmp_path / "missing.yaml", "No such file"), (bad, "not valid YAML"),
             (flat, "ros__parameters"))
    for path, needle in cases:   # the check every node runs before rclpy.init
        problem = params_file_error(["--ros-args", "-p", "a:=1", "--params-file", str(path)])
        assert needle in problem and str(path) in problem
    assert params_file_error(["--ros-args", "--params-file",
                              os.path.join(ROOT, "config", "paper.yaml")]) is None
    path, needle = cases[{"world_sim": 0, "learner": 1, "recorder": 2}[exe]]
    r = subprocess.run([executable_path(exe), "--ros-args", "--params-file", str(path)],
                       env=ros_env, capture_output=True, text=True, timeout=60)
    assert_one_line_error(r, "--params-file", str(path), needle)


@pytest.mark.parametrize("value", ["abc", "1", "nan", "-5"])
def test_a_bad_dds_lease_is_one_line(value, ros_env, cli, monkeypatch):
    """BOXPUSH_DDS_LEASE (the participant lease, msg_docs/recovery.md "Stalls"): a
    node and experiment name the variable and the range, exit 2."""
    from boxpush_ros.nodes.launch import executable_path
    env = dict(ros_env, BOXPUSH_DDS_LEASE=value)
    r = subprocess.run([executable_path("learner"), "--ros-args", "-p", "algorithm:=single"],
                       env=env, capture_output=True, text=True, timeout=60)
    assert_one_line_error(r, f"BOXPUSH_DDS_LEASE='{value}'", "from 2 to 86400")
    monkeypatch.setenv("BOXPUSH_DDS_LEASE", value)
    assert_one_line_error(cli(["experiment", "--algorithm", "single", "--trials", "1"]),
                          "BOXPUSH_DDS_LEASE")


@pytest.mark.parametrize("exe", ["world_sim", "learner", "batch_world_sim", "batch_learner"])
def test_a_missing_or_short_team_key_file_is_one_line(exe, tmp_path, ros_env):
    """team_key_file / BOXPUSH_TEAM_KEY_FILE (msg_docs/recovery.md, "Team key"): a file
    that is not there, or holds fewer than 16 bytes: one line naming it, exit 2."""
    from boxpush_ros.nodes.launch import executable_path
    short = tmp_path / "short.key"
    short.write_text("abc\n")
    for how, path, words in (("parameter", tmp_path / "none.key", "No such file"),
                             ("environment", short, "3 byte(s)")):
        args, env = [executable_path(exe), "--ros-args"], dict(ros_env)
        if how == "parameter":
            args += ["-p", f"team_key_file:={path}"]
        else:
            env["BOXPUSH_TEAM_KEY_FILE"] = str(path)
        r = subprocess.run(args, env=env, capture_output=True, text=True, timeout=60)
        assert_one_line_error(r, f"{exe}: error: team key file '{path}'", words)


def test_learner_checkpoint_in_a_missing_folder(tmp_path, ros_env):
    from boxpush_ros.nodes.launch import executable_path
    path = tmp_path / "no" / "such" / "ckpt.npz"
    r = subprocess.run([executable_path("learner"), "--ros-args", "-p", f"checkpoint:={path}"],
                       env=ros_env, capture_output=True, text=True, timeout=60)
    assert_one_line_error(r, "checkpoint", "does not exist")
    assert not path.parent.exists()


def test_batch_learner_checkpoint_that_is_not_its_journal(tmp_path, ros_env):
    """batch_learner's checkpoint (team/batch_checkpoint.py): a file that is not a
    journal, or another robot's, is one line and exit 2, and the file is left as it was;
    a missing folder as for the K = 1 learner."""
    from boxpush_ros.nodes.launch import executable_path
    from boxpush_ros.team.batch_checkpoint import CheckpointJournal
    npz = tmp_path / "ckpt.npz"
    npz.write_bytes(b"PK\x03\x04 not a journal")
    other = tmp_path / "robot_2.journal"
    CheckpointJournal(str(other), 2, 2).close()
    for path, words in ((npz, "is not a batched learner's checkpoint"),
                        (other, "holds robot 2's 2 trials, not robot 0's 2"),
                        (tmp_path / "no" / "x.journal", "does not exist")):
        before = path.read_bytes() if path.exists() else None
        r = subprocess.run([executable_path("batch_learner"), "--ros-args", "-p",
                            f"checkpoint:={path}"], env=ros_env, capture_output=True,
                           text=True, timeout=60)
        assert_one_line_error(r, "checkpoint", words)
        assert (path.read_bytes() if path.exists() else None) == before


@pytest.mark.slow
def test_executables_work_without_env_sh(tmp_path, ros_env):
    """No AMENT_PREFIX_PATH, no activated venv: experiment still finds its executables
    (the package's own prefix) and its result equals train's."""
    env = {k: v for k, v in ros_env.items()
           if k not in ("AMENT_PREFIX_PATH", "VIRTUAL_ENV", "BOXPUSH_ROOT", "BOXPUSH_VENV",
                        "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    env["PATH"] = "/usr/bin:/bin"
    args = ["--algorithm", "single", "--episodes", "1", "--max-iterations", "30", "--quiet"]
    r = run(["experiment", *args, "--out", str(tmp_path / "ros")], env=env, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    # ROS_DOMAIN_ID (given) is honoured and printed; discovery stays on localhost
    assert f"ROS domain {ros_env['ROS_DOMAIN_ID']} (discovery LOCALHOST" in r.stderr
    t = run(["train", *args, "--out", str(tmp_path / "headless")], env=env)
    assert t.returncode == 0, t.stderr
    assert (tmp_path / "ros" / "episodes.csv").read_text() == \
        (tmp_path / "headless" / "episodes.csv").read_text()


def test_experiment_rejects_a_bad_domain(cli, monkeypatch):
    assert_one_line_error(cli(["experiment", *TINY, "--domain", "300"]), "--domain")
    monkeypatch.setenv("ROS_DOMAIN_ID", "abc")
    assert_one_line_error(cli(["experiment", *TINY]), "ROS_DOMAIN_ID")
