"""Start a team (world_sim + one learner per robot) without launch files.

``run_team_in_process`` spins every node on one executor in this process;
``run_team_processes`` starts them as separate OS processes exactly as ``ros2 run``
does (the executables under ``<prefix>/lib/boxpush_ros``) and watches the run from
here.  Both return the episode summaries and the final Q-tables.  Each run takes a
ROS domain of its own (an flock-ed lock file per domain id), so concurrent runs on
one machine never cross.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

from ..core.algorithms import get_spec
from ..core.params import ModelParams, _tuple_to_str
from ..core.schedule import n_episodes
from ..util import startup_mark
from .discovery import apply_discovery_defaults, discovery_env

DOMAIN_RANGE = range(1, 102)
# ROS domain ids a user may choose (Fast DDS derives its UDP ports from them)
DOMAIN_IDS = range(0, 233)
_LOCK_DIR = os.path.join(tempfile.gettempdir(), "boxpush_ros_domains")


def _try_lock(domain: int):
    f = open(os.path.join(_LOCK_DIR, f"{domain}.lock"), "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        return None
    return f


class DomainLease:
    """An exclusive ROS domain id for one run; released on close or process exit.

    ``exact``: the domain the user chose; it is used whether or not its lock is free
    (``exclusive`` says which), and holding it keeps other leases off it."""

    def __init__(self, preferred: int | None = None, exact: int | None = None):
        os.makedirs(_LOCK_DIR, exist_ok=True)
        if exact is not None:
            if exact not in DOMAIN_IDS:
                raise ValueError(f"ROS domain id must be in 0..{DOMAIN_IDS[-1]}, got {exact}")
            self.domain_id, self._file = exact, _try_lock(exact)
            self.exclusive = self._file is not None
            return
        ids = list(DOMAIN_RANGE)
        start = (preferred if preferred is not None else os.getpid()) % len(ids)
        for k in range(len(ids)):
            domain = ids[(start + k) % len(ids)]
            f = _try_lock(domain)
            if f is not None:
                self.domain_id, self._file, self.exclusive = domain, f, True
                return
        raise RuntimeError("no free ROS domain id in 1..101")

    def close(self):
        if self._file:
            self._file.close()
            self._file = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def ros_parameter_values(params: ModelParams) -> dict:
    """ModelParams as ROS parameter values of the declared types (tuples as strings)."""
    out = {}
    for f in dataclasses.fields(ModelParams):
        v, default = getattr(params, f.name), f.default
        if isinstance(default, tuple):
            out[f.name] = _tuple_to_str(v)
        elif isinstance(default, bool):
            out[f.name] = bool(v)
        elif isinstance(default, float):
            out[f.name] = float(v)
        else:
            out[f.name] = v
    return out


@dataclass
class TeamRun:
    episodes: list          # episode summary dicts (EPISODE_FIELDS), in arrival order
    tables: dict            # robot -> (snapshot header, final table)
    wall_time: float        # including start-up and discovery
    ticks: int              # observations published (box moves + episode boundaries), -1 if unknown
    steady_rate: float      # box moves/s between the first and the last episode end
    dropped: dict = dataclasses.field(default_factory=dict)  # node -> dropped-message counts
    snapshots: dict = dataclasses.field(default_factory=dict)  # robot -> Q-table snapshots received
    # wall-clock stamps (time.time(), comparable with the nodes' log stamps) of the run's
    # phases: start, spawned, world_exited, collected, finals, stopped (bench_startup.py)
    phases: dict = dataclasses.field(default_factory=dict)
    restarts: dict = dataclasses.field(default_factory=dict)   # process name -> times respawned
    replayed: int = 0       # episode summaries superseded by a replay (recovery)


@contextlib.contextmanager
def team_key_file(team_key):
    """The team key file of a run (team/integrity.py): ``team_key`` True makes a fresh
    key in a private folder of the run's own (mode 0700, the file 0600), removed at the
    end; a str is a key file of the caller's (checked); False or None: no key, nothing
    signed.  Yields the path or ''."""
    from ..team.integrity import load_key, new_key_file
    if not team_key:
        yield ""
    elif isinstance(team_key, str):
        load_key(team_key)
        yield team_key
    else:
        with tempfile.TemporaryDirectory(prefix="boxpush_key_") as folder:
            yield new_key_file(folder)


class Team:
    """The processes of a team run: started as ``ros2 run`` starts them; ``restart(k)``
    starts process k again with the same command (a respawn, or a person's restart)."""

    def __init__(self, commands, env, log_dir=None, names=None, forkable=None):
        self.commands, self.env, self.log_dir = commands, env, log_dir
        self.procs, self.logs = [], []
        self.restarts = [0] * len(commands)
        self.kinds = names or [os.path.basename(c[0]) for c in commands]
        self.names = [f"{n}_{k}" for k, n in enumerate(self.kinds)]
        self.forkable = forkable or [False] * len(commands)
        for k in range(len(commands)):
            path = os.path.join(log_dir, f"{self.names[k]}.log") if log_dir else None
            if path:
                open(path, "w").close()     # a restart appends to it
            self.logs.append(path)
            self.procs.append(self._start(k))

    def _start(self, k):
        if self.forkable[k]:
            from .zygote import ForkedProcess
            return ForkedProcess(self.kinds[k], self.commands[k][1:], self.env, self.logs[k])
        with open(self.logs[k], "a") if self.logs[k] else open(os.devnull, "w") as log:
            return subprocess.Popen(self.commands[k], env=self.env, stdout=log,
                                    stderr=subprocess.STDOUT)

    def restart(self, k):
        if self.procs[k].poll() is None:
            raise RuntimeError(f"{self.names[k]} is still running")
        self.restarts[k] += 1
        self.procs[k] = self._start(k)

    def close(self):
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def node_parameters(params: ModelParams, algorithm: str, trials: int, seed: int,
                    step_timeout: float, world_extra: dict | None = None) -> tuple[dict, dict]:
    """(world_sim, learner) parameters; ``world_extra`` is merged into the world's."""
    model = ros_parameter_values(params)
    world = {**model, "algorithm": algorithm, "trials": trials, "seed": seed,
             "step_timeout": step_timeout, **(world_extra or {})}
    # A learner's readers besides itself, the world's q_table reader and its peers: the
    # monitor (q_table), and the world when it records (q_delta). Counting too few let
    # another reader stand in for a monitor not yet matched, which then missed every
    # snapshot; the same holds for a peer's q_delta reader.
    records = 1 if world.get("record") else 0
    learner = {**model, "algorithm": algorithm, "seed": seed, "observers": 1,
               "delta_observers": records}
    return world, learner


def batch_node_parameters(params: ModelParams, algorithm: str, trials: int, seed: int,
                          step_timeout: float, world_extra: dict | None) -> tuple[dict, dict]:
    """(world, learner) parameters of a trial-batched team (nodes/batch.py: K = trials
    per tick); ``world_extra`` (record, record_metadata, record_tables, record_deltas,
    tick_period) is merged into the world's."""
    model = ros_parameter_values(params)
    common = {**model, "algorithm": algorithm, "seed": seed, "trials": trials}
    world = {**common, "step_timeout": step_timeout, **(world_extra or {})}
    # the learners' readers besides their peers: the monitor and the world on q_table
    # (the world keeps each trial's last snapshot for a restarted learner, recording or
    # not), and the world on q_delta when it records them (record_deltas). Counting the world's q_table
    # reader as the monitor let a learner that finished within moments of its start
    # exit before the monitor had matched: its final snapshots were lost and the
    # launcher waited 15 s for them (seen once a batch-preloading forkserver made a
    # tiny team's run take 0.2 s)
    records = 1 if world.get("record") and world.get("record_deltas") else 0
    return world, {**common, "observers": 2, "delta_observers": records}


def run_team_in_process(params: ModelParams, algorithm: str, trials: int = 1, seed: int = 0,
                        timeout: float = 600.0, executor: str = "events", domain_id=None,
                        extra_nodes=(), step_timeout: float = 5.0, observers: int = 0,
                        world_extra: dict | None = None, progress=None,
                        on_domain=None, batch: bool = False, team_key=True) -> TeamRun:
    """All nodes on one executor in this process; ``extra_nodes(context)`` adds more.

    ``observers``: extra subscribers of the episode topic (e.g. a recorder) that the
    world waits for, besides this function's monitor.  ``progress(done, total)`` is
    called with the episode summaries received so far.  ``domain_id``: the ROS domain
    (default: a free one, leased); ``on_domain(id, exclusive)`` is called once it is
    known (``exclusive``: no other run on this machine holds its lease).  An
    exception leaving here carries ``team_run``: what had arrived by then
    (:func:`_partial`), so a caller can keep the finished episodes.  ``batch``: the
    trials run together, K = ``trials`` per tick (nodes/batch.py).  ``team_key``: as
    :func:`team_key_file` (default: a fresh key for this team; False: no key).
    """
    with team_key_file(team_key) as key_file:
        return _run_team_in_process(params, algorithm, trials, seed, timeout, executor,
                                    domain_id, extra_nodes, step_timeout, observers,
                                    world_extra, progress, on_domain, batch, key_file)


def _run_team_in_process(params, algorithm, trials, seed, timeout, executor, domain_id,
                         extra_nodes, step_timeout, observers, world_extra, progress,
                         on_domain, batch, key_file) -> TeamRun:
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.task import Future

    from .monitor import TeamMonitor
    from .runner import make_executor
    if batch:
        from .batch import BatchLearnerNode as LearnerNode, BatchWorldSimNode as WorldSimNode
    else:
        from .learner import LearnerNode
        from .world_sim import WorldSimNode

    spec = get_spec(algorithm)
    expected = trials * n_episodes(params)
    world_p, learner_p = (batch_node_parameters if batch else node_parameters)(
        params, algorithm, trials, seed, step_timeout, world_extra)
    world_p["team_key_file"] = learner_p["team_key_file"] = key_file
    lease = DomainLease(exact=domain_id) if domain_id is not None else DomainLease()
    apply_discovery_defaults(os.environ)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=lease.domain_id)
    nodes, monitor, t0 = [], None, time.monotonic()
    state = tempfile.TemporaryDirectory(prefix="boxpush_state_")   # no other run finds it
    try:
        def overrides(d):
            return [Parameter(k, value=v) for k, v in d.items()]
        monitor = TeamMonitor(spec.n_robots, expected, progress=progress, context=context,
                              algorithm=algorithm, key=_key(key_file))
        nodes.append(monitor)
        learners = [LearnerNode(f"learner_{i}", context=context, parameter_overrides=overrides(
            {**learner_p, "robot_id": i, **_checkpoint(state.name, i, batch)}))
            for i in range(spec.n_robots)]
        nodes += learners
        nodes += [make(context) for make in extra_nodes]
        world = WorldSimNode(context=context, parameter_overrides=overrides(
            {**world_p, "observers": 1 + observers}))
        nodes.append(world)
        ex = make_executor(executor, context=context)
        for n in nodes:
            ex.add_node(n)
        t0 = time.monotonic()
        if on_domain:
            on_domain(lease.domain_id, lease.exclusive)
        # EventsExecutor's spin_until_future_complete does not return at its timeout
        # while callbacks keep coming (measured: a 4 s timeout ran a 60 s team to its
        # end), so a timer of the executor's own ends the wait.
        ended = Future()
        world.finished.add_done_callback(lambda _: ended.done() or ended.set_result(True))
        deadline_timer = monitor.create_timer(
            timeout, lambda: ended.done() or ended.set_result(False))
        ex.spin_until_future_complete(ended, timeout_sec=timeout + 60.0)  # never unbounded
        monitor.destroy_timer(deadline_timer)
        if not world.finished.done():
            raise TimeoutError(f"{algorithm} team run did not finish within {timeout} s")
        deadline = time.monotonic() + 10.0
        extras = [n for n in nodes[1 + len(learners):-1] if hasattr(n, "finished")]
        while time.monotonic() < deadline and not (
                _collected(monitor, spec.n_robots, expected)
                and all(n.finished.done() for n in extras)):   # e.g. a recorder's last messages
            ex.spin_once(timeout_sec=0.05)
        wall = time.monotonic() - t0
        dropped = {"world_sim": dict(world.dropped),
                   **{f"learner_{l.robot_id}": dict(getattr(l.core, "dropped", {}))
                      for l in learners}}
        return TeamRun(list(monitor.episodes), dict(monitor.tables), wall, world.world.tick,
                       monitor.steady_rate(), dropped, dict(monitor.table_counts))
    except BaseException as e:
        e.team_run = _partial(monitor, t0)
        raise
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=context)
        lease.close()
        state.cleanup()


def _key(key_file: str):
    from ..team.integrity import load_key
    return load_key(key_file) if key_file else None


def _partial(monitor, t0) -> TeamRun | None:
    """What a monitor had received when a run stopped early (None before it existed)."""
    if monitor is None:
        return None
    return TeamRun(list(monitor.episodes), dict(monitor.tables), time.monotonic() - t0, -1,
                   monitor.steady_rate(), monitor.dropped_counts(), dict(monitor.table_counts))


def _collected(monitor, n_robots, expected) -> bool:
    if len(monitor.episodes) < expected:
        return False
    last = monitor.episodes[-1]
    return all(r in monitor.tables and
               (monitor.tables[r][0]["trial"], monitor.tables[r][0]["episode"])
               == (last["trial"], last["episode"]) for r in range(n_robots))


def executable_path(name: str) -> str:
    """``<prefix>/lib/boxpush_ros/<name>``, found through the ament index as ros2run does,
    else in the package's own prefix (the venv or install tree this Python runs from), so
    that the launcher works without ``source scripts/env.sh``."""
    prefixes = []
    try:
        from ament_index_python.packages import get_package_prefix
        prefixes.append(get_package_prefix("boxpush_ros"))
    except (LookupError, OSError):  # PackageNotFoundError; AMENT_PREFIX_PATH unset
        pass
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # .../boxpush_ros
    # sys.prefix: a venv with the editable install; else <prefix>/lib/pythonX.Y/site-packages
    prefixes += [sys.prefix, os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(
        here))))]
    for prefix in prefixes:
        path = os.path.join(prefix, "lib", "boxpush_ros", name)
        if os.access(path, os.X_OK):
            return path
    raise RuntimeError(f"executable '{name}' not found under {', '.join(prefixes)}: run "
                       f"scripts/setup, or source the workspace's setup (AMENT_PREFIX_PATH)")


def ros_args(values: dict) -> list:
    args = ["--ros-args"]
    for k, v in values.items():
        if isinstance(v, bool):
            text = "true" if v else "false"
        elif isinstance(v, float):
            text = repr(v) if math.isfinite(v) else ("-.inf" if v < 0 else ".inf")  # YAML
        elif isinstance(v, str):
            text = f"'{v}'"
        else:
            text = str(v)
        args += ["-p", f"{k}:={text}"]
    return args


SPAWN_MODES = ("fork", "exec")


def _forkable(commands, names, spawn, wrap) -> list:
    """Which commands run forked from the warm server (see :func:`run_team_processes`)."""
    spawn = spawn or os.environ.get("BOXPUSH_SPAWN") or "fork"
    if spawn not in SPAWN_MODES:
        raise ValueError(f"spawn mode must be one of {', '.join(SPAWN_MODES)}, got '{spawn}'")
    if spawn == "exec" or wrap is not None:
        return [False] * len(commands)
    from .zygote import FORKABLE
    out = []
    for cmd, name in zip(commands, names):
        try:
            ours = name in FORKABLE and cmd[0] == executable_path(name)
        except RuntimeError:
            ours = False
        out.append(ours)
    return out


# How a team's nodes map to processes: "processes", one per node as ``ros2 run`` starts
# them (the default); "learners", the robots' learners in one container (nodes/container.py)
# and the world in its own process; "team", all of a team's nodes in one container.
LAYOUTS = ("processes", "learners", "team")
# the executables that are a team's members (respawned when they die); the rest are extras
TEAM_EXECUTABLES = ("world_sim", "learner", "batch_world_sim", "batch_learner", "container")


def team_commands(params: ModelParams, algorithm: str, trials: int = 1, seed: int = 0,
                  step_timeout: float = 5.0, world_extra: dict | None = None,
                  learner_extra: dict | None = None, observers: int = 0,
                  extra_commands=(), batch: bool = False,
                  checkpoint_dir: str | None = None, layout: str = "processes",
                  params_dir: str | None = None) -> list:
    """The command lines of a team: one learner per robot, the extras, world_sim last
    (``batch``: the trial-batched executables, batch_learner and batch_world_sim).
    ``checkpoint_dir``: learner i keeps its state in ``checkpoint_dir/robot_<i>.npz``
    (None: the learners' default location).  ``layout`` (:data:`LAYOUTS`): "learners"
    makes the learners one ``container`` command (first), "team" the whole team one
    (last); their parameters go to ``params_dir/<algorithm>.yaml``, a section per node."""
    if layout not in LAYOUTS:
        raise ValueError(f"team layout must be one of {', '.join(LAYOUTS)}, got '{layout}'")
    world_p, learner_p = (batch_node_parameters if batch else node_parameters)(
        params, algorithm, trials, seed, step_timeout, world_extra)
    learner_p.update(learner_extra or {})
    kinds = [f"{'batch_' if batch else ''}{name}" for name in ("learner", "world_sim")]
    n_robots = get_spec(algorithm).n_robots
    learners = {f"learner_{i}": {**learner_p, "robot_id": i,
                                 **_checkpoint(checkpoint_dir, i, batch)}
                for i in range(n_robots)}
    world = {"observers": 1 + observers, **world_p}     # 1: the monitor
    extras = [list(c) for c in extra_commands]
    if layout == "processes":
        learner_exe, world_exe = (executable_path(kind) for kind in kinds)
        return [[learner_exe, *ros_args(values), "-r", f"__node:={name}"]
                for name, values in learners.items()] + extras + [[world_exe, *ros_args(world)]]
    if not params_dir:
        raise ValueError(f"team layout '{layout}' needs a folder for its parameter file")
    sections = {**learners, **({"world_sim": world} if layout == "team" else {})}
    nodes = [f"{kinds[0]}:{name}" for name in learners] + ([kinds[1]] if layout == "team" else [])
    container = [executable_path("container"), "--nodes", ",".join(nodes), "--ros-args",
                 "--params-file", params_file(os.path.join(params_dir, f"{algorithm}.yaml"),
                                              sections)]
    if layout == "team":
        return extras + [container]
    return [container] + extras + [[executable_path(kinds[1]), *ros_args(world)]]


def params_file(path: str, sections: dict) -> str:
    """Write a ROS 2 parameter file, ``node: {ros__parameters: values}`` per section, the
    values of the types the nodes declare (as :func:`ros_args` gives them); returns path."""
    import yaml
    doc = {node: {"ros__parameters": dict(values)} for node, values in sections.items()}
    with open(path, "w") as f:
        yaml.safe_dump(doc, f, sort_keys=False)
    return path


def _checkpoint(folder: str | None, robot: int, batch: bool = False) -> dict:
    """Learner ``robot``'s ``checkpoint`` in ``folder`` (none: its default location), by
    the learner's file name (a batched learner's journal: nodes/batch.py)."""
    if not folder:
        return {}
    return {"checkpoint": os.path.join(folder, f"robot_{robot}"
                                       + (".journal" if batch else ".npz"))}


class TeamCancelled(RuntimeError):
    """A team stopped from outside its run (``run_team_processes(cancel=...)``)."""


def run_team_processes(params: ModelParams, algorithm: str, trials: int = 1, seed: int = 0,
                       timeout: float = 600.0, log_dir: str | None = None, extra_commands=(),
                       step_timeout: float = 5.0, observers: int = 0,
                       extras_required: bool = True, world_extra: dict | None = None,
                       progress=None, domain_id: int | None = None, on_domain=None,
                       env=None, wrap=None, spawn: str | None = None,
                       batch: bool = False, learner_extra: dict | None = None,
                       respawn: int = 0, fault=None,
                       checkpoint_dir: str | None = None, cancel=None,
                       team_key=True, layout: str = "processes") -> TeamRun:
    """world_sim and each learner as its own process (or composed in containers:
    ``layout``); a monitor node here.

    ``extra_commands`` (e.g. a recorder) start with them; ``observers`` counts the
    extra episode-topic subscribers among them that the world waits for.  With
    ``extras_required`` the run fails as soon as one of them exits with an error.
    ``progress(done, total)`` is called with the episode summaries received so far.
    ``domain_id``, ``on_domain`` and the ``team_run`` of an exception: as
    :func:`run_team_in_process`.  The children get ``env`` (default os.environ) with
    the domain and the discovery defaults (the user's ROS_AUTOMATIC_DISCOVERY_RANGE and
    ROS_STATIC_PEERS are kept).  ``wrap(k, command)`` may return another command for
    process k (learners 0..n-1, the extras, world_sim last), e.g. one that runs it in
    another network namespace or on another host.

    ``spawn``: ``fork`` (default; ``BOXPUSH_SPAWN`` overrides) forks the package's node
    executables from a warm forkserver (:mod:`.zygote`: ~0.9 CPU-s less per process,
    same ``main(argv)``), ``exec`` starts every command as a new program; wrapped
    commands and other programs are always started as programs.  ``batch``: the trials
    run together, K = ``trials`` per tick (nodes/batch.py: batch_learner, batch_world_sim).
    ``respawn``: like launch's ``respawn``, a team process (world_sim, a learner) that
    dies (non-zero exit or signal) is started again with the same command, up to that
    many times each; the team then recovers (msg_docs/recovery.md), batched or not.
    ``fault(team, monitor)`` is called while the run goes (tests inject faults with it).
    ``cancel``: a ``threading.Event``; once it is set the team is stopped and
    :class:`TeamCancelled` raised (another team of the same experiment failed, or the
    user interrupted it: cli/experiment.py runs teams in threads).
    ``checkpoint_dir``: where the learners keep their state (a respawned learner finds
    it); None: a folder of this run's own, removed at the end, so that no other run
    finds it; '': the learners' default location (nodes/learner.py).
    ``team_key``: as :func:`team_key_file` (default: a fresh key for this team, its file
    named by every member's ``team_key_file`` parameter, so a respawn has it too; False:
    no key).  ``layout`` (:data:`LAYOUTS`): one process per node (default), or the
    learners / the whole team composed in one ``container`` process (nodes/container.py),
    which a respawn starts again as a whole.
    """
    with team_key_file(team_key) as key_file:
        keyed = {"team_key_file": key_file} if key_file else {}
        return _run_team_processes(
            params, algorithm, trials, seed, timeout, log_dir, extra_commands, step_timeout,
            observers, extras_required, {**(world_extra or {}), **keyed}, progress,
            domain_id, on_domain, env, wrap, spawn, batch, {**(learner_extra or {}), **keyed},
            respawn, fault, checkpoint_dir, cancel, key_file, layout)


def _run_team_processes(params, algorithm, trials, seed, timeout, log_dir, extra_commands,
                        step_timeout, observers, extras_required, world_extra, progress,
                        domain_id, on_domain, env, wrap, spawn, batch, learner_extra,
                        respawn, fault, checkpoint_dir, cancel, key_file, layout) -> TeamRun:
    import rclpy

    from .monitor import TeamMonitor
    from .runner import make_executor

    spec = get_spec(algorithm)
    expected = trials * n_episodes(params)
    own = tempfile.TemporaryDirectory(prefix="boxpush_state_") \
        if checkpoint_dir is None else None
    # a container's parameter file, there for its respawns too
    composed = tempfile.TemporaryDirectory(prefix="boxpush_params_") \
        if layout != "processes" else None
    commands = team_commands(params, algorithm, trials, seed, step_timeout, world_extra,
                             learner_extra, observers, extra_commands, batch,
                             own.name if own else checkpoint_dir, layout,
                             composed.name if composed else None)
    with own or contextlib.nullcontext(), composed or contextlib.nullcontext(), \
            (DomainLease(exact=domain_id) if domain_id is not None else DomainLease()) as lease:
        env = dict(discovery_env(os.environ if env is None else env),
                   ROS_DOMAIN_ID=str(lease.domain_id), PYTHONUNBUFFERED="1")
        names = [os.path.basename(c[0]) for c in commands]
        forkable = _forkable(commands, names, spawn, wrap)
        server_batch = False
        if any(forkable):
            from .zygote import start_server
            # preloads while this process starts its monitor; True: the batched kernels
            server_batch = start_server(batch)
            startup_mark("launcher: forkserver requested")
        if batch and not (any(forkable) and server_batch):
            # compiled once here if the cache is cold (not by each node at once); a
            # forkserver that preloads them has them for every node it forks
            from .zygote import warm_kernels
            warm_kernels(batch=True)
            startup_mark("launcher: batched kernels warm")
        if wrap is not None:
            commands = [list(wrap(k, c)) for k, c in enumerate(commands)]
        apply_discovery_defaults(os.environ)   # the monitor here, as the children
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=lease.domain_id)
        startup_mark("launcher: rclpy.init")
        team = monitor = None
        t0 = time.monotonic()
        phases = {"start": time.time()}
        try:
            monitor = TeamMonitor(spec.n_robots, expected, progress=progress, context=context,
                                  algorithm=algorithm, key=_key(key_file))
            ex = make_executor("events", context=context)
            ex.add_node(monitor)
            t0 = time.monotonic()
            if on_domain:
                on_domain(lease.domain_id, lease.exclusive)
            startup_mark("launcher: monitor up")
            team = Team(commands, env, log_dir, names, forkable)
            phases["spawned"] = time.time()
            startup_mark("launcher: team spawned")
            last = len(commands) - 1       # world_sim (or the container that has it)
            # respawned when they die: a restarted world resumes, a learner rejoins
            team_members = {k for k, name in enumerate(names) if name in TEAM_EXECUTABLES}
            while time.monotonic() - t0 < timeout:
                # once every episode is in, the world's exit is near: look more often
                ex.spin_once(timeout_sec=0.02 if len(monitor.episodes) >= expected else 0.1)
                if fault is not None:
                    fault(team, monitor)
                if cancel is not None and cancel.is_set():
                    raise TeamCancelled(f"{algorithm}: stopped (cancelled)")
                if team.procs[last].poll() == 0:
                    break
                for k, p in enumerate(team.procs):
                    code = p.poll()
                    if code in (None, 0) or not (extras_required or k in team_members):
                        continue
                    if k in team_members and team.restarts[k] < respawn:
                        print(f"{team.names[k]} exited with code {code}: respawning "
                              f"({team.restarts[k] + 1} of {respawn})", file=sys.stderr,
                              flush=True)
                        team.restart(k)
                        continue
                    raise RuntimeError(f"{team.names[k].rsplit('_', 1)[0]} exited with code "
                                       f"{code} (logs: {log_dir or 'not kept'})")
            world = team.procs[last]
            if world.poll() is None:
                raise TimeoutError(f"{algorithm} team run did not finish within {timeout} s")
            if world.returncode != 0:
                raise RuntimeError(f"world_sim exited with code {world.returncode} "
                                   f"(logs: {log_dir or 'not kept'})")
            phases["world_exited"] = time.time()
            startup_mark("launcher: world exited")
            deadline = time.monotonic() + 15.0
            while not _collected(monitor, spec.n_robots, expected) and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.05)
            phases["collected"] = time.time()
            startup_mark("launcher: tables collected")
            # the members' final dropped-message counts (/boxpush/status) follow their
            # last snapshots: a short wait for them
            deadline = time.monotonic() + 3.0
            while monitor.finals() < spec.n_robots + 1 and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.05)
            phases["finals"] = time.time()
            startup_mark("launcher: final reports")
            wall = time.monotonic() - t0
            return TeamRun(list(monitor.episodes), dict(monitor.tables), wall, -1,
                           monitor.steady_rate(), monitor.dropped_counts(),
                           dict(monitor.table_counts), phases,
                           {n: r for n, r in zip(team.names, team.restarts) if r},
                           monitor.replayed)
        except BaseException as e:
            e.team_run = _partial(monitor, t0)
            raise
        finally:
            if team is not None:
                team.close()
            startup_mark("launcher: team closed")
            if monitor is not None:
                monitor.destroy_node()
            rclpy.try_shutdown(context=context)
            phases["stopped"] = time.time()
            startup_mark("launcher: rclpy shut down")
