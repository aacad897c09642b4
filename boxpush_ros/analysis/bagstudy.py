"""A study read from bags: a recorded ROS 2 run as a :class:`~.ablation.Study`, and its
episode-by-episode comparison with the headless engine.

    runs = {alg: load_bag(f"runs/r/ros/bags/{alg}") for alg in ALGORITHMS}
    ros = study_from_bags(runs, params, base_seed=0)    # the same Study as run_study's
    ros.claims()                                        # claims from the bags' episodes
    eq = compare_studies(ros, run_study(params, 30, 0)) # every episode, every column
    eq.equal, eq.summary(), eq.differences              # what differs, if anything

The bags' Study has what the headless one has -- the episode table (the bags' episode
summaries, :func:`.bagdata.load_bag`), per trial the distinct cells, displacement and
still share of the recorded training paths, and the visited states of the trial's last
Q-table snapshots -- computed by the same functions (:func:`.claims.trial_path_stats`,
:func:`.claims.table_states`, :meth:`Study.metrics`), so the claims, figures and
confidence intervals of a report come from the bags by the rules of the study: one rule
in one place.  Nothing here runs anything or reads a file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..core.algorithms import get_spec
from ..core.params import ALGORITHMS, ModelParams
from ..results import EPISODE_COLUMNS
from .ablation import Study
from .claims import CELL_SIZE, join_paths, table_states, trial_path_stats

# the per-trial path and table statistics a Study carries besides its table
TRIAL_STATS = ("cells", "displacement", "still", "states")
_KEY = ("algorithm", "trial", "episode")
_VALUES = tuple(c for c in EPISODE_COLUMNS if c not in _KEY)


def _empty(runs) -> dict:
    first = next(iter(runs.values())).table
    return {c: first[c][:0] for c in EPISODE_COLUMNS}


def study_from_bags(runs: dict, params: ModelParams, base_seed: int = 0,
                    cell: float = CELL_SIZE) -> Study:
    """The Study of recorded runs (``runs``: algorithm -> :class:`.bagdata.BagRun`).

    Trials without recorded paths get NaN path statistics, trials without a last
    Q-table snapshot NaN states (no figure or claim then uses them silently: the claims
    of :mod:`.claims` say n/a when a value is missing)."""
    if not runs:
        raise ValueError("no recorded runs")
    algs = [a for a in ALGORITHMS if a in runs]
    tables, steps = [], 0
    stats = {name: {} for name in TRIAL_STATS}
    n_train = int(params.episodes)
    for alg in algs:
        run = runs[alg]
        tables.append(run.table)
        trials = sorted(set(run.table["trial"].tolist()))
        spec = get_spec(alg)
        per = {name: [] for name in TRIAL_STATS}
        for k in trials:
            eps = sorted(e for t, e in run.paths if t == k and e < n_train)
            if eps:
                c, d, s = trial_path_stats(join_paths([run.paths[(k, e)] for e in eps]), cell)
            else:
                c, d, s = math.nan, math.nan, math.nan
            per["cells"].append(c)
            per["displacement"].append(d)
            per["still"].append(s)
            final = {r: q for (r, t), q in run.trial_q_tables.items() if t == k}
            # one table per table id (shared: the robots' replicas are one table)
            first_robot = {}
            for robot, tid in enumerate(spec.table_of_robot):
                first_robot.setdefault(tid, robot)
            if all(r in final for r in first_robot.values()):
                per["states"].append(table_states([final[r] for r in first_robot.values()]))
            else:
                per["states"].append(math.nan)
        for name in TRIAL_STATS:
            stats[name][alg] = np.array(per[name], dtype=np.float64)
        steps += sum(len(p) - 1 for p in run.paths.values())
    table = {c: np.concatenate([t[c] for t in tables]) for c in EPISODE_COLUMNS} \
        if tables else _empty(runs)
    trials = sorted(set(table["trial"].tolist()))
    seeds = []
    for k in trials:
        sel = table["trial"] == k
        seeds.append((int(table["layout_seed"][sel][0]), int(table["learning_seed"][sel][0])))
    return Study(params, len(trials), base_seed, table, stats["cells"], stats["displacement"],
                 stats["still"], stats["states"], int(steps), 0.0, seeds)


# -- equivalence with the headless engine ---------------------------------------------

@dataclass
class Equivalence:
    """The recorded run against the headless study, episode by episode (every column of
    episodes.csv) and trial by trial (the path and table statistics), over the recorded
    (algorithm, trial) pairs."""
    episodes: int = 0                                 # recorded episodes compared
    differences: list = field(default_factory=list)   # (alg, trial, episode, {col: (ros, headless)})
    missing: list = field(default_factory=list)       # (alg, trial, episode, where it is missing)
    stat_differences: list = field(default_factory=list)   # (alg, trial, stat, ros, headless)
    trials: dict = field(default_factory=dict)        # algorithm -> recorded trials

    @property
    def equal(self) -> bool:
        return self.episodes > 0 and not (self.differences or self.missing
                                          or self.stat_differences)

    def summary(self) -> str:
        """One sentence: equal, or how many episodes / statistics differ."""
        scope = ", ".join(f"{a} {len(t)}" for a, t in self.trials.items())
        if self.equal:
            return (f"every episode equal: all {self.episodes} recorded episodes ({scope} "
                    f"trials) match the headless engine's in every column of episodes.csv, "
                    f"and every trial's cells, displacement, still share and visited states")
        parts = []
        if self.differences:
            parts.append(f"{len(self.differences)} of {self.episodes} recorded episodes differ")
        if self.missing:
            parts.append(f"{len(self.missing)} episode(s) are in one run only")
        if self.stat_differences:
            parts.append(f"{len(self.stat_differences)} trial statistic(s) differ")
        return "NOT equivalent: " + "; ".join(parts or ["nothing was compared"]) + \
            f" ({scope} trials compared)"

    def lines(self, limit: int = 20) -> list:
        """The differing episodes and statistics, one line each (at most ``limit`` each)."""
        out = []
        for alg, trial, ep, cols in self.differences[:limit]:
            out.append(f"{alg} trial {trial} episode {ep}: " + ", ".join(
                f"{c} {_v(r)} (headless {_v(h)})" for c, (r, h) in cols.items()))
        if len(self.differences) > limit:
            out.append(f"... and {len(self.differences) - limit} more differing episodes")
        for alg, trial, ep, where in self.missing[:limit]:
            out.append(f"{alg} trial {trial} episode {ep}: {where}")
        if len(self.missing) > limit:
            out.append(f"... and {len(self.missing) - limit} more missing episodes")
        for alg, trial, name, r, h in self.stat_differences[:limit]:
            out.append(f"{alg} trial {trial}: {name} {_v(r)} (headless {_v(h)})")
        if len(self.stat_differences) > limit:
            out.append(f"... and {len(self.stat_differences) - limit} more differing statistics")
        return out


def _v(x):
    if isinstance(x, (float, np.floating)):
        return repr(float(x))
    return str(x.item() if isinstance(x, np.generic) else x)


def _rows(table: dict, keep) -> dict:
    """(alg, trial, episode) -> tuple of the value columns, for the rows ``keep`` accepts."""
    out = {}
    cols = [table[c] for c in _VALUES]
    for i, key in enumerate(zip(table["algorithm"].tolist(), table["trial"].tolist(),
                                table["episode"].tolist())):
        if keep(key):
            out[key] = tuple(c[i] for c in cols)
    return out


def _same(a, b) -> bool:
    if isinstance(a, (float, np.floating)) or isinstance(b, (float, np.floating)):
        fa, fb = float(a), float(b)
        return fa == fb or (math.isnan(fa) and math.isnan(fb))
    return a == b


def compare_studies(ros: Study, headless: Study) -> Equivalence:
    """Every recorded episode (and trial statistic) against the headless study's."""
    eq = Equivalence()
    recorded = set(zip(ros.table["algorithm"].tolist(), ros.table["trial"].tolist()))
    for alg in ALGORITHMS:
        ts = sorted(t for a, t in recorded if a == alg)
        if ts:
            eq.trials[alg] = ts
    keep = lambda key: (key[0], key[1]) in recorded
    r_rows, h_rows = _rows(ros.table, keep), _rows(headless.table, keep)
    eq.episodes = len(r_rows)
    for key in sorted(set(r_rows) | set(h_rows), key=lambda k: (ALGORITHMS.index(k[0])
                                                               if k[0] in ALGORITHMS else 99,
                                                               k[1], k[2])):
        r, h = r_rows.get(key), h_rows.get(key)
        if r is None or h is None:
            eq.missing.append((*key, "not in the bags" if r is None else
                               "not in the headless study"))
            continue
        cols = {c: (a, b) for c, a, b in zip(_VALUES, r, h) if not _same(a, b)}
        if cols:
            eq.differences.append((*key, cols))
    for alg, ts in eq.trials.items():
        h_trials = sorted(set(headless.table["trial"][headless.table["algorithm"] == alg]
                              .tolist()))
        for name in TRIAL_STATS:
            rv = getattr(ros, name).get(alg)
            hv = getattr(headless, name).get(alg)
            if rv is None or hv is None:
                continue
            for i, t in enumerate(ts):
                if t not in h_trials:
                    continue
                a, b = rv[i], hv[h_trials.index(t)]
                if not _same(a, b):
                    eq.stat_differences.append((alg, t, name, a, b))
    return eq
