"""Headless studies (many trials) with path statistics, and the ablation of our choices.

    study = run_study(ModelParams(), n_trials=30, base_seed=0)
    study.table                 # episode table (results.EPISODE_COLUMNS), all trials
    study.cells["single"]       # (trials,) distinct grid cells visited (claim 6)
    rows = run_ablations(ModelParams(), 30, 0, ABLATIONS)

A study is :func:`core.trials.run_comparison` (trial k of base seed B gets
``trial_seeds(B, k)``, shared by all four algorithms) run in chunks of trials with the
poses recorded, so that exploration (distinct cells) and movement (mean displacement per
move) can be measured without keeping every pose of every run in memory.  Identical
seeds and parameters give the numbers of ``train --trials N``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..core.engine import run_batch
from ..core.params import ALGORITHMS, ModelParams
from ..core.trials import trial_seeds
from ..results import table_from_batch
from .claims import CELL_SIZE, compact_paths, evaluate_claims, table_states, \
    trial_metrics, trial_path_stats

CHUNK_TRIALS = 30

# (parameter, what it is, levels; the first level is the default)
ABLATIONS = (
    ("combine", "joint move of separate/shared: mean or sum of the action effects",
     ("mean", "sum")),
    ("coop_normalize", "cooperative blend averages neighbours (false = the paper's literal sum)",
     ("true", "false")),
    ("neighbor_range", "cooperative neighbour range between contact points (72.1 rear-side, "
     "80 side-side; 50 = no neighbours)", ("inf", "75", "50")),
    ("step_length", "translation l of actions 1-4", ("10", "5", "20")),
    ("rotation_step_deg", "rotation of actions 5-6, degrees", ("10", "5", "20")),
    ("sensing_radius", "radius of each robot's sensing disc", ("100", "50", "150")),
    ("epsilon_schedule", "epsilon constant 0.3, or linear from 0.3 to 0 over training",
     ("constant", "linear")),
    ("eval_learn", "the greedy evaluation episode also learns (affects only the evaluation)",
     ("false", "true")),
)


@dataclass
class Study:
    params: ModelParams
    n_trials: int
    base_seed: int
    table: dict
    cells: dict                       # algorithm -> (trials,) distinct cells (train episodes)
    displacement: dict                # algorithm -> (trials,) mean centre displacement / move
    still: dict                       # algorithm -> (trials,) share of moves leaving the pose
    states: dict                      # algorithm -> (trials,) visited states per Q-table
    env_steps: int
    wall_time_s: float
    seeds: list = field(default_factory=list)   # (layout_seed, learning_seed) per trial

    def metrics(self) -> dict:
        return trial_metrics(self.table, explore=self.cells,
                             extra={"displacement": self.displacement, "still": self.still,
                                    "states": self.states},
                             max_iterations=self.params.max_iterations)

    def claims(self) -> list:
        return evaluate_claims(self.metrics())


def _concat(tables: list) -> dict:
    return {c: np.concatenate([t[c] for t in tables]) for c in tables[0]}


def run_study(params: ModelParams, n_trials: int, base_seed: int = 0, algorithms=ALGORITHMS,
              chunk: int = CHUNK_TRIALS, cell: float = CELL_SIZE, progress=None) -> Study:
    """All ``algorithms`` on trials 0..n_trials-1 (seeds as ``run_comparison``)."""
    if n_trials < 1:
        raise ValueError(f"number of trials must be >= 1, got {n_trials}")
    algorithms = list(algorithms)
    t0 = time.monotonic()
    seeds = [trial_seeds(base_seed, k) for k in range(n_trials)]
    tables, steps = [], 0
    per = {name: {a: {} for a in algorithms} for name in ("cells", "disp", "still", "states")}
    for start in range(0, n_trials, chunk):
        ks = list(range(start, min(start + chunk, n_trials)))
        names = [a for a in algorithms for _ in ks]
        trials = np.array([k for _ in algorithms for k in ks])
        res = run_batch(params, names, [seeds[k][0] for k in trials],
                        [seeds[k][1] for k in trials], record_paths=True)
        steps += int(res.env_steps)
        tables.append(table_from_batch(res, trials))
        n_train = res.train_episodes
        for r, (alg, k) in enumerate(zip(names, trials)):
            c, d, s = trial_path_stats(compact_paths(res.paths[r, :n_train]), cell)
            per["cells"][alg][k], per["disp"][alg][k], per["still"][alg][k] = c, d, s
            per["states"][alg][k] = table_states(res.q_tables[r, :res.n_tables[r]])
        del res
        if progress:
            progress(min(start + chunk, n_trials), n_trials)
    arr = lambda d: {a: np.array([d[a][k] for k in sorted(d[a])]) for a in d}
    return Study(params, n_trials, base_seed, _concat(tables), arr(per["cells"]),
                 arr(per["disp"]), arr(per["still"]), arr(per["states"]), steps,
                 time.monotonic() - t0, seeds)


def run_ablations(base: ModelParams, n_trials: int, base_seed: int, ablations=ABLATIONS,
                  baseline: Study | None = None, all_levels: bool = True, log=None) -> list:
    """One dict per (parameter, level): the study's claims and key numbers.

    The default level reuses ``baseline`` when given.  ``all_levels=False`` runs only the
    first non-default level of each parameter."""
    rows = []
    for name, what, levels in ablations:
        default = str(getattr(base, name)).lower()
        for i, level in enumerate(levels):
            if not all_levels and i > 1:
                continue
            params = base.with_overrides({name: level})
            is_default = str(getattr(params, name)).lower() == default
            if is_default and baseline is not None:
                study = baseline
            else:
                study = run_study(params, n_trials, base_seed)
            m = study.metrics()
            rows.append({"parameter": name, "what": what, "level": level, "default": is_default,
                         "claims": evaluate_claims(m), "metrics": m, "trials": n_trials,
                         "wall_time_s": study.wall_time_s, "env_steps": study.env_steps})
            if log:
                v = " ".join(f"{c['id']}:{_short(c['verdict'])}" for c in rows[-1]["claims"])
                log(f"ablation {name}={level}: {v} ({study.wall_time_s:.1f} s)")
    return rows


def _short(v: str) -> str:
    return {"holds": "yes", "partly": "part", "does not hold": "no"}.get(v, v)
