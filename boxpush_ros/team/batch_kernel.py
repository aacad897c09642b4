"""The compiled per-tick work of one robot's K trials (team/batch.py BatchLearnerCore).

A trial-batched learner holds one robot's K trials as arrays: tables (K, 1, 8192, 6),
each row's counters and bookkeeping in one int64 array (K, N_INTS), the peers' recent
Q-deltas in a small ring per (row, robot).  Three compiled calls do the per-tick work
for all K rows at once:

* :func:`accept_steps`: a batched step record arrives; check each row (malformed, stale,
  duplicate, as ``LearnerCore.on_step``) and return a row to an episode start when the
  world replays that episode (recovery);
* :func:`accept_deltas`: a peer's batched Q-delta arrives; file each row's transition
  (foreign, stale, duplicate and malformed rows dropped, as ``LearnerCore.on_delta``);
* :func:`advance`: run each row's observation through the stages of
  ``team.learner.LearnerCore`` (observe, TD, Eq. 4 pooling, shared replica, decide),
  resuming rows that waited for a peer's delta; the batched command and delta rows
  come out in arrays.

Each stage calls the same compiled rules as the headless engine and ``LearnerCore``
(``core.state``, ``core.qlearning``, ``core.rng``, ``core.schedule``), in the same
order, so every row equals the engine's trial bit for bit.  The stage machine is
``LearnerCore``'s (msg_docs/step_protocol.md section 10) with rows for objects; its
per-stage docstrings say what each rule means.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..core import qlearning, rng, schedule, state, world
from ..core.jit import njit
from ..core.params import Constants
from . import protocol as P

# --- record columns (protocol.py is part of the compiled-code hash: core/jit.py) -----
_S = {name: i for i, name in enumerate(P.STEP_FIELDS)}
S_SEC, S_NSEC, S_TICK, S_TRIAL = _S["stamp_sec"], _S["stamp_nanosec"], _S["tick"], _S["trial"]
S_EPISODE, S_STEP, S_ACTING, S_REWARD = _S["episode"], _S["step"], _S["acting_robot"], _S["reward"]
S_REACHED, S_OVER, S_DONE = _S["reached_goal"], _S["episode_over"], _S["done"]
S_X, S_Y, S_QZ, S_QW = _S["x"], _S["y"], _S["qz"], _S["qw"]
_S_PHASE, _S_COLLIDED = _S["phase"], _S["collided"]
N_STEP = len(P.STEP_FIELDS)
_D = {name: i for i, name in enumerate(P.DELTA_FIELDS)}
D_SEC, D_NSEC, D_TRIAL, D_EPISODE, D_STEP = (_D[f] for f in ("stamp_sec", "stamp_nanosec",
                                                              "trial", "episode", "step"))
D_ROBOT, D_STATE, D_ACTION, D_NEXT = (_D[f] for f in ("robot", "state", "action", "next_state"))
D_REWARD, D_TERMINAL, D_VALUE, D_SENDER = (_D[f] for f in ("reward", "terminal", "value",
                                                           "sender"))
N_DELTA = len(P.DELTA_FIELDS)
ALL_ROBOTS, NO_ACTION = P.ALL_ROBOTS, P.NO_ACTION
N_RANGES = state.N_SECTORS
N_ACTIONS = world.N_ACTIONS
STAMP_NS = 1_000_000_000

# --- stages (LearnerCore's Stage) ----------------------------------------------------
IDLE, OBSERVE, TD, POOL, SHARE, SYNC, DECIDE, DONE = range(8)

# --- dropped-message reasons (the names LearnerCore counts) ----------------------------
DROP_REASONS = ("malformed", "stale", "duplicate", "foreign", "unknown_robot",
                "before_start", "overflow", "forged")   # forged: team key (team/integrity.py)
MALFORMED, STALE, DUPLICATE, FOREIGN, UNKNOWN_ROBOT, BEFORE_START, OVERFLOW, FORGED = range(8)

# --- a row's ints: the memory (saved at an episode's start) first ----------------------
(TRIAL, EPISODE, DECISIONS, PREV_HAS, PREV_TRIAL, PREV_EPISODE, PREV_LEN, APP_HAS,
 APP_TRIAL, APP_EPISODE, APP_STEP) = range(11)
N_MEMORY = 11
(STAGE, LAST_TICK, LAST_STAMP, NEWEST, MIN_STAMP, PEND_HAS, PEND_STAMP, PEND_STEP, PEND_S,
 PEND_A, S_NOW, REWINDS) = range(N_MEMORY, N_MEMORY + 12)
# the two kept episode starts: valid, trial, episode, epoch (stamp), tick of each
START0 = N_MEMORY + 12
ST_VALID, ST_TRIAL, ST_EPISODE, ST_EPOCH, ST_TICK = range(5)
N_INTS = START0 + 2 * 5
NONE = -1            # trial / episode / tick not known yet

# restart points (LearnerCore._restart_point); POINT_AFRESH: a replay of the row's
# trial's first episode whose start it did not keep (every row can begin it: from nothing)
POINT_NONE, POINT_SKIP, POINT_WAIT, POINT_REWIND, POINT_LOST, POINT_AFRESH = range(6)

RING = 8             # peers' deltas kept per row and robot (a few ticks' worth)


class Config(NamedTuple):
    """The robot's fixed setup (compiled code reads it)."""
    robot: int
    n_robots: int
    shared: bool
    cooperative: bool
    own_pair: bool
    turn_taking: bool
    reset_latest: bool       # coop_reset_each_episode
    identity: float
    neighbors: np.ndarray    # (n_robots,) bool
    eps: np.ndarray          # (n_episodes,) the episode's exploration rate
    learn: np.ndarray        # (n_episodes,) bool: the tables learn in the episode
    n_episodes: int
    relay: bool              # shared, K > 1: every robot's transition from the records


class Rows(NamedTuple):
    """The K rows' arrays (updated in place)."""
    ints: np.ndarray         # (K, N_INTS) int64
    keys: np.ndarray         # (K,) uint64: the trial's stream key
    next_keys: np.ndarray    # (K,) uint64: the key of the record's trial (set by Python)
    q: np.ndarray            # (K, 1, 8192, 6)
    replicas: np.ndarray     # (K, n_robots, 8192, 6) own_pair, else (K, 1, 1, 1)
    lat_s: np.ndarray        # (K, n) int64: cooperative, neighbours' latest state
    lat_a: np.ndarray        # (K, n) int64  ... action
    lat_v: np.ndarray        # (K, n) float64 ... value
    lat_have: np.ndarray     # (K, n) bool
    ring: np.ndarray         # (K, n, RING, N_DELTA): filed deltas; robot NaN = free
    ring_applied: np.ndarray  # (K, n, RING) bool: own_pair, in the neighbour's replica
    sv_ints: np.ndarray      # (K, 2, N_MEMORY) the memory at each kept episode start
    sv_keys: np.ndarray      # (K, 2) uint64
    sv_q: np.ndarray         # (K, 2, 1, 8192, 6)
    sv_replicas: np.ndarray  # (K, 2, ...) as replicas
    sv_lat_s: np.ndarray     # (K, 2, n)
    sv_lat_a: np.ndarray
    sv_lat_v: np.ndarray
    sv_lat_have: np.ndarray
    dropped: np.ndarray      # (K, len(DROP_REASONS)) int64
    cmd: np.ndarray          # (K, 4) BATCH_COMMAND_FIELDS of the record in progress
    delta: np.ndarray        # (K, N_DELTA) deltas made by the last advance()
    has_delta: np.ndarray    # (K,) bool
    snapshot: np.ndarray     # (K,) bool: the row's episode ended in this record
    ack: np.ndarray          # (K,) bool: the row answers an episode's start it does not act in
    row_done: np.ndarray     # (K,) bool: the row has finished the record in progress
    seen: np.ndarray         # (K, n) int64: relay, every robot's state at the last record
    seen_prev: np.ndarray    # (K, n) int64: ... at the record before it


def new_rows(k: int, n_robots: int, own_pair: bool, n_tables_shape) -> Rows:
    ints = np.zeros((k, N_INTS), dtype=np.int64)
    for col in (TRIAL, EPISODE, LAST_TICK, LAST_STAMP, NEWEST, MIN_STAMP):
        ints[:, col] = NONE
    ints[:, STAGE] = IDLE
    rep = (k, n_robots, *n_tables_shape) if own_pair else (k, 1, 1, 1)
    ring = np.full((k, n_robots, RING, N_DELTA), np.nan)
    return Rows(
        ints, np.zeros(k, dtype=np.uint64), np.zeros(k, dtype=np.uint64),
        np.zeros((k, 1, *n_tables_shape)), np.zeros(rep),
        np.zeros((k, n_robots), dtype=np.int64), np.zeros((k, n_robots), dtype=np.int64),
        np.zeros((k, n_robots)), np.zeros((k, n_robots), dtype=np.bool_),
        ring, np.zeros((k, n_robots, RING), dtype=np.bool_),
        np.zeros((k, 2, N_MEMORY), dtype=np.int64), np.zeros((k, 2), dtype=np.uint64),
        np.zeros((k, 2, 1, *n_tables_shape)), np.zeros((rep[0], 2, *rep[1:])),
        np.zeros((k, 2, n_robots), dtype=np.int64), np.zeros((k, 2, n_robots), dtype=np.int64),
        np.zeros((k, 2, n_robots)), np.zeros((k, 2, n_robots), dtype=np.bool_),
        np.zeros((k, len(DROP_REASONS)), dtype=np.int64),
        np.zeros((k, len(P.BATCH_COMMAND_FIELDS))), np.full((k, N_DELTA), np.nan),
        np.zeros(k, dtype=np.bool_), np.zeros(k, dtype=np.bool_), np.zeros(k, dtype=np.bool_),
        np.ones(k, dtype=np.bool_),
        np.zeros((k, n_robots), dtype=np.int64), np.zeros((k, n_robots), dtype=np.int64))


# --- small helpers --------------------------------------------------------------------
@njit
def _lt(a0, a1, a2, b0, b1, b2):
    """(a0, a1, a2) < (b0, b1, b2), as Python compares tuples."""
    if a0 != b0:
        return a0 < b0
    if a1 != b1:
        return a1 < b1
    return a2 < b2


@njit
def _is_int(v):
    return np.isfinite(v) and v == np.floor(v)


@njit
def _stamp(sec, nsec):
    return np.int64(sec) * STAMP_NS + np.int64(nsec)


@njit(inline="always")
def _is_stale(ints, k, trial, episode):
    """Deltas older than the previous episode can no longer be needed."""
    if ints[k, TRIAL] == NONE or ints[k, EPISODE] == NONE:
        return False
    return _lt(trial, episode, 0, ints[k, TRIAL], ints[k, EPISODE] - 1, 0)


@njit(inline="always")
def _start_slot(ints, k, trial, episode):
    """The kept episode start of (trial, episode), or -1."""
    for slot in range(2):
        base = START0 + 5 * slot
        if ints[k, base + ST_VALID] and ints[k, base + ST_TRIAL] == trial \
                and ints[k, base + ST_EPISODE] == episode:
            return slot
    return -1


@njit(inline="always")
def _epoch(ints, k, trial, episode):
    slot = _start_slot(ints, k, trial, episode)
    return -1 if slot < 0 else ints[k, START0 + 5 * slot + ST_EPOCH]


@njit(inline="always")
def _find(rows, k, j, trial, episode, step):
    """Ring slot holding robot j's delta of (trial, episode, step) in row k, or -1."""
    ring = rows.ring
    for r in range(RING):
        e = ring[k, j, r]
        if not np.isnan(e[D_ROBOT]) and e[D_TRIAL] == trial and e[D_EPISODE] == episode \
                and e[D_STEP] == step:
            return r
    return -1


@njit(inline="always")
def _free(rows, k, j, r):
    rows.ring[k, j, r, D_ROBOT] = np.nan
    rows.ring_applied[k, j, r] = False


@njit(inline="always")
def _file(rows, cfg, k, j, values):
    """Put robot j's delta ``values`` (N_DELTA) into row k's ring: a free slot, a stale
    one, else the oldest (an own_pair replica's unapplied delta is counted: overflow)."""
    ring, ints = rows.ring, rows.ints
    best, best_rank = -1, 3
    for r in range(RING):
        e = ring[k, j, r]
        if np.isnan(e[D_ROBOT]):
            rank = 0
        elif _is_stale(ints, k, np.int64(e[D_TRIAL]), np.int64(e[D_EPISODE])):
            rank = 1
        else:
            rank = 2
        if rank < best_rank or (rank == 2 and best_rank == 2 and _lt(
                e[D_TRIAL], e[D_EPISODE], e[D_STEP], ring[k, j, best, D_TRIAL],
                ring[k, j, best, D_EPISODE], ring[k, j, best, D_STEP])):
            best, best_rank = r, rank
    if best_rank == 2 and cfg.own_pair and j != cfg.robot and not rows.ring_applied[k, j, best] \
            and ring[k, j, best, D_TRIAL] == ints[k, TRIAL]:
        rows.dropped[k, OVERFLOW] += 1
    ring[k, j, best, :] = values
    rows.ring_applied[k, j, best] = False


# --- inputs -----------------------------------------------------------------------------
@njit
def _accept_steps(cfg, rows, rec, present):
    """A batched step record ``rec`` (K, row length): ``present[k]`` = row k is a new
    observation for its learner (LearnerCore.on_step's checks, counted in ``dropped``);
    a row that starts an episode the row kept the start of goes back there (recovery:
    the world replays the episode).  Finished rows are not looked at."""
    ints = rows.ints
    first = N_STEP + cfg.robot * N_RANGES
    for k in range(rec.shape[0]):
        present[k] = False
        if ints[k, STAGE] == DONE and not _replays_kept_start(ints, k, rec):
            continue
        ok = True
        for f in range(N_STEP):
            if not np.isfinite(rec[k, f]):
                ok = False
        for b in range(N_RANGES):
            if not rec[k, first + b] >= 0.0:        # NaN fails too
                ok = False
        if cfg.relay:       # the robots' actions after the ranges: NO_ACTION or an action
            for r in range(cfg.n_robots):
                a = rec[k, N_STEP + cfg.n_robots * N_RANGES + r]
                if not (_is_int(a) and NO_ACTION <= a < N_ACTIONS):
                    ok = False
        if not ok or not _is_int(rec[k, S_SEC]) or not _is_int(rec[k, S_NSEC]):
            rows.dropped[k, MALFORMED] += 1
            continue
        stamp = _stamp(rec[k, S_SEC], rec[k, S_NSEC])
        if stamp <= ints[k, LAST_STAMP]:
            rows.dropped[k, STALE] += 1
            continue
        if stamp <= ints[k, NEWEST]:
            rows.dropped[k, DUPLICATE] += 1
            continue
        ints[k, NEWEST] = stamp
        present[k] = True
        if ints[k, LAST_TICK] == NONE and rec[k, S_DONE] == 0 and rec[k, S_OVER] == 0 \
                and rec[k, S_STEP] == 0:
            # a row that has processed nothing begins at the newest episode start it
            # got: older records are an attempt the world abandoned (it re-sent them
            # before it saw this learner's ready), LearnerCore._drop_superseded
            ints[k, MIN_STAMP] = stamp
        point = _restart_point(cfg, ints, k, rec, stamp)
        if point == POINT_AFRESH:
            # the trial's start is the same for every row (nothing learnt yet): kept
            # now, as if the row had saved it, and the replay goes back there
            _keep_start(cfg, rows, k, ints[k, TRIAL], 0, 0, rows.keys[k])
            point = POINT_REWIND
        if point == POINT_REWIND:
            _rewind(cfg, rows, k, rec, stamp)


@njit(inline="always")
def _replays_kept_start(ints, k, rec):
    """Whether row k's record starts an episode whose start the row kept, at a later
    stamp than that start's: a replay.  A finished row takes one (a batched world that
    died in the ticks between a trial's end and every learner taking it replays the
    trial's last episode, BatchWorldSim.resume); anything else is nothing to it."""
    for f in (S_TRIAL, S_EPISODE, S_STEP, S_SEC, S_NSEC):
        if not _is_int(rec[k, f]):
            return False
    if rec[k, S_DONE] != 0 or rec[k, S_OVER] != 0 or rec[k, S_STEP] != 0:
        return False
    slot = _start_slot(ints, k, np.int64(rec[k, S_TRIAL]), np.int64(rec[k, S_EPISODE]))
    return slot >= 0 and ints[k, START0 + 5 * slot + ST_EPOCH] < _stamp(rec[k, S_SEC],
                                                                        rec[k, S_NSEC])


@njit
def _accept_deltas(cfg, rows, topic_robot, rec, peer_identity):
    """Peer ``topic_robot``'s batched Q-delta ``rec`` (K, N_DELTA); a row whose robot is
    NaN carries no transition.  LearnerCore.on_delta's checks per row."""
    ints = rows.ints
    for k in range(rec.shape[0]):
        d = rec[k]
        if np.isnan(d[D_ROBOT]):
            continue
        ok = True
        for f in range(N_DELTA):
            if not np.isfinite(d[f]) and not (f == D_VALUE and np.isnan(d[f])):
                ok = False
        for f in (D_ROBOT, D_TRIAL, D_EPISODE, D_STEP, D_STATE, D_ACTION, D_NEXT, D_SEC, D_NSEC):
            if not _is_int(d[f]):
                ok = False
        if not ok:
            rows.dropped[k, MALFORMED] += 1
            continue
        robot = np.int64(d[D_ROBOT])
        if not 0 <= robot < cfg.n_robots:
            rows.dropped[k, UNKNOWN_ROBOT] += 1
            continue
        if robot != topic_robot or robot == cfg.robot or d[D_SENDER] != peer_identity[robot]:
            rows.dropped[k, FOREIGN] += 1
            continue
        s, a, s2 = d[D_STATE], d[D_ACTION], d[D_NEXT]
        if not (0 <= s < state.N_STATES and 0 <= s2 < state.N_STATES and 0 <= a < 6):
            rows.dropped[k, MALFORMED] += 1
            continue
        if cfg.cooperative and not np.isfinite(d[D_VALUE]):
            rows.dropped[k, MALFORMED] += 1
            continue
        trial, episode, step = np.int64(d[D_TRIAL]), np.int64(d[D_EPISODE]), np.int64(d[D_STEP])
        stamp = _stamp(d[D_SEC], d[D_NSEC])
        if _is_stale(ints, k, trial, episode) or stamp < _epoch(ints, k, trial, episode):
            rows.dropped[k, STALE] += 1     # an older trial, or a rewound attempt's
            continue
        r = _find(rows, k, robot, trial, episode, step)
        if r >= 0:
            old = _stamp(rows.ring[k, robot, r, D_SEC], rows.ring[k, robot, r, D_NSEC])
            if stamp <= old:
                rows.dropped[k, DUPLICATE if stamp == old else STALE] += 1
                continue
            rows.ring[k, robot, r, :] = d      # a newer attempt (after a rewind) replaces it
            rows.ring_applied[k, robot, r] = False
        else:
            _file(rows, cfg, k, robot, d)


# --- recovery (LearnerCore._restart_point, _save_start, _rewind) ------------------------
@njit(inline="always")
def _restart_point(cfg, ints, k, rec, stamp):
    if rec[k, S_DONE] != 0 or rec[k, S_OVER] != 0 or rec[k, S_STEP] != 0:
        return POINT_SKIP if ints[k, LAST_TICK] == NONE and rec[k, S_DONE] == 0 else POINT_NONE
    trial, episode = np.int64(rec[k, S_TRIAL]), np.int64(rec[k, S_EPISODE])
    slot = _start_slot(ints, k, trial, episode)
    if slot >= 0 and ints[k, START0 + 5 * slot + ST_EPOCH] < stamp:
        return POINT_REWIND
    if slot < 0 and ints[k, LAST_TICK] != NONE \
            and _lt(trial, episode, 0, ints[k, TRIAL], ints[k, EPISODE], 0):
        # an earlier episode than the row's, at a later stamp, whose start it did not
        # keep: the world went back further than the row can.  Its trial's first
        # episode it can begin afresh; another one, LearnerCore's 'lost': not followed
        # until a hand-back gives the row that start (the world hands every robot that
        # cannot return there its snapshot before, msg_docs/recovery.md, "Several
        # batched learners lost at once"), or the world gives up
        if episode == 0 and trial == ints[k, TRIAL]:
            return POINT_AFRESH
        return POINT_LOST
    if ints[k, LAST_TICK] == NONE:
        # a fresh row starts a trial; a restored one the episode after its snapshot
        if ints[k, TRIAL] == NONE or ints[k, EPISODE] == NONE:
            ok = episode == 0
        else:
            nt, ne = ints[k, TRIAL], ints[k, EPISODE] + 1
            if ne >= cfg.n_episodes:
                nt, ne = nt + 1, 0
            ok = (trial == nt and episode == ne) or (trial != ints[k, TRIAL] and episode == 0)
        if not ok:
            return POINT_WAIT
    return POINT_NONE


@njit(inline="always")
def _older_slot(ints, k):
    """The kept-start slot a new start replaces: a free one, else the older episode's
    (a row keeps the two newest starts)."""
    b0, b1 = START0, START0 + 5
    if not ints[k, b0 + ST_VALID]:
        return 0
    if not ints[k, b1 + ST_VALID]:
        return 1
    if _lt(ints[k, b1 + ST_TRIAL], ints[k, b1 + ST_EPISODE], 0,
           ints[k, b0 + ST_TRIAL], ints[k, b0 + ST_EPISODE], 0):
        return 1
    return 0


@njit
def _keep_start(cfg, rows, k, trial, episode, decisions, key):
    """Row k keeps a start of (trial, episode) it did not save itself: the memory at
    the start of the episode after a snapshot (its table, which the caller writes into
    the returned slot, and decision counter; the rest as at any episode start under the
    readings a snapshot holds everything of, learner.snapshot_gap): a hand-back
    (BatchLearnerCore._keep_handed_back), or the trial's first episode (table zeros).
    It takes the slot _save_start would, dated at the row's last stamp, so that the
    replay's first record, later, rewinds the row there (_rewind).  -1, and nothing
    changes, when the row kept that start already (its own is kept, as LearnerCore's)."""
    ints = rows.ints
    if _start_slot(ints, k, trial, episode) >= 0:
        return -1
    slot = _older_slot(ints, k)
    base = START0 + 5 * slot
    ints[k, base + ST_VALID], ints[k, base + ST_TRIAL] = 1, trial
    ints[k, base + ST_EPISODE], ints[k, base + ST_EPOCH] = episode, ints[k, LAST_STAMP]
    ints[k, base + ST_TICK] = -1
    rows.sv_ints[k, slot, :] = 0
    rows.sv_ints[k, slot, TRIAL], rows.sv_ints[k, slot, EPISODE] = trial, episode
    rows.sv_ints[k, slot, DECISIONS] = decisions
    rows.sv_keys[k, slot] = key
    rows.sv_q[k, slot] = 0.0
    if cfg.own_pair:
        rows.sv_replicas[k, slot] = 0.0
    rows.sv_lat_have[k, slot] = False
    return slot


@njit
def _save_start(cfg, rows, k, stamp, tick):
    """Keep row k's memory at the start of its episode (the two newest starts)."""
    ints = rows.ints
    trial, episode = ints[k, TRIAL], ints[k, EPISODE]
    slot = _older_slot(ints, k)
    base = START0 + 5 * slot
    ints[k, base + ST_VALID], ints[k, base + ST_TRIAL] = 1, trial
    ints[k, base + ST_EPISODE], ints[k, base + ST_EPOCH], ints[k, base + ST_TICK] = \
        episode, stamp, tick
    rows.sv_ints[k, slot, :] = ints[k, :N_MEMORY]
    rows.sv_keys[k, slot] = rows.keys[k]
    rows.sv_q[k, slot] = rows.q[k]
    if cfg.own_pair:
        rows.sv_replicas[k, slot] = rows.replicas[k]
    rows.sv_lat_s[k, slot] = rows.lat_s[k]
    rows.sv_lat_a[k, slot] = rows.lat_a[k]
    rows.sv_lat_v[k, slot] = rows.lat_v[k]
    rows.sv_lat_have[k, slot] = rows.lat_have[k]


@njit
def _rewind(cfg, rows, k, rec, stamp):
    """Back to the start of the record row's episode: the world replays it from
    ``stamp``; what the abandoned attempt left (older records, deltas) is dropped."""
    ints = rows.ints
    trial, episode = np.int64(rec[k, S_TRIAL]), np.int64(rec[k, S_EPISODE])
    slot = _start_slot(ints, k, trial, episode)
    ints[k, :N_MEMORY] = rows.sv_ints[k, slot]
    rows.keys[k] = rows.sv_keys[k, slot]
    rows.q[k] = rows.sv_q[k, slot]
    if cfg.own_pair:
        rows.replicas[k] = rows.sv_replicas[k, slot]
    rows.lat_s[k] = rows.sv_lat_s[k, slot]
    rows.lat_a[k] = rows.sv_lat_a[k, slot]
    rows.lat_v[k] = rows.sv_lat_v[k, slot]
    rows.lat_have[k] = rows.sv_lat_have[k, slot]
    ints[k, PEND_HAS] = 0
    ints[k, STAGE] = IDLE
    other = START0 + 5 * (1 - slot)
    if ints[k, other + ST_VALID] and _lt(trial, episode, 0, ints[k, other + ST_TRIAL],
                                         ints[k, other + ST_EPISODE], 0):
        ints[k, other + ST_VALID] = 0             # a later episode's start: gone
    base = START0 + 5 * slot
    ints[k, base + ST_TICK] = np.int64(rec[k, S_TICK])
    ints[k, base + ST_EPOCH] = stamp
    for j in range(cfg.n_robots):
        for r in range(RING):
            e = rows.ring[k, j, r]
            if not np.isnan(e[D_ROBOT]) and not _lt(e[D_TRIAL], e[D_EPISODE], 0, trial,
                                                    episode, 0) \
                    and _stamp(e[D_SEC], e[D_NSEC]) < stamp:
                _free(rows, k, j, r)
    ints[k, MIN_STAMP] = stamp                    # older records are the abandoned attempt's
    ints[k, LAST_TICK] = np.int64(rec[k, S_TICK]) - 1
    ints[k, REWINDS] += 1


# --- the stages ---------------------------------------------------------------------
@njit(inline="always")
def _begin_record(rows):
    """A new record in progress: every unfinished row has it to do."""
    for k in range(rows.ints.shape[0]):
        rows.row_done[k] = rows.ints[k, STAGE] == DONE
        rows.cmd[k, 0], rows.cmd[k, 1], rows.cmd[k, 2] = 0.0, 0.0, 0.0
        rows.cmd[k, 3] = NO_ACTION
        rows.snapshot[k] = False
        rows.ack[k] = False


@njit
def _advance(cfg, c, rows, rec, present, begin):
    """Take every row of the record in progress (``begin``: a new one) as far as it goes
    now: a row either
    finishes the record (``row_done``) or waits for a peer's delta (resumed at its stage
    by the next call).  Deltas made go to ``delta`` (NaN rows elsewhere), the command
    rows to ``cmd``; a finished episode sets ``snapshot``.  Returns (rows still waiting,
    a delta was made, a row has a command)."""
    if begin:
        _begin_record(rows)
    ints = rows.ints
    n = cfg.n_robots
    values = np.zeros(n)
    have = np.zeros(n, dtype=np.bool_)
    waiting, made = 0, False
    for k in range(ints.shape[0]):
        rows.has_delta[k] = False
        if not rows.row_done[k]:
            if not present[k] or _stamp(rec[k, S_SEC], rec[k, S_NSEC]) < ints[k, MIN_STAMP]:
                rows.row_done[k] = _finish(rows, k)      # nothing new for this row
            elif _run_row(cfg, c, rows, k, rec, values, have):
                rows.row_done[k] = _finish(rows, k)
            else:
                waiting += 1
        if rows.has_delta[k]:
            made = True
        else:
            rows.delta[k, :] = np.nan
    acts = False
    for k in range(ints.shape[0]):
        if rows.cmd[k, 3] != NO_ACTION or rows.ack[k]:
            acts = True
    return waiting, made, acts


@njit(inline="always")
def _finish(rows, k):
    if rows.cmd[k, 3] == NO_ACTION:
        rows.cmd[k, 2] = max(rows.ints[k, TRIAL], 0)
    return True


@njit(inline="always")
def _learning(cfg, episode):
    return cfg.learn[min(episode, cfg.learn.shape[0] - 1)]


@njit(inline="always")
def _run_row(cfg, c, rows, k, rec, values, have):
    """LearnerCore.poll for row k's observation: True once it is processed (or dropped),
    False while a stage waits for a peer's delta."""
    ints = rows.ints
    stamp = _stamp(rec[k, S_SEC], rec[k, S_NSEC])
    while True:
        stage = ints[k, STAGE]
        if stage == DONE:
            return True
        if stage == IDLE:
            point = _restart_point(cfg, ints, k, rec, stamp)
            if point == POINT_SKIP:
                rows.dropped[k, BEFORE_START] += 1
                return True
            if point == POINT_WAIT or point >= POINT_LOST:
                # a restarted row waits for its episode-start snapshot; a replay it
                # cannot return to is not followed (the world gives up on it)
                return False
            if ints[k, LAST_TICK] != NONE and np.int64(rec[k, S_TICK]) != ints[k, LAST_TICK] + 1:
                return False     # an earlier tick is still on its way
            ints[k, STAGE] = OBSERVE
        elif stage == OBSERVE:
            ints[k, STAGE] = _observe(cfg, c, rows, k, rec, stamp)
        elif stage == TD:
            ints[k, STAGE] = _td(cfg, c, rows, k, rec)
        elif stage == POOL:
            nxt = _pool(cfg, c, rows, k, rec, values, have)
            if nxt < 0:
                return False
            ints[k, STAGE] = nxt
        elif stage == SHARE:
            ints[k, STAGE] = _share(cfg, c, rows, k, rec)
        elif stage == SYNC:
            if not _apply_shared(cfg, c, rows, k, ints[k, TRIAL], ints[k, EPISODE],
                                 np.int64(rec[k, S_STEP]) - 1):
                return False
            ints[k, STAGE] = DECIDE
        elif stage == DECIDE:
            ints[k, STAGE] = _decide(cfg, c, rows, k, rec, stamp)
        if ints[k, STAGE] == IDLE or ints[k, STAGE] == DONE:
            ints[k, LAST_STAMP] = stamp
            ints[k, LAST_TICK] = np.int64(rec[k, S_TICK])
            return True


@njit(inline="always")
def _observe(cfg, c, rows, k, rec, stamp):
    """A new observation: trial/episode roll-over, my state; what comes next."""
    ints = rows.ints
    if rec[k, S_DONE] != 0:
        return DONE
    trial, episode = np.int64(rec[k, S_TRIAL]), np.int64(rec[k, S_EPISODE])
    if trial != ints[k, TRIAL]:
        _new_trial(cfg, rows, k, trial)
    if episode != ints[k, EPISODE]:
        _new_episode(cfg, rows, k, episode)
    if rec[k, S_STEP] == 0 and _start_slot(ints, k, trial, episode) < 0:
        _save_start(cfg, rows, k, stamp, np.int64(rec[k, S_TICK]))
    theta = state.theta_bits(rec[k, S_X], rec[k, S_Y], rec[k, S_QZ], rec[k, S_QW],
                             c.goal_x, c.goal_y)
    if cfg.relay:       # every robot's state, by the rule of my own (the next transition's)
        for r in range(cfg.n_robots):
            first = N_STEP + r * N_RANGES
            rows.seen_prev[k, r] = rows.seen[k, r]
            rows.seen[k, r] = state.encode_state(
                theta, state.sector_code_of(rec[k, first:first + N_RANGES]))
        ints[k, S_NOW] = rows.seen[k, cfg.robot]
    else:
        first = N_STEP + cfg.robot * N_RANGES
        ints[k, S_NOW] = state.encode_state(
            theta, state.sector_code_of(rec[k, first:first + N_RANGES]))
    if not ints[k, PEND_HAS] or not _learning(cfg, episode):
        ints[k, PEND_HAS] = 0
        return DECIDE
    return SHARE if cfg.shared else TD


@njit(inline="always")
def _terminal(c, rec, k):
    return rec[k, S_REACHED] != 0 and c.terminal_at_goal


@njit(inline="always")
def _td(cfg, c, rows, k, rec):
    """TD update of my pending action on my own table (its result is observed)."""
    ints = rows.ints
    qlearning.td_learn(rows.q[k], 0, ints[k, PEND_S], ints[k, PEND_A], rec[k, S_REWARD],
                       ints[k, S_NOW], _terminal(c, rec, k), c.alpha, c.gamma)
    if cfg.cooperative:
        return POOL
    _send_delta(cfg, c, rows, k, rec, rows.q[k, 0, ints[k, PEND_S], ints[k, PEND_A]])
    return DECIDE


@njit(inline="always")
def _pool(cfg, c, rows, k, rec, values, have):
    """Eq. 4 with the neighbours' latest values; -1 until their deltas are in."""
    ints = rows.ints
    step, s, a = ints[k, PEND_STEP], ints[k, PEND_S], ints[k, PEND_A]
    if not _collect_neighbors(cfg, rows, k, step):
        return -1
    if cfg.own_pair:
        _pool_own_pair(cfg, rows, k, step, s, a, values, have)
    else:
        for j in range(cfg.n_robots):
            have[j] = cfg.neighbors[j] and rows.lat_have[k, j]
            if have[j]:
                values[j] = rows.lat_v[k, j]
    qlearning.pooled_update(rows.q[k], 0, s, a, values, have, c.omega, c.coop_normalize)
    _send_delta(cfg, c, rows, k, rec, rows.q[k, 0, s, a])
    return DECIDE


@njit(inline="always")
def _collect_neighbors(cfg, rows, k, my_step):
    """Each neighbour's delta of its latest turn before ``my_step`` (without the
    per-episode reset possibly the previous episode's last); False while one is missing."""
    ints = rows.ints
    n = cfg.n_robots
    trial, episode = ints[k, TRIAL], ints[k, EPISODE]
    for j in range(n):
        if not cfg.neighbors[j]:
            continue
        last = schedule.last_turn_before(j, my_step, n, cfg.turn_taking)
        ke = episode
        if last < 0:
            if (cfg.reset_latest and not cfg.own_pair) or not ints[k, PREV_HAS] \
                    or ints[k, PREV_TRIAL] != trial or ints[k, PREV_EPISODE] != episode - 1:
                continue
            last = schedule.last_turn_before(j, ints[k, PREV_LEN], n, cfg.turn_taking)
            if last < 0:
                continue
            ke = episode - 1
        r = _find(rows, k, j, trial, ke, last)
        if r < 0:
            return False
        e = rows.ring[k, j, r]
        rows.lat_s[k, j], rows.lat_a[k, j] = np.int64(e[D_STATE]), np.int64(e[D_ACTION])
        rows.lat_v[k, j], rows.lat_have[k, j] = e[D_VALUE], True
    return True


@njit(inline="always")
def _pool_own_pair(cfg, rows, k, step, s, a, values, have):
    """coop_pool = own_pair: bring each neighbour's replica up to its last turn before my
    step (its deltas in order), then pool the replicas at my (s, a)."""
    ints = rows.ints
    trial, episode = ints[k, TRIAL], ints[k, EPISODE]
    ring = rows.ring
    for j in range(cfg.n_robots):
        have[j] = False
        if not cfg.neighbors[j]:
            continue
        while True:      # the oldest unapplied delta before mine, until none is left
            best = -1
            for r in range(RING):
                e = ring[k, j, r]
                if np.isnan(e[D_ROBOT]) or rows.ring_applied[k, j, r] \
                        or not _lt(e[D_TRIAL], e[D_EPISODE], e[D_STEP], trial, episode, step):
                    continue
                if best < 0 or _lt(e[D_TRIAL], e[D_EPISODE], e[D_STEP], ring[k, j, best, D_TRIAL],
                                   ring[k, j, best, D_EPISODE], ring[k, j, best, D_STEP]):
                    best = r
            if best < 0:
                break
            rows.ring_applied[k, j, best] = True
            e = ring[k, j, best]
            if e[D_TRIAL] == trial:
                rows.replicas[k, j, np.int64(e[D_STATE]), np.int64(e[D_ACTION])] = e[D_VALUE]
        have[j] = True
        values[j] = rows.replicas[k, j, s, a]


@njit(inline="always")
def _share(cfg, c, rows, k, rec):
    """Shared: publish my transition; the replica takes every robot's transition of the
    step, in robot order, before the next action (or the episode's snapshot).  Relay
    (K > 1): the record holds them all (the robots' states of this record and the one
    before, their actions, the reward), so the replica applies the step here and
    waits for nobody; my delta goes only to readers that want it."""
    step = rows.ints[k, PEND_STEP]
    _send_delta(cfg, c, rows, k, rec, np.nan)
    if cfg.relay:
        _apply_step(cfg, c, rows, k, rows.seen_prev[k], _record_actions(cfg, rec, k),
                    rows.seen[k], rec[k, S_REWARD], _terminal(c, rec, k))
        _applied(rows.ints, k, rows.ints[k, TRIAL], rows.ints[k, EPISODE], step)
        return DECIDE
    _file(rows, cfg, k, cfg.robot, rows.delta[k])
    return SYNC if rec[k, S_OVER] != 0 else DECIDE


@njit(inline="always")
def _record_actions(cfg, rec, k):
    """Row k's actions column (relay): each robot's action in the move to this record."""
    first = N_STEP + cfg.n_robots * N_RANGES
    return rec[k, first:first + cfg.n_robots]


@njit(inline="always")
def _apply_step(cfg, c, rows, k, states, actions, next_states, reward, terminal):
    """One step of every robot on row k's replica, in robot order (qlearning.joint_td_learn,
    the engine's rule); ``actions`` NO_ACTION where a robot did not act."""
    n = cfg.n_robots
    a = np.empty(n, dtype=np.int64)
    acting = np.empty(n, dtype=np.bool_)
    for r in range(n):
        acting[r] = actions[r] != NO_ACTION
        a[r] = np.int64(actions[r]) if acting[r] else 0
    qlearning.joint_td_learn(rows.q[k], np.zeros(n, dtype=np.int64), states, a, acting,
                             reward, next_states, terminal, c.alpha, c.gamma)


@njit(inline="always")
def _applied(ints, k, trial, episode, step):
    ints[k, APP_HAS], ints[k, APP_TRIAL], ints[k, APP_EPISODE], ints[k, APP_STEP] = \
        1, trial, episode, step


@njit(inline="always")
def _apply_shared(cfg, c, rows, k, trial, episode, step):
    """Apply every robot's transition of ``step`` to the replica, in robot order."""
    ints = rows.ints
    if ints[k, APP_HAS] and ints[k, APP_TRIAL] == trial and ints[k, APP_EPISODE] == episode \
            and ints[k, APP_STEP] == step:
        return True
    n = cfg.n_robots
    for r in range(n):
        if _find(rows, k, r, trial, episode, step) < 0:
            return False
    states, actions, nexts = np.empty(n, dtype=np.int64), np.empty(n), np.empty(n, dtype=np.int64)
    reward, terminal = 0.0, False
    for r in range(n):
        slot = _find(rows, k, r, trial, episode, step)
        e = rows.ring[k, r, slot]
        states[r], actions[r], nexts[r] = np.int64(e[D_STATE]), e[D_ACTION], np.int64(e[D_NEXT])
        if r == 0:      # the joint move's: every robot's delta carries the same
            reward, terminal = e[D_REWARD], e[D_TERMINAL] != 0
        _free(rows, k, r, slot)
    _apply_step(cfg, c, rows, k, states, actions, nexts, reward, terminal)
    _applied(ints, k, trial, episode, step)
    return True


@njit(inline="always")
def _decide(cfg, c, rows, k, rec, stamp):
    """My action if I act in this step, or the episode's end (my table's snapshot)."""
    ints = rows.ints
    step = np.int64(rec[k, S_STEP])
    if rec[k, S_OVER] != 0:
        ints[k, PREV_HAS], ints[k, PREV_TRIAL] = 1, ints[k, TRIAL]
        ints[k, PREV_EPISODE], ints[k, PREV_LEN] = ints[k, EPISODE], step
        rows.snapshot[k] = True
        return IDLE
    acting = np.int64(rec[k, S_ACTING])
    if acting == ALL_ROBOTS or acting == cfg.robot:
        episode = ints[k, EPISODE]
        if cfg.shared and _learning(cfg, episode) and step > 0 and not (
                ints[k, APP_HAS] and ints[k, APP_TRIAL] == ints[k, TRIAL]
                and ints[k, APP_EPISODE] == episode and ints[k, APP_STEP] == step - 1):
            return SYNC
        eps = cfg.eps[episode] if episode < cfg.eps.shape[0] else 0.0
        u_explore, u_pick = rng.decision_uniforms(rows.keys[k], np.uint64(ints[k, DECISIONS]))
        ints[k, DECISIONS] += 1
        s_now = ints[k, S_NOW]
        a = qlearning.select_action(rows.q[k, 0, s_now], u_explore, u_pick, eps)
        ints[k, PEND_HAS], ints[k, PEND_STAMP], ints[k, PEND_STEP] = 1, stamp, step
        ints[k, PEND_S], ints[k, PEND_A] = s_now, a
        rows.cmd[k, 0], rows.cmd[k, 1] = stamp // STAMP_NS, stamp % STAMP_NS
        rows.cmd[k, 2], rows.cmd[k, 3] = ints[k, TRIAL], a
    elif schedule.answers(cfg.robot, step, cfg.n_robots, cfg.turn_taking):
        # an episode's start I do not act in: acknowledged (NO_ACTION at this stamp), so
        # that the world cannot go on before my journal holds the episode before's end
        # (the node waits for it before any command, msg_docs/recovery.md)
        rows.cmd[k, 0], rows.cmd[k, 1] = stamp // STAMP_NS, stamp % STAMP_NS
        rows.cmd[k, 2] = ints[k, TRIAL]
        rows.ack[k] = True
    return IDLE


@njit(inline="always")
def _new_trial(cfg, rows, k, trial):
    ints = rows.ints
    ints[k, TRIAL] = trial
    rows.q[k] = 0.0
    ints[k, DECISIONS] = 0
    rows.keys[k] = rows.next_keys[k]
    ints[k, EPISODE] = NONE
    rows.lat_have[k] = False
    ints[k, PREV_HAS] = 0
    ints[k, APP_HAS] = 0
    if cfg.own_pair:
        rows.replicas[k] = 0.0
    for j in range(cfg.n_robots):
        for r in range(RING):
            if rows.ring[k, j, r, D_TRIAL] < trial:      # NaN (free) compares False
                _free(rows, k, j, r)


@njit(inline="always")
def _new_episode(cfg, rows, k, episode):
    rows.ints[k, EPISODE] = episode
    rows.ints[k, PEND_HAS] = 0
    if cfg.reset_latest:
        rows.lat_have[k] = False


@njit(inline="always")
def _send_delta(cfg, c, rows, k, rec, value):
    """My pending transition's delta (``value``: the updated Q(s, a), NaN for a shared
    replica's); the pending action is then complete."""
    ints = rows.ints
    d = rows.delta[k]
    stamp = ints[k, PEND_STAMP]
    d[D_SEC], d[D_NSEC] = stamp // STAMP_NS, stamp % STAMP_NS
    d[D_TRIAL], d[D_EPISODE], d[D_STEP] = ints[k, TRIAL], ints[k, EPISODE], ints[k, PEND_STEP]
    d[D_ROBOT], d[D_STATE], d[D_ACTION] = cfg.robot, ints[k, PEND_S], ints[k, PEND_A]
    d[D_NEXT], d[D_REWARD] = ints[k, S_NOW], rec[k, S_REWARD]
    d[D_TERMINAL] = 1.0 if _terminal(c, rec, k) else 0.0
    d[D_VALUE], d[D_SENDER] = value, cfg.identity
    rows.has_delta[k] = True
    ints[k, PEND_HAS] = 0


# --- the worlds (team/batch.py BatchWorldSim): K WorldSims as arrays -------------------
# a world row's ints
(W_TICK, W_TRIAL, W_EPISODE, W_STEP, W_COLL, W_COLLIDED, W_REACHED, W_OVER, W_DONE,
 W_START_TICK) = range(10)
N_WORLD_INTS = 10
W_X, W_Y, W_PHI, W_RET, W_REWARD = range(5)
N_WORLD_FLOATS = 5
# submit() outcomes, as WorldSim.submit names them
SUBMIT_STATUS = ("ok", "idle", "unknown_robot", "stale", "future", "not_acting", "duplicate",
                 "bad_action")
SUB_OK, SUB_IDLE, SUB_UNKNOWN, SUB_STALE, SUB_FUTURE, SUB_NOT_ACTING, SUB_DUPLICATE, \
    SUB_BAD = range(8)
_C = {name: i for i, name in enumerate(P.BATCH_COMMAND_FIELDS)}
C_SEC, C_NSEC, C_ACTION = _C["stamp_sec"], _C["stamp_nanosec"], _C["action"]


class WorldConfig(NamedTuple):
    n_robots: int
    turn_taking: bool
    tick_ns: int
    n_episodes: int
    phase: np.ndarray        # (n_episodes,) PHASE_TRAIN / PHASE_EVAL of each episode
    contacts: np.ndarray     # (n_robots, 2)
    effects: np.ndarray      # (6, 3)
    start: np.ndarray        # (3,) start x, y, phi
    actions: bool            # K > 1: the records carry the robots' actions (moved)


class Worlds(NamedTuple):
    ints: np.ndarray         # (K, N_WORLD_INTS) int64
    floats: np.ndarray       # (K, N_WORLD_FLOATS)
    obstacles: np.ndarray    # (K, n_obstacles, 2)
    actions: np.ndarray      # (K, n_robots) int64: submitted actions of the tick
    submitted: np.ndarray    # (K, n_robots) bool
    ended: np.ndarray        # (K,) bool: the row's episode ended in the last tick
    moved: np.ndarray        # (K, n_robots) int64: each robot's action in the move to the
    #                          row's current record, NO_ACTION where it did not act


@njit(inline="always")
def _acting(wc, w, k, robot):
    """Robot acts in world row k's current step (WorldSim.acting_robots)."""
    ints = w.ints
    if ints[k, W_DONE] or ints[k, W_OVER]:
        return False
    return schedule.acts(robot, ints[k, W_STEP], wc.n_robots, wc.turn_taking)


@njit(inline="always")
def _answers(wc, w, k, robot):
    """The world waits for robot's command row in row k's current step: it acts, or the
    step starts an episode (schedule.answers: an acknowledgement where it does not act)."""
    ints = w.ints
    if ints[k, W_DONE] or ints[k, W_OVER]:
        return False
    return schedule.answers(robot, ints[k, W_STEP], wc.n_robots, wc.turn_taking)


@njit
def _start_episode(wc, w, k):
    """World row k at its episode's start pose (WorldSim._start_episode)."""
    w.floats[k, W_X], w.floats[k, W_Y], w.floats[k, W_PHI] = wc.start[0], wc.start[1], \
        wc.start[2]
    w.floats[k, W_RET], w.floats[k, W_REWARD] = 0.0, 0.0
    w.ints[k, W_STEP], w.ints[k, W_COLL] = 0, 0
    w.ints[k, W_COLLIDED], w.ints[k, W_REACHED], w.ints[k, W_OVER] = 0, 0, 0
    w.submitted[k] = False
    w.moved[k] = NO_ACTION


@njit
def _world_record(wc, c, w, out):
    """The batched step record (K, row length) of the worlds' current tick: each row
    WorldSim.observation() packed as protocol.pack_step does."""
    ints, fl = w.ints, w.floats
    n = wc.n_robots
    for k in range(ints.shape[0]):
        o = out[k]
        stamp = ints[k, W_TICK] * wc.tick_ns
        o[S_SEC], o[S_NSEC], o[S_TICK] = stamp // STAMP_NS, stamp % STAMP_NS, ints[k, W_TICK]
        o[S_TRIAL], o[S_EPISODE], o[S_STEP] = ints[k, W_TRIAL], ints[k, W_EPISODE], \
            ints[k, W_STEP]
        episode = ints[k, W_EPISODE]
        o[_S_PHASE] = wc.phase[min(episode, wc.phase.shape[0] - 1)]
        who = P.NO_ROBOT
        for r in range(n):
            if _acting(wc, w, k, r):
                who = r if wc.turn_taking else ALL_ROBOTS
                break
        o[S_ACTING] = who
        o[S_REWARD], o[_S_COLLIDED], o[S_REACHED] = fl[k, W_REWARD], ints[k, W_COLLIDED], \
            ints[k, W_REACHED]
        o[S_OVER], o[S_DONE] = ints[k, W_OVER], ints[k, W_DONE]
        x, y, phi = fl[k, W_X], fl[k, W_Y], fl[k, W_PHI]
        qz, qw = state.quaternion_from_yaw(phi)
        o[S_X], o[S_Y], o[S_QZ], o[S_QW] = x, y, qz, qw
        for i in range(n):
            px, py = state.contact_point(x, y, phi, wc.contacts[i, 0], wc.contacts[i, 1])
            state.sector_ranges(px, py, phi, w.obstacles[k], c.obstacle_radius,
                                c.sensing_radius, o[N_STEP + i * N_RANGES:N_STEP + (i + 1) * N_RANGES])
            if wc.actions:
                o[N_STEP + n * N_RANGES + i] = w.moved[k, i]


@njit
def _world_submit(wc, w, robot, rows, status):
    """Robot's batched command rows (K, BATCH_COMMAND_FIELDS): ``status[k]`` a
    SUBMIT_STATUS index per row (WorldSim.submit's checks; NO_ACTION: idle)."""
    ints = w.ints
    for k in range(rows.shape[0]):
        a = rows[k, C_ACTION]
        if a == NO_ACTION:
            status[k] = SUB_IDLE
            # at this tick's stamp, where the robot answers but does not act: its
            # acknowledgement of the episode's start (schedule.answers)
            if 0 <= robot < wc.n_robots and _is_int(rows[k, C_SEC]) \
                    and _is_int(rows[k, C_NSEC]) \
                    and _stamp(rows[k, C_SEC], rows[k, C_NSEC]) == ints[k, W_TICK] * wc.tick_ns \
                    and _answers(wc, w, k, robot) and not _acting(wc, w, k, robot):
                w.submitted[k, robot] = True
            continue
        if not 0 <= robot < wc.n_robots:
            status[k] = SUB_UNKNOWN
            continue
        if not (_is_int(rows[k, C_SEC]) and _is_int(rows[k, C_NSEC])):
            status[k] = SUB_STALE
            continue
        stamp, now = _stamp(rows[k, C_SEC], rows[k, C_NSEC]), ints[k, W_TICK] * wc.tick_ns
        if stamp != now:
            status[k] = SUB_STALE if stamp < now else SUB_FUTURE
        elif not _acting(wc, w, k, robot):
            status[k] = SUB_NOT_ACTING
        elif w.submitted[k, robot]:
            status[k] = SUB_DUPLICATE
        elif not (_is_int(a) and 0 <= a < wc.effects.shape[0]):
            status[k] = SUB_BAD
        else:
            w.actions[k, robot], w.submitted[k, robot] = np.int64(a), True
            status[k] = SUB_OK


@njit
def _world_ready(wc, w):
    """(every world has the command rows it waits for this tick: its acting robots'
    actions, every robot's answer at an episode's start; some world waits for
    commands)."""
    ready, waits = True, False
    for k in range(w.ints.shape[0]):
        for r in range(wc.n_robots):
            if _answers(wc, w, k, r):
                waits = True
                if not w.submitted[k, r]:
                    ready = False
    return ready, waits


@njit
def _world_tick(wc, c, w):
    """One batched tick: every active world moves (WorldSim.move) or crosses its episode
    boundary (WorldSim.end_episode; a row holds one trial, so after its last episode it
    is done).  ``ended[k]``: row k's episode ended with this move.  Returns -1, or the
    first row whose acting robot had not acted."""
    ints, fl = w.ints, w.floats
    n = wc.n_robots
    acting = np.zeros(n, dtype=np.bool_)
    for k in range(ints.shape[0]):
        w.ended[k] = False
        if ints[k, W_DONE]:
            continue
        if ints[k, W_OVER]:
            ints[k, W_EPISODE] += 1
            if ints[k, W_EPISODE] < wc.n_episodes:
                _start_episode(wc, w, k)
            else:
                ints[k, W_TRIAL] += 1
                ints[k, W_DONE], ints[k, W_OVER] = 1, 0
                w.moved[k] = NO_ACTION
            ints[k, W_TICK] += 1
            ints[k, W_START_TICK] = ints[k, W_TICK]
            continue
        for r in range(n):
            acting[r] = _acting(wc, w, k, r)
            if acting[r] and not w.submitted[k, r]:
                return k
        for r in range(n):
            w.moved[k, r] = w.actions[k, r] if acting[r] else NO_ACTION
        tx, ty, rot = world.combined_effect(w.actions[k], acting, wc.effects, c.combine_mean)
        x, y, phi, reward, collided, reached = world.step_world(
            fl[k, W_X], fl[k, W_Y], fl[k, W_PHI], tx, ty, rot, w.obstacles[k], c)
        fl[k, W_X], fl[k, W_Y], fl[k, W_PHI] = x, y, phi
        ints[k, W_STEP] += 1
        fl[k, W_RET] += reward
        ints[k, W_COLL] += np.int64(collided)
        fl[k, W_REWARD], ints[k, W_COLLIDED], ints[k, W_REACHED] = reward, collided, reached
        w.submitted[k] = False
        cap = schedule.move_cap(c.max_iterations, wc.turn_taking, n, c.round_unit)
        if schedule.episode_over(ints[k, W_STEP], reached, cap):
            ints[k, W_OVER] = 1
            w.ended[k] = True
        ints[k, W_TICK] += 1
    return -1


# --- what accept_steps, advance and accept_advance report back (one place) -------------
@njit(inline="always")
def _present_rewinds(rows, present):
    """(rows present in the record just accepted, the rows' rewinds so far: REWINDS
    summed)."""
    n, rewinds = 0, 0
    for k in range(present.shape[0]):
        n += present[k]
        rewinds += rows.ints[k, REWINDS]
    return n, rewinds


@njit(inline="always")
def _snapshot_done(rows):
    """(a row's episode ended in the record in progress: a snapshot is due, every row is
    done)."""
    snap, done = False, True
    for k in range(rows.ints.shape[0]):
        snap = snap or rows.snapshot[k]
        done = done and rows.ints[k, STAGE] == DONE
    return snap, done


# --- entry points: the bundles come in as plain tuples (numba types a plain tuple of
# arrays in C, a NamedTuple field by field in Python: ~100x slower per call) and are
# rebuilt as NamedTuples here -------------------------------------------------------

@njit
def accept_steps(cfg_t, rows_t, rec, present):
    """_accept_steps; returns (rows present, the rows' rewinds so far: REWINDS summed)."""
    rows = Rows(*rows_t)
    _accept_steps(Config(*cfg_t), rows, rec, present)
    return _present_rewinds(rows, present)

@njit
def rewind_kept(cfg_t, rows_t, k, rec):
    """Row k of ``rec``, a record taken before the row kept the start it replays (a
    hand-back that came after it, BatchLearnerCore._keep_handed_back): the row goes back
    there (_rewind) when it does; whether it did."""
    cfg, rows = Config(*cfg_t), Rows(*rows_t)
    stamp = _stamp(rec[k, S_SEC], rec[k, S_NSEC])
    if _restart_point(cfg, rows.ints, k, rec, stamp) != POINT_REWIND:
        return False
    _rewind(cfg, rows, k, rec, stamp)
    return True


@njit
def keep_start(cfg_t, rows_t, k, trial, episode, decisions, key, table):
    """_keep_start with the start's table (a hand-back's, BatchLearnerCore.
    _keep_handed_back): the slot it took, or -1 (the row kept that start already)."""
    rows = Rows(*rows_t)
    slot = _keep_start(Config(*cfg_t), rows, k, trial, episode, decisions, key)
    if slot >= 0:
        rows.sv_q[k, slot, 0] = table
    return slot


@njit
def accept_deltas(cfg_t, rows_t, topic_robot, rec, peer_identity):
    return _accept_deltas(Config(*cfg_t), Rows(*rows_t), topic_robot, rec, peer_identity)


@njit
def advance(cfg_t, c_t, rows_t, rec, present, begin):
    """_advance's (waiting, made, acts), then (a row's episode ended: ``snapshot``, every
    row is done)."""
    rows = Rows(*rows_t)
    waiting, made, acts = _advance(Config(*cfg_t), Constants(*c_t), rows, rec, present, begin)
    snap, done = _snapshot_done(rows)
    return waiting, made, acts, snap, done

@njit
def accept_advance(cfg_t, c_t, rows_t, rec, present, key_trial):
    """accept_steps, then (some row present, none with a trial whose stream key
    ``key_trial`` does not hold: BatchLearnerCore._stream_keys has nothing to do) advance
    with ``begin``, in one call: (rows present, rewinds, advanced, then advance's five
    values, or zeros when not advanced).  A learner whose rows never wait for a peer's
    delta takes its usual tick this way (one compiled call instead of two)."""
    rows, cfg = Rows(*rows_t), Config(*cfg_t)
    _accept_steps(cfg, rows, rec, present)
    n, rewinds = _present_rewinds(rows, present)
    keys_due = False
    for k in range(present.shape[0]):
        if present[k] and rec[k, S_TRIAL] != key_trial[k]:
            keys_due = True
    if n == 0 or keys_due:
        return n, rewinds, False, 0, False, False, False, False
    waiting, made, acts = _advance(cfg, Constants(*c_t), rows, rec, present, True)
    snap, done = _snapshot_done(rows)
    return n, rewinds, True, waiting, made, acts, snap, done


@njit
def world_record(wc_t, c_t, w_t, out):
    return _world_record(WorldConfig(*wc_t), Constants(*c_t), Worlds(*w_t), out)

@njit
def world_submit(wc_t, w_t, robot, rows, status):
    return _world_submit(WorldConfig(*wc_t), Worlds(*w_t), robot, rows, status)

@njit
def world_ready(wc_t, w_t):
    return _world_ready(WorldConfig(*wc_t), Worlds(*w_t))

@njit
def world_tick(wc_t, c_t, w_t):
    return _world_tick(WorldConfig(*wc_t), Constants(*c_t), Worlds(*w_t))

@njit
def world_submit_ready(wc_t, w_t, robot, rows, status, counts):
    """world_submit, its outcomes counted (``counts[s]``: rows of SUBMIT_STATUS s), then
    world_ready's first flag: every world whose robots act has all their actions (one
    call per command instead of two)."""
    wc, w = WorldConfig(*wc_t), Worlds(*w_t)
    _world_submit(wc, w, robot, rows, status)
    counts[:] = 0
    for k in range(status.shape[0]):
        counts[status[k]] += 1
    return _world_ready(wc, w)[0]

@njit
def world_step(wc_t, c_t, w_t, out):
    """world_tick, then (no row late) world_record into ``out``: (-1 or the late row,
    rows whose episode ended, every row done, some world waits for commands), one call
    per tick instead of three."""
    wc, c, w = WorldConfig(*wc_t), Constants(*c_t), Worlds(*w_t)
    late = _world_tick(wc, c, w)
    if late >= 0:
        return late, 0, False, False
    _world_record(wc, c, w, out)
    ended, done = 0, True
    for k in range(w.ints.shape[0]):
        ended += w.ended[k]
        done = done and w.ints[k, W_DONE] != 0
    return -1, ended, done, _world_ready(wc, w)[1]

@njit
def start_episode(wc_t, w_t, k):
    return _start_episode(WorldConfig(*wc_t), Worlds(*w_t), k)
