"""``analyze``: the paper's figures and a summary from bags or episodes.csv runs.

    ros2 run boxpush_ros analyze runs/ros --out runs/ros/analysis
    ros2 run boxpush_ros analyze bags/single bags/cooperative/cooperative_0.mcap --out fig
    python -m boxpush_ros analyze runs/study --out runs/study/analysis   # episodes.csv

Each input is a bag directory, a ``.mcap`` file, a directory containing bags (e.g. an
``experiment --out`` with ``bags/<algorithm>/``), or a run directory (or file) with
``episodes.csv`` -- then the figures that need paths or Q-tables are skipped, with a note.
Writes to ``--out``: ``iterations_<algorithm>.png`` (Figs. 3b-6b), ``comparison.png``
(Fig. 7), ``path_<algorithm>.png`` (Figs. 3a-6a), ``all_paths.png`` (Fig. 8),
``q_coverage_<algorithm>.png``, ``summary.md`` and ``summary.csv``.

Every input is read and checked before anything is written; a bad input is one line on
stderr and exit code 2, and --out is left untouched.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass

import numpy as np

from ..results import EPISODE_COLUMNS, read_episodes_csv
from .common import CliError, Parser, run_cli

PROG = "analyze"
SUMMARY_FILES = ("summary.md", "summary.csv")
_MAX_DEPTH = 4


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Figures (paper Figs. 3-8) and summary.md/summary.csv "
               "from boxpush bags or episodes.csv runs.")
    p.add_argument("inputs", nargs="+", metavar="BAG_OR_DIR",
                   help="bag directory, .mcap file, directory containing bags, or run "
                        "directory / file with episodes.csv")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--force", action="store_true", help="overwrite an earlier analysis in --out")
    p.add_argument("--max-iterations", type=int, metavar="N",
                   help="iteration cap for the capped share (default: from the bag's params "
                        "or run.json)")
    p.add_argument("--box-every", type=int, default=10, metavar="K",
                   help="draw the box outline every K moves in the path figures (default: 10)")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    return p


# -- input discovery ------------------------------------------------------------------

def _bag_dirs_below(root: str) -> list:
    from ..analysis.bagdata import is_bag_path

    found = []
    for dirpath, dirnames, _files in os.walk(root):
        depth = os.path.relpath(dirpath, root).count(os.sep) + (dirpath != root)
        if dirpath != root and is_bag_path(dirpath):
            found.append(dirpath)
            dirnames[:] = []
            continue
        if depth >= _MAX_DEPTH:
            dirnames[:] = []
        dirnames.sort()
    return found


def resolve_input(arg: str, notes: list) -> list:
    """[(kind, path)] with kind 'bag' or 'csv' for one command-line argument."""
    from ..analysis.bagdata import is_bag_path

    if not os.path.exists(arg):
        raise CliError(f"'{arg}': no such file or directory")
    if os.path.isfile(arg):
        if arg.endswith(".mcap") or os.path.basename(arg) == "metadata.yaml":
            return [("bag", arg)]
        if arg.endswith(".csv"):
            return [("csv", arg)]
        raise CliError(f"'{arg}': not a bag (.mcap), a bag directory, an episodes.csv or a "
                       "directory containing them")
    if not os.path.isdir(arg):
        raise CliError(f"'{arg}': not a regular file or directory")
    if is_bag_path(arg):
        return [("bag", arg)]
    bags = _bag_dirs_below(arg)
    csv_path = os.path.join(arg, "episodes.csv")
    if bags:
        if os.path.isfile(csv_path):
            notes.append(f"`{csv_path}` not used: the bags below `{arg}` were analyzed instead")
        return [("bag", b) for b in bags]
    if os.path.isfile(csv_path):
        return [("csv", csv_path)]
    raise CliError(f"'{arg}': no bag (metadata.yaml / .mcap) and no episodes.csv in this directory")


def _run_json_max_iterations(csv_path: str):
    path = os.path.join(os.path.dirname(os.path.abspath(csv_path)), "run.json")
    if not os.path.isfile(path):
        return None
    try:
        with open(path, encoding="utf-8") as f:
            v = json.load(f)["parameters"]["max_iterations"]
        return int(v)
    except (OSError, ValueError, KeyError, TypeError):
        raise CliError(f"'{path}': malformed run.json (no parameters.max_iterations)") from None


class Source:
    def __init__(self, kind, path, table, max_iterations, run=None):
        self.kind, self.path, self.table = kind, path, table
        self.max_iterations, self.run = max_iterations, run

    @property
    def algorithms(self):
        return list(dict.fromkeys(self.table["algorithm"].tolist()))


def load_sources(inputs: list, notes: list) -> list:
    from ..analysis.bagdata import load_bag
    from ..bag import BagError

    sources = []
    for arg in inputs:
        for kind, path in resolve_input(arg, notes):
            if kind == "bag":
                try:
                    run = load_bag(path)
                except BagError as e:
                    raise CliError(str(e)) from None
                if not len(run.table["episode"]):
                    raise CliError(f"{path}: the bag holds no finished episode")
                if run.algorithm == "unknown":
                    raise CliError(f"{path}: cannot tell the algorithm (no custom_data "
                                   "'algorithm', no robot topics)")
                for w in run.warnings:
                    notes.append(w)
                if run.algorithm_source != "custom_data":
                    notes.append(f"`{path}`: algorithm '{run.algorithm}' {run.algorithm_source} "
                                 "(no custom_data 'algorithm' in the bag)")
                sources.append(Source("bag", path, run.table, run.max_iterations, run))
            else:
                try:
                    table = read_episodes_csv(path)
                except ValueError as e:
                    raise CliError(str(e)) from None
                sources.append(Source("csv", path, table, _run_json_max_iterations(path)))
    seen = {}
    for s in sources:
        for alg, trial in set(zip(s.table["algorithm"].tolist(), s.table["trial"].tolist())):
            other = seen.setdefault((alg, trial), s.path)
            if other != s.path:
                raise CliError(f"{alg} trial {trial} is in both '{other}' and '{s.path}'; "
                               "analyze them separately")
    return sources


def merge_tables(tables: list) -> dict:
    return {c: np.concatenate([t[c] for t in tables]) for c in EPISODE_COLUMNS}


def check_out(out: str, force: bool) -> None:
    if os.path.exists(out) and not os.path.isdir(out):
        raise CliError(f"--out '{out}' exists and is not a directory")
    if not force:
        for name in SUMMARY_FILES:
            if os.path.exists(os.path.join(out, name)):
                raise CliError(f"'{os.path.join(out, name)}' exists; choose another --out or "
                               "add --force")
    parent = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(out) and not os.path.isdir(parent):
        raise CliError(f"--out '{out}': parent directory '{parent}' does not exist")


def max_iterations_of(sources, override, notes) -> dict:
    from ..core.params import ModelParams

    caps = {}
    for s in sources:
        for alg in s.algorithms:
            if override is not None:
                caps[alg] = override
                continue
            if s.max_iterations is None:
                continue
            if caps.setdefault(alg, s.max_iterations) != s.max_iterations:
                raise CliError(f"{alg}: inputs disagree on max_iterations ({caps[alg]} vs "
                               f"{s.max_iterations}); pass --max-iterations")
    default = ModelParams().max_iterations
    for alg in dict.fromkeys(a for s in sources for a in s.algorithms):
        if alg in caps:
            continue
        # an episode ends at the goal or at the cap: unreached episodes show the cap exactly
        t = [s.table for s in sources if alg in s.algorithms]
        unreached = np.unique(np.concatenate([
            x["iterations"][(x["algorithm"] == alg) & (x["reached_goal"] == 0)] for x in t]))
        if unreached.size == 1:
            caps[alg] = int(unreached[0])
            notes.append(f"{alg}: max_iterations not recorded (no params in the bag / no run.json); "
                         f"{caps[alg]} taken from the episodes that missed the goal")
        else:
            caps[alg] = default
            notes.append(f"{alg}: max_iterations unknown (no params in the bag / no run.json); "
                         f"assumed {default} for the capped share")
    return caps


# -- main -----------------------------------------------------------------------------

@dataclass
class Analysis:
    """What ``analyze`` produced: the values its files were written from."""
    sources: list           # Source per input (its bag data in .run)
    table: dict             # merged episode table
    caps: dict              # algorithm -> iteration cap
    rows: list              # summary rows (analysis.summary.summary_rows)
    figures: list           # [(file name in out, what it shows)]
    notes: list             # what was skipped or assumed

    @property
    def bag_runs(self) -> dict:
        """algorithm -> the first bag's data (with paths) of that algorithm."""
        runs = {}
        for s in self.sources:
            if s.run is not None and s.run.paths:
                runs.setdefault(s.run.algorithm, s.run)
        return runs


def run_analysis(inputs: list, out: str, *, force: bool = False, max_iterations=None,
                 box_every: int = 10, sources: list | None = None,
                 curves: bool = True) -> Analysis:
    """Read and check every input, then write the figures, summary.csv and summary.md to
    ``out``; return the values they came from.  ``sources``: inputs already read
    (:func:`load_sources`), analysed besides ``inputs``; ``curves=False``: no iteration
    curves (:func:`analysis.figures.run_figures`)."""
    if box_every < 1:
        raise CliError(f"--box-every must be >= 1, got {box_every}")
    if max_iterations is not None and max_iterations < 1:
        raise CliError(f"--max-iterations must be >= 1, got {max_iterations}")
    check_out(out, force)
    notes = []
    sources = list(sources or []) + (load_sources(inputs, notes) if inputs else [])
    if not sources:
        raise CliError("nothing to analyze")
    table = merge_tables([s.table for s in sources])
    caps = max_iterations_of(sources, max_iterations, notes)

    from ..analysis import figures as F
    from ..analysis.summary import summary_markdown, summary_rows, write_summary_csv
    from ..results import write_text

    rows = summary_rows(table, caps)
    result = Analysis(sources, table, caps, rows, [], notes)
    os.makedirs(out, exist_ok=True)
    result.figures = F.run_figures(out, table, caps, result.bag_runs, box_every, notes, curves)
    write_summary_csv(os.path.join(out, "summary.csv"), rows)
    srcs = [f"{s.path} ({s.kind}: {', '.join(s.algorithms)}, "
            f"{len(set(s.table['trial'].tolist()))} trial(s), {len(s.table['episode'])} episodes)"
            for s in sources]
    write_text(os.path.join(out, "summary.md"), summary_markdown(rows, srcs, result.figures, notes))
    return result


def analyze(argv=None) -> int:
    args = build_parser().parse_args(argv)
    result = run_analysis(args.inputs, args.out, force=args.force,
                          max_iterations=args.max_iterations, box_every=args.box_every)
    if not args.quiet:
        from ..analysis.summary import format_summary
        print(format_summary(result.rows))
        for n in result.notes:
            print(f"{PROG}: note: {n}", file=sys.stderr)
        print(f"{PROG}: wrote {len(result.figures)} figure(s), summary.md and summary.csv to "
              f"{args.out}")
    return 0


def main(argv=None) -> int:
    return run_cli(analyze, argv, PROG)


if __name__ == "__main__":
    sys.exit(main())
