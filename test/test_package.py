"""Packaging contract: package.xml, executables, `python -m boxpush_ros`,
and `ros2 run boxpush_ros <exe>` after a colcon build."""
import importlib
import inspect
import os
import re
import shutil
import subprocess
import sys
import sysconfig

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PKG = "boxpush_ros"
sys.path.insert(0, REPO)
from boxpush_ros.executables import EXECUTABLES  # noqa: E402

MAINTAINER_EMAIL = "boxpush-ros@users.noreply.github.com"
EXPECTED_EXEC_DEPENDS = {
    "rclpy", "builtin_interfaces", "std_msgs", "geometry_msgs",
    "sensor_msgs", "visualization_msgs", "rosgraph_msgs",
    "ament_index_python", "python3-numpy", "python3-yaml",
}


# --- (a) package.xml ------------------------------------------------------

def test_package_xml_is_valid_ament_python():
    from catkin_pkg.package import parse_package

    pkg = parse_package(os.path.join(REPO, "package.xml"))  # raises if invalid
    pkg.validate()
    assert pkg.name == PKG
    assert pkg.package_format == 3
    assert pkg.get_build_type() == "ament_python"
    assert [m.email for m in pkg.maintainers] == [MAINTAINER_EMAIL]
    assert pkg.licenses == ["Apache-2.0"]
    assert EXPECTED_EXEC_DEPENDS <= {d.name for d in pkg.exec_depends}
    assert "python3-pytest" in {d.name for d in pkg.test_depends}


@pytest.mark.slow   # colcon
def test_colcon_identifies_ament_python_package():
    # catkin_pkg rejecting package.xml makes colcon silently fall back to
    # plain "python"; make sure it sees ament_python.
    colcon = _colcon()
    out = subprocess.run(
        [colcon, "--log-base", os.devnull, "list", "--base-paths", REPO],
        capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr
    rows = [line.split("\t") for line in out.stdout.splitlines()]
    assert [r[0] for r in rows] == [PKG], out.stdout
    assert rows[0][2].strip("()") == "ros.ament_python", out.stdout


# --- (b) executables registry ---------------------------------------------

@pytest.mark.parametrize("name", sorted(EXECUTABLES))
def test_executable_entry_resolves(name):
    module_name, sep, func_name = EXECUTABLES[name].partition(":")
    assert sep and module_name and func_name, EXECUTABLES[name]
    func = getattr(importlib.import_module(module_name), func_name)
    assert callable(func)
    sig = inspect.signature(func)
    sig.bind()          # main()
    sig.bind(["--x"])   # main(argv)
    assert "argv" in sig.parameters
    assert sig.parameters["argv"].default is None


def test_executable_names_are_valid():
    for name in EXECUTABLES:
        assert re.fullmatch(r"[a-z][a-z0-9_]*", name), name


# --- (c) python -m boxpush_ros --------------------------------------------

def _run_module(args, env):
    return subprocess.run([sys.executable, "-m", PKG] + args, cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("args", [["--help"], []])
def test_module_help_lists_executables(args, ros_env):
    out = _run_module(args, ros_env)
    assert out.returncode == 0, out.stderr
    for name in EXECUTABLES:
        assert re.search(r"^\s+%s\b" % re.escape(name), out.stdout, re.M), \
            out.stdout


def test_module_unknown_executable_exits_2(ros_env):
    out = _run_module(["no_such_executable", "--help"], ros_env)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert "no_such_executable" in lines[0]
    assert out.stdout == ""


@pytest.mark.parametrize("name", sorted(EXECUTABLES))
def test_module_dispatches_help(name, ros_env):
    out = _run_module([name, "--help"], ros_env)
    assert out.returncode == 0, out.stderr
    assert _usage_names(out.stdout, name), out.stdout


# --- (d) the `ros2 run` contract after colcon build -----------------------

def _colcon():
    exe = os.path.join(os.path.dirname(sys.executable), "colcon")
    if not os.path.exists(exe):
        exe = shutil.which("colcon")
    if not exe:
        pytest.fail("colcon not found (run scripts/setup)")
    return exe


def _usage_names(text, name):
    """True if an argparse-style usage line names the executable."""
    return re.search(r"usage:\s*(\S*/)?%s\b" % re.escape(name), text,
                     re.I) is not None


def _venv_prefix():
    # the ROS wheels install their ament index into <venv>/share
    return sys.prefix


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory):
    """colcon build the repo once into a temporary workspace; return the
    package's install prefix (isolated install layout)."""
    tmp = tmp_path_factory.mktemp("colcon")
    cmd = [_colcon(), "--log-base", str(tmp / "log"), "build",
           "--base-paths", REPO,
           "--build-base", str(tmp / "build"),
           "--install-base", str(tmp / "install"),
           "--event-handlers", "console_direct-"]
    out = subprocess.run(cmd, cwd=str(tmp), capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, "colcon build failed:\n%s\n%s" % (
        out.stdout[-4000:], out.stderr[-4000:])
    prefix = tmp / "install" / PKG
    assert prefix.is_dir(), out.stdout
    return str(prefix)


def _site_packages(prefix):
    return sysconfig.get_path(
        "purelib", vars={"base": prefix, "platbase": prefix})


@pytest.fixture
def ros2_run_env(colcon_install, ros_env, monkeypatch):
    """Environment as after `source install/setup.bash` of the tmp build."""
    ament = os.pathsep.join([colcon_install, _venv_prefix()])
    monkeypatch.setenv("AMENT_PREFIX_PATH", ament)
    env = dict(ros_env)
    env["AMENT_PREFIX_PATH"] = ament
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in [_site_packages(colcon_install), env.get("PYTHONPATH")]
        if p)
    return env


def _ros2run_executable_path(package_name, executable_name):
    """Resolve an executable exactly as ros2run's get_executable_path does."""
    from ament_index_python.packages import (PackageNotFoundError,
                                             get_package_prefix)
    try:
        prefix = get_package_prefix(package_name)
    except PackageNotFoundError:
        pytest.fail("package %s not in the ament index" % package_name)
    base = os.path.join(prefix, "lib", package_name)
    matches = []
    for dirpath, dirnames, filenames in os.walk(base):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for filename in sorted(filenames):
            path = os.path.join(dirpath, filename)
            if os.access(path, os.X_OK) and filename == executable_name:
                matches.append(path)
    assert len(matches) <= 1, "multiple executables: %s" % matches
    return prefix, (matches[0] if matches else None)


@pytest.mark.slow   # colcon
def test_colcon_install_layout(colcon_install):
    assert os.path.isfile(os.path.join(
        colcon_install, "share", "ament_index", "resource_index",
        "packages", PKG))
    assert os.path.isfile(os.path.join(
        colcon_install, "share", PKG, "package.xml"))
    assert os.path.isfile(os.path.join(
        _site_packages(colcon_install), PKG, "executables.py"))


@pytest.mark.slow   # colcon
def test_colcon_installed_package_is_imported(ros2_run_env, colcon_install):
    out = subprocess.run(
        [sys.executable, "-c", "import boxpush_ros; print(boxpush_ros.__file__)"],
        env=ros2_run_env, capture_output=True, text=True, timeout=60,
        cwd=os.path.dirname(colcon_install))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().startswith(colcon_install), out.stdout


@pytest.mark.slow   # colcon
@pytest.mark.parametrize("name", sorted(EXECUTABLES))
def test_ros2_run_resolves_and_runs(name, ros2_run_env, colcon_install):
    prefix, path = _ros2run_executable_path(PKG, name)
    assert prefix == colcon_install
    assert path == os.path.join(colcon_install, "lib", PKG, name)
    assert os.access(path, os.X_OK)
    # ros2run: subprocess.run([path] + argv)
    out = subprocess.run([path, "--help"], env=ros2_run_env,
                         capture_output=True, text=True, timeout=120,
                         cwd=os.path.dirname(colcon_install))
    assert out.returncode == 0, out.stdout + out.stderr
    assert _usage_names(out.stdout, name), out.stdout


@pytest.mark.slow   # colcon
def test_only_registered_executables_installed(colcon_install):
    base = os.path.join(colcon_install, "lib", PKG)
    installed = {f for f in os.listdir(base)
                 if os.access(os.path.join(base, f), os.X_OK)}
    assert installed == set(EXECUTABLES)


@pytest.mark.slow   # colcon
@pytest.mark.parametrize("subdir", ["config", "msg_docs"])
def test_data_dirs_installed(subdir, colcon_install):
    src = os.path.join(REPO, subdir)
    files = sorted(f for f in os.listdir(src)
                   if os.path.isfile(os.path.join(src, f))) \
        if os.path.isdir(src) else []
    for f in files:
        assert os.path.isfile(os.path.join(
            colcon_install, "share", PKG, subdir, f)), f


# --- (e) what a ROS 2 user finds in the default (editable) install -------------

def test_editable_install_shares_config_and_msg_docs():
    """share/boxpush_ros/config/paper.yaml is where ament_index says, in the venv too."""
    from ament_index_python.packages import get_package_share_directory
    share = get_package_share_directory(PKG)
    for rel in ("package.xml", os.path.join("config", "paper.yaml"),
                os.path.join("msg_docs", "README.md")):
        path = os.path.join(share, rel)
        assert os.path.isfile(path), path
    with open(os.path.join(share, "config", "paper.yaml")) as f, \
            open(os.path.join(REPO, "config", "paper.yaml")) as g:
        assert f.read() == g.read()


def test_module_usage_names_the_parameters_file(ros_env):
    out = _run_module([], ros_env)
    m = re.search(r"^parameters file: (\S+)$", out.stdout, re.M)
    assert m, out.stdout
    assert m.group(1).endswith(os.path.join("share", PKG, "config", "paper.yaml"))
    assert os.path.isfile(m.group(1))


MACHINE_PATH = re.compile(r"(?<![\w.~-])/(?:work|root|tmp|home)(?:/|\b)")


@pytest.mark.parametrize("doc_dir", ["msg_docs", "docs", "."])
def test_docs_name_no_paths_of_the_writing_machine(doc_dir):
    """The hand-written docs (msg_docs/, docs/*.md, README.md, BENCHMARKS.md) tell the
    reader nothing about the machine they were written on (generated docs/reference/
    outputs are not checked)."""
    base = os.path.join(REPO, doc_dir)
    bad = []
    for name in sorted(os.listdir(base)):
        path = os.path.join(base, name)
        if not (os.path.isfile(path) and name.endswith((".md", ".yaml", ".json"))):
            continue
        with open(path, encoding="utf-8") as f:
            for k, line in enumerate(f, 1):
                if MACHINE_PATH.search(line):
                    bad.append(f"{os.path.relpath(path, REPO)}:{k}: {line.strip()}")
    assert not bad, "\n".join(bad)
