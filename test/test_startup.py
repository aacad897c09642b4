"""Start-up machinery: numba's cache keyed on the sources, the Fast DDS writer profile,
nodes forked from the warm forkserver (nodes/zygote.py)."""

import os
import shutil
import signal
import time
import xml.etree.ElementTree as ET

import pytest

from boxpush_ros.core import jit
from boxpush_ros.nodes import discovery
from boxpush_ros.nodes.launch import _forkable, executable_path


def test_numba_cache_dir_follows_every_compiled_source(tmp_path, monkeypatch):
    """An edit of a callee's file (world.py) changes the cache directory of every kernel,
    so a cached caller (engine.py) cannot run the old callee."""
    core, envs = tmp_path / "core", tmp_path / "envs"
    shutil.copytree(jit._JIT_SOURCE_DIRS[0], core, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(jit._JIT_SOURCE_DIRS[1], envs, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(jit, "_JIT_SOURCE_DIRS", (str(core), str(envs)))
    before = jit.sources_hash()
    assert jit.sources_hash() == before
    with open(core / "world.py", "a") as f:
        f.write("\n# edited\n")
    after = jit.sources_hash()
    assert after != before
    with open(envs / "vector.py", "a") as f:
        f.write("\n# edited\n")
    assert jit.sources_hash() not in (before, after)
    assert jit.cache_dir({"NUMBA_CACHE_DIR": "/x"}) == f"/x/boxpush-{jit.sources_hash()}"


@pytest.mark.skipif(jit.numba is None, reason="numba not in use (BOXPUSH_NO_JIT)")
def test_numba_uses_the_keyed_cache_dir():
    import numba
    assert numba.config.CACHE_DIR == jit.cache_dir()
    assert jit.sources_hash() in numba.config.CACHE_DIR


def test_fastdds_profile_is_set_unless_the_user_has_one(tmp_path):
    env = {}
    discovery.apply_discovery_defaults(env)
    path = env[discovery.PROFILE_VARS[0]]
    root = ET.parse(path).getroot()         # well-formed, and says what it sets
    period = root.find(".//{*}heartbeatPeriod/{*}nanosec")
    assert int(period.text) == discovery.HEARTBEAT_PERIOD_NS
    own = {"FASTDDS_DEFAULT_PROFILES_FILE": str(tmp_path / "mine.xml")}
    discovery.apply_discovery_defaults(own)
    assert discovery.PROFILE_VARS[0] not in own
    other = {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}
    discovery.apply_discovery_defaults(other)
    assert not any(v in other for v in discovery.PROFILE_VARS)


def test_which_commands_are_forked(monkeypatch):
    monkeypatch.delenv("BOXPUSH_SPAWN", raising=False)
    commands = [[executable_path("learner"), "--ros-args"], ["/bin/sleep", "1"],
                [executable_path("world_sim")]]
    names = [os.path.basename(c[0]) for c in commands]
    assert _forkable(commands, names, None, None) == [True, False, True]
    assert _forkable(commands, names, "exec", None) == [False] * 3
    assert _forkable(commands, names, None, lambda k, c: c) == [False] * 3   # wrapped
    monkeypatch.setenv("BOXPUSH_SPAWN", "exec")
    assert _forkable(commands, names, None, None) == [False] * 3
    with pytest.raises(ValueError, match="spawn mode"):
        _forkable(commands, names, "vfork", None)


def test_forkable_nodes_run_the_console_scripts_main():
    from boxpush_ros.executables import EXECUTABLES
    from boxpush_ros.nodes.zygote import FORKABLE
    for name, target in FORKABLE.items():
        assert EXECUTABLES[name] == f"boxpush_ros.nodes.{target}"


def _wait_for(path, text, proc, seconds=60):
    end = time.monotonic() + seconds
    while time.monotonic() < end and proc.poll() is None:
        if os.path.exists(path) and text in open(path, errors="replace").read():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.ros
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_forked_nodes_stop_on_signals_as_executables_do(sig, ros_env, tmp_path):
    from boxpush_ros.nodes.zygote import ForkedProcess
    logs = [str(tmp_path / f"{exe}.log") for exe in ("world_sim", "learner")]
    procs = [ForkedProcess(exe, ["--ros-args", "-p", "algorithm:=separate"], ros_env, log)
             for exe, log in zip(("world_sim", "learner"), logs)]
    try:
        for p, log in zip(procs, logs):
            assert _wait_for(log, "waiting for", p), open(log).read() if os.path.exists(log) else p.poll()
        for p in procs:
            p.send_signal(sig)
        for p, log in zip(procs, logs):
            assert p.wait(timeout=30) == 128 + sig, open(log).read()
            assert "Traceback" not in open(log).read()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)


@pytest.mark.ros
def test_forked_node_rejects_a_bad_parameter_in_one_line(ros_env, tmp_path):
    from boxpush_ros.nodes.zygote import ForkedProcess
    log = tmp_path / "world.log"
    p = ForkedProcess("world_sim", ["--ros-args", "-p", "trials:=0"], ros_env, str(log))
    assert p.wait(timeout=60) == 2
    lines = [l for l in log.read_text().splitlines() if l.strip()]
    assert len(lines) == 1 and "trials" in lines[0], lines
