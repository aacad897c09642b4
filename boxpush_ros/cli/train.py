"""``train``: the headless comparison (no ROS), the reference every other result checks.

    ros2 run boxpush_ros train --algorithm all --trials 30 --out runs/study
    python -m boxpush_ros train --algorithm cooperative --set omega=0.5
"""

from __future__ import annotations

import os
import sys
import time

from ..analysis.summary import format_summary, summarize
from ..core.trials import run_comparison, trial_of_run
from ..results import table_from_batch, write_episodes_csv, write_run_json
from .common import CliError, Parser, add_model_arguments, params_from_args, parse_algorithms, \
    run_cli, writable_dir
from .progress import Progress

PROG = "train"


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Train the paper's Q-learning algorithms headless (no "
               "ROS) and write episodes.csv and run.json.")
    add_model_arguments(p)
    p.add_argument("--force", action="store_true", help="overwrite results already in --out")
    p.add_argument("--quiet", action="store_true", help="no progress, no summary")
    return p


def prepare_out_dir(out: str | None, force: bool) -> str | None:
    """Create ``out``; refuse to overwrite earlier results unless ``force``."""
    if out is None:
        return None
    writable_dir(out, create=False)
    for name in ("episodes.csv", "run.json"):
        if os.path.exists(os.path.join(out, name)) and not force:
            raise CliError(f"'{os.path.join(out, name)}' exists; choose another --out or add --force")
    return writable_dir(out)


def train(argv=None) -> int:
    args = build_parser().parse_args(argv)
    algorithms = parse_algorithms(args.algorithm)
    params = params_from_args(args)
    out = prepare_out_dir(args.out, args.force)
    progress = Progress(PROG, unit="episodes", mode="off" if args.quiet else "auto")
    t0 = time.monotonic()
    try:
        with progress:
            result = run_comparison(params, algorithms, args.trials, args.seed, progress=progress)
    except ValueError as e:
        raise CliError(str(e)) from None
    wall = time.monotonic() - t0
    table = table_from_batch(result, trial_of_run(result))
    if out:
        write_episodes_csv(os.path.join(out, "episodes.csv"), table)
        write_run_json(os.path.join(out, "run.json"), params, command=[PROG, *(argv or sys.argv[1:])],
                       mode="headless", algorithms=algorithms, trials=args.trials,
                       base_seed=args.seed, env_steps=result.env_steps, wall_time_s=wall)
    if not args.quiet:
        print(format_summary(summarize(table, params.max_iterations)))
        print(f"{result.env_steps} box moves in {wall:.2f} s"
              + (f"; results in {out}/episodes.csv and {out}/run.json" if out else ""))
    return 0


def main(argv=None) -> int:
    return run_cli(train, argv, PROG)


if __name__ == "__main__":
    sys.exit(main())
