"""Shared pieces of the command-line front-ends: one-line errors, --set.

Progress bars and lines: :mod:`boxpush_ros.cli.progress`.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys

from ..core.params import ALGORITHMS, ModelParams
from ..core.trials import check_seed


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error message (and exit code 2) instead of usage + error."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_trials_argument(parser: argparse.ArgumentParser, default, help_text: str) -> None:
    """``--trials N`` (``args.trials``), the number of trials of every front-end; ``--seeds``
    is its deprecated alias (the name ``train``/``experiment``/``explore`` had first)."""
    parser.add_argument("--trials", type=int, default=default, metavar="N", help=help_text)
    parser.add_argument("--seeds", type=int, dest="trials", default=argparse.SUPPRESS,
                        metavar="N", help="deprecated alias of --trials")


def add_model_arguments(parser: argparse.ArgumentParser, default_algorithm="all") -> None:
    parser.add_argument("--algorithm", default=default_algorithm,
                        help=f"{' | '.join(ALGORITHMS)} | all, or a comma list "
                             f"(default: {default_algorithm})")
    add_trials_argument(parser, 1, "number of trials; trial k gets layout and learning seeds "
                                   "derived from --seed and k (default: 1)")
    parser.add_argument("--seed", type=int, default=0, help="base seed (default: 0)")
    parser.add_argument("--episodes", type=int, help="training episodes (paper: 80)")
    parser.add_argument("--max-iterations", type=int, help="iteration cap per episode (paper: 2000)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="set any model parameter (see docs/MODEL.md); repeatable")
    parser.add_argument("--out", metavar="DIR", help="output directory")


def parse_algorithms(text: str) -> list:
    names = list(ALGORITHMS) if text == "all" else [a.strip() for a in text.split(",") if a.strip()]
    for a in names:
        if a not in ALGORITHMS:
            raise CliError(f"unknown algorithm '{a}' (allowed: {', '.join(ALGORITHMS)}, all)")
    if not names:
        raise CliError("--algorithm is empty")
    return names


def params_from_args(args, base: ModelParams | None = None) -> ModelParams:
    overrides = {}
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise CliError(f"--set expects NAME=VALUE, got '{item}'")
        overrides[name.strip()] = value
    if args.episodes is not None:
        overrides["episodes"] = str(args.episodes)
    if args.max_iterations is not None:
        overrides["max_iterations"] = str(args.max_iterations)
    if args.trials < 1:
        raise CliError(f"--trials must be >= 1, got {args.trials}")
    seed_argument(args.seed)
    try:
        return (base or ModelParams()).with_overrides(overrides)
    except ValueError as e:
        raise CliError(str(e)) from None


def seed_argument(seed: int) -> int:
    """``--seed``, checked against the one seed range (core.trials.check_seed)."""
    try:
        return check_seed(seed, "--seed")
    except ValueError as e:
        raise CliError(str(e)) from None


def positive_argument(value, name: str, default):
    """``value`` of an optional count argument (``default`` when not given, None), >= 1."""
    if value is None:
        return default
    if value < 1:
        raise CliError(f"{name} must be >= 1, got {value}")
    return value


def writable_dir(path: str, name: str = "--out", create: bool = True) -> str:
    """``path`` as an output directory: created (with its parents) when ``create``;
    CliError naming ``name`` when it is a file, lies under a file, or cannot be written.
    Nothing is created when the check fails."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise CliError(f"{name} '{path}' exists and is not a directory")
    parent = path
    while not os.path.exists(parent):      # the nearest existing ancestor
        parent = os.path.dirname(os.path.abspath(parent))
    if not os.path.isdir(parent):
        raise CliError(f"{name} '{path}': '{parent}' is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CliError(f"{name} '{path}': '{parent}' is not writable")
    if create:
        try:
            os.makedirs(path, exist_ok=True)
        except OSError as e:
            raise CliError(f"{name} '{path}': cannot create it ({e.strerror})") from None
    return path


class Interrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM: the run stops, cleans up, and exits 128 + the signal number."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def _raise_interrupted(signum, _frame):
    raise Interrupted(signum)


def run_cli(main_fn, argv, prog):
    """Run ``main_fn(argv)`` turning user errors into one line on stderr and exit code 2.

    Ctrl-C and SIGTERM raise :class:`Interrupted` (a KeyboardInterrupt) wherever the run
    is, so its ``finally`` clean-up runs; the exit code is then 130 or 143."""
    import threading
    previous = signal.signal(signal.SIGTERM, _raise_interrupted) \
        if (signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
            and threading.current_thread() is threading.main_thread()) else None
    try:
        return main_fn(argv)
    except CliError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        code = e.exit_code if isinstance(e, Interrupted) else 130
        print(f"{prog}: interrupted ({signal.Signals(code - 128).name}), exit {code}",
              file=sys.stderr)
        return code
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def say_line(text: str, stream=None) -> None:
    """``text`` and its newline in one write (threads of one run print side by side:
    cli/experiment.py runs its teams in threads), flushed."""
    stream = stream if stream is not None else sys.stderr
    stream.write(text + "\n")
    stream.flush()
