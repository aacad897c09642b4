"""The boxpush topic contract, without rclpy: names, field layouts, packing.

msg_docs/ describes the same contract for people; this module is its single source
in code.  Messages that have no meaningful standard type are ``Float64MultiArray``
whose ``data`` fields are listed here (and named in ``layout.dim[0].label``).
Every per-step message identifies its step by the world's simulated-time stamp
(``stamp_ns``), which also appears as fields of the step message.
"""

from __future__ import annotations

import math
import secrets

import numpy as np

from ..core.schedule import EPISODE_MEASURES
from ..core.state import N_SECTORS, N_STATES
from ..core.world import N_ACTIONS

NAMESPACE = "/boxpush"
CLOCK_TOPIC = "/clock"
SCENE_TOPIC = f"{NAMESPACE}/scene"              # visualization_msgs/MarkerArray
BOX_POSE_TOPIC = f"{NAMESPACE}/box_pose"        # geometry_msgs/PoseStamped
STEP_TOPIC = f"{NAMESPACE}/step"                # std_msgs/Float64MultiArray (STEP_FIELDS)
EPISODE_TOPIC = f"{NAMESPACE}/episode"          # std_msgs/Float64MultiArray (EPISODE_FIELDS)
STATUS_TOPIC = f"{NAMESPACE}/status"            # std_msgs/String: JSON, dropped-message counts
WORLD_FRAME = "world"
BOX_FRAME = "box"                               # the box, at its pose in world
TF_TOPIC = "/tf"    # tf2_msgs/msg/TFMessage in bags, foxglove.FrameTransforms live (team/frames.py)


def resend_window(n_robots: int) -> int:
    """How many of its last messages a waiting participant sends again (msg_docs/
    recovery.md, "Stalls"): the world its last step records, a learner its last
    commands and deltas.  2N + 2 covers the ticks a learner can be behind the world
    (the world waits at the next turn of a learner that lost a record, at most N ticks
    and an episode boundary's two on)."""
    return 2 * n_robots + 2


def robot_topic(robot_id: int, leaf: str) -> str:
    """Per-robot topics: scan (LaserScan), cmd (TwistStamped), q_delta, q_table, ready,
    progress (the learner's identity and position), restore (the world hands a restarted
    learner its episode-start snapshot)."""
    return f"{NAMESPACE}/robot_{robot_id}/{leaf}"


def robot_frame(robot_id: int) -> str:
    return f"robot_{robot_id}"


def parse_robot_frame(frame: str):
    """Robot id named by a frame 'robot_<i>', or None."""
    if not frame.startswith("robot_"):
        return None
    try:
        return int(frame[6:])
    except ValueError:
        return None


# The step record repeats the box pose (as on box_pose) and, after its fields, every
# robot's sector ranges (as on its scan), so that a learner needs one message per
# step, not three: across processes each delivery costs ~0.1 ms.
STEP_FIELDS = ("stamp_sec", "stamp_nanosec", "tick", "trial", "episode", "step", "phase",
               "acting_robot", "reward", "collided", "reached_goal", "episode_over", "done",
               "x", "y", "qz", "qw")
RANGES_LABEL = "sector_ranges"  # layout.dim[1] of a step record: n_robots x N_SECTORS
# The last dim of a trial-batched step record's rows (K > 1): each robot's action in the
# move that led to the row's record, NO_ACTION where it did not act (or the row is idle,
# or at an episode's first record).  A batched shared replica takes every robot's
# transition from the records alone (step_protocol.md section 11).
ACTIONS_LABEL = "actions"
DELTA_FIELDS = ("stamp_sec", "stamp_nanosec", "trial", "episode", "step", "robot", "state",
                "action", "next_state", "reward", "terminal", "value", "sender")
# A learner's progress (latched, msg_docs/recovery.md): its identity, the episode whose
# start it can return to, and the tick of that episode's first observation (-1: none yet).
PROGRESS_FIELDS = ("identity", "trial", "episode", "tick")
EPISODE_FIELDS = ("trial", "episode", "phase") + EPISODE_MEASURES + ("layout_seed",
                                                                     "learning_seed")
SNAPSHOT_HEADER = ("trial", "episode", "robot", "decisions", "n_tables")
ALL_ROBOTS = -1     # acting_robot when every robot acts (joint move)
NO_ROBOT = -2       # acting_robot when nobody acts (episode over, done)
PHASE_TRAIN, PHASE_EVAL = 0, 1


# Identities are random integers below 2**52 (exact in a float64 field) and never 0.
IDENTITY_LIMIT = 2 ** 52


def new_identity() -> int:
    """A learner's identity for one process lifetime: announced on its ``progress``
    topic and carried by each of its commands (``twist.linear.z``) and deltas
    (``sender``), so that nobody else's messages are taken for its own."""
    return 1 + secrets.randbelow(IDENTITY_LIMIT - 1)


def valid_identity(value: float) -> bool:
    return math.isfinite(value) and value == int(value) and 0 < value < IDENTITY_LIMIT


class MessageError(ValueError):
    """A message that breaks the contract; the receiver drops and counts it."""


def stamp_ns(sec: int, nanosec: int) -> int:
    return int(sec) * 1_000_000_000 + int(nanosec)


def split_stamp(ns: int):
    return divmod(int(ns), 1_000_000_000)


def pack(fields, values: dict) -> list:
    return [float(values[f]) for f in fields]


def unpack(fields, data, what: str) -> dict:
    """Field dict of a flat record; MessageError on a wrong length or NaN."""
    if len(data) != len(fields):
        raise MessageError(f"{what}: expected {len(fields)} values, got {len(data)}")
    out = dict(zip(fields, map(float, data)))
    if all(map(math.isfinite, out.values())):
        return out
    # 'value' may be NaN (a shared replica's delta); nothing may be infinite.
    bad = [f for f, v in out.items() if not math.isfinite(v) and not (f == "value" and math.isnan(v))]
    if bad:
        raise MessageError(f"{what}: NaN or inf in {', '.join(bad)}")
    return out


def step_length(n_robots: int) -> int:
    """Values in a step record: the fields, then N_SECTORS ranges per robot."""
    return len(STEP_FIELDS) + n_robots * N_SECTORS


def step_layout(n_robots: int, actions: bool = False) -> list:
    """layout.dim of a step record, (label, size, stride): the fields, then the ranges
    (and with ``actions`` the robots' actions: a trial-batched row's)."""
    n_fields = len(STEP_FIELDS)
    dims = [(",".join(STEP_FIELDS), n_fields, n_fields), (RANGES_LABEL, n_robots, N_SECTORS)]
    return dims + [(ACTIONS_LABEL, n_robots, 1)] if actions else dims


# layout.dim of a Q-delta record
DELTA_LAYOUT = [(",".join(DELTA_FIELDS), len(DELTA_FIELDS), len(DELTA_FIELDS))]


# --- trial batching (msg_docs/step_protocol.md, "Trial-batched lockstep") ---------------
# A team may step K independent worlds (trials) per tick.  A trial-batched record is K
# rows of the single-trial record, and its layout says so: layout.dim[0] is
# ("trials", K, K * row length), followed by the single-trial record's dims.  K = 1 is
# exactly today's records (no "trials" dim), so a reader tells the two apart by dim[0].
TRIALS_LABEL = "trials"
# a batched command: one row per trial; action NO_ACTION where the robot does not act
BATCH_COMMAND_FIELDS = ("stamp_sec", "stamp_nanosec", "trial", "action")
NO_ACTION = -1
# which Q-table snapshots a recording batched world writes (its record_tables parameter):
# every trial's at each of its episode ends, each trial's final one, or none
RECORD_TABLES = ("all", "last", "none")


def batched_layout(layout, k: int) -> list:
    """layout.dim of K rows of a record whose single-trial layout is ``layout``."""
    if k == 1:
        return list(layout)
    return [(TRIALS_LABEL, k, k * record_length(layout)), *layout]


def batched_step_layout(n_robots: int, k: int) -> list:
    """layout.dim of a trial-batched step record of K rows: K > 1 rows carry the robots'
    actions after their ranges; K = 1 is exactly the single-trial record."""
    return batched_layout(step_layout(n_robots, actions=k > 1), k)


def batched_step_row(n_robots: int, k: int) -> int:
    """Values in one row of a trial-batched step record of K rows."""
    return step_length(n_robots) + (n_robots if k > 1 else 0)


def record_length(layout) -> int:
    """Values in one row of a record with single-trial ``layout``: the fields (dim[0]),
    then each further dim's blocks (a step record's n_robots x 8 ranges)."""
    return layout[0][1] + sum(size * stride for _label, size, stride in layout[1:])


def batch_size(layout) -> int:
    """K of a record's layout.dim (label, size, stride): 1 without a "trials" dim."""
    return layout[0][1] if layout and layout[0][0] == TRIALS_LABEL else 1


BATCH_COMMAND_LAYOUT = [(",".join(BATCH_COMMAND_FIELDS), len(BATCH_COMMAND_FIELDS),
                         len(BATCH_COMMAND_FIELDS))]


def batch_rows(data, k: int, row_length: int, what: str) -> list:
    """The K rows of a trial-batched record; MessageError on a wrong length."""
    if len(data) != k * row_length:
        raise MessageError(f"{what}: expected {k} rows of {row_length} values, got {len(data)}")
    return [data[j * row_length:(j + 1) * row_length] for j in range(k)]


def pack_step(values: dict, ranges) -> list:
    """A step record's data: STEP_FIELDS, then the (n_robots, 8) ranges robot-major."""
    return pack(STEP_FIELDS, values) + [float(v) for v in np.ravel(ranges)]


def unpack_step(data, n_robots: int, robot: int):
    """(field dict, robot's 8 ranges) of a step record; MessageError when malformed."""
    if len(data) != step_length(n_robots):
        raise MessageError(f"step: expected {step_length(n_robots)} values ({len(STEP_FIELDS)} "
                           f"fields + {n_robots} x {N_SECTORS} ranges), got {len(data)}")
    n = len(STEP_FIELDS)
    fields = unpack(STEP_FIELDS, data[:n], "step")
    first = n + robot * N_SECTORS
    return fields, validate_scan(data[first:first + N_SECTORS])


def episode_start(step: dict) -> bool:
    """Whether a step record (STEP_FIELDS values) is an episode's first observation:
    where a (re)started learner can begin, and where a replay begins (recovery.md)."""
    return not step["done"] and not step["episode_over"] and step["step"] == 0


def as_int(values: dict, name: str) -> int:
    v = values[name]
    if not math.isfinite(v) or v != int(v):
        raise MessageError(f"field '{name}' must be an integer, got {v}")
    return int(v)


def snapshot_layout(n_tables: int) -> list:
    """layout.dim of a Q-table snapshot of ``n_tables`` tables (data_offset: the
    SNAPSHOT_HEADER values before them)."""
    size = N_STATES * N_ACTIONS
    return [("tables", n_tables, n_tables * size), ("states", N_STATES, size),
            ("actions", N_ACTIONS, N_ACTIONS)]


def pack_snapshot(q_tables: np.ndarray, header: dict) -> list:
    """Header values (data_offset of them) followed by the tables, row-major."""
    head = np.array(pack(SNAPSHOT_HEADER, header))
    return np.concatenate([head, np.asarray(q_tables, dtype=np.float64).ravel()])


def unpack_snapshot(data, expected_tables: int | None = None):
    """(header dict, tables (n, 8192, 6)) of a snapshot; MessageError when malformed."""
    data = np.asarray(data, dtype=np.float64)
    n_head = len(SNAPSHOT_HEADER)
    if data.size < n_head:
        raise MessageError(f"Q-table snapshot too short ({data.size} values)")
    header = dict(zip(SNAPSHOT_HEADER, data[:n_head].tolist()))
    n_tables = header["n_tables"]
    if not math.isfinite(n_tables) or n_tables < 1 or n_tables != int(n_tables):
        raise MessageError(f"Q-table snapshot: bad n_tables {n_tables}")
    n_tables = int(n_tables)
    if expected_tables is not None and n_tables != expected_tables:
        raise MessageError(f"Q-table snapshot has {n_tables} tables, expected {expected_tables}")
    size = n_tables * N_STATES * N_ACTIONS
    if data.size != n_head + size:
        raise MessageError(f"Q-table snapshot has {data.size - n_head} values, expected {size} "
                           f"({n_tables} x {N_STATES} x {N_ACTIONS})")
    tables = data[n_head:].reshape(n_tables, N_STATES, N_ACTIONS)
    if not np.isfinite(tables).all():
        raise MessageError("Q-table snapshot contains NaN or inf")
    return header, tables


def validate_scan(ranges) -> list:
    """8 sector ranges, each >= 0 (+inf = empty sector); MessageError otherwise."""
    r = [float(v) for v in ranges]
    if len(r) != N_SECTORS:
        raise MessageError(f"ranges: expected {N_SECTORS}, got {len(r)}")
    if any(not v >= 0.0 for v in r):   # NaN fails the comparison too
        raise MessageError("ranges: NaN or negative range")
    return r


# name -> (type, QoS profile name in nodes/qos.py) of every boxpush topic of a team.
def team_topics(n_robots: int) -> dict:
    topics = {
        CLOCK_TOPIC: ("rosgraph_msgs/msg/Clock", "CLOCK_QOS"),
        SCENE_TOPIC: ("visualization_msgs/msg/MarkerArray", "LATCHED_QOS"),
        BOX_POSE_TOPIC: ("geometry_msgs/msg/PoseStamped", "STEP_QOS"),
        STEP_TOPIC: ("std_msgs/msg/Float64MultiArray", "STEP_QOS"),
        EPISODE_TOPIC: ("std_msgs/msg/Float64MultiArray", "EPISODE_QOS"),
    }
    for i in range(n_robots):
        topics[robot_topic(i, "scan")] = ("sensor_msgs/msg/LaserScan", "STEP_QOS")
        topics[robot_topic(i, "cmd")] = ("geometry_msgs/msg/TwistStamped", "STEP_QOS")
        topics[robot_topic(i, "q_delta")] = ("std_msgs/msg/Float64MultiArray", "STEP_QOS")
        topics[robot_topic(i, "q_table")] = ("std_msgs/msg/Float64MultiArray", "LATCHED_QOS")
        topics[robot_topic(i, "ready")] = ("std_msgs/msg/Header", "LATCHED_QOS")
        topics[robot_topic(i, "progress")] = ("std_msgs/msg/Float64MultiArray", "LATCHED_QOS")
        topics[robot_topic(i, "restore")] = ("std_msgs/msg/Float64MultiArray", "RESTORE_QOS")
    return topics
