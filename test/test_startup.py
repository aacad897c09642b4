"""Start-up machinery: numba's cache keyed on the sources, the Fast DDS writer profile,
nodes forked from the warm forkserver (nodes/zygote.py)."""

import os
import random
import shutil
import signal
import subprocess
import sys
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


def _fresh(code: str, **env) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter (this environment, plus ``env``)."""
    return subprocess.run([sys.executable, "-c", code], env=dict(os.environ, **env),
                          capture_output=True, text=True, timeout=300)


def test_the_experiment_command_and_the_launcher_do_not_load_numba():
    r = _fresh("import sys\n"
               "import boxpush_ros.cli.experiment, boxpush_ros.cli.analyze\n"
               "import boxpush_ros.nodes.launch, boxpush_ros.nodes.monitor\n"
               "import boxpush_ros.core.engine, boxpush_ros.team.protocol\n"
               "print(sorted(m for m in sys.modules if m.split('.')[0] in "
               "('numba', 'llvmlite', 'matplotlib', 'dask')))")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


@pytest.mark.skipif(jit.numba is None, reason="numba not in use (BOXPUSH_NO_JIT)")
def test_deferred_kernels_become_numba_dispatchers_on_first_call():
    """The first call of any compiled function compiles (loads) them all and puts numba's
    dispatchers (and its prange) in place of the stand-ins, where compiled callers look
    their callees up; the results are the compiled ones."""
    r = _fresh("from boxpush_ros.core import engine, jit, schedule, world\n"
               "from boxpush_ros.core.world import step_world\n"
               "assert isinstance(world.step_world, jit._Deferred)\n"
               "assert isinstance(engine.prange, jit._DeferredPrange)\n"
               "import sys; assert 'numba' not in sys.modules\n"
               "assert schedule.rounds_of(7, True, 3) == 3\n"
               "import numba\n"
               "from numba.core.registry import CPUDispatcher\n"
               "assert isinstance(world.step_world, CPUDispatcher)\n"
               "assert isinstance(engine.run_episode, CPUDispatcher)\n"
               "assert engine.prange is numba.prange and jit.prange is numba.prange\n"
               "assert schedule.rounds_of.signatures\n"      # ran compiled
               "assert step_world(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, __import__('numpy')"
               ".zeros((0, 2)), engine.constants(engine.ModelParams())) is not None\n"
               "print('ok')")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


def test_fastdds_profile_is_set_unless_the_user_has_one(tmp_path):
    env = {}
    discovery.apply_discovery_defaults(env)
    path = env[discovery.PROFILE_VARS[0]]
    root = ET.parse(path).getroot()         # well-formed, and says what it sets
    period = root.find(".//{*}heartbeatPeriod/{*}nanosec")
    assert int(period.text) == discovery.HEARTBEAT_PERIOD_NS
    announcements = root.find(".//{*}participant//{*}initialAnnouncements")
    assert int(announcements.find("{*}count").text) == discovery.INITIAL_ANNOUNCEMENTS
    assert int(announcements.find("{*}period/{*}nanosec").text) \
        == discovery.INITIAL_ANNOUNCEMENT_PERIOD_NS
    lease = root.find(".//{*}participant//{*}leaseAnnouncement/{*}nanosec")
    assert int(lease.text) == discovery.ANNOUNCEMENT_PERIOD_NS
    assert root.find(".//{*}participant").get("is_default_profile") == "true"
    lease = root.find(".//{*}participant//{*}leaseDuration")
    assert int(lease.find("{*}sec").text) == discovery.LEASE_DURATION_S == 120
    short = {discovery.LEASE_VAR: "2.5"}        # a test's short lease: another file
    discovery.apply_discovery_defaults(short)
    lease = ET.parse(short[discovery.PROFILE_VARS[0]]).getroot().find(
        ".//{*}participant//{*}leaseDuration")
    assert (int(lease.find("{*}sec").text), int(lease.find("{*}nanosec").text)) \
        == (2, 500_000_000)
    assert discovery.rejoin_after(short) == 0.75 * 2.5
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


def _wait_for(path, text, proc, seconds=60, poll=0.05):
    end = time.monotonic() + seconds
    while time.monotonic() < end and proc.poll() is None:
        if os.path.exists(path) and text in open(path, errors="replace").read():
            return True
        time.sleep(poll)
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
def test_sigint_at_random_moments_always_exits_130(ros_env, tmp_path):
    """Issue 9: a node stopped by SIGINT sometimes aborted (exit -6, rclpy's events
    executor: "Destroying callback manager with callbacks remaining"): rclpy's own
    handler shut the context down from its signal thread while the executor was still
    registering the node's entities in its first spin.  spin_node now handles the
    signals itself and takes the node down in order (nodes/runner.py).  A team of one
    (world_sim and its learner, algorithm single) is started again and again, and each
    process gets SIGINT at its own random moment: right after its start-up line (its
    first spin), during the handshake, or while the team runs.  Every one exits 130,
    without an abort or a traceback.  (The abort itself is too rare to show here: none
    in 200 such SIGINTs before the fix; the test below makes its moment deterministic.)"""
    from boxpush_ros.nodes.zygote import ForkedProcess
    rounds, rng = 8, random.Random(9)
    args = ["--ros-args", "-p", "algorithm:=single", "-p", "episodes:=100000"]
    for r in range(rounds):
        logs = [str(tmp_path / f"{exe}_{r}.log") for exe in ("world_sim", "learner")]
        procs = [ForkedProcess(exe, args, ros_env, log)
                 for exe, log in zip(("world_sim", "learner"), logs)]
        try:
            for p, log in zip(procs, logs):
                assert _wait_for(log, "waiting for", p, poll=0.005), _log(log, p)
            start = time.monotonic()
            delays = [rng.uniform(0.0, 1.5) for _ in procs]
            for delay, k in sorted(zip(delays, range(len(procs)))):
                time.sleep(max(0.0, start + delay - time.monotonic()))
                procs[k].send_signal(signal.SIGINT)
            for p, log in zip(procs, logs):
                assert p.wait(timeout=30) == 130, (r, delays, _log(log, p))
                text = open(log).read()
                assert "Traceback" not in text and "Aborted" not in text, (r, delays, text)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait(timeout=10)


# A node whose first spin gets the signal exactly while the events executor registers
# its entities: a waitable of the node sends it when the executor asks for its entities,
# then sleeps, so that a signal handler that shuts the context down from a thread of its
# own (rclpy's) does so in the middle of the registration.
_SIGNAL_IN_FIRST_SPIN = """
import os, signal, sys, time
from rclpy.waitable import NumberOfEntities, Waitable
from boxpush_ros.nodes import runner
from boxpush_ros.nodes.{module} import {cls} as Node_, PARAMETERS

class Trap(Waitable):
    fired = False
    def is_ready(self, wait_set): return False
    def take_data(self): return None
    async def execute(self, data): return None
    def add_to_wait_set(self, wait_set): pass
    def get_num_entities(self):
        if not Trap.fired:
            Trap.fired = True
            os.kill(os.getpid(), {sig})
            time.sleep(0.3)
        return NumberOfEntities()

class Late(Node_):
    # gets the signal while the executor takes it (between its creation and the spin)
    @property
    def executor(self):
        return Node_.executor.fget(self)

    @executor.setter
    def executor(self, new):
        if not Trap.fired:
            Trap.fired = True
            os.kill(os.getpid(), {sig})
            time.sleep(0.3)
        Node_.executor.fset(self, new)

def factory():
    if "{moment}" == "add_node":
        return Late()
    node = Node_()
    node.add_waitable(Trap(node.default_callback_group))
    return node

code = runner.spin_node(factory, ["--ros-args", "-p", "algorithm:=single"], "{module}", "",
                        params=PARAMETERS)
assert Trap.fired
sys.exit(code)
"""


@pytest.mark.ros
@pytest.mark.parametrize("module, cls, sig, moment", [
    ("world_sim", "WorldSimNode", signal.SIGINT, "register"),
    ("learner", "LearnerNode", signal.SIGTERM, "register"),
    ("world_sim", "WorldSimNode", signal.SIGTERM, "add_node")])
def test_a_signal_while_the_executor_registers_the_node_exits_cleanly(module, cls, sig,
                                                                      moment, ros_env):
    """The abort's mechanism, made deterministic (``register``): with rclpy's own signal
    handlers, the context was shut down half-way through the first spin's registration
    of the node's entities, the rest failed, the callbacks registered so far were never
    removed, and the executor aborted when it was freed (exit -6 / 134).  With
    spin_node's handlers the node exits 128 + the signal after its clean close, also
    when the signal comes while the executor takes the node, before the spin
    (``add_node``: a first version of those handlers missed that moment and spun on)."""
    script = _SIGNAL_IN_FIRST_SPIN.format(module=module, cls=cls, sig=int(sig),
                                          moment=moment)
    r = subprocess.run([sys.executable, "-c", script], env=ros_env, capture_output=True,
                       text=True, timeout=90)
    out = r.stdout + r.stderr
    assert r.returncode == 128 + sig, out
    assert "Destroying callback manager" not in out and "Traceback" not in out, out


def _log(path, proc):
    return open(path).read() if os.path.exists(path) else f"no log; exit {proc.poll()}"


@pytest.mark.ros
def test_forked_node_rejects_a_bad_parameter_in_one_line(ros_env, tmp_path):
    from boxpush_ros.nodes.zygote import ForkedProcess
    log = tmp_path / "world.log"
    p = ForkedProcess("world_sim", ["--ros-args", "-p", "trials:=0"], ros_env, str(log))
    assert p.wait(timeout=60) == 2
    lines = [l for l in log.read_text().splitlines() if l.strip()]
    assert len(lines) == 1 and "trials" in lines[0], lines


def test_an_unused_early_forkserver_is_stopped_at_exit():
    """experiment starts the forkserver before it checks its arguments; a command that
    then fails (exit 2) does not leave it running its preload."""
    r = _fresh("import os, sys\n"
               "from multiprocessing import forkserver\n"
               "from boxpush_ros.nodes.zygote import start_early\n"
               "assert start_early()\n"
               "print(forkserver._forkserver._forkserver_pid, flush=True)\n"
               "sys.exit(2)", BOXPUSH_SPAWN="fork")
    assert r.returncode == 2, r.stderr
    pid = int(r.stdout.split()[0])
    end = time.monotonic() + 30
    while time.monotonic() < end and _alive(pid):
        time.sleep(0.05)
    assert not _alive(pid)
    assert _fresh("from boxpush_ros.nodes.zygote import start_early; "
                  "assert not start_early()", BOXPUSH_SPAWN="exec").returncode == 0


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_signalling_a_forked_node_that_has_just_exited_is_no_error():
    """The forkserver reaps a child before its exit status reaches the launcher: for a
    moment the pid is gone (ESRCH) while ``exitcode`` is still None.  Team.close sent
    SIGINT into that gap once (a stall test failed after its run had completed)."""
    import types

    from boxpush_ros.nodes.zygote import ForkedProcess
    gone = subprocess.Popen(["true"])
    gone.wait()                     # reaped: its pid no longer exists
    p = ForkedProcess.__new__(ForkedProcess)
    p._proc, p.pid = types.SimpleNamespace(exitcode=None), gone.pid
    with pytest.raises(ProcessLookupError):
        os.kill(gone.pid, signal.SIGINT)
    p.send_signal(signal.SIGINT)    # no error


@pytest.mark.parametrize("argv,batched", [
    (["--algorithm", "all", "--trials", "30"], True),
    (["--trials=2", "--episodes", "3"], True),
    (["--trials", "30", "--no-batch"], False),
    (["--trials", "1"], False),
    ([], False),
    (["--trials", "many"], False),          # the command reports it; no guess
])
def test_the_early_forkserver_knows_a_batched_command(argv, batched):
    from boxpush_ros.nodes.zygote import batched_command
    assert batched_command(argv) is batched


@pytest.mark.ros
def test_a_batch_preloading_forkserver_spares_the_launcher_its_kernels(ros_env):
    """A forkserver started for batched teams preloads their kernels (whoever starts it
    next is told so), and a batched team forked from it equals the engine while the
    launcher never imports numba (it warms nothing itself)."""
    r = _fresh("import sys\n"
               "from boxpush_ros.core.params import ModelParams\n"
               "from boxpush_ros.nodes import zygote\n"
               "from boxpush_ros.nodes.launch import run_team_processes\n"
               "assert zygote.start_server(batch=True) is True\n"
               "assert zygote.start_server() is True      # the running server's kind\n"
               "p = ModelParams(episodes=2, max_iterations=40)\n"
               "run = run_team_processes(p, 'cooperative', trials=2, batch=True, timeout=300)\n"
               "assert 'numba' not in sys.modules, 'the launcher loaded numba'\n"
               "got = sorted((int(e['trial']), int(e['episode']), int(e['iterations']))\n"
               "             for e in run.episodes)\n"
               "print(got)\n",
               **{k: v for k, v in ros_env.items() if k.startswith(("ROS_", "BOXPUSH"))},
               BOXPUSH_SPAWN="fork")
    assert r.returncode == 0, r.stderr[-3000:]
    from boxpush_ros.core.params import ModelParams
    from boxpush_ros.team.batch import BatchLoopback
    world, _, _ = BatchLoopback(ModelParams(episodes=2, max_iterations=40), "cooperative",
                                2).run()
    expected = sorted((int(e["trial"]), int(e["episode"]), int(e["iterations"]))
                      for row in world.worlds for e in row.episodes_done)
    assert r.stdout.strip() == str(expected)
