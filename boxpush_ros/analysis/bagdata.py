"""A recorded team run (rosbag2 MCAP bag) as analysis data: episode table, paths, scene, Q-tables.

    from boxpush_ros.analysis.bagdata import load_bag
    run = load_bag("runs/ros/bags/cooperative")      # bag dir or bare .mcap
    run.table                  # same columns as results.read_episodes_csv
    run.paths[(0, 80)]         # (iterations+1, 3) x, y, phi of trial 0's episode 80
    run.obstacles[0], run.goal # trial 0's obstacle centres; (goal_x, goal_y, goal_radius)
    run.q_tables[1]            # robot 1's last Q-table snapshot, (8192, 6)
    run.trial_q_tables[(1, 4)] # robot 1's last snapshot in trial 4
    run.trials_per_tick        # K of a trial-batched team's records (1: one world per tick)

No matplotlib here.  The large arrays are decoded without per-element Python:
step records (Float64MultiArray, one per tick) whose CDR prefix (layout) is
byte-identical are parsed in one numpy pass; anything else goes through rclpy's
deserializer, and ``np.asarray(msg.data)`` (array.array -> numpy, a buffer copy).
Anything that is not a readable boxpush bag raises :class:`BagError` (a
ValueError) with one line naming the path.

The records are typed: the step records are a numpy structured array
(:class:`StepRecords`, one float64 field per ``protocol.STEP_FIELDS`` name: ``rec["x"]``)
and the episode summaries one of ``EPISODE_FIELDS`` (``EPISODE_DTYPE``), so columns are
named where they are used.  ``load_bag`` reads the bag (:class:`BagContent`), decodes,
then derives the table, paths, scene, Q-tables and algorithm, one function each.
"""

from __future__ import annotations

import json
import math
import os
import struct
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

from ..bag import BagError, BagReader, deserialize
from ..core.algorithms import get_spec
from ..core.params import ALGORITHMS, ModelParams
from ..core.schedule import EPISODE_MEASURES, iterations_of, rounds_of, takes_turns
from ..team import protocol as P
from ..team.cdr import float64_array_head, float64_array_layout, float64_array_padding
from ..util import one_line

__all__ = ["BagRun", "load_bag", "decode_float64_arrays", "decode_float64_matrix", "is_bag_path"]

FLOAT64_ARRAY = "std_msgs/msg/Float64MultiArray"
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
    q_tables: Dict[int, np.ndarray]        # robot -> (8192, 6) last snapshot (of the last trial)
    q_table_headers: Dict[int, dict]       # robot -> snapshot header (trial, episode, ...)
    n_robots: int
    n_steps: int                           # step records (rows: one per world and tick)
    train_episodes: Optional[int]
    truncated: bool = False
    warnings: List[str] = field(default_factory=list)
    # (robot, trial) -> that trial's last snapshot of the robot's table, and its header
    trial_q_tables: Dict[Tuple[int, int], np.ndarray] = field(default_factory=dict)
    trial_q_table_headers: Dict[Tuple[int, int], dict] = field(default_factory=dict)
    trials_per_tick: int = 1               # K: the "trials" dim of the step records' layout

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
    for idx, mat in fast:
        if mat.shape == (n, width) and not slow:      # every message, in order: no copy
            return np.ones(n, dtype=bool), mat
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


def params_from_custom(cd: dict, warnings: list, path: str) -> Optional[ModelParams]:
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


@dataclass
class BagContent:
    """The boxpush records of a bag, as read (still encoded)."""
    types: Dict[str, str]                    # topic -> type
    robots: Dict[int, set]                   # robot id -> its topic leaves
    custom: dict                             # the bag's custom_data
    step_blobs: List[bytes] = field(default_factory=list)
    step_times: List[int] = field(default_factory=list)
    episode_blobs: List[bytes] = field(default_factory=list)
    scene_msgs: List[Tuple[int, str, bytes]] = field(default_factory=list)  # (t, type, data)
    # (robot, trial) -> the last snapshot of that trial
    last_table: Dict[Tuple[int, int], bytes] = field(default_factory=dict)
    truncated: bool = False
    steps: Optional["StepRecords"] = None    # the step records, when decoded in bulk


@dataclass
class StepRecords:
    """The decodable step records, in log-time order: ``rec`` is a structured array with
    one float64 field per ``protocol.STEP_FIELDS`` name (``rec["trial"]``, ...)."""
    rec: np.ndarray
    times_ns: np.ndarray             # each record's log time
    legacy: bool                     # 13-value records: the pose comes from box_pose
    k: int = 1                       # rows per record (trial-batched: K worlds per tick)

    @property
    def n(self) -> int:
        return int(self.rec.shape[0])


STEP_DTYPE = np.dtype([(f, "<f8") for f in P.STEP_FIELDS])
EPISODE_DTYPE = np.dtype([(f, "<f8") for f in P.EPISODE_FIELDS])
_POSE = ("x", "y", "qz", "qw")


def _as_records(m: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """A (n, len(dtype.names)) float64 matrix as n records of ``dtype`` (no copy)."""
    return np.ascontiguousarray(m, dtype=np.float64).view(dtype).reshape(-1)


def _load(path: str) -> BagRun:
    with BagReader(path) as reader:
        warnings = list(reader.warnings)
        content = _read(reader, path)
        params = params_from_custom(content.custom, warnings, path)
        steps = content.steps if content.steps is not None else \
            _decode_steps(content.step_blobs, content.step_times, warnings, path)
        if steps is not None and steps.legacy and P.BOX_POSE_TOPIC in content.types:
            # step records without the pose (older layout): a second pass for box_pose
            pose_msgs = [(ty, d) for _t, ty, d, _ns in reader.messages([P.BOX_POSE_TOPIC])]
            _poses_from_box_pose(steps, pose_msgs, warnings, path)
    summaries = _decode_episodes(content.episode_blobs, warnings, path)
    if not summaries.size and (steps is None or steps.n == 0):
        raise BagError(f"{path}: bag has boxpush topics but no readable step or episode records")
    trial_tables, trial_headers = _q_tables(content.last_table, warnings, path)
    q_tables, q_headers = {}, {}
    for (robot, _trial), table in sorted(trial_tables.items()):    # the last trial's
        q_tables[robot], q_headers[robot] = table, trial_headers[(robot, _trial)]
    n_robots = len(content.robots) if content.robots else (len(q_tables) or 0)
    alg, source = _algorithm(content.custom, n_robots, steps, q_tables, q_headers, warnings, path)
    # episode table: the summaries, and completed episodes without one from the steps
    # the episodes' step rows, sorted once for the table and the paths
    groups = _episode_groups(steps.rec) if steps is not None and steps.n else None
    table = _episode_table(summaries, steps, alg, warnings, path, params, groups)
    train_eps = params.episodes if params is not None else None
    if train_eps is None and len(table["phase"]):
        ev = table["episode"][table["phase"] == "eval"]
        if ev.size:
            train_eps = int(ev.min())
    paths = _paths(steps, groups) if steps is not None else {}
    obstacles, goal = _scene(content.scene_msgs, steps, warnings, path)
    if params is not None:
        _scene_from_params(params, table, paths, obstacles)
        if goal is None:
            goal = (float(params.goal_x), float(params.goal_y), float(params.goal_radius))
    return BagRun(path=path, algorithm=alg, algorithm_source=source, params=params, table=table,
                  paths=paths, obstacles=obstacles, goal=goal, q_tables=q_tables,
                  q_table_headers=q_headers, n_robots=n_robots,
                  n_steps=steps.n if steps is not None else 0,
                  train_episodes=train_eps, truncated=content.truncated, warnings=warnings,
                  trial_q_tables=trial_tables, trial_q_table_headers=trial_headers,
                  trials_per_tick=steps.k if steps is not None else 1)


def _read(reader: BagReader, path: str) -> BagContent:
    """Check that ``reader`` holds a boxpush bag and collect its records in one pass."""
    types = reader.topic_types
    robots = _robot_ids(types)
    table_topics = {P.robot_topic(robot, "q_table"): robot for robot, leaves in robots.items()
                    if "q_table" in leaves}
    if P.STEP_TOPIC not in types and P.EPISODE_TOPIC not in types:
        raise BagError(f"{path}: not a boxpush bag (no {P.STEP_TOPIC} or {P.EPISODE_TOPIC} "
                       f"topic; topics: {', '.join(sorted(types)) or 'none'})")
    for name in (P.STEP_TOPIC, P.EPISODE_TOPIC, *table_topics):
        if types.get(name) not in ("", FLOAT64_ARRAY):
            raise BagError(f"{path}: topic {name} has type {types[name]}, expected {FLOAT64_ARRAY}")
    c = BagContent(types, robots, reader.custom_data, truncated=reader.truncated)
    topics = [P.STEP_TOPIC, P.EPISODE_TOPIC, P.SCENE_TOPIC, *table_topics]
    blocks = reader.message_blocks(topics)
    if blocks is not None:
        # chunk by chunk: the step records decoded in bulk, the few others as bytes
        counts = {t.name: t.count for t in reader.topics}
        gather, others = _StepGather(counts.get(P.STEP_TOPIC, 0)), []
        for n, b in blocks:
            is_step = b.cid == 0
            if is_step.any():
                gather.add(n, b, is_step)
            for i in np.flatnonzero(~is_step).tolist():
                others.append((int(b.time[i]), n, b.chunk_offset, int(b.rec[i]),
                               topics[int(b.cid[i])], b.buf[b.start[i]:b.start[i] + b.length[i]]))
        others.sort(key=lambda m: m[:4])            # log-time order, as messages() gives
        c.steps = gather.records()
        if c.steps is None and gather.n:            # not one layout: message by message
            for m in reader.messages([P.STEP_TOPIC]):
                c.step_blobs.append(m.data)
                c.step_times.append(m.log_time_ns)
        messages = ((topic, types.get(topic, ""), data, t_ns)
                    for t_ns, _n, _c, _r, topic, data in others)
    else:
        messages = reader.messages(topics)
    for topic, type_name, data, t_ns in messages:
        if topic == P.STEP_TOPIC:
            c.step_blobs.append(data)
            c.step_times.append(t_ns)
        elif topic == P.EPISODE_TOPIC:
            c.episode_blobs.append(data)
        elif topic == P.SCENE_TOPIC:
            c.scene_msgs.append((t_ns, type_name, data))
        else:
            head = float64_array_head(data, len(P.SNAPSHOT_HEADER))
            trial = head[0] if head and math.isfinite(head[0]) else -1
            c.last_table[(table_topics[topic], int(trial))] = data
    return c


class _StepGather:
    """The step records of a bag's chunks (:meth:`BagReader.message_blocks`), decoded in
    bulk when they all have the first record's length and layout (byte for byte, less
    the serializer's unset padding): per chunk one numpy gather of the STEP_FIELDS of
    the K rows of every record, no per-record Python.  ``records()`` is None when some
    record differs (the caller then decodes message by message: :func:`_decode_steps`)."""

    def __init__(self, capacity: int = 0):
        self.n = self.filled = 0
        self.ok = True
        self.capacity = capacity     # the records expected (the bag's count)
        self.parts = []              # (values (m, k * n_fields), times, file, chunk, rec)

    def _first(self, blob: bytes) -> None:
        lay = float64_array_layout(blob)
        self.k = trials_per_record(blob)
        if lay is None or lay[2] % self.k or lay[2] == _LEGACY_STEP_LEN \
                or lay[2] not in _step_widths(self.k):
            self.ok = False
            return
        self.length = len(blob)
        self.prefix, self.data_at, count = lay
        significant = np.ones(self.prefix, dtype=bool)
        for a, b in float64_array_padding(blob):
            significant[a:b] = False
        self.sig = np.flatnonzero(significant)
        self.ref = np.frombuffer(blob, dtype=np.uint8)[self.sig]
        self.row = count // self.k
        self.vals = np.empty((self.capacity, self.k * len(P.STEP_FIELDS)))
        self.keys = [np.empty(self.capacity, dtype=np.int64) for _ in range(4)]

    def add(self, file_no: int, b, mask: np.ndarray) -> None:
        start, length = b.start[mask], b.length[mask]
        if not self.n:
            s0 = int(start[0])
            self._first(b.buf[s0:s0 + int(length[0])])
        self.n += int(start.size)
        if not self.ok:
            return
        if not (length == self.length).all():
            self.ok = False
            return
        size, buf = self.length, b.buf
        # the chunk's step records side by side (one memcpy each), then numpy views
        raw = np.frombuffer(b"".join([buf[s:s + size] for s in start.tolist()]),
                            dtype=np.uint8).reshape(start.size, size)
        if not (raw[:, self.sig] == self.ref).all():
            self.ok = False
            return
        k, row, n_full = self.k, self.row, len(P.STEP_FIELDS)
        vals = raw[:, self.data_at:self.data_at + 8 * k * row].view("<f8")
        # straight into the matrix of the expected count (the bag's index), else a part
        at, n = self.filled, start.size
        keys = (b.time[mask], file_no, b.chunk_offset, b.rec[mask])
        if self.parts or at + n > self.capacity:
            if not self.parts and at:
                self.parts.append(tuple(a[:at] for a in (self.vals, *self.keys)))
            out = np.empty((n, k * n_full))
            self.parts.append((out, keys[0], np.full(n, file_no), np.full(n, b.chunk_offset),
                               keys[3]))
        else:
            out = self.vals[at:at + n]
            for a, v in zip(self.keys, keys):
                a[at:at + n] = v
        out.reshape(n, k, n_full)[...] = vals.reshape(n, k, row)[:, :, :n_full]
        self.filled = at + n

    def records(self) -> Optional["StepRecords"]:
        if not self.ok or not self.n:
            return None
        if self.parts:
            vals, times, files, chunks, recs = (np.concatenate(a) for a in zip(*self.parts))
        else:
            vals = self.vals[:self.filled]
            times, files, chunks, recs = (a[:self.filled] for a in self.keys)
        order = np.lexsort((recs, chunks, files, times))   # log-time order, as messages()
        if not (order == np.arange(order.size)).all():
            vals, times = vals[order], times[order]
        m = vals.reshape(vals.shape[0] * self.k, len(P.STEP_FIELDS))
        return StepRecords(_as_records(m, STEP_DTYPE), np.repeat(times, self.k), False, self.k)


def _q_tables(last_table: Dict[Tuple[int, int], bytes], warnings, path):
    """(robot, trial) -> the last Q-table snapshot's table, and -> the snapshot header."""
    q_tables, q_headers = {}, {}
    for (robot, trial), blob in sorted(last_table.items()):
        arr = decode_float64_arrays([blob])[0]
        if arr is None:
            warnings.append(f"{path}: robot {robot}'s last Q-table snapshot is undecodable")
            continue
        try:
            header, tables = P.unpack_snapshot(arr)
        except P.MessageError as e:
            warnings.append(f"{path}: robot {robot}'s last Q-table snapshot dropped ({e})")
            continue
        q_tables[(robot, trial)] = tables[0]
        q_headers[(robot, trial)] = header
    return q_tables, q_headers


def _algorithm(custom, n_robots, steps, q_tables, q_headers, warnings, path):
    """(algorithm, where it came from): custom_data, else inferred, else the directory."""
    alg = str(custom.get("algorithm", "")).strip()
    if alg in ALGORITHMS:
        return alg, "custom_data"
    if alg:
        warnings.append(f"{path}: custom_data algorithm {alg!r} unknown; inferring")
    alg, source = _infer_algorithm(n_robots, steps, q_tables, q_headers), "inferred"
    hint = _dir_hint(path)
    if alg is None:
        return (hint, "directory") if hint else ("unknown", "unknown")
    if hint and hint != alg and alg in ("separate", "shared") and hint in ("separate", "shared"):
        return hint, "directory"
    return alg, source


def _scene_from_params(params, table, paths, obstacles) -> None:
    """Obstacles of the trials without a scene message, regenerated from their layout seed."""
    for t in sorted(set(table["trial"].tolist()) | {t for t, _ in paths}):
        if t not in obstacles:
            seeds = table["layout_seed"][table["trial"] == t]
            if seeds.size:
                from ..core.world import generate_obstacles

                obstacles[t] = generate_obstacles(params, int(seeds[0]))


def _step_widths(k: int = 1):
    """The step record lengths, most likely first: 3, 1, 2 robots' ranges (K rows of
    them in a trial-batched record, each with the robots' actions after the ranges),
    then the older layouts (batched rows without the actions; 17 values: no ranges;
    13: no pose either)."""
    if k > 1:
        return (*(k * P.batched_step_row(n, k) for n in (3, 1, 2)),
                *(k * P.step_length(n) for n in (3, 1, 2)))
    return (*(P.step_length(n) for n in (3, 1, 2)), len(P.STEP_FIELDS), _LEGACY_STEP_LEN)


def _best_width(blobs, groups, k: int = 1):
    """(width, keep mask, matrix) of the step record length most records have."""
    best = None
    for width in _step_widths(k):
        keep, m = decode_float64_matrix(blobs, width, groups)
        if best is None or keep.sum() > best[1].sum():
            best = (width, keep, m)
    return best


def trials_per_record(blob: bytes) -> int:
    """K of a step record: its layout's "trials" dim (team.protocol.batch_size), else 1."""
    try:
        dims = deserialize(FLOAT64_ARRAY, blob).layout.dim
    except Exception:  # noqa: BLE001 - undecodable: counted with the step records
        return 1
    return P.batch_size([(d.label, d.size, d.stride) for d in dims])


def _decode_steps(blobs, times, warnings, path) -> Optional[StepRecords]:
    """Step records with their STEP_FIELDS columns, the width most records have; the
    others are counted as malformed.  A trial-batched record (K rows) gives K rows, each
    with its own trial, episode, step and tick, at the record's log time."""
    if not blobs:
        return None
    n_full = len(P.STEP_FIELDS)
    k = trials_per_record(blobs[0])
    width, keep, m = _best_width(blobs, _decode_groups(blobs), k)
    legacy = width == _LEGACY_STEP_LEN and bool(keep.any())
    if legacy:
        m = np.concatenate([m, np.full((m.shape[0], len(_POSE)), np.nan)], axis=1)
    elif keep.any():
        m = m.reshape(m.shape[0] * k, width // k)[:, :n_full]
    else:
        m = np.zeros((0, n_full))
    bad = int((~keep).sum())
    if bad:
        warnings.append(f"{path}: {bad} step record(s) with a wrong length or undecodable, ignored")
    return StepRecords(_as_records(m, STEP_DTYPE),
                       np.repeat(np.asarray(times, dtype=np.int64)[keep], k), legacy, k)


def _poses_from_box_pose(steps: StepRecords, pose_msgs, warnings, path):
    """Legacy step records without the pose: take it from box_pose of the same stamp."""
    rec = steps.rec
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
    for k in range(steps.n):
        pose = stamps.get(P.stamp_ns(rec["stamp_sec"][k], rec["stamp_nanosec"][k]))
        if pose is None:
            missing += 1
            continue
        for name, v in zip(_POSE, pose):
            rec[name][k] = v
    if missing:
        warnings.append(f"{path}: {missing} step record(s) without a box_pose of the same stamp")


def _decode_episodes(blobs, warnings, path) -> np.ndarray:
    """The valid episode summaries (EPISODE_DTYPE records), the last of each (trial,
    episode): an episode replayed after a restart (msg_docs/recovery.md) counts once."""
    seen, bad, dup = {}, 0, 0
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
            dup += 1    # an episode replayed after a restart: the last version counts
        seen[key] = tuple(s[f] for f in P.EPISODE_FIELDS)
    if bad:
        warnings.append(f"{path}: {bad} malformed episode summary record(s) ignored")
    if dup:
        warnings.append(f"{path}: {dup} episode summary record(s) superseded by a later "
                        "version of the same episode (a replay after a restart, or a copy)")
    return np.array(list(seen.values()), dtype=EPISODE_DTYPE)


def _infer_algorithm(n_robots, steps, q_tables, q_headers) -> Optional[str]:
    if n_robots == 1:
        return "single"
    if n_robots != 3:
        return None
    if steps is not None and steps.n and (steps.rec["acting_robot"] >= 0).any():
        return "cooperative"
    if len(q_tables) == 3:
        keys = {(h["trial"], h["episode"]) for h in q_headers.values()}
        if len(keys) == 1:
            tabs = list(q_tables.values())
            same = all(np.array_equal(tabs[0], t) for t in tabs[1:])
            return "shared" if same else "separate"
    return None


def _episode_groups(rec: np.ndarray):
    """Rows of the non-'done' step records sorted by (trial, episode, step, tick), first of
    each duplicate (trial, episode, step) kept; and the start/end of each episode group.

    An episode replayed after a restart (msg_docs/recovery.md) has several attempts, each
    starting with a step-0 record at a later tick: only the last attempt is kept."""
    idx = np.flatnonzero(rec["done"] == 0)
    if not idx.size:
        return idx, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    live = {f: rec[f][idx] for f in ("trial", "episode", "step", "tick")}
    keys, inverse = np.unique(np.column_stack([live["trial"], live["episode"]]), axis=0,
                              return_inverse=True) if not _small_ints(live) else \
        np.unique(_pair_key(live), return_inverse=True)
    inverse = inverse.ravel()
    last_start = np.full(len(keys), -np.inf)
    first = live["step"] == 0
    np.maximum.at(last_start, inverse[first], live["tick"][first])
    keep = live["tick"] >= last_start[inverse]
    idx, inverse = idx[keep], inverse[keep]
    live = {f: v[keep] for f, v in live.items()}
    # sorted by (trial, episode, step, tick): a stable sort by (trial, episode) is that
    # order when each episode's rows already come in (step, tick) order (log order does)
    order = np.argsort(inverse, kind="stable")
    st, tk, inv = live["step"][order], live["tick"][order], inverse[order]
    same = inv[1:] == inv[:-1]
    if not np.all(~same | (st[1:] > st[:-1]) | ((st[1:] == st[:-1]) & (tk[1:] >= tk[:-1]))):
        order = np.lexsort((live["tick"], live["step"], live["episode"], live["trial"]))
    idx = idx[order]
    tr, ep, st = live["trial"][order], live["episode"][order], live["step"][order]
    dup = np.zeros(idx.size, dtype=bool)
    dup[1:] = (tr[1:] == tr[:-1]) & (ep[1:] == ep[:-1]) & (st[1:] == st[:-1])
    idx, tr, ep = idx[~dup], tr[~dup], ep[~dup]
    new = np.ones(idx.size, dtype=bool)
    new[1:] = (tr[1:] != tr[:-1]) | (ep[1:] != ep[:-1])
    starts = np.flatnonzero(new)
    ends = np.append(starts[1:], idx.size)
    return idx, starts, ends


def _small_ints(live: dict) -> bool:
    """Trials and episodes are non-negative integers that fit one int64 key together."""
    t, e = live["trial"], live["episode"]
    return bool(t.size and t.min() >= 0 and e.min() >= 0 and t.max() < 2 ** 31
                and e.max() < 2 ** 31 and np.all(t == np.floor(t)) and np.all(e == np.floor(e)))


def _pair_key(live: dict) -> np.ndarray:
    """One int64 per (trial, episode), ordered as the pairs."""
    return live["trial"].astype(np.int64) * 2 ** 31 + live["episode"].astype(np.int64)


def _paths(steps: StepRecords, groups=None) -> Dict[Tuple[int, int], np.ndarray]:
    if not steps.n:
        return {}
    idx, starts, ends = groups if groups is not None else _episode_groups(steps.rec)
    rec = steps.rec
    xyphi = np.empty((idx.size, 3))
    xyphi[:, 0], xyphi[:, 1] = rec["x"][idx], rec["y"][idx]
    xyphi[:, 2] = 2.0 * np.arctan2(rec["qz"][idx], rec["qw"][idx])
    first = idx[starts]
    keys = zip(rec["trial"][first].astype(np.int64).tolist(),
               rec["episode"][first].astype(np.int64).tolist())
    return {key: xyphi[a:b] for key, a, b in zip(keys, starts.tolist(), ends.tolist())}


def _rebuilt_summary(rec: np.ndarray, spec, seeds, per_round=False, turns=False):
    """The summary of one episode's step records (``rec``, in step order), or None when
    the episode is incomplete or records are missing."""
    first, last = rec[0], rec[-1]
    if last["episode_over"] != 1 or first["step"] != 0:
        return None
    it = int(last["step"])
    if rec.shape[0] != it + 1:
        return None                         # records missing: cannot rebuild exactly
    moves = rec[1:]
    ret = 0.0
    for r in moves["reward"].tolist():
        ret += r                            # the world's order of accumulation
    trial = int(first["trial"])
    ls, lr = seeds.get(trial, (-1, -1))
    values = {"trial": trial, "episode": int(first["episode"]), "phase": first["phase"],
              "iterations": iterations_of(it, turns, spec.n_robots, per_round) if spec else it,
              "rounds": rounds_of(it, turns, spec.n_robots) if spec else it,
              "reached_goal": int(last["reached_goal"]), "return": ret,
              "collisions": int(moves["collided"].sum()), "layout_seed": ls,
              "learning_seed": lr}
    return tuple(values[f] for f in P.EPISODE_FIELDS)


def _episode_table(summaries: np.ndarray, steps, alg, warnings, path, params=None,
                   groups=None) -> dict:
    rows = {(int(s["trial"]), int(s["episode"])): tuple(s) for s in summaries}
    if steps is not None and steps.n:
        idx, starts, ends = groups if groups is not None else _episode_groups(steps.rec)
        seeds = {int(s["trial"]): (s["layout_seed"], s["learning_seed"]) for s in summaries}
        spec = get_spec(alg) if alg in ALGORITHMS else None
        rebuilt = 0
        first = idx[starts]
        keys = zip(steps.rec["trial"][first].astype(np.int64).tolist(),
                   steps.rec["episode"][first].astype(np.int64).tolist())
        for key, a, b in zip(keys, starts.tolist(), ends.tolist()):
            if key in rows:
                continue
            rec = steps.rec[idx[a:b]]
            s = _rebuilt_summary(rec, spec, seeds,
                                 params is not None and params.iteration_unit == "round",
                                 takes_turns(spec, params) if spec else False)
            if s is not None:
                rows[key] = s
                rebuilt += 1
        if rebuilt:
            warnings.append(f"{path}: {rebuilt} episode(s) without a summary record rebuilt "
                            "from the step records")
    if not rows:
        return _empty_table()
    t = np.array([rows[k] for k in sorted(rows)], dtype=EPISODE_DTYPE)
    table = {"algorithm": np.array([alg] * t.size, dtype=object)}
    for c in ("trial", "layout_seed", "learning_seed", "episode"):
        table[c] = t[c].astype(np.int64)
    table["phase"] = np.where(t["phase"].astype(np.int64) == P.PHASE_EVAL, "eval",
                              "train").astype(object)
    for c in P.EPISODE_FIELDS:
        if c not in table:
            table[c] = t[c].astype(np.float64 if c == "return" else np.int64)
    return {c: table[c] for c in ("algorithm", "trial", "layout_seed", "learning_seed",
                                  "episode", "phase", *EPISODE_MEASURES)}


def _scene(scene_msgs, steps, warnings, path):
    obstacles: Dict[int, np.ndarray] = {}
    goal = None
    if not scene_msgs:
        return obstacles, goal
    trial_of_step = steps.rec["trial"] if steps is not None and steps.n else None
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
        if trial_of_step is not None:
            k = int(np.searchsorted(steps.times_ns, t_ns, side="left"))
            trial = int(trial_of_step[min(k, len(trial_of_step) - 1)])
        else:
            trial = len(obstacles)
        obstacles[trial] = np.array([(x, y) for _i, x, y in obs], dtype=np.float64).reshape(-1, 2)
    if bad:
        warnings.append(f"{path}: {bad} undecodable scene message(s) ignored")
    return obstacles, goal
