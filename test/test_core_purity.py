"""The layering of ARCHITECTURE.md, enforced: what each folder may import, and which
folders run without ROS 2 (the model, the protocol, bags, analysis, environments).

The rules are read from ARCHITECTURE.md's table, so the document and this test cannot
disagree: change the table to change a rule."""

import ast
import os
import pathlib
import re
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
PKG = REPO / "boxpush_ros"
ROS_PREFIXES = ("rclpy", "rosbag2_py", "rosidl", "rosidl_runtime_py", "std_msgs",
                "geometry_msgs", "sensor_msgs", "builtin_interfaces", "launch",
                "ament_index_python", "visualization_msgs", "rosgraph_msgs", "tf2_msgs")
TOP_LEVEL = {"__init__", "__main__", "executables"}   # above (or beside) every layer


def architecture_rules():
    """{component: (allowed imports, ROS column)} from ARCHITECTURE.md's layer table."""
    rows = {}
    for line in (REPO / "ARCHITECTURE.md").read_text(encoding="utf-8").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 4 or not cells[0].startswith("`"):
            continue
        name = cells[0].strip("`").rstrip("/").removesuffix(".py")
        allowed = set(re.findall(r"`(\w+)`", cells[2]))
        rows[name] = (allowed, cells[3])
    return rows


RULES = architecture_rules()
# no ROS 2 module imported anywhere in their source / at import time
ROS_FREE_SOURCE = sorted(n for n, (_a, ros) in RULES.items() if ros == "none")
ROS_FREE_AT_IMPORT = sorted(n for n, (_a, ros) in RULES.items() if ros != "yes")


def component_files(name):
    path = PKG / name
    return sorted(path.rglob("*.py")) if path.is_dir() else [PKG / f"{name}.py"]


def pure_files():
    files = [f for n in ROS_FREE_AT_IMPORT for f in component_files(n)]
    assert {f.relative_to(PKG).parts[0].removesuffix(".py") for f in files} \
        == set(ROS_FREE_AT_IMPORT), files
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


def package_imports(path):
    """(line, component) of every import of a boxpush_ros component in ``path``."""
    rel = path.relative_to(PKG)
    here = list(rel.parts[:-1])              # the file's package, relative to boxpush_ros
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        targets = []
        if isinstance(node, ast.ImportFrom) and node.level:
            base = here[:len(here) - (node.level - 1)] if node.level > 1 else here
            mod = (node.module or "").split(".") if node.module else []
            full = base + mod
            targets = [full[0]] if full else [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("boxpush_ros"):
            parts = node.module.split(".")
            targets = [parts[1]] if len(parts) > 1 else [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            targets = [a.name.split(".")[1] for a in node.names
                       if a.name.startswith("boxpush_ros.")]
        for t in targets:
            yield node.lineno, t


def test_architecture_table_covers_the_package():
    components = {p.name for p in PKG.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    components |= {p.stem for p in PKG.glob("*.py")} - TOP_LEVEL
    assert set(RULES) == components, "ARCHITECTURE.md's layer table is out of date"
    for name, (allowed, _ros) in RULES.items():
        assert allowed <= set(RULES), (name, allowed - set(RULES))


def test_each_folder_imports_only_what_architecture_allows():
    offenders = []
    for name, (allowed, _ros) in RULES.items():
        for f in component_files(name):
            for line, target in package_imports(f):
                if target == name or target == "__version__":
                    continue
                if target not in allowed:
                    offenders.append(f"{f.relative_to(REPO)}:{line} imports {target}")
    assert not offenders, offenders


def test_no_ros_imports_in_source():
    offenders = []
    for name in ROS_FREE_SOURCE:
        for f in component_files(name):
            tree = ast.parse(f.read_text(), filename=str(f))
            for mod in imported_names(tree):
                if mod.split(".")[0] in ROS_PREFIXES:
                    offenders.append(f"{f.relative_to(PKG.parent)}: {mod}")
    assert not offenders, offenders


def test_relative_imports_stay_pure():
    # a ROS-free folder must not reach into a ROS-facing one (nodes/, testing/, cli/)
    ros_facing = {n for n, (_a, ros) in RULES.items() if ros == "yes"}
    assert {"nodes", "cli"} <= ros_facing
    offenders = []
    for f in pure_files():
        for line, target in package_imports(f):
            if target in ros_facing:
                offenders.append(f"{f.relative_to(PKG.parent)}:{line}: {target}")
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
