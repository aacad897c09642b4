"""Run outputs: ``episodes.csv`` (one row per algorithm, trial, episode) and ``run.json``.

Both ``train`` (headless) and ``experiment`` (ROS 2 graph) write these files, and
``analyze`` reads them, so their format is defined once, here.
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import sys
import threading

import numpy as np

from .util import atomic_open, write_text  # noqa: F401 - write_text: results' writers

EPISODE_COLUMNS = ("algorithm", "trial", "layout_seed", "learning_seed", "episode", "phase",
                   "iterations", "rounds", "reached_goal", "return", "collisions")
_INT_COLUMNS = ("trial", "layout_seed", "learning_seed", "episode", "iterations", "rounds",
                "reached_goal", "collisions")


def table_from_batch(result, trials) -> dict:
    """Episode table (column -> array) of an engine ``BatchResult``."""
    n_runs, n_eps = result.episodes["iterations"].shape
    run = np.repeat(np.arange(n_runs), n_eps)
    ep = np.tile(np.arange(n_eps), n_runs)
    table = {
        "algorithm": np.asarray(result.algorithms, dtype=object)[run],
        "trial": np.asarray(trials)[run],
        "layout_seed": result.layout_seeds[run],
        "learning_seed": result.learning_seeds[run],
        "episode": ep,
        "phase": np.where(ep >= result.train_episodes, "eval", "train").astype(object),
    }
    for name in ("iterations", "rounds", "reached_goal", "return", "collisions"):
        table[name] = result.episodes[name].reshape(-1)
    return table


def write_episodes_csv(path, table: dict) -> None:
    """Write atomically: a reader never sees half a file, a crash leaves the old one."""
    n = len(table["episode"])
    with atomic_open(path, newline="") as f:
        w = csv.writer(f)
        w.writerow(EPISODE_COLUMNS)
        cols = [table[c] for c in EPISODE_COLUMNS]
        for k in range(n):
            w.writerow([_cell(col[k]) for col in cols])


def _cell(v):
    if isinstance(v, (float, np.floating)):
        return repr(float(v))  # shortest exact representation: bags and CSV compare equal
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    return v.item() if isinstance(v, np.generic) else v


def read_episodes_csv(path) -> dict:
    """Episode table of an ``episodes.csv``; ValueError naming the file when malformed."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror})") from None
    if not rows or set(EPISODE_COLUMNS) - set(rows[0]):
        raise ValueError(f"{path}: not an episodes.csv (need columns {', '.join(EPISODE_COLUMNS)})")
    table = {}
    try:
        for c in EPISODE_COLUMNS:
            values = [r[c] for r in rows]
            if c in _INT_COLUMNS:
                table[c] = np.array([int(v) for v in values], dtype=np.int64)
            elif c == "return":
                table[c] = np.array([float(v) for v in values])
            else:
                table[c] = np.array(values, dtype=object)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: column '{c}' has a malformed value") from None
    return table


def _json_safe(v):
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, tuple):
        return [_json_safe(x) for x in v]
    return v


def ament_package_version(package: str) -> str | None:
    """``<version>`` of ``package``'s package.xml in the ament index (AMENT_PREFIX_PATH),
    as ``ros2 pkg xml`` reads it; None when the package is not in the index."""
    import xml.etree.ElementTree as ET
    for prefix in filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)):
        marker = os.path.join(prefix, "share", "ament_index", "resource_index", "packages",
                              package)
        xml = os.path.join(prefix, "share", package, "package.xml")
        if os.path.exists(marker) and os.path.isfile(xml):
            try:
                v = ET.parse(xml).getroot().findtext("version")
            except (OSError, ET.ParseError):
                return None
            return v.strip() if v else None
    return None


def _distribution_version(*names) -> tuple[str, str] | None:
    """(name, version) of the first installed Python distribution of ``names``."""
    from importlib import metadata
    for name in names:
        try:
            return name, metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return None


def rclpy_version() -> str | None:
    """rclpy's version: its package.xml in the ament index (every install mode has one) and,
    when it came from PyPI, the wheel's version if that differs (the ros-jazzy-rclpy wheels
    carry their own release numbers)."""
    xml = ament_package_version("rclpy")
    wheel = _distribution_version("ros-jazzy-rclpy", "ros-rclpy")
    if wheel and xml and wheel[1] != xml:
        return f"{xml} (package.xml; wheel {wheel[0]} {wheel[1]})"
    return xml or (wheel[1] if wheel else None)


_versions = None
_versions_lock = threading.Lock()


def prefetch_versions() -> None:
    """Look :func:`versions` up in a background thread now (importlib.metadata and the
    look-ups cost ~0.1 CPU-s), while the caller mostly waits (``experiment`` waits for
    its team), rather than when it writes run.json at the end."""
    threading.Thread(target=versions, name="versions", daemon=True).start()


def versions() -> dict:
    """Versions of Python, the numeric libraries, rclpy, mcap, matplotlib and boxpush_ros
    (installed ones; read from the package metadata, nothing is imported); looked up once
    per process."""
    global _versions
    with _versions_lock:
        if _versions is None:
            _versions = _look_up_versions()
        return dict(_versions)


def _look_up_versions() -> dict:
    out = {"python": sys.version.split()[0], "platform": platform.platform(),
           "machine": platform.machine(), "cpu_count": os.cpu_count()}
    for mod in ("numpy", "numba", "rclpy", "mcap", "matplotlib"):
        if mod == "rclpy":
            found = rclpy_version()
        else:
            dist = _distribution_version(mod)
            found = dist[1] if dist else None
        if found:
            out[mod] = found
    from . import __version__
    out["boxpush_ros"] = __version__
    return out


def write_run_json(path, params, **extra) -> dict:
    """Write ``run.json`` (parameters, versions, ``extra``) atomically; return its content."""
    doc = {"parameters": {k: _json_safe(v) for k, v in params.to_dict().items()},
           "versions": versions(), **extra}
    with atomic_open(path) as f:
        json.dump(doc, f, indent=2, default=str)
        f.write("\n")
    return doc


def table_from_summaries(runs: dict, train_episodes: int) -> dict:
    """Episode table from per-algorithm lists of episode-summary dicts (a ROS 2 run)."""
    rows = [(alg, s) for alg, summaries in runs.items() for s in summaries]
    rows.sort(key=lambda r: (list(runs).index(r[0]), r[1]["trial"], r[1]["episode"]))
    col = lambda name, kind=np.int64: np.array([kind(s[name]) for _, s in rows], dtype=kind)
    episode = col("episode")
    return {
        "algorithm": np.array([a for a, _ in rows], dtype=object),
        "trial": col("trial"), "layout_seed": col("layout_seed"),
        "learning_seed": col("learning_seed"), "episode": episode,
        "phase": np.where(episode >= train_episodes, "eval", "train").astype(object),
        "iterations": col("iterations"), "rounds": col("rounds"),
        "reached_goal": col("reached_goal"), "return": col("return", np.float64),
        "collisions": col("collisions"),
    }
