"""The paper's claims over a factorial design of readings (*our choice* parameters).

    from boxpush_ros.analysis import explore as X
    design = X.load_design("config/explore.yaml")         # {parameter: [level, ...]}
    ex = X.run_design(design, ModelParams(), n_trials=30, base_seed=0, cache_dir="out/cache")
    X.write_outputs(ex, "out")      # explore.csv, explore.md, explore.png, explore_run.json

Every configuration (one level of each design parameter, everything else at ``base``) is
a full study: the four algorithms on trials 0..n-1 of ``base_seed``
(:func:`analysis.ablation.run_study`), its claims evaluated by the rules the report uses
(:func:`analysis.claims.evaluate_claims`).

Results are cached per configuration and algorithm, one JSON file per *unit* keyed by
the algorithm, every parameter value, the trials, the base seed and the code version
(:func:`code_version`); parameters the algorithm never reads are keyed at their
defaults (:func:`unread_parameters`), so configurations that differ only in, say, the
cooperative parameters share the other three algorithms' units.  A rerun computes only the missing units; the main process writes
each unit as soon as its task returns, so an interrupted run loses only the tasks in
flight.  The tables are always built from the cached files, so every engine -- in this
process, a Dask ``LocalCluster``, or a remote Dask scheduler -- gives byte-identical
``explore.csv`` files (each run is independent of the others in its batch, and the
cache stores exact float representations).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import socket
import time
from dataclasses import dataclass, field

import numpy as np

from ..core.params import ALGORITHMS, ModelParams
from ..util import atomic_open, write_text
from .claims import CLAIMS, FAILS, HOLDS, NA, PARTLY, evaluate_claims, windows
from .stats import mean_ci

PKG_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLAIM_IDS = tuple(c[0] for c in CLAIMS)
# per-algorithm columns of explore.csv: (metric of claims.trial_metrics, what it is)
CSV_METRICS = (("all", "mean iterations over all training episodes"),
               ("last", "mean iterations over the last training episodes"),
               ("settle", "settling episode"))
SCORE = {HOLDS: 2, PARTLY: 1, FAILS: 0}
CACHE_FORMAT = 1


class DesignError(ValueError):
    """A design file that cannot be used: the message names the file and what is wrong."""


# -- the design ---------------------------------------------------------------------------

def shipped_design(name: str = "explore.yaml") -> str:
    """Path of a design shipped in config/ (source tree or installed share/ directory)."""
    import sys
    for root in (os.path.join(os.path.dirname(PKG_DIR), "config"),
                 os.path.join(sys.prefix, "share", "boxpush_ros", "config")):
        path = os.path.join(root, name)
        if os.path.isfile(path):
            return path
    raise DesignError(f"shipped design '{name}' not found in config/")


def _level_text(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "inf" if value == math.inf else repr(value)
    return str(value).strip()


def load_design(path: str, base: ModelParams | None = None) -> dict:
    """{parameter: [level text, ...]} of a YAML design (mapping parameter -> levels).

    Every level is checked by ``base.with_overrides``; a problem raises DesignError with
    one line naming the file, the parameter and the level."""
    import yaml
    base = base or ModelParams()
    try:
        with open(path) as f:
            doc = yaml.safe_load(f)
    except OSError as e:
        raise DesignError(f"design '{path}': cannot read ({e.strerror})") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise DesignError(f"design '{path}': not valid YAML{where}") from None
    return check_design(doc, base, where=f"design '{path}'")


def check_design(doc, base: ModelParams | None = None, where: str = "design") -> dict:
    """Validate a design given as a mapping (see :func:`load_design`)."""
    base = base or ModelParams()
    if not isinstance(doc, dict) or not doc:
        raise DesignError(f"{where}: expected a mapping 'parameter: [level, ...]'")
    known = base.to_dict()
    design = {}
    for name, levels in doc.items():
        if not isinstance(name, str) or name not in known:
            raise DesignError(f"{where}: unknown parameter '{name}' (see docs/MODEL.md)")
        if not isinstance(levels, list) or not levels:
            raise DesignError(f"{where}: parameter '{name}' needs a non-empty list of levels")
        texts, parsed = [], []
        for level in levels:
            if isinstance(level, (dict, list)) or level is None:
                raise DesignError(f"{where}: parameter '{name}': bad level {level!r}")
            text = _level_text(level)
            try:
                value = getattr(base.with_overrides({name: text}), name)
            except ValueError as e:
                raise DesignError(f"{where}: parameter '{name}' level {text!r}: {e}") from None
            if value in parsed:
                raise DesignError(f"{where}: parameter '{name}': level {text!r} is given twice")
            texts.append(text)
            parsed.append(value)
        design[name] = texts
    return design


def configurations(design: dict) -> list:
    """Every combination of levels ({parameter: level}), the last parameter varying fastest."""
    names = list(design)
    return [dict(zip(names, combo)) for combo in itertools.product(*design.values())]


def config_label(config: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in config.items())


# -- cache keys ------------------------------------------------------------------------------

def code_version() -> str:
    """Hash of the code a unit's numbers come from: core/, results.py and analysis/ (less
    this module's reporting and the figures)."""
    h = hashlib.sha256()
    files = []
    for sub in ("core", "analysis"):
        d = os.path.join(PKG_DIR, sub)
        files += [os.path.join(sub, f) for f in sorted(os.listdir(d)) if f.endswith(".py")]
    files.append("results.py")
    for rel in files:
        if rel in (os.path.join("analysis", "explore.py"), os.path.join("analysis", "figures.py")):
            continue
        with open(os.path.join(PKG_DIR, rel), "rb") as f:
            h.update(rel.encode() + b"\0" + f.read() + b"\0")
    return h.hexdigest()[:16]


def _json_value(v):
    if isinstance(v, tuple):
        return [_json_value(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)
    return v


def unit_key(algorithm: str, params: ModelParams, n_trials: int, base_seed: int,
             code: str) -> str:
    doc = {"format": CACHE_FORMAT, "algorithm": algorithm, "trials": int(n_trials),
           "base_seed": int(base_seed), "code": code,
           "params": {k: _json_value(v) for k, v in params.to_dict().items()}}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:24]


# Parameters an algorithm never reads (engine.run_batch / run_episode): a unit's key uses
# their default instead, so configurations that differ only in them share that unit
# (e.g. the single-agent study does not depend on the cooperative parameters).
# test_explore.test_unread_parameters_change_nothing checks every entry on tiny runs.
COOPERATIVE_ONLY = ("omega", "coop_normalize", "neighbor_range", "coop_reset_each_episode",
                    "iteration_unit", "coop_pool", "coop_schedule")


def unread_parameters(algorithm: str, params: ModelParams) -> tuple:
    """Names of the parameters that cannot change ``algorithm``'s results under ``params``."""
    names = set(params.to_dict())
    out = set()
    if algorithm != "cooperative":
        out.update(COOPERATIVE_ONLY)
    if algorithm == "single":
        out.update(("team_contacts", "combine"))      # one robot: no joint move to combine
    else:
        out.add("single_contact")
    if algorithm == "cooperative" and getattr(params, "coop_schedule", "turns") == "turns":
        out.add("combine")                            # one robot acts per move
    return tuple(sorted(out & names))


def canonical(algorithm: str, params: ModelParams) -> ModelParams:
    """``params`` with the parameters ``algorithm`` does not read at their defaults."""
    import dataclasses
    default = ModelParams()
    return dataclasses.replace(params, **{n: getattr(default, n)
                                          for n in unread_parameters(algorithm, params)})


class Cache:
    """One JSON file per unit under ``root``; written atomically, unreadable = missing."""

    def __init__(self, root: str):
        self.root = root
        os.makedirs(root, exist_ok=True)

    def path(self, key: str) -> str:
        return os.path.join(self.root, f"{key}.json")

    def get(self, key: str):
        try:
            with open(self.path(key)) as f:
                doc = json.load(f)
        except (OSError, ValueError):
            return None
        return doc if isinstance(doc, dict) and doc.get("key") == key else None

    def put(self, key: str, doc: dict) -> None:
        with atomic_open(self.path(key)) as f:
            json.dump(dict(doc, key=key), f)


# -- computing ---------------------------------------------------------------------------

def compute_units(params: ModelParams, algorithms, n_trials: int, base_seed: int,
                  numba_threads: int | None = None) -> dict:
    """One study of ``algorithms`` under ``params``: per-trial claim metrics of each.

    Runs wherever the engine puts it (this process or a Dask worker) and returns plain
    data: {"units": {algorithm: {metric: [per-trial values]}}, "windows", timings}."""
    from .ablation import run_study
    if numba_threads:
        import numba
        numba.set_num_threads(max(1, min(int(numba_threads), numba.config.NUMBA_NUM_THREADS)))
    t0 = time.monotonic()
    study = run_study(params, n_trials, base_seed, algorithms=list(algorithms))
    m = study.metrics()
    w = m.pop("_windows")
    units = {alg: {k: np.asarray(v, dtype=np.float64).tolist() for k, v in d.items()}
             for alg, d in m.items()}
    return {"units": units, "windows": {k: list(v) if isinstance(v, tuple) else v
                                        for k, v in w.items()},
            "env_steps": int(study.env_steps), "wall_time_s": time.monotonic() - t0,
            "host": socket.gethostname(), "pid": os.getpid()}


def metrics_of(units: dict) -> dict:
    """claims.trial_metrics-shaped dict from cached units {algorithm: cache document}."""
    m, w = {}, None
    for alg in ALGORITHMS:
        doc = units[alg]
        m[alg] = {k: np.asarray(v, dtype=np.float64) for k, v in doc["metrics"].items()}
        w = w or {k: tuple(v) if isinstance(v, list) else v for k, v in doc["windows"].items()}
    m["_windows"] = w
    return m


@dataclass
class Task:
    config_index: int
    params: ModelParams
    algorithms: list
    keys: dict                # algorithm -> unit key


@dataclass
class Exploration:
    design: dict
    base: ModelParams
    n_trials: int
    base_seed: int
    code: str
    configs: list                     # [{parameter: level}]
    metrics: list                     # per config: trial_metrics-shaped dict
    claims: list                      # per config: evaluate_claims rows
    record: dict = field(default_factory=dict)   # engine, timings (explore_run.json)

    def verdicts(self) -> list:
        """Per config: {claim id: verdict}."""
        return [{c["id"]: c["verdict"] for c in rows} for rows in self.claims]


def plan(design: dict, base: ModelParams, n_trials: int, base_seed: int, cache: Cache,
         code: str):
    """(configs, unit keys per config, tasks for the missing units)."""
    configs = configurations(design)
    keys, tasks, planned = [], [], set()
    for i, cfg in enumerate(configs):
        params = base.with_overrides(cfg)
        k = {a: unit_key(a, canonical(a, params), n_trials, base_seed, code)
             for a in ALGORITHMS}
        keys.append(k)
        todo = [a for a in ALGORITHMS if k[a] not in planned and cache.get(k[a]) is None]
        if todo:
            planned.update(k[a] for a in todo)
            tasks.append(Task(i, params, todo, {a: k[a] for a in todo}))
    return configs, keys, tasks


def make_client(scheduler: str | None = None, workers: int | None = None):
    """(Dask client, description, numba threads per task).

    ``scheduler``: address of a running scheduler (``dask scheduler``, dask-jobqueue);
    else a LocalCluster of ``workers`` processes (default: one per core), one task at a
    time each, with the cores shared out among them as numba threads."""
    import logging

    from distributed import Client, LocalCluster
    if scheduler:
        try:
            client = Client(scheduler, timeout="30s")
        except (OSError, TimeoutError) as e:
            raise RuntimeError(f"cannot reach the Dask scheduler at {scheduler}: {e}") from None
        n = len(client.scheduler_info().get("workers", {}))
        return client, f"Dask scheduler {scheduler} ({n} workers at start)", None
    cores = os.cpu_count() or 1
    n = max(1, int(workers or cores))
    threads = max(1, cores // n)
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=":0", silence_logs=logging.ERROR,
                           env={"NUMBA_NUM_THREADS": str(threads)})
    client = Client(cluster)
    return client, f"Dask LocalCluster, {n} worker processes x {threads} numba threads", threads


def run_design(design: dict, base: ModelParams, n_trials: int, base_seed: int = 0,
               cache_dir: str = "explore_cache", client=None, engine: str = "in-process",
               numba_threads: int | None = None, progress=None) -> Exploration:
    """Run (or read from the cache) every configuration of ``design``.

    ``client``: a ``distributed.Client`` (None = compute in this process).
    ``progress(done, total)`` is called with configurations complete."""
    if n_trials < 1:
        raise ValueError(f"number of trials must be >= 1, got {n_trials}")
    cache = Cache(cache_dir)
    code = code_version()
    t0 = time.monotonic()
    configs, keys, tasks = plan(design, base, n_trials, base_seed, cache, code)
    have = {k for ks in keys for k in ks.values() if cache.get(k) is not None}
    complete = lambda: sum(all(k in have for k in ks.values()) for ks in keys)
    done0 = complete()
    if progress:
        progress(done0, len(configs))
    timings = []

    def store(task, res):
        for alg in task.algorithms:
            cache.put(task.keys[alg], {"algorithm": alg, "config": configs[task.config_index],
                                       "metrics": res["units"][alg], "windows": res["windows"],
                                       "task_algorithms": task.algorithms,
                                       "task_wall_time_s": res["wall_time_s"]})
            have.add(task.keys[alg])
        timings.append({"config": task.config_index, "algorithms": task.algorithms,
                        "wall_time_s": round(res["wall_time_s"], 3),
                        "env_steps": res["env_steps"], "worker": f"{res['host']}:{res['pid']}"})
        if progress:
            progress(complete(), len(configs))

    if client is None:
        for task in tasks:
            store(task, compute_units(task.params, task.algorithms, n_trials, base_seed,
                                      numba_threads))
    else:
        from distributed import as_completed
        futures = {}
        for task in tasks:
            fut = client.submit(compute_units, task.params, task.algorithms, n_trials,
                                base_seed, numba_threads, pure=False,
                                key=f"explore-{task.keys[task.algorithms[0]]}")
            futures[fut] = task
        try:
            for fut in as_completed(futures):
                store(futures[fut], fut.result())
        finally:
            for fut in futures:
                fut.cancel()
    wall = time.monotonic() - t0
    metrics, claims = [], []
    for ks in keys:
        m = metrics_of({a: cache.get(ks[a]) for a in ALGORITHMS})
        metrics.append(m)
        claims.append(evaluate_claims(m))
    record = {"engine": engine, "configurations": len(configs),
              "configurations_cached_at_start": done0, "tasks_run": len(tasks),
              "units_run": sum(len(t.algorithms) for t in tasks),
              "wall_time_s": round(wall, 3),
              "task_wall_time_s": round(sum(t["wall_time_s"] for t in timings), 3),
              "env_steps": sum(t["env_steps"] for t in timings), "tasks": timings}
    return Exploration(design, base, n_trials, base_seed, code, configs, metrics, claims, record)


# -- reading the map -------------------------------------------------------------------------

def claim_counts(ex: Exploration) -> dict:
    """{claim id: {verdict: number of configurations}}."""
    out = {cid: {v: 0 for v in (HOLDS, PARTLY, FAILS, NA)} for cid in CLAIM_IDS}
    for v in ex.verdicts():
        for cid in CLAIM_IDS:
            out[cid][v[cid]] += 1
    return out


def closest(ex: Exploration) -> list:
    """Indices of the configurations under which the most claims hold (ties: most partly
    next), in design order."""
    score = [(sum(x == HOLDS for x in v.values()), sum(x == PARTLY for x in v.values()))
             for v in ex.verdicts()]
    best = max(score)
    return [i for i, s in enumerate(score) if s == best]


def _index(ex: Exploration) -> dict:
    return {tuple(c.values()): i for i, c in enumerate(ex.configs)}


def main_effects(ex: Exploration) -> list:
    """Per parameter: verdict flips between configurations that differ in it alone.

    One comparison = a pair of its levels x a setting of every other parameter x a claim;
    a flip = the two verdicts differ.  Sorted by share of flips, largest first."""
    names = list(ex.design)
    idx, ver = _index(ex), ex.verdicts()
    rows = []
    for p, name in enumerate(names):
        levels = ex.design[name]
        flips = total = 0
        per_claim = {cid: 0 for cid in CLAIM_IDS}
        for combo, i in idx.items():
            if combo[p] != levels[0]:
                continue
            for a, b in itertools.combinations(levels, 2):
                ia = idx[combo[:p] + (a,) + combo[p + 1:]]
                ib = idx[combo[:p] + (b,) + combo[p + 1:]]
                for cid in CLAIM_IDS:
                    total += 1
                    if ver[ia][cid] != ver[ib][cid]:
                        flips += 1
                        per_claim[cid] += 1
        rows.append({"parameter": name, "flips": flips, "comparisons": total,
                     "share": flips / total if total else 0.0, "per_claim": per_claim})
    return sorted(rows, key=lambda r: (-r["share"], names.index(r["parameter"])))


def interactions(ex: Exploration) -> list:
    """Per pair of parameters: 2 x 2 squares (two levels of each, the rest fixed) x claims
    whose interaction contrast on the verdict score (holds 2, partly 1, does not hold 0)
    is non-zero: the effect of one parameter on the claim depends on the other's level."""
    names = list(ex.design)
    idx, ver = _index(ex), ex.verdicts()
    rows = []
    for p, q in itertools.combinations(range(len(names)), 2):
        lp, lq = ex.design[names[p]], ex.design[names[q]]
        hits = total = 0
        per_claim = {cid: 0 for cid in CLAIM_IDS}
        for combo, i in idx.items():
            if combo[p] != lp[0] or combo[q] != lq[0]:
                continue
            for a1, a2 in itertools.combinations(lp, 2):
                for b1, b2 in itertools.combinations(lq, 2):
                    def at(a, b):
                        c = list(combo)
                        c[p], c[q] = a, b
                        return ver[idx[tuple(c)]]
                    corners = (at(a1, b1), at(a2, b1), at(a1, b2), at(a2, b2))
                    for cid in CLAIM_IDS:
                        s = [SCORE.get(v[cid]) for v in corners]
                        if None in s:
                            continue
                        total += 1
                        if (s[3] - s[2]) - (s[1] - s[0]) != 0:
                            hits += 1
                            per_claim[cid] += 1
        rows.append({"parameters": (names[p], names[q]), "interactions": hits,
                     "comparisons": total, "share": hits / total if total else 0.0,
                     "per_claim": per_claim})
    return sorted(rows, key=lambda r: (-r["share"], r["parameters"]))


def claim_readings(ex: Exploration) -> dict:
    """{claim id: [(parameter, {level: verdict counts})]} for every parameter whose level
    changes the claim's verdict somewhere in the design."""
    ver = ex.verdicts()
    effects = {r["parameter"]: r for r in main_effects(ex)}
    out = {}
    for cid in CLAIM_IDS:
        rows = []
        for name, levels in ex.design.items():
            if not effects[name]["per_claim"][cid]:
                continue
            per = {}
            for level in levels:
                vs = [ver[i][cid] for i, c in enumerate(ex.configs) if c[name] == level]
                per[level] = {v: vs.count(v) for v in (HOLDS, PARTLY, FAILS, NA) if vs.count(v)}
            rows.append((name, per))
        out[cid] = rows
    return out


def default_level(ex: Exploration, name: str) -> str:
    """The level of design parameter ``name`` equal to the base value (else the first)."""
    if not hasattr(ex.base, name):
        return ex.design[name][0]
    want = getattr(ex.base, name)
    for level in ex.design[name]:
        if getattr(ex.base.with_overrides({name: level}), name) == want:
            return level
    return ex.design[name][0]


def one_factor(ex: Exploration, name: str) -> dict:
    """{level: {claim id: verdict}} with every other design parameter at its default level."""
    ver = ex.verdicts()
    rest = {n: default_level(ex, n) for n in ex.design if n != name}
    return {c[name]: ver[i] for i, c in enumerate(ex.configs)
            if all(c[n] == v for n, v in rest.items())}


def holding_configs(ex: Exploration, cid: int) -> list:
    """Indices of the configurations where claim ``cid`` holds, fewest non-default levels
    first (then design order)."""
    defaults = {n: default_level(ex, n) for n in ex.design}
    ver = ex.verdicts()
    hits = [i for i in range(len(ex.configs)) if ver[i][cid] == HOLDS]
    return sorted(hits, key=lambda i: (sum(ex.configs[i][n] != defaults[n] for n in defaults), i))


def non_default(ex: Exploration, i: int) -> dict:
    """The levels of configuration ``i`` that differ from the defaults."""
    return {n: l for n, l in ex.configs[i].items() if l != default_level(ex, n)}


# -- outputs ---------------------------------------------------------------------------------

def csv_columns(design: dict) -> list:
    cols = list(design)
    for alg in ALGORITHMS:
        for metric, _what in CSV_METRICS:
            cols += [f"{alg}_{metric}_{s}" for s in ("mean", "lo", "hi")]
    return cols + [f"claim_{cid}" for cid in CLAIM_IDS]


def _num(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else "nan"


def csv_rows(ex: Exploration) -> list:
    rows = []
    for cfg, m, ver in zip(ex.configs, ex.metrics, ex.verdicts()):
        row = [cfg[name] for name in ex.design]
        for alg in ALGORITHMS:
            for metric, _what in CSV_METRICS:
                row += [_num(x) for x in mean_ci(m[alg][metric])]
        rows.append(row + [ver[cid] for cid in CLAIM_IDS])
    return rows


def write_csv(ex: Exploration, path: str) -> None:
    import csv
    with atomic_open(path, newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(csv_columns(ex.design))
        w.writerows(csv_rows(ex))


def figure_order(ex: Exploration) -> list:
    """Configurations sorted by the most verdict-flipping parameters first (blocks show
    which parameter decides a claim), then by the number of claims that hold."""
    rank = [r["parameter"] for r in main_effects(ex)]
    lvl = {name: {l: k for k, l in enumerate(levels)} for name, levels in ex.design.items()}
    ver = ex.verdicts()
    return sorted(range(len(ex.configs)),
                  key=lambda i: (tuple(lvl[n][ex.configs[i][n]] for n in rank),
                                 -sum(SCORE.get(v, 0) for v in ver[i].values())))


def explore_figure(ex: Exploration):
    """Claims x configurations coloured by verdict, with one strip per parameter below
    showing each configuration's level (parameters ordered by how many verdicts they flip)."""
    from matplotlib.colors import ListedColormap
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    order = figure_order(ex)
    rank = [r["parameter"] for r in main_effects(ex)]
    ver = ex.verdicts()
    code = {FAILS: 0, PARTLY: 1, HOLDS: 2, NA: 3}
    grid = np.array([[code[ver[i][cid]] for i in order] for cid in CLAIM_IDS])
    n = len(order)
    fig = Figure(figsize=(min(16.0, max(7.5, 0.06 * n + 4.0)), 2.6 + 0.28 * len(rank)),
                 layout="constrained")
    axes = fig.subplots(2, 1, height_ratios=[len(CLAIM_IDS), max(1, len(rank))], sharex=True)
    cmap = ListedColormap(["#d62728", "#ffbf3f", "#2ca02c", "#bbbbbb"])
    axes[0].imshow(grid, aspect="auto", cmap=cmap, vmin=-0.5, vmax=3.5, interpolation="nearest")
    axes[0].set_yticks(range(len(CLAIM_IDS)), [f"claim {c}" for c in CLAIM_IDS], fontsize=8)
    axes[0].set_title(f"The paper's claims over {n} configurations ({ex.n_trials} trials "
                      f"each)", fontsize=10, loc="left")
    axes[0].legend(handles=[Patch(color=cmap(code[v]), label=v) for v in (HOLDS, PARTLY, FAILS)],
                   fontsize=7, ncols=3, loc="upper right", bbox_to_anchor=(1, 1.32))
    strip = np.array([[ex.design[name].index(ex.configs[i][name]) /
                       max(1, len(ex.design[name]) - 1) for i in order] for name in rank])
    axes[1].imshow(strip, aspect="auto", cmap="Greys", vmin=-0.25, vmax=1.0,
                   interpolation="nearest")
    axes[1].set_yticks(range(len(rank)),
                       [f"{name} ({' / '.join(ex.design[name])})" for name in rank], fontsize=7)
    axes[1].set_xlabel("configurations, sorted by the levels below (top row first; "
                       "light = first level)", fontsize=8)
    if n <= 40:
        axes[1].set_xticks(range(n), [str(i + 1) for i in order], fontsize=6)
    else:
        axes[1].set_xticks([])
    return fig


def _verdict_counts_text(c: dict) -> str:
    return ", ".join(f"{v} {k}" for v, k in ((HOLDS, c[HOLDS]), (PARTLY, c[PARTLY]),
                                              (FAILS, c[FAILS]), (NA, c[NA])) if k)


def markdown(ex: Exploration, figure: str | None = "explore.png", top: int = 5) -> list:
    """explore.md as lines."""
    n = len(ex.configs)
    ver = ex.verdicts()
    counts = claim_counts(ex)
    text = {cid: t for cid, t, _s in CLAIMS}
    L = ["# The paper's claims over the space of readings", "",
         f"{n} configurations (factorial design over {len(ex.design)} parameters), each a "
         f"{ex.n_trials}-trial study of the four algorithms (base seed {ex.base_seed}, "
         f"{ex.base.episodes} episodes, cap {ex.base.max_iterations}); verdicts by the rules "
         f"of the report (analysis/claims.py). Code version {ex.code}.", "",
         "| parameter | levels |", "|---|---|"]
    L += [f"| `{k}` | {', '.join(v)} |" for k, v in ex.design.items()]
    L += ["", "## How many configurations make each claim hold", "",
          "| claim | holds | partly | does not hold | n/a |", "|---|---|---|---|---|"]
    for cid in CLAIM_IDS:
        c = counts[cid]
        L.append(f"| {cid}: {text[cid]} | {c[HOLDS]} | {c[PARTLY]} | {c[FAILS]} | {c[NA]} |")
    best = closest(ex)
    nh = sum(v == HOLDS for v in ver[best[0]].values())
    L += ["", "## The closest reading", "",
          f"The most claims that hold under one configuration: **{nh} of {len(CLAIM_IDS)}**, "
          f"under {len(best)} configuration{'s' if len(best) > 1 else ''} (ties broken by the "
          f"number of claims that partly hold):", ""]
    for i in best[:top]:
        fail = [f"claim {cid} {ver[i][cid]}" for cid in CLAIM_IDS if ver[i][cid] != HOLDS]
        L.append(f"* #{i + 1}: {config_label(ex.configs[i])} -- still failing: "
                 f"{', '.join(fail) if fail else 'none'}")
    if len(best) > top:
        L.append(f"* ... and {len(best) - top} more (explore.csv)")
    L += ["", "## Which parameters flip the verdicts", "",
          "Main effects: over every pair of configurations that differ in this parameter "
          "alone, the share of claim verdicts that differ.", "",
          "| parameter | flips / comparisons | share | flips per claim (1-6) |",
          "|---|---|---|---|"]
    for r in main_effects(ex):
        L.append(f"| `{r['parameter']}` | {r['flips']} / {r['comparisons']} | "
                 f"{100 * r['share']:.1f}% | "
                 + " ".join(str(r["per_claim"][c]) for c in CLAIM_IDS) + " |")
    inter = [r for r in interactions(ex) if r["interactions"]][:top]
    L += ["", "Strongest two-way interactions: over every 2 x 2 square of two parameters' "
          "levels (the rest fixed), the share of claims whose interaction contrast on the "
          "verdict score (holds 2, partly 1, does not hold 0) is not zero, i.e. one "
          "parameter's effect depends on the other's level.", ""]
    if inter:
        L += ["| parameters | squares x claims | share | per claim (1-6) |", "|---|---|---|---|"]
        for r in inter:
            L.append(f"| `{r['parameters'][0]}` x `{r['parameters'][1]}` | "
                     f"{r['interactions']} / {r['comparisons']} | {100 * r['share']:.1f}% | "
                     + " ".join(str(r["per_claim"][c]) for c in CLAIM_IDS) + " |")
    else:
        L.append("No interactions: every parameter's effect is the same at every level of the "
                 "others.")
    if figure:
        L += ["", "## The map", "", f"![claims x configurations]({figure})", "",
              "Columns are configurations, sorted by the levels of the most verdict-flipping "
              "parameters first; the grey strips below give each configuration's levels."]
    L += ["", "Files: `explore.csv` (one row per configuration: its levels, per-algorithm "
          "mean [95% CI] of "
          + ", ".join(f"{what} (`<algorithm>_{k}_mean/lo/hi`)" for k, what in CSV_METRICS)
          + ", verdicts `claim_1`..`claim_6`); `explore_run.json` (engine and timings).", ""]
    return L


def write_outputs(ex: Exploration, out: str, record: dict | None = None) -> dict:
    """explore.csv, explore.png, explore.md and explore_run.json in ``out``."""
    from ..results import versions
    from .figures import save
    os.makedirs(out, exist_ok=True)
    paths = {"csv": os.path.join(out, "explore.csv"), "figure": os.path.join(out, "explore.png"),
             "md": os.path.join(out, "explore.md"), "run": os.path.join(out, "explore_run.json")}
    write_csv(ex, paths["csv"])
    save(explore_figure(ex), paths["figure"])
    write_text(paths["md"], "\n".join(markdown(ex, os.path.basename(paths["figure"]))))
    doc = {"design": ex.design, "trials": ex.n_trials, "base_seed": ex.base_seed,
           "code_version": ex.code,
           "base_parameters": {k: _json_value(v) for k, v in ex.base.to_dict().items()},
           "versions": versions(), **ex.record, **(record or {})}
    write_text(paths["run"], json.dumps(doc, indent=2, default=str) + "\n")
    return paths
