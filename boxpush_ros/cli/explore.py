"""``explore``: the paper's claims over a factorial design of readings, on Dask.

    python -m boxpush_ros explore --trials 30 --out runs/explore            # shipped design
    python -m boxpush_ros explore --design my.yaml --trials 30 --out DIR --workers 1
    python -m boxpush_ros explore --trials 30 --out DIR --scheduler tcp://HOST:8786

Writes DIR/explore.csv, DIR/explore.png, DIR/explore.md and DIR/explore_run.json; the
per-configuration results are cached in DIR/cache (or --cache), so a rerun computes only
what is missing.  See :mod:`boxpush_ros.analysis.explore` and docs/EXPLORE.md.
"""

from __future__ import annotations

import os
import sys

from .common import CliError, Parser, add_trials_argument, params_from_args, run_cli
from .progress import Progress

PROG = "explore"


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Run a factorial design over model parameters (each "
               "configuration a full four-algorithm study) and map the paper's claims.")
    p.add_argument("--design", metavar="FILE",
                   help="YAML mapping parameter -> list of levels (default: the shipped "
                        "config/explore.yaml)")
    add_trials_argument(p, 30, "trials per configuration (default: 30)")
    p.add_argument("--seed", type=int, default=0, help="base seed (default: 0)")
    p.add_argument("--out", metavar="DIR", required=True, help="output directory")
    p.add_argument("--cache", metavar="DIR", help="result cache (default: DIR/cache)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="use a running Dask scheduler instead of a LocalCluster")
    p.add_argument("--workers", type=int, metavar="N",
                   help="LocalCluster worker processes (default: one per core); 0 = no Dask, "
                        "compute in this process")
    p.add_argument("--episodes", type=int, help="training episodes (paper: 80)")
    p.add_argument("--max-iterations", type=int, help="iteration cap per episode (paper: 2000)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="set a model parameter for every configuration; repeatable")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def explore(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from ..analysis import explore as X

    base = params_from_args(args)
    if args.workers is not None and args.workers < 0:
        raise CliError(f"--workers must be >= 0, got {args.workers}")
    if args.scheduler and args.workers is not None:
        raise CliError("--workers applies to the LocalCluster; with --scheduler the cluster "
                       "has its own workers")
    try:
        design = X.load_design(args.design or X.shipped_design(), base)
    except X.DesignError as e:
        raise CliError(str(e)) from None
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise CliError(f"--out '{args.out}' exists and is not a directory")
    os.makedirs(args.out, exist_ok=True)
    cache = args.cache or os.path.join(args.out, "cache")

    client, engine, threads = None, "in this process (no Dask)", None
    if args.workers != 0:
        try:
            client, engine, threads = X.make_client(args.scheduler, args.workers)
        except RuntimeError as e:
            raise CliError(str(e)) from None
    n = len(X.configurations(design))
    if not args.quiet:
        print(f"{PROG}: {n} configurations x {args.trials} trials x 4 algorithms; {engine}",
              file=sys.stderr, flush=True)
    progress = Progress(PROG, unit="configurations", mode="off" if args.quiet else "auto")
    try:
        ex = X.run_design(design, base, args.trials, args.seed, cache_dir=cache, client=client,
                          engine=engine, numba_threads=threads, progress=progress)
    finally:
        progress.close()
        if client is not None:
            cluster = client.cluster
            client.close()
            if cluster is not None and not args.scheduler:
                cluster.close()
    paths = X.write_outputs(ex, args.out, {"command": [PROG, *(argv if argv is not None
                                                                 else sys.argv[1:])]})
    if not args.quiet:
        counts = X.claim_counts(ex)
        for cid in X.CLAIM_IDS:
            print(f"claim {cid}: holds in {counts[cid]['holds']}/{n} configurations",
                  file=sys.stderr)
        print(f"{PROG}: {ex.record['units_run']} units computed, "
              f"{ex.record['wall_time_s']:.1f} s; {paths['md']}", file=sys.stderr)
    print(paths["md"])
    return 0


def main(argv=None) -> int:
    return run_cli(explore, argv, PROG)


if __name__ == "__main__":
    sys.exit(main())
