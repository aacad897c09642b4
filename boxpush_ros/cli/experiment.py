"""``experiment``: the comparison through the ROS 2 graph (world_sim + one learner each).

    ros2 run boxpush_ros experiment --algorithm all --episodes 80 --out runs/ros
    ros2 run boxpush_ros experiment --algorithm shared --in-process

Every algorithm runs as its own team: world_sim and the learners as separate OS
processes started as ``ros2 run`` starts them (``--layout team``: each team's nodes
composed in one container process, ``learners``: the learners in one and the world in
another, nodes/container.py; ``--in-process``: all nodes on one executor here), in a ROS
domain of its own.  With ``--trials N`` > 1 a team runs
its N trials together, N worlds per lockstep tick (the trial-batched nodes,
nodes/batch.py; msg_docs/step_protocol.md section 11); ``--no-batch`` keeps one world
per tick, the trials in sequence.  Writes the same episodes.csv and run.json as ``train``; for
the same options the numbers are identical.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass

from ..analysis.summary import format_summary, summarize
from ..nodes.launch import LAYOUTS
from ..team.protocol import RECORD_TABLES
from ..results import prefetch_versions, table_from_summaries, write_episodes_csv, \
    write_run_json
from .common import CliError, Parser, add_model_arguments, params_from_args, parse_algorithms, \
    run_cli, say_line
from .progress import Progress
from .train import prepare_out_dir

PROG = "experiment"
DEFAULT_RESPAWN = 3


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Run the algorithms through the ROS 2 graph "
               "(world_sim + learners) and write episodes.csv and run.json.")
    add_model_arguments(p)
    p.add_argument("--in-process", action="store_true",
                   help="all nodes in this process on one executor (default: one process each)")
    p.add_argument("--layout", choices=LAYOUTS, default="processes",
                   help="how a team's nodes map to processes: processes (one per node, as "
                        "ros2 run starts them; the default), learners (the robots' learners "
                        "composed in one container process, the world in its own), team "
                        "(the whole team in one container: about half the CPU per tick; "
                        "every message still goes through the ROS 2 graph)")
    p.add_argument("--executor", choices=("events", "single"), default="events",
                   help="executor for --in-process (default: events)")
    p.add_argument("--timeout", type=float, default=3600.0,
                   help="seconds allowed per algorithm (default: 3600)")
    p.add_argument("--step-timeout", type=float, default=5.0,
                   help="world_sim's step_timeout in seconds (default: 5)")
    p.add_argument("--respawn", type=int, default=None,
                   help="times each team process (world_sim, a learner) that dies is started "
                        "again, like launch's respawn; the team replays the episode it was in "
                        f"(default: {DEFAULT_RESPAWN}; 0 = a death ends the run). In a "
                        "trial-batched team each world replays its own episode")
    p.add_argument("--record", action="store_true",
                   help="record each algorithm's run to its own bag, OUT/bags/<algorithm> "
                        "(a batched team: one bag with every trial)")
    p.add_argument("--record-tables", choices=RECORD_TABLES, default="last",
                   help="which Q-table snapshots a batched team's bag keeps: last (each "
                        "trial's final one, what analyze reads), all (every trial's at each "
                        "episode end: a bag ~1.6x as large, recording costs ~15%% of the step "
                        "rate), none (default: last; a single-trial team's bag keeps all)")
    p.add_argument("--record-deltas", action="store_true",
                   help="a batched team's bag also keeps the learners' Q-deltas "
                        "(robot_<i>/q_delta; the world then receives every delta: ~15%% more "
                        "CPU a tick; the analysis does not read them; a single-trial team's "
                        "bag always keeps them)")
    p.add_argument("--record-commands", action="store_true",
                   help="a batched team's bag also keeps the learners' batched commands "
                        "(robot_<i>/cmd_batch; each step record row carries every robot's "
                        "action already, msg_docs/step.md; the analysis does not read them; "
                        "a single-trial team's bag always keeps them)")
    p.add_argument("--batch", action=argparse.BooleanOptionalAction, default=None,
                   help="trial-batched lockstep (the default with --trials > 1): each "
                        "algorithm's trials run together in one team, K = --trials worlds "
                        "per tick; --no-batch: one world per tick, the trials in sequence")
    p.add_argument("--domain", type=int, metavar="ID",
                   help="ROS domain of the teams (default: ROS_DOMAIN_ID when set, else a "
                        "free one leased per team); printed for each team")
    p.add_argument("--parallel", action=argparse.BooleanOptionalAction, default=True,
                   help="run the algorithms' teams side by side, each in its own ROS domain "
                        "(default); --no-parallel: one after another (always so with "
                        "--domain / ROS_DOMAIN_ID or --in-process)")
    p.add_argument("--team-key", action=argparse.BooleanOptionalAction, default=True,
                   help="a fresh secret key per team (default): every lockstep message is "
                        "signed with it and forged ones are dropped (msg_docs/recovery.md, "
                        "'Team key'); --no-team-key: none, as before (less CPU: "
                        "BENCHMARKS.md, 'Team key')")
    p.add_argument("--force", action="store_true", help="overwrite results already in --out")
    p.add_argument("--quiet", action="store_true", help="no progress, no summary")
    return p


def chosen_domain(args) -> int | None:
    """--domain, else ROS_DOMAIN_ID, else None (lease a free one); CliError when bad."""
    from ..nodes.launch import DOMAIN_IDS
    if args.domain is not None:
        value, name = args.domain, "--domain"
    elif os.environ.get("ROS_DOMAIN_ID", "").strip():
        text, name = os.environ["ROS_DOMAIN_ID"].strip(), "ROS_DOMAIN_ID"
        try:
            value = int(text)
        except ValueError:
            raise CliError(f"ROS_DOMAIN_ID must be an integer, got '{text}'") from None
    else:
        return None
    if value not in DOMAIN_IDS:
        raise CliError(f"{name} must be in 0..{DOMAIN_IDS[-1]}, got {value}")
    return value


@dataclass
class ExperimentResult:
    table: dict                 # episode table (results.EPISODE_COLUMNS), as episodes.csv
    runs: dict                  # algorithm -> TeamRun
    wall_time_s: float          # all algorithms, with start-up
    mode: str                   # "ros2-processes" or "ros2-in-process"
    run_json: dict | None = None   # what run.json holds (None without --out)


def run_experiment(params, algorithms, trials: int, seed: int, *, out: str | None = None,
                   record: bool = False, in_process: bool = False, executor: str = "events",
                   timeout: float = 3600.0, step_timeout: float = 5.0, command=None,
                   log=None, progress=None, domain: int | None = None,
                   batch: bool = False, respawn: int = DEFAULT_RESPAWN,
                   record_tables: str = "last", record_deltas: bool = False,
                   record_commands: bool = False,
                   parallel: bool = True, team_key: bool = True,
                   layout: str = "processes") -> ExperimentResult:
    """Each algorithm through the ROS 2 graph, its own team; the teams side by side
    (``parallel``, see :func:`teams_at_once`) or one after another; episodes.csv and
    run.json (and with ``record`` the bags, ``out/bags/<algorithm>``) in ``out``, the
    algorithms in the order given whichever team finished first.

    ``log(line)`` receives status lines; ``progress(algorithm)`` makes the algorithm's
    :class:`.progress.Progress`, called with the episode summaries the team monitor has
    received (progress from the episode topic, not from log lines).  ``domain``: the ROS
    domain of every team (default: a free one leased per team); each team's domain is
    printed on stderr in any case, so a user can watch the live run.  ``batch``: each
    team runs its ``trials`` together (K = trials per tick), its bag keeping
    the snapshots ``record_tables`` says (and the Q-deltas with ``record_deltas``, the
    learners' commands with ``record_commands``).
    ``team_key``: each team gets a fresh team key (nodes/launch.py ``team_key_file``).
    ``layout``: how each team's nodes map to processes (nodes/launch.py ``LAYOUTS``; not
    with ``in_process``, which has every node here).

    When a team fails (CliError) or the run is interrupted (KeyboardInterrupt), the
    episodes completed so far still go to episodes.csv, and run.json says ``status``
    (``failed`` / ``interrupted``, else ``ok``) and ``reason``."""
    from ..nodes.discovery import apply_discovery_defaults, describe
    from ..nodes.launch import run_team_in_process, run_team_processes

    say = log or (lambda _line: None)
    prefetch_versions()         # for run.json, while the team starts
    apply_discovery_defaults(os.environ)
    if record:
        taken = [a for a in algorithms if os.path.exists(os.path.join(out, "bags", a))]
        if taken:
            raise CliError(f"bag '{os.path.join(out, 'bags', taken[0])}' exists; choose another --out")
        os.makedirs(os.path.join(out, "bags"), exist_ok=True)
    mode = "ros2-in-process" if in_process else "ros2-processes"
    where = "one process" if in_process else {
        "processes": "separate processes", "learners": "the learners in one container",
        "team": "the team in one container"}[layout]
    runs, partial, partial_dropped = {}, {}, {}
    t0 = time.monotonic()

    def finish(status: str, reason: str = "") -> ExperimentResult:
        """episodes.csv (every episode completed) and run.json (with the status)."""
        episodes = {a: r.episodes for a, r in runs.items()} | partial
        episodes = {a: episodes[a] for a in algorithms if a in episodes}   # the given order
        table = table_from_summaries(episodes, params.episodes)
        dropped = {a: r.dropped for a, r in runs.items()} | partial_dropped
        dropped = {a: dropped[a] for a in algorithms if a in dropped}
        # messages of participants that are not the team (msg_docs/recovery.md, identity)
        foreign, forged = ({a: n for a, d in dropped.items()
                            if (n := sum(c.get(what, 0) for c in d.values()))}
                           for what in ("foreign", "forged"))
        # ... and messages without the team key's MAC (team/integrity.py)
        seen = [f"{what} seen and dropped (results unaffected): "
                + ", ".join(f"{a} {n} message(s)" for a, n in counts.items())
                for counts, what in ((forged, "forged traffic (no valid team-key MAC)"),
                                     (foreign, "foreign traffic")) if counts]
        if seen and not reason:
            reason = "; ".join(seen)
        result = ExperimentResult(table, runs, time.monotonic() - t0, mode)
        if out:
            write_episodes_csv(os.path.join(out, "episodes.csv"), table)
            result.run_json = write_run_json(
                os.path.join(out, "run.json"), params, command=list(command or [PROG]),
                mode=mode, algorithms=list(algorithms), trials=trials, base_seed=seed,
                trials_per_tick=trials if batch else 1,
                status=status, reason=reason, episodes_completed=len(table["episode"]),
                dropped=dropped, foreign_traffic=foreign, forged_traffic=forged,
                team_key=bool(team_key), layout="in-process" if in_process else layout,
                wall_time_s=result.wall_time_s,
                wall_time_per_algorithm_s={a: runs[a].wall_time for a in algorithms
                                           if a in runs},
                teams_at_once=teams_at_once(len(algorithms), parallel, domain, in_process),
                # recovery (msg_docs/recovery.md): processes respawned, episodes replayed
                restarts={a: r.restarts for a, r in runs.items() if r.restarts},
                replayed_episodes={a: r.replayed for a, r in runs.items() if r.replayed})
        return result

    def run_one(alg, cancel=None):
        """One algorithm's team; its TeamRun (or the team's exception)."""
        say(f"{alg}: {trials} trial(s) through ROS 2 "
            f"({where}, "
            f"{trials if batch else 1} world(s) per tick)")

        def announce(domain_id, exclusive, alg=alg):
            # always printed (--quiet too): a user can watch the live run in that domain
            shared = "" if exclusive else "; warning: another run on this machine holds it"
            say_line(f"{PROG}: {alg}: ROS domain {domain_id} ({describe(os.environ)}{shared})")
        # world_sim records the run itself: its own topics as it publishes them and the
        # learners' through its subscriptions (a fraction of a recorder process's cost).
        extra = {"record": os.path.join(out, "bags", alg),
                 "record_metadata": bag_metadata(params, alg, trials, seed)} if record else None
        if extra and batch:
            extra["record_tables"] = record_tables
            extra["record_deltas"] = record_deltas
            extra["record_commands"] = record_commands
        bar = progress(alg) if progress else Progress(alg, mode="off")
        with bar:
            if in_process:
                return run_team_in_process(
                    params, alg, trials, seed, timeout, executor=executor,
                    step_timeout=step_timeout, world_extra=extra, progress=bar,
                    domain_id=domain, on_domain=announce, batch=batch, team_key=team_key)
            log_dir = os.path.join(out, "logs", alg) if out else None
            if log_dir:
                os.makedirs(log_dir, exist_ok=True)
            return run_team_processes(
                params, alg, trials, seed, timeout, log_dir=log_dir,
                step_timeout=step_timeout, world_extra=extra, progress=bar,
                domain_id=domain, on_domain=announce, batch=batch, respawn=respawn,
                cancel=cancel, team_key=team_key, layout=layout)

    def keep_partial(alg, e):
        got = getattr(e, "team_run", None)
        if got is not None and got.episodes:
            partial[alg] = got.episodes
        if got is not None:
            partial_dropped[alg] = got.dropped

    def fail(alg, e):
        """KeyboardInterrupt: finish as interrupted and re-raise; a team's failure:
        finish as failed, CliError; anything else: re-raised."""
        if isinstance(e, KeyboardInterrupt):
            finish("interrupted", f"{alg}: stopped by {signal_name(e)}")
            raise e
        if not isinstance(e, (RuntimeError, TimeoutError, ValueError)):
            raise e
        done = finish("failed", f"{alg}: {e}")
        kept = (f"; {len(done.table['episode'])} completed episode(s) kept in "
                f"{out}/episodes.csv") if out else ""
        raise CliError(f"{alg}: {e}{kept}") from None

    def report(alg, run):
        runs[alg] = run
        moves = sum(int(e["iterations"]) for e in run.episodes)
        say(f"{alg}: {len(run.episodes)} episodes, {moves} box moves in {run.wall_time:.1f} s "
            f"with start-up; {run.steady_rate:.0f} moves/s once running; dropped: "
            f"{dropped_summary(run.dropped)}"
            + (f"; recovered from {sum(run.restarts.values())} restart(s) "
               f"({', '.join(run.restarts)})" if run.restarts else ""))

    if teams_at_once(len(algorithms), parallel, domain, in_process) == 1:
        for alg in algorithms:
            try:
                run = run_one(alg)
            except BaseException as e:
                keep_partial(alg, e)
                fail(alg, e)
            report(alg, run)
        return finish("ok")
    # Teams at once, each in its own domain and thread: a team's lockstep waits on round
    # trips, and a batched team's last ticks carry its slowest trials nearly alone, so
    # teams side by side fill each other's waits.  The first failure stops the others.
    if (os.environ.get("BOXPUSH_SPAWN") or "fork") == "fork":
        # before the threads: starting it redirects this process's output for a moment
        from ..nodes.zygote import start_server
        start_server(batch)
    cancel = threading.Event()
    first_error = None
    with ThreadPoolExecutor(max_workers=len(algorithms), thread_name_prefix="team") as pool:
        futures = {pool.submit(run_one, alg, cancel): alg for alg in algorithms}
        try:
            for future in as_completed(futures):
                alg = futures[future]
                try:
                    report(alg, future.result())
                except BaseException as e:      # noqa: B036 - re-raised by fail() below
                    keep_partial(alg, e)
                    if first_error is None:
                        first_error = (alg, e)
                    cancel.set()
        except KeyboardInterrupt as e:
            cancel.set()
            for future, alg in futures.items():     # every team stopped, its part kept
                try:
                    run = future.result()
                except BaseException as err:        # noqa: B036
                    keep_partial(alg, err)
                else:
                    if alg not in runs:             # it ended during the interrupt
                        report(alg, run)
            fail(", ".join(a for a in algorithms if a not in runs), e)
    if first_error is not None:
        fail(*first_error)
    return finish("ok")


def teams_at_once(n_algorithms: int, parallel: bool, domain, in_process: bool) -> int:
    """How many teams run side by side: all of them with ``parallel`` (the default),
    unless they share one process (``in_process``) or one ROS domain (``domain``: teams
    in one domain would hear each other's topics), then one after another."""
    return n_algorithms if parallel and domain is None and not in_process else 1


def dropped_summary(dropped: dict) -> str:
    """'none', or 'learner_1: stale 3; world_sim: timeouts 1' (the nodes that dropped)."""
    from ..nodes.status import dropped_text
    parts = [f"{node}: {dropped_text(c)}" for node, c in sorted(dropped.items()) if any(c.values())]
    return "; ".join(parts) or "none"


def signal_name(error: KeyboardInterrupt) -> str:
    return "SIGTERM" if getattr(error, "exit_code", 130) == 143 else "SIGINT (Ctrl-C)"


def experiment(argv=None) -> int:
    args = build_parser().parse_args(argv)
    algorithms = parse_algorithms(args.algorithm)
    params = params_from_args(args)
    if not (args.timeout > 0 and args.step_timeout > 0):    # NaN fails too
        raise CliError("--timeout and --step-timeout must be > 0")
    if args.respawn is not None and args.respawn < 0:
        raise CliError("--respawn must be >= 0")
    if args.in_process and args.layout != "processes":
        raise CliError("--layout is for teams in processes of their own, not --in-process")
    batch = choose_batch(args)
    if args.record and not args.out:
        raise CliError("--record needs --out (the bags go to OUT/bags/<algorithm>)")
    domain = chosen_domain(args)
    from ..nodes.discovery import lease_seconds
    try:
        lease_seconds(os.environ)       # what every node of its teams reads
    except ValueError as e:
        raise CliError(str(e)) from None
    if not args.in_process:     # the nodes fork from it: its preload overlaps what follows
        from ..nodes.zygote import start_early
        start_early(batch=batch)
    out = prepare_out_dir(args.out, args.force)
    log = None if args.quiet else (lambda line: say_line(f"{PROG}: {line}"))
    result = run_experiment(params, algorithms, args.trials, args.seed, out=out,
                            record=args.record, in_process=args.in_process,
                            executor=args.executor, timeout=args.timeout,
                            step_timeout=args.step_timeout,
                            respawn=DEFAULT_RESPAWN if args.respawn is None else args.respawn,
                            record_tables=args.record_tables,
                            record_deltas=args.record_deltas,
                            record_commands=args.record_commands,
                            command=[PROG, *(argv or sys.argv[1:])], log=log,
                            progress=lambda alg: Progress(f"{PROG}: {alg}", unit="episodes",
                                                          mode="off" if args.quiet else "auto"),
                            domain=domain, batch=batch, parallel=args.parallel,
                            team_key=args.team_key, layout=args.layout)
    if not args.quiet:
        print(format_summary(summarize(result.table, params.max_iterations)))
        if out:
            print(f"results in {out}/episodes.csv and {out}/run.json")
    return 0


def choose_batch(args) -> bool:
    """Whether the teams run their trials together (K = --trials per tick): by default
    with --trials > 1, unless --no-batch."""
    return not (args.trials == 1 or args.batch is False)


def bag_metadata(params, algorithm, trials: int, seed: int) -> str:
    """The bag's custom_data: what was run (analyze reads the parameters from it)."""
    from ..results import _json_safe
    return json.dumps({"algorithm": algorithm, "trials": trials, "base_seed": seed,
                       "params": {k: _json_safe(v) for k, v in params.to_dict().items()}})


def main(argv=None) -> int:
    return run_cli(experiment, argv, PROG)


if __name__ == "__main__":
    sys.exit(main())
