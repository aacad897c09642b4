"""A recorded team run (rosbag2 MCAP bag) as analysis data: episode table, paths, scene, Q-tables.

    from boxpush_ros.analysis.bagdata import load_bag
    run = load_bag("runs/ros/bags/cooperative")      # bag dir or bare .mcap
    run.table                  # same columns as results.read_episodes_csv
    run.paths[(0, 80)]         # (iterations+1, 3) x, y, phi of trial 0's episode 80
    run.obstacles[0], run.goal # trial 0's obstacle centres; (goal_x, goal_y, goal_radius)
    run.q_tables[1]            # robot 1's last Q-table snapshot, (8192, 6)

No matplotlib here.  The large arrays are decoded without per-element Python:
step records (Float64MultiArray, one per tick) whose CDR prefix (layout) is
byte-identical are parsed in one numpy pass; anything else goes through rclpy's
deserializer, and ``np.asarray(msg.data)`` (array.array -> numpy, a buffer copy).
Anything that is not a readable boxpush bag raises :class:`BagError` (a
ValueError) with one line naming the path.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

from ..bag import BagError, BagReader, deserialize
from ..core.algorithms import get_spec
from ..core.params import ALGORITHMS, ModelParams
from ..core.schedule import rounds_of
from ..team import protocol as P
from ..team.cdr import float64_array_layout, float64_array_padding
from ..util import one_line

__all__ = ["BagRun", "load_bag", "decode_float64_arrays", "decode_float64_matrix", "is_bag_path"]

FLOAT64_ARRAY = "std_msgs/msg/Float64MultiArray"
_STEP_IDX = {f: i for i, f in enumerate(P.STEP_FIELDS)}
_LEGACY_STEP_LEN = 13          # step records before x, y, qz, qw were added (pose on box_pose)
_EPISODE_INT = ("trial", "layout_seed", "learning_seed", "episode", "iterations", "rounds",
                "reached_goal", "collisions")


@dataclass
class BagRun:
    """What a bag says about one team run (one algorithm, one or more trials)."""
    path: str
    algorithm: str
    algorithm_source: str                  # 'custom_data', 'inferred', 'directory', 'unknown'
    params: Optional[ModelParams]          # from custom_data 'params', else None
    table: dict                            # episode table (results.EPISODE_COLUMNS)
    paths: Dict[Tuple[int, int], np.ndarray]   # (trial, episode) -> (n, 3) x, y, phi
    obstacles: Dict[int, np.ndarray]       # trial -> (k, 2) obstacle centres
    goal: Optional[Tuple[float, float, float]]  # (x, y, radius)
    q_tables: Dict[int, np.ndarray]        # robot -> (8192, 6) last snapshot
    q_table_headers: Dict[int, dict]       # robot -> snapshot header (trial, episode, ...)
    n_robots: int
    n_steps: int
    train_episodes: Optional[int]
    truncated: bool = False
    warnings: List[str] = field(default_factory=list)

    @property
    def max_iterations(self) -> Optional[int]:
        return None if self.params is None else int(self.params.max_iterations)

    @property
    def box_size(self) -> Tuple[float, float]:
        p = self.params or ModelParams()
        return float(p.box_length), float(p.box_width)

    @property
    def arena(self) -> Tuple[float, float]:
        p = self.params or ModelParams()
        return float(p.arena_width), float(p.arena_height)

    def trials(self) -> List[int]:
        return sorted(set(int(t) for t in self.table["trial"])) if len(self.table["trial"]) \
            else sorted({t for t, _e in self.paths})


# -- fast Float64MultiArray decoding ------------------------------------------------

def _decode_groups(blobs: List[bytes]):
    """(fast, slow): fast = [(indices, (len(indices), count) float64 matrix)] for messages of
    equal size whose bytes before ``data`` (the layout) equal the group's first message's;
    slow = {index: array or None} decoded by rclpy."""
    by_len: Dict[int, List[int]] = {}
    for i, b in enumerate(blobs):
        by_len.setdefault(len(b), []).append(i)
    fast, slow_idx = [], []
    for length, idx in by_len.items():
        lay = float64_array_layout(blobs[idx[0]])
        if lay is None or len(idx) < 8:
            slow_idx.extend(idx)
            continue
        prefix, start, count = lay
        raw = np.frombuffer(b"".join(blobs[i] for i in idx), dtype=np.uint8).reshape(len(idx), length)
        significant = np.ones(prefix, dtype=bool)   # the layout, less rclpy's unset padding
        for a, b in float64_array_padding(blobs[idx[0]]):
            significant[a:b] = False
        same = (raw[:, :prefix][:, significant] == raw[0, :prefix][significant]).all(axis=1)
        vals = np.ascontiguousarray(raw[same, start:start + 8 * count]).view("<f8")
        idx_a = np.asarray(idx, dtype=np.int64)
        fast.append((idx_a[same], vals.reshape(int(same.sum()), count)))  # count may be 0
        slow_idx.extend(idx_a[~same].tolist())
    slow = {}
    for i in slow_idx:
        try:
            slow[i] = np.asarray(deserialize(FLOAT64_ARRAY, blobs[i]).data, dtype=np.float64)
        except Exception:  # noqa: BLE001 - a corrupt message is dropped and counted
            slow[i] = None
    return fast, slow


def decode_float64_arrays(blobs: List[bytes]) -> List[Optional[np.ndarray]]:
    """``data`` of each CDR Float64MultiArray as a float64 array (None if undecodable).

    Messages of equal size whose bytes before ``data`` (the layout) are identical are
    decoded together by one numpy view; the rest by rclpy."""
    out: List[Optional[np.ndarray]] = [None] * len(blobs)
    fast, slow = _decode_groups(blobs)
    for idx, mat in fast:
        for k, i in enumerate(idx.tolist()):
            out[i] = mat[k]
    for i, a in slow.items():
        out[i] = a
    return out


def decode_float64_matrix(blobs: List[bytes], width: int, groups=None) -> Tuple[np.ndarray, np.ndarray]:
    """(keep mask over blobs, (keep.sum(), width) matrix in blob order) of the messages whose
    ``data`` has exactly ``width`` values.  ``groups``: ``_decode_groups(blobs)``, if known."""
    fast, slow = groups if groups is not None else _decode_groups(blobs)
    n = len(blobs)
    keep = np.zeros(n, dtype=bool)
    full = np.empty((n, width))
    for idx, mat in fast:
        if mat.shape[1] == width:
            full[idx] = mat
            keep[idx] = True
    for i, a in slow.items():
        if a is not None and a.size == width:
            full[i] = a
            keep[i] = True
    return keep, full[keep]


# -- helpers --------------------------------------------------------------------------

def is_bag_path(path: str) -> bool:
    """A bag directory (metadata.yaml or .mcap files in it) or a .mcap file."""
    if os.path.isfile(path):
        return path.endswith(".mcap") or os.path.basename(path) == "metadata.yaml"
    if os.path.isdir(path):
        try:
            names = os.listdir(path)
        except OSError:
            return False
        return "metadata.yaml" in names or any(n.endswith(".mcap") for n in names)
    return False


def _params_from_custom(cd: dict, warnings: list, path: str) -> Optional[ModelParams]:
    raw = cd.get("params", cd.get("parameters"))
    if raw is None:
        return None
    try:
        doc = json.loads(raw) if isinstance(raw, str) else dict(raw)
        if isinstance(doc, dict) and isinstance(doc.get("parameters"), dict):
            doc = doc["parameters"]
        known = {k for k in ModelParams().to_dict()}
        unknown = sorted(set(doc) - known)
        if unknown:
            warnings.append(f"{path}: custom_data params: ignored unknown {', '.join(unknown)}")
        over = {}
        for k, v in doc.items():
            if k not in known:
                continue
            if isinstance(v, str) and v in ("inf", "-inf", "nan", "Infinity", "-Infinity"):
                v = float(v.replace("Infinity", "inf"))
            over[k] = v
        return ModelParams().with_overrides(over)
    except (ValueError, TypeError, AttributeError) as e:
        warnings.append(f"{path}: custom_data params unusable ({one_line(e)})")
        return None


def _robot_ids(topics) -> Dict[int, set]:
    out: Dict[int, set] = {}
    prefix = f"{P.NAMESPACE}/robot_"
    for name in topics:
        if name.startswith(prefix):
            rest = name[len(prefix):]
            rid, _, leaf = rest.partition("/")
            if rid.isdigit():
                out.setdefault(int(rid), set()).add(leaf)
    return out


def _dir_hint(path: str) -> Optional[str]:
    p = os.path.abspath(path)
    if os.path.isfile(p):
        p = os.path.dirname(p)
    for name in (os.path.basename(p), os.path.basename(os.path.dirname(p))):
        if name in ALGORITHMS:
            return name
    return None


def _empty_table() -> dict:
    t = {c: np.zeros(0, dtype=np.int64) for c in _EPISODE_INT}
    t["return"] = np.zeros(0)
    t["algorithm"] = np.zeros(0, dtype=object)
    t["phase"] = np.zeros(0, dtype=object)
    return t


# -- the loader -----------------------------------------------------------------------

def load_bag(path) -> BagRun:
    """Read a boxpush bag (directory or .mcap).  BagError (ValueError), one line, when the
    path is not a readable bag or holds no boxpush records."""
    path = os.fspath(path)
    try:
        return _load(path)
    except BagError:
        raise
    except (ValueError, KeyError, IndexError, TypeError, struct.error, OSError, MemoryError) as e:
        raise BagError(f"{path}: cannot analyze bag: {one_line(e)}") \
            from None


def _load(path: str) -> BagRun:
    with BagReader(path) as reader:
        types = reader.topic_types
        warnings = list(reader.warnings)
        robots = _robot_ids(types)
        table_topics = {n: robot for robot, leaves in robots.items() for n in
                        [P.robot_topic(robot, "q_table")] if "q_table" in leaves}
        boxpush = [n for n in types if n.startswith(P.NAMESPACE + "/")]
        if P.STEP_TOPIC not in types and P.EPISODE_TOPIC not in types:
            raise BagError(f"{path}: not a boxpush bag (no {P.STEP_TOPIC} or {P.EPISODE_TOPIC} "
                           f"topic; topics: {', '.join(sorted(types)) or 'none'})")
        for name in (P.STEP_TOPIC, P.EPISODE_TOPIC, *table_topics):
            if types.get(name) not in ("", FLOAT64_ARRAY):
                raise BagError(f"{path}: topic {name} has type {types[name]}, expected {FLOAT64_ARRAY}")
        custom = reader.custom_data
        params = _params_from_custom(custom, warnings, path)

        step_blobs, step_times = [], []
        episode_blobs, scene_msgs = [], []
        last_table: Dict[int, bytes] = {}
        wanted = [P.STEP_TOPIC, P.EPISODE_TOPIC, P.SCENE_TOPIC, *table_topics]
        for topic, type_name, data, t_ns in reader.messages(wanted):
            if topic == P.STEP_TOPIC:
                step_blobs.append(data)
                step_times.append(t_ns)
            elif topic == P.EPISODE_TOPIC:
                episode_blobs.append(data)
            elif topic == P.SCENE_TOPIC:
                scene_msgs.append((t_ns, type_name, data))
            else:
                last_table[table_topics[topic]] = data
        # -- step records -> arrays
        steps = _decode_steps(step_blobs, warnings, path)
        if steps is not None and steps["legacy"] and P.BOX_POSE_TOPIC in types:
            # step records without the pose (older layout): a second pass for box_pose
            pose_msgs = [(ty, d) for _t, ty, d, _ns in reader.messages([P.BOX_POSE_TOPIC])]
            _poses_from_box_pose(steps, pose_msgs, warnings, path)
        truncated = reader.truncated
    del boxpush
    step_times_a = np.asarray(step_times, dtype=np.int64)
    keep_t = steps["keep"] if steps is not None else np.zeros(0, dtype=bool)
    step_times_a = step_times_a[keep_t] if steps is not None else step_times_a[:0]

    # -- episode summaries
    summaries = _decode_episodes(episode_blobs, warnings, path)
    if not summaries and (steps is None or steps["n"] == 0):
        raise BagError(f"{path}: bag has boxpush topics but no readable step or episode records")

    # -- Q-tables
    q_tables, q_headers = {}, {}
    for robot, blob in sorted(last_table.items()):
        arr = decode_float64_arrays([blob])[0]
        if arr is None:
            warnings.append(f"{path}: robot {robot}'s last Q-table snapshot is undecodable")
            continue
        try:
            header, tables = P.unpack_snapshot(arr)
        except P.MessageError as e:
            warnings.append(f"{path}: robot {robot}'s last Q-table snapshot dropped ({e})")
            continue
        q_tables[robot] = tables[0]
        q_headers[robot] = header

    n_robots = len(robots) if robots else (len(q_tables) or 0)

    # -- algorithm
    alg = str(custom.get("algorithm", "")).strip()
    source = "custom_data"
    if alg not in ALGORITHMS:
        if alg:
            warnings.append(f"{path}: custom_data algorithm {alg!r} unknown; inferring")
        alg, source = _infer_algorithm(n_robots, steps, q_tables, q_headers), "inferred"
        hint = _dir_hint(path)
        if alg is None:
            alg, source = (hint, "directory") if hint else ("unknown", "unknown")
        elif hint and hint != alg and alg in ("separate", "shared") and hint in ("separate", "shared"):
            alg, source = hint, "directory"

    # -- episode table (summaries; completed episodes without a summary from steps)
    table = _episode_table(summaries, steps, alg, warnings, path)

    train_eps = params.episodes if params is not None else None
    if train_eps is None and len(table["phase"]):
        ev = table["episode"][table["phase"] == "eval"]
        if ev.size:
            train_eps = int(ev.min())

    paths = _paths(steps) if steps is not None else {}
    obstacles, goal = _scene(scene_msgs, steps, step_times_a, warnings, path)
    if params is not None:
        for t in sorted(set(table["trial"].tolist()) | {t for t, _ in paths}):
            if t not in obstacles:
                seeds = table["layout_seed"][table["trial"] == t]
                if seeds.size:
                    from ..core.world import generate_obstacles

                    obstacles[t] = generate_obstacles(params, int(seeds[0]))
        if goal is None:
            goal = (float(params.goal_x), float(params.goal_y), float(params.goal_radius))

    return BagRun(path=path, algorithm=alg, algorithm_source=source, params=params, table=table,
                  paths=paths, obstacles=obstacles, goal=goal, q_tables=q_tables,
                  q_table_headers=q_headers, n_robots=n_robots,
                  n_steps=int(steps["n"]) if steps is not None else 0,
                  train_episodes=train_eps, truncated=truncated, warnings=warnings)


def _decode_steps(blobs, warnings, path):
    """Step records as a matrix of their STEP_FIELDS columns.

    Current records carry 1-3 robots' ranges after the fields (``P.step_length``);
    older ones end after the pose (17 values) or before it (13, ``legacy``).  The
    width most records have wins; the others are counted as malformed.
    """
    if not blobs:
        return None
    n_full = len(P.STEP_FIELDS)
    best, groups = None, _decode_groups(blobs)
    for width in (*(P.step_length(k) for k in (3, 1, 2)), n_full, _LEGACY_STEP_LEN):
        keep, m = decode_float64_matrix(blobs, width, groups)
        if best is None or keep.sum() > best[1].sum():
            best = (width, keep, m)
    width, keep, m = best
    legacy = width == _LEGACY_STEP_LEN and bool(keep.any())
    if legacy:
        m = np.concatenate([m, np.full((m.shape[0], 4), np.nan)], axis=1)
    elif keep.any():
        m = np.ascontiguousarray(m[:, :n_full])
    else:
        m = np.zeros((0, n_full))
    bad = int((~keep).sum())
    if bad:
        warnings.append(f"{path}: {bad} step record(s) with a wrong length or undecodable, ignored")
    return {"n": m.shape[0], "legacy": legacy, "keep": keep, "m": m}


def _poses_from_box_pose(steps, pose_msgs, warnings, path):
    """Legacy step records without the pose: take it from box_pose of the same stamp."""
    m = steps["m"]
    stamps = {}
    for type_name, blob in pose_msgs:
        try:
            msg = deserialize(type_name or "geometry_msgs/msg/PoseStamped", blob)
        except Exception:  # noqa: BLE001
            continue
        s = P.stamp_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
        o, q = msg.pose.position, msg.pose.orientation
        stamps.setdefault(s, (o.x, o.y, q.z, q.w))
    missing = 0
    for k in range(m.shape[0]):
        s = P.stamp_ns(m[k, 0], m[k, 1])
        pose = stamps.get(s)
        if pose is None:
            missing += 1
        else:
            m[k, 13:17] = pose
    if missing:
        warnings.append(f"{path}: {missing} step record(s) without a box_pose of the same stamp")


def _decode_episodes(blobs, warnings, path) -> List[dict]:
    out, seen, bad, dup = [], set(), 0, 0
    for arr in decode_float64_arrays(blobs):
        if arr is None:
            bad += 1
            continue
        try:
            s = P.unpack(P.EPISODE_FIELDS, arr, "episode summary")
        except P.MessageError:
            bad += 1
            continue
        key = (s["trial"], s["episode"])
        if key in seen:
            dup += 1
            continue
        seen.add(key)
        out.append(s)
    if bad:
        warnings.append(f"{path}: {bad} malformed episode summary record(s) ignored")
    if dup:
        warnings.append(f"{path}: {dup} duplicate episode summary record(s) ignored")
    return out


def _infer_algorithm(n_robots, steps, q_tables, q_headers) -> Optional[str]:
    if n_robots == 1:
        return "single"
    if n_robots != 3:
        return None
    if steps is not None and steps["n"] and (steps["m"][:, _STEP_IDX["acting_robot"]] >= 0).any():
        return "cooperative"
    if len(q_tables) == 3:
        keys = {(h["trial"], h["episode"]) for h in q_headers.values()}
        if len(keys) == 1:
            tabs = list(q_tables.values())
            same = all(np.array_equal(tabs[0], t) for t in tabs[1:])
            return "shared" if same else "separate"
    return None


def _episode_groups(m: np.ndarray):
    """Rows of the non-'done' step records sorted by (trial, episode, step, tick), first of
    each duplicate (trial, episode, step) kept; and the start/end of each episode group."""
    live = m[:, _STEP_IDX["done"]] == 0
    idx = np.flatnonzero(live)
    if not idx.size:
        return idx, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    tr, ep, st, tk = (m[idx, _STEP_IDX[f]] for f in ("trial", "episode", "step", "tick"))
    order = np.lexsort((tk, st, ep, tr))
    idx = idx[order]
    tr, ep, st = tr[order], ep[order], st[order]
    dup = np.zeros(idx.size, dtype=bool)
    dup[1:] = (tr[1:] == tr[:-1]) & (ep[1:] == ep[:-1]) & (st[1:] == st[:-1])
    idx, tr, ep = idx[~dup], tr[~dup], ep[~dup]
    new = np.ones(idx.size, dtype=bool)
    new[1:] = (tr[1:] != tr[:-1]) | (ep[1:] != ep[:-1])
    starts = np.flatnonzero(new)
    ends = np.append(starts[1:], idx.size)
    return idx, starts, ends


def _paths(steps) -> Dict[Tuple[int, int], np.ndarray]:
    m = steps["m"]
    if not steps["n"]:
        return {}
    idx, starts, ends = _episode_groups(m)
    x, y = m[idx, _STEP_IDX["x"]], m[idx, _STEP_IDX["y"]]
    phi = 2.0 * np.arctan2(m[idx, _STEP_IDX["qz"]], m[idx, _STEP_IDX["qw"]])
    xyphi = np.column_stack([x, y, phi])
    tr, ep = m[idx, _STEP_IDX["trial"]], m[idx, _STEP_IDX["episode"]]
    return {(int(tr[a]), int(ep[a])): xyphi[a:b] for a, b in zip(starts, ends)}


def _episode_table(summaries, steps, alg, warnings, path) -> dict:
    rows = {(int(s["trial"]), int(s["episode"])): s for s in summaries}
    if steps is not None and steps["n"]:
        m = steps["m"]
        idx, starts, ends = _episode_groups(m)
        seeds = {int(s["trial"]): (s["layout_seed"], s["learning_seed"]) for s in summaries}
        spec = get_spec(alg) if alg in ALGORITHMS else None
        rebuilt = 0
        for a, b in zip(starts, ends):
            rec = m[idx[a:b]]
            key = (int(rec[0, _STEP_IDX["trial"]]), int(rec[0, _STEP_IDX["episode"]]))
            last = rec[-1]
            if key in rows or last[_STEP_IDX["episode_over"]] != 1 or rec[0, _STEP_IDX["step"]] != 0:
                continue
            it = int(last[_STEP_IDX["step"]])
            if rec.shape[0] != it + 1:
                continue                    # records missing: cannot rebuild exactly
            moves = rec[1:]
            ret = 0.0
            for r in moves[:, _STEP_IDX["reward"]].tolist():
                ret += r                    # the world's order of accumulation
            ls, lr = seeds.get(key[0], (-1, -1))
            rows[key] = {"trial": key[0], "episode": key[1], "phase": rec[0, _STEP_IDX["phase"]],
                         "iterations": it,
                         "rounds": rounds_of(it, spec.turn_taking, spec.n_robots) if spec else it,
                         "reached_goal": int(last[_STEP_IDX["reached_goal"]]), "return": ret,
                         "collisions": int(moves[:, _STEP_IDX["collided"]].sum()),
                         "layout_seed": ls, "learning_seed": lr}
            rebuilt += 1
        if rebuilt:
            warnings.append(f"{path}: {rebuilt} episode(s) without a summary record rebuilt "
                            "from the step records")
    if not rows:
        return _empty_table()
    keys = sorted(rows)
    col = lambda name: np.array([int(rows[k][name]) for k in keys], dtype=np.int64)
    phase = np.array(["eval" if int(rows[k]["phase"]) == P.PHASE_EVAL else "train" for k in keys],
                     dtype=object)
    return {
        "algorithm": np.array([alg] * len(keys), dtype=object),
        "trial": col("trial"), "layout_seed": col("layout_seed"),
        "learning_seed": col("learning_seed"), "episode": col("episode"), "phase": phase,
        "iterations": col("iterations"), "rounds": col("rounds"),
        "reached_goal": col("reached_goal"),
        "return": np.array([float(rows[k]["return"]) for k in keys], dtype=np.float64),
        "collisions": col("collisions"),
    }


def _scene(scene_msgs, steps, step_times, warnings, path):
    obstacles: Dict[int, np.ndarray] = {}
    goal = None
    if not scene_msgs:
        return obstacles, goal
    trial_of_step = steps["m"][:, _STEP_IDX["trial"]] if steps is not None and steps["n"] else None
    bad = 0
    for t_ns, type_name, blob in scene_msgs:
        try:
            msg = deserialize(type_name or "visualization_msgs/msg/MarkerArray", blob)
        except Exception:  # noqa: BLE001
            bad += 1
            continue
        obs = sorted((mk.id, mk.pose.position.x, mk.pose.position.y) for mk in msg.markers
                     if mk.id >= 10 and mk.action == 0)
        for mk in msg.markers:
            if mk.id == 1:
                goal = (float(mk.pose.position.x), float(mk.pose.position.y),
                        float(mk.scale.x) / 2.0)
        if trial_of_step is not None and len(step_times) == len(trial_of_step):
            k = int(np.searchsorted(step_times, t_ns, side="left"))
            trial = int(trial_of_step[min(k, len(trial_of_step) - 1)])
        else:
            trial = len(obstacles)
        obstacles[trial] = np.array([(x, y) for _i, x, y in obs], dtype=np.float64).reshape(-1, 2)
    if bad:
        warnings.append(f"{path}: {bad} undecodable scene message(s) ignored")
    return obstacles, goal
