"""The simulation/learning core and the analysis code must not depend on ROS 2."""

import ast
import os
import pathlib
import subprocess
import sys

PKG = pathlib.Path(__file__).resolve().parents[1] / "boxpush_ros"
PURE_DIRS = ("core", "analysis", "envs")


def pure_files():
    files = sorted(f for d in PURE_DIRS for f in (PKG / d).rglob("*.py"))
    assert {f.relative_to(PKG).parts[0] for f in files} == set(PURE_DIRS), files
    return files


def module_name(path):
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_names(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module":
            for arg in node.args:
                if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                    yield arg.value
        elif isinstance(node, ast.Call) and getattr(node.func, "id", None) == "__import__":
            for arg in node.args[:1]:
                if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                    yield arg.value


ROS_PREFIXES = ("rclpy", "rosbag2_py", "rosidl", "std_msgs", "geometry_msgs",
                "sensor_msgs", "builtin_interfaces", "launch", "ament_index_python")


def test_no_ros_imports_in_source():
    offenders = []
    for f in pure_files():
        tree = ast.parse(f.read_text(), filename=str(f))
        for name in imported_names(tree):
            if name.split(".")[0] in ROS_PREFIXES:
                offenders.append(f"{f.relative_to(PKG.parent)}: {name}")
    assert not offenders, offenders


def test_relative_imports_stay_pure():
    # a relative import from core/analysis must not reach into a ROS-facing package:
    # nodes/ and cli/ are; results, bag and team are pure at import (the next test
    # imports everything and checks that no rclpy was loaded); envs is pure
    allowed = {"core", "analysis", "results", "bag", "team", "envs", "util"}
    offenders = []
    for f in pure_files():
        tree = ast.parse(f.read_text(), filename=str(f))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level >= 2:
                top = (node.module or "").split(".")[0]
                if top not in allowed:
                    offenders.append(f"{f.relative_to(PKG.parent)}: {'.' * node.level}"
                                     f"{node.module or ''}")
    assert not offenders, offenders


def test_importing_everything_loads_no_rclpy():
    names = [module_name(f) for f in pure_files()]
    code = ("import importlib, sys\n"
            f"for n in {names!r}:\n"
            "    importlib.import_module(n)\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
            f"{ROS_PREFIXES!r})\n"
            "print('LOADED', len(sys.modules)); print('BAD', bad)\n"
            "sys.exit(1 if bad else 0)\n")
    # the caller's environment (a sourced ROS 2 would make rclpy importable), with
    # this checkout first on the path
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(PKG.parent)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "BAD []" in proc.stdout


def test_bag_does_not_import_team_or_nodes():
    # bag/ is the storage layer: the test-bag builder that runs a team lives in testing/
    offenders = []
    for f in sorted((PKG / "bag").rglob("*.py")):
        tree = ast.parse(f.read_text(), filename=str(f))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                name = node.module or ""
                top = name.split(".")[0] if node.level >= 2 else \
                    (name.split(".")[1] if name.startswith("boxpush_ros.") else "")
                if top in ("team", "nodes", "cli", "analysis", "testing"):
                    offenders.append(f"{f.relative_to(PKG.parent)}: {'.' * node.level}{name}")
    assert not offenders, offenders
