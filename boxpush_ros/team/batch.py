"""Trial-batched lockstep, without rclpy: K independent worlds (trials) per tick.

The lockstep costs one round trip per tick whatever a message holds, so a team can
carry K trials at once (msg_docs/step_protocol.md, "Trial-batched lockstep"):

* :class:`BatchWorldSim` steps K :class:`~.world_sim.WorldSim` worlds together, world k
  running trial ``first_trial + k``.  One batched step record per tick holds the K
  worlds' rows, each the single-trial record with its own stamp, trial, episode and
  step; a world whose trial is finished stays in the record as an idle row (``done``).
  Every active world advances one of its own ticks per batched tick, so an active
  world's tick is the batch's tick.
* :class:`BatchLearnerCore` is one robot holding its K trials' learners; it takes a
  batched step record and batched Q-deltas and emits, per tick, one batched command
  (the K actions, ``NO_ACTION`` in rows where it does not act), one batched delta (the
  K transitions, NaN rows where it has none) and the per-trial snapshots.

Both hold their K rows as arrays and do each tick's work for all K in a few compiled
calls (team/batch_kernel.py): the learner's stages (observe, TD, Eq. 4, the shared
replica, the epsilon-greedy decision) are ``LearnerCore``'s, the worlds' moves and
records ``WorldSim``'s, each calling the same ``core`` rules as the headless engine, so
every trial equals ``train``'s and K = 1 is today's protocol.  Python only moves the
arrays between the messages and the compiled calls.  The nodes carrying it are
nodes/batch.py.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from ..core import qlearning, rng, schedule, state, world
from ..core.algorithms import get_spec
from ..core.engine import neighbor_matrix
from ..core.params import constants
from ..core.trials import trial_seeds
from ..core.world import N_ACTIONS
from . import batch_kernel as K
from . import protocol as P
from .learner import Snapshot, introduce, progress_of, snapshot_gap
from .world_sim import (SNAPSHOT_AND_BEFORE, HeldSnapshots, episode_ticks, plan_replay,  # noqa: F401
                        resume_gap, resume_point)


@dataclass
class BatchCommand:
    rows: np.ndarray     # (K, BATCH_COMMAND_FIELDS) values


@dataclass
class BatchDelta:
    rows: np.ndarray     # (K, DELTA_FIELDS) values; a row of NaN: no transition


# A batched learner's progress (msg_docs/recovery.md): K rows of PROGRESS_FIELDS, one
# per trial, every row with the learner's one identity; layout dim[0] ("trials", K, 4 K)
PROGRESS_LAYOUT = [(",".join(P.PROGRESS_FIELDS), len(P.PROGRESS_FIELDS),
                    len(P.PROGRESS_FIELDS))]


def progress_layout(k: int) -> list:
    """layout.dim of a batched learner's progress message (K rows)."""
    return P.batched_layout(PROGRESS_LAYOUT, k)


def pack_progress(rows) -> list:
    """The data of a batched progress message: the K rows' fields, row-major."""
    return [v for row in rows for v in P.pack(P.PROGRESS_FIELDS, row)]


def unpack_progress(data, k: int) -> list:
    """The K PROGRESS_FIELDS rows of a batched progress message; MessageError on a wrong
    length, NaN, or rows that do not share one valid identity."""
    n = len(P.PROGRESS_FIELDS)
    rows = [P.unpack(P.PROGRESS_FIELDS, row, "progress")
            for row in P.batch_rows(data, k, n, "progress")]
    identity = rows[0]["identity"]
    if not P.valid_identity(identity) or any(r["identity"] != identity for r in rows):
        raise P.MessageError("progress: the rows do not share one valid identity")
    return rows


def trial_finished(row: dict, trial: int, n_episodes: int) -> bool:
    """Whether a progress row of a learner's row that runs ``trial`` says the trial is
    over for it (it reports a later trial, or the episode one past the last: msg_docs/
    recovery.md): the world's resume and a finished learner's wait for the others."""
    return row["trial"] > trial or row["episode"] >= n_episodes


class _WorldRow:
    """Row k of a :class:`BatchWorldSim`, read like a one-trial WorldSim (its tick,
    trial, episode, done, and the summaries of its finished episodes)."""

    def __init__(self, batch, k):
        self._b, self._k = batch, k
        self.episodes_done = []

    def _int(self, col):
        return int(self._b.w.ints[self._k, col])

    tick = property(lambda self: self._int(K.W_TICK))
    trial = property(lambda self: self._int(K.W_TRIAL))
    episode = property(lambda self: self._int(K.W_EPISODE))
    done = property(lambda self: bool(self._int(K.W_DONE)))
    over = property(lambda self: bool(self._int(K.W_OVER)))
    episode_start_tick = property(lambda self: self._int(K.W_START_TICK))
    tick_ns = property(lambda self: self._b.tick_ns)


class BatchWorldSim:
    """K worlds stepped together (see the module docstring): world k runs trial
    ``first_trial + k``; the worlds are arrays and each tick's moves and record are one
    compiled call each (team/batch_kernel.py), with WorldSim's rules."""

    def __init__(self, params, algorithm, trials: int, first_trial: int = 0,
                 base_seed: int = 0, tick_ns: int = 100_000_000):
        if trials < 1:
            raise ValueError(f"trials must be >= 1, got {trials}")
        self.params, self.algorithm = params, algorithm
        self.spec = spec = get_spec(algorithm)
        self.c = constants(params)
        n = spec.n_robots
        self.turn_taking = schedule.takes_turns(spec, params)
        self.k = trials
        self.first_trial = first_trial
        self.tick = 0
        self.tick_ns = int(tick_ns)
        self.row_length = P.batched_step_row(n, trials)
        self.layout = P.batched_step_layout(n, trials)
        n_eps = schedule.n_episodes(params)
        self.wc = K.WorldConfig(
            n, self.turn_taking, int(tick_ns), n_eps,
            np.array([P.PHASE_EVAL if schedule.is_eval_episode(params, e) else P.PHASE_TRAIN
                      for e in range(n_eps)], dtype=np.float64),
            np.asarray(params.contacts(algorithm), dtype=np.float64).reshape(n, 2),
            world.action_effects(params),
            np.array([params.start_x, params.start_y, np.radians(params.start_phi_deg)],
                     dtype=np.float64), trials > 1)
        self.seeds = [trial_seeds(base_seed, first_trial + k) for k in range(trials)]
        obstacles = np.zeros((trials, params.n_obstacles, 2))
        for k, (layout_seed, _) in enumerate(self.seeds):
            obstacles[k] = world.generate_obstacles(params, layout_seed)
            world.check_start_pose(obstacles[k], params, self.c)
        self.w = K.Worlds(np.zeros((trials, K.N_WORLD_INTS), dtype=np.int64),
                          np.zeros((trials, K.N_WORLD_FLOATS)), obstacles,
                          np.zeros((trials, n), dtype=np.int64),
                          np.zeros((trials, n), dtype=np.bool_), np.zeros(trials, dtype=np.bool_),
                          np.full((trials, n), P.NO_ACTION, dtype=np.int64))
        self.w.ints[:, K.W_TRIAL] = first_trial + np.arange(trials)
        self._wc_t, self._c_t, self._w_t = tuple(self.wc), tuple(self.c), tuple(self.w)
        for k in range(trials):
            K.start_episode(self._wc_t, self._w_t, k)
        self.worlds = [_WorldRow(self, k) for k in range(trials)]
        self._record = np.empty((trials, self.row_length))
        self._status = np.zeros(trials, dtype=np.int64)
        self._counts = np.zeros(len(K.SUBMIT_STATUS), dtype=np.int64)
        self._done = None           # cached: set by step(), cleared where a row changes
        # (robot, trial) -> the earliest episode of the trial that robot's row can still
        # return to, as a replay left it (replay_for_restarted; a living row also keeps
        # its current and previous episode's start)
        self.reach = {}

    @property
    def done(self) -> bool:
        """Every world has finished its trial (the node asks on every command)."""
        if self._done is None:
            self._done = bool(self.w.ints[:, K.W_DONE].all())
        return self._done

    def record(self) -> np.ndarray:
        """The batched step record of this tick: the K worlds' rows, flat."""
        K.world_record(self._wc_t, self._c_t, self._w_t, self._record)
        return self._record.ravel().copy()

    def submit(self, robot: int, rows) -> list:
        """Robot's batched command (K rows of BATCH_COMMAND_FIELDS): per row 'ok', 'idle'
        (no action in that row) or why world k dropped it."""
        counts = self.submit_counts(robot, rows)
        if counts is None:
            return ["malformed"] * self.k
        return [K.SUBMIT_STATUS[s] for s in self._status]

    def submit_counts(self, robot: int, rows):
        """As :meth:`submit`, the outcomes counted: an array indexed like
        ``K.SUBMIT_STATUS`` (rows ok, idle, dropped per reason), or None when ``rows``
        is not K command rows."""
        got = self.submit_ready(robot, rows)
        return None if got is None else got[0].copy()

    def submit_ready(self, robot: int, rows):
        """(:meth:`submit_counts`'s counts, :meth:`ready` after the submit) in one
        compiled call, or None when ``rows`` is not K command rows (the node's hot path:
        no per-row Python); the counts array is reused by the next call."""
        rows = np.array(rows, dtype=np.float64)     # writable (as on_step's)
        if rows.shape != (self.k, len(P.BATCH_COMMAND_FIELDS)):
            return None
        ready = K.world_submit_ready(self._wc_t, self._w_t, int(robot), rows, self._status,
                                     self._counts)
        return self._counts, ready

    def ready(self) -> bool:
        """Every world whose robots act this tick has all their actions."""
        return K.world_ready(self._wc_t, self._w_t)[0]

    def waits_for_commands(self) -> bool:
        return K.world_ready(self._wc_t, self._w_t)[1]

    def missing(self) -> list:
        """The robots whose command some active world waits for (liveness reports)."""
        n, ints = self.spec.n_robots, self.w.ints
        return sorted({r for k in range(self.k) for r in range(n)
                       if not (ints[k, K.W_DONE] or ints[k, K.W_OVER])
                       and schedule.answers(r, ints[k, K.W_STEP], n, self.turn_taking)
                       and not self.w.submitted[k, r]})

    def step(self, sink) -> None:
        """One batched tick once ``ready()``: every active world moves (or crosses its
        episode boundary); then the record, then the summaries of the episodes that
        ended.  Ticks in which no world waits for a command follow at once."""
        while True:
            # the moves, the record and whether to stop: one compiled call (world_step)
            late, ended, done, waits = K.world_step(self._wc_t, self._c_t, self._w_t,
                                                    self._record)
            if late >= 0:
                raise RuntimeError(f"world {late}: a robot has not acted at tick "
                                   f"{self.worlds[late].tick}")
            self.tick += 1
            self._done = bool(done)
            summaries = [self._summary(k) for k in np.flatnonzero(self.w.ended)] \
                if ended else ()
            sink.publish_record(self._record.ravel().copy())
            for summary in summaries:
                sink.publish_episode(summary)
            if done or waits:
                return

    def rewind_row(self, k: int, episode: int, tick: int) -> None:
        """World k back to the start of its ``episode``, its first observation at ``tick``
        (later than any published), as WorldSim.rewind_to (recovery: the learners' rows
        return to their saved start of that episode when its first record comes)."""
        ints = self.w.ints[k]
        if not 0 <= episode < self.wc.n_episodes:
            raise ValueError(f"cannot rewind world {k} to episode {episode}")
        trial = int(ints[K.W_TRIAL]) - (1 if ints[K.W_DONE] else 0)
        ints[K.W_TRIAL], ints[K.W_EPISODE], ints[K.W_DONE] = trial, episode, 0
        self._done = None
        K.start_episode(self._wc_t, self._w_t, k)
        ints[K.W_TICK] = ints[K.W_START_TICK] = tick
        done = self.worlds[k].episodes_done
        done[:] = [e for e in done if e["episode"] < episode]

    def replay_for_restarted(self, restarted, held: "HeldSnapshots"):
        """Learners came back with new identities (msg_docs/recovery.md, "A batched
        learner restarts", "Several learners lost at once"): ``restarted`` the
        robots, planned together; ``held`` the snapshots the world keeps.  Every active
        row goes back to the **earliest** episode any restarted robot can return to: the
        episode after the newest snapshot of its trial the world holds of it (the trial's
        first episode without one), or the row's own episode when that is earlier (an
        earlier replay took it back), all at one fresh tick.  Each robot that cannot
        return to that episode's start is handed the snapshot that ends the episode
        before it (not always its newest): every restarted robot, and a robot whose row
        began later than that episode in an earlier replay or lost the older start in
        one (``self.reach``; a living row keeps its current and previous episode's
        start).  The trial's first episode needs no snapshot: every row can begin it
        afresh (the kernel's ``POINT_AFRESH``).  The rule is ``world_sim.plan_replay``,
        row by row (the K = 1 world's replay calls the same).  Returns ({row: episode},
        [(robot, trial, payload handed back)], None), or ({}, [], reason) when that is
        not exact: the world holds no such snapshot, or a snapshot does not hold all it
        carries (``snapshot_gap``).  Nothing changes in that case."""
        restarted = sorted(set(restarted))
        targets, hand, reach = {}, [], {}
        for k, row in enumerate(self.worlds):
            if row.done:
                continue
            episode, got, left, reason = plan_replay(self.params, self.algorithm, restarted,
                                                     row.trial, row.episode, held,
                                                     self.reach)
            if reason:
                return {}, [], reason
            hand += got
            reach.update(left)
            targets[k] = episode
        tick = max([self.tick] + [self.worlds[k].tick for k in targets]) + 1  # a fresh stamp
        for k, episode in targets.items():
            self.rewind_row(k, episode, tick)
        self.tick = tick
        self.reach.update(reach)
        return targets, sorted(hand, key=lambda h: h[:2]), None

    def resume(self, progress: list):
        """A restarted batched world continues where its learners are (msg_docs/
        recovery.md, "A batched world restarts"): ``progress`` holds each robot's K
        PROGRESS_FIELDS rows (its latched ``progress``).  Each row by the rule of one
        world (``world_sim.resume_point``, ``resume_gap``): world k goes back to the
        start of the latest episode of its trial that every learner can return to; a
        trial every learner reports finished stays finished; all at one fresh tick
        (past anything the previous world can have published).  Returns None for a
        fresh team (nobody reports an episode), else {row: its episode, None for a
        finished one}.  ValueError (the reason) when a row cannot be resumed exactly;
        nothing changes then."""
        n_eps, ticks = self.wc.n_episodes, episode_ticks(self.params, self.spec.n_robots,
                                                         self.turn_taking)
        plan, tick, fresh = {}, self.tick, True
        for k in range(self.k):
            trial = self.first_trial + k
            rows = [p[k] for p in progress]
            wrong = [r["trial"] for r in rows if 0 <= r["trial"] < trial]
            if wrong:
                raise ValueError(f"a learner reports trial {wrong[0]:.0f} in row {k}, which "
                                 f"runs trial {trial}")
            finished = [trial_finished(r, trial, n_eps) for r in rows]
            if all(finished):
                plan[k], fresh = None, False
                continue
            if any(finished):
                # the world died in the ticks between the trial's end and every learner
                # taking it: a finished row that kept its last episode's start replays
                # that episode with the others (its start's tick is in its report)
                if any(f and (r["trial"] != trial or r["tick"] < 0)
                       for r, f in zip(rows, finished)):
                    raise ValueError(
                        f"trial {trial} is finished for robot(s) "
                        f"{[i for i, f in enumerate(finished) if f]} and not for robot(s) "
                        f"{[i for i, f in enumerate(finished) if not f]}, and a finished "
                        "one kept no start of its last episode: they cannot replay it "
                        "together")
                rows = [dict(r, episode=n_eps - 1) if f else r
                        for r, f in zip(rows, finished)]
            try:
                point = resume_point(rows, ticks)
            except ValueError as e:
                raise ValueError(f"trial {trial}: {e}") from None
            if point is None:           # nobody started this trial: its first episode
                plan[k] = 0
                continue
            fresh = False
            gap = resume_gap(self.params, self.algorithm, dict(enumerate(rows)), point[1])
            if gap:
                raise ValueError(f"cannot resume trial {trial} at episode {point[1]} "
                                 f"exactly: {gap}")
            plan[k], tick = point[1], max(tick, point[2])
        if fresh:
            return None
        for k, episode in plan.items():
            if episode is None:
                self.finish_row(k, tick)
            else:
                self.rewind_row(k, episode, tick)
        self.tick = tick
        return plan

    def finish_row(self, k: int, tick: int) -> None:
        """World k past its trial's last episode (done), its record stamped ``tick``."""
        ints = self.w.ints[k]
        if not ints[K.W_DONE]:
            ints[K.W_TRIAL] += 1        # as the kernel's boundary after the last episode
        ints[K.W_DONE], ints[K.W_OVER] = 1, 0
        self._done = None
        ints[K.W_TICK] = ints[K.W_START_TICK] = tick
        self.w.submitted[k] = False

    def _summary(self, k) -> dict:
        """The episode row k just ended (WorldSim._move's summary)."""
        ints, n = self.w.ints[k], self.spec.n_robots
        moves, episode = int(ints[K.W_STEP]), int(ints[K.W_EPISODE])
        layout_seed, learning_seed = self.seeds[k]
        summary = {"trial": int(ints[K.W_TRIAL]), "episode": episode,
                   "phase": P.PHASE_EVAL if schedule.is_eval_episode(self.params, episode)
                   else P.PHASE_TRAIN,
                   "iterations": schedule.iterations_of(moves, self.turn_taking, n,
                                                        self.c.round_unit),
                   "rounds": schedule.rounds_of(moves, self.turn_taking, n),
                   "reached_goal": int(ints[K.W_REACHED]), "return": float(self.w.floats[k, K.W_RET]),
                   "collisions": int(ints[K.W_COLL]), "layout_seed": layout_seed,
                   "learning_seed": learning_seed}
        self.worlds[k].episodes_done.append(summary)
        return summary


class DropCounts:
    """The K rows' dropped-message counts summed per reason, read live (the mapping
    methods a node's drop report and ``dict()`` use)."""

    def __init__(self, counts):
        self.counts = counts          # (K, len(DROP_REASONS)) int64, updated in place

    def _sum(self) -> dict:
        total = self.counts.sum(axis=0)
        return {name: int(v) for name, v in zip(K.DROP_REASONS, total) if v}

    def items(self):
        return self._sum().items()

    def values(self):
        return self._sum().values()

    def keys(self):
        return self._sum().keys()

    def __getitem__(self, key):
        return self._sum().get(key, 0)

    def get(self, key, default=0):
        return self._sum().get(key, default)

    def __bool__(self):
        return bool(self.counts.any())

    def add(self, reason: str, n: int = 1) -> None:
        """Count a whole-message drop (in row 0's counts)."""
        self.counts[0, K.DROP_REASONS.index(reason)] += n


def relays(spec, trials: int) -> bool:
    """Whether a batched learner of ``spec`` takes every robot's transition from the step
    records instead of its peers' deltas: shared (robots of one table) with K > 1, whose
    records carry the robots' actions (protocol.batched_step_layout).  K = 1 is today's
    protocol: the peers' deltas (msg_docs/step_protocol.md section 4)."""
    return spec.table_of_robot.count(0) > 1 and trials > 1


class BatchLearnerCore:
    """One robot's K trials (see the module docstring): the rows are arrays, and the
    per-tick work is a few compiled calls (team/batch_kernel.py) for all K rows."""

    def __init__(self, params, algorithm, robot_id: int, trials: int, base_seed: int = 0):
        self.spec = spec = get_spec(algorithm)
        if not 0 <= robot_id < spec.n_robots:
            raise ValueError(f"parameter 'robot_id' = {robot_id} is outside [0, "
                             f"{spec.n_robots - 1}] for algorithm '{algorithm}'")
        if trials < 1:
            raise ValueError(f"trials must be >= 1, got {trials}")
        # one identity for the robot's learner (msg_docs/recovery.md), shared by its rows
        self.identity = P.new_identity()
        self.params, self.algorithm, self.base_seed = params, algorithm, base_seed
        self.robot_id = robot_id
        self.k = trials
        n = spec.n_robots
        self.c = constants(params)
        contacts = np.asarray(params.contacts(algorithm), dtype=np.float64).reshape(-1, 2)
        n_eps = schedule.n_episodes(params)
        self.cfg = K.Config(
            robot_id, n, spec.table_of_robot.count(0) > 1, bool(spec.cooperative),
            bool(spec.cooperative and params.coop_pool == "own_pair"),
            schedule.takes_turns(spec, params), bool(params.coop_reset_each_episode),
            float(self.identity), neighbor_matrix(contacts, params.neighbor_range)[robot_id],
            np.array([qlearning.epsilon_for_episode(params, e) for e in range(n_eps)]),
            np.array([schedule.learns_in_episode(params, e) for e in range(n_eps)],
                     dtype=np.bool_), n_eps, relays(spec, trials))
        self.rows = K.new_rows(trials, n, self.cfg.own_pair, (state.N_STATES, N_ACTIONS))
        self.peer_identity = np.full(n, np.nan)
        self.row_length = P.batched_step_row(n, trials)
        # the robots whose deltas this learner reads: a cooperative's neighbours, a K = 1
        # shared replica's peers; none for single, separate and a K > 1 shared replica,
        # which takes every robot's transition from the step records (relay)
        self.peers = [j for j in range(n) if j != robot_id] \
            if spec.cooperative or (self.cfg.shared and not self.cfg.relay) else []
        self._key_trial = np.full(trials, -1.0)   # the trial each row's next_keys is for
        self.from_file = set()       # rows restored from a checkpoint, nothing observed yet
        self._before = {}            # such a row -> the snapshot before its own (or None)
        self.took_before = []        # (row, episode) restored from that one (the node logs)
        self._records = deque()      # (rows, present) of batched step records to process
        self._current = None         # the record in progress
        self._advanced = None        # on_step's advance of it (accept_advance), for poll
        self._done = None
        self.dropped = DropCounts(self.rows.dropped)
        # progress (msg_docs/recovery.md): recomputed after a record in which it can have
        # changed (the first, one after a row's episode end, a rewind, a restore)
        self._progress_due = True
        self._rewinds = 0
        self._progress = self.progress()
        self.progress_changed = True
        # the bundles as plain tuples, as the compiled entry points take them (the arrays
        # are updated in place, so these stay valid)
        self._cfg_t, self._c_t, self._rows_t = tuple(self.cfg), tuple(self.c), tuple(self.rows)

    def set_peer_identity(self, robot: int, identity: float) -> bool:
        """A peer's progress record announced its identity; False if it is not one."""
        if not (0 <= robot < self.spec.n_robots and robot != self.robot_id
                and P.valid_identity(identity)):
            self.dropped.add("foreign")
            return False
        self.peer_identity[robot] = float(identity)
        return True

    @property
    def done(self) -> bool:
        if self._done is None:      # cached between records
            self._done = bool((self.rows.ints[:, K.STAGE] == K.DONE).all())
        return self._done

    @property
    def tables(self) -> np.ndarray:
        """(K, 8192, 6): each row's table, a view."""
        return self.rows.q[:, 0]

    def restore(self, header: dict, table, handed_back: bool = False) -> bool:
        """Row ``trial`` continues from the snapshot (a restarted learner; the world hands
        back its last snapshot of each trial, msg_docs/recovery.md): its table, decision
        counter, trial and episode, as LearnerCore.restore.  Only a row that has not
        observed anything yet takes it (a snapshot sent again changes nothing); False
        when ignored.  A hand-back (``handed_back``: the world's, on ``restore``) that
        comes after the row began (on records of an attempt the world abandoned, re-sent
        before it saw this learner's ``ready``) is kept as the row's start of the
        episode after it (:meth:`_keep_handed_back`): the world replays that episode."""
        trial = int(header["trial"])
        ints = self.rows.ints
        if not 0 <= trial < self.k:
            return False
        if ints[trial, K.LAST_TICK] != K.NONE:
            if handed_back:
                self._keep_handed_back(trial, header, table)
            return False
        k = trial
        ints[k, K.TRIAL], ints[k, K.EPISODE] = trial, int(header["episode"])
        ints[k, K.DECISIONS] = int(header["decisions"])
        ints[k, K.PREV_HAS] = ints[k, K.APP_HAS] = 0
        ints[k, K.START0 + K.ST_VALID] = ints[k, K.START0 + 5 + K.ST_VALID] = 0
        self.rows.q[k, 0] = table
        self.rows.lat_have[k] = False
        seed = trial_seeds(self.base_seed, trial)[1]
        self.rows.keys[k] = self.rows.next_keys[k] = rng.stream_key(np.uint64(seed),
                                                                    np.uint64(self.robot_id))
        self._key_trial[k] = trial
        self._progress_due = True
        self._update_progress()
        return True

    def _keep_handed_back(self, k: int, header: dict, table) -> None:
        """Row k's start of the episode after the handed-back snapshot, as the row would
        have kept it had it taken the snapshot before it began (LearnerCore's
        ``_beginning``, batched): the world's replay of that episode (its step-0 record
        at a later stamp) then rewinds the row there (the kernel's ``_rewind``), instead
        of the row waiting for a tick the replay skipped or taking the replay's first
        record with the memory of the abandoned attempt.  A row that kept a start of that
        episode itself (it began there, exactly) keeps it, as LearnerCore prefers its own
        (replacing it would also make the replay's deltas before now 'stale': a kept
        start's stamp dates the attempt); else the hand-back replaces its older start."""
        trial, episode = int(header["trial"]), int(header["episode"]) + 1
        if episode >= self.cfg.n_episodes or snapshot_gap(self.params, self.algorithm,
                                                          episode):
            return
        seed = trial_seeds(self.base_seed, trial)[1]
        key = np.uint64(rng.stream_key(np.uint64(seed), np.uint64(self.robot_id)))
        if K.keep_start(self._cfg_t, self._rows_t, k, trial, episode,
                        int(header["decisions"]), key, np.array(table, dtype=np.float64)) < 0:
            return          # its own start of that episode: kept
        # a record of that start already taken (the replay's, or the abandoned attempt's
        # re-sent one): the newest goes back there now, as it would on arrival
        pending = ([self._current] if self._current is not None else []) + list(self._records)
        for rec, present in reversed(pending):
            if present[k] and K.rewind_kept(self._cfg_t, self._rows_t, k, rec):
                break
        self._progress_due = True
        self._update_progress()

    def on_step(self, data) -> bool:
        """Take a batched step record; True when some row takes it as a new observation
        (a record it has, or one older than its newest, is dropped: False)."""
        # a writable copy: a read-only view (the node's bytes) would be another compiled
        # signature of every entry point
        rec = np.array(data, dtype=np.float64)
        if rec.size != self.k * self.row_length:
            self.dropped.add("malformed")          # counted once, in row 0's
            return
        rec = rec.reshape(self.k, self.row_length)
        if self.from_file:
            self._first_episode_afresh(rec)
        present = np.zeros(self.k, dtype=np.bool_)
        if not self.peers and self._current is None and not self._records:
            # nothing in progress and no row can wait for a peer: accepted and advanced in
            # one compiled call (poll emits what it made: _advanced)
            n_present, rewinds, advanced, *result = K.accept_advance(
                self._cfg_t, self._c_t, self._rows_t, rec, present, self._key_trial)
        else:
            n_present, rewinds = K.accept_steps(self._cfg_t, self._rows_t, rec, present)
            advanced = False
        if rewinds != self._rewinds:        # a row went back to an episode start
            self._rewinds, self._progress_due = rewinds, True
        if advanced:
            self._current, self._advanced = (rec, present), result
            return True
        if n_present:
            self._records.append((rec, present))
            return True
        return False

    def restore_from_file(self, header: dict, table, before=None) -> bool:
        """As :meth:`restore`, from this learner's own checkpoint (team/batch_checkpoint.py
        ``restore_rows``): the row remembers that, for :meth:`_first_episode_afresh`.
        ``before``: the (header, table) of the snapshot before, or None; with it (or
        when the snapshot ends the trial's first episode, before which a row starts
        afresh) the row can also take the episode before the one after the snapshot,
        and its progress says so (tick ``SNAPSHOT_AND_BEFORE``, msg_docs/recovery.md)."""
        if not self.restore(header, table):
            return False
        k = int(header["trial"])
        self.from_file.add(k)
        if before is not None or int(header["episode"]) == 0:
            self._before[k] = before
        self._progress_due = True
        self._update_progress()
        return True

    def _first_episode_afresh(self, rec):
        """A row restored from its checkpoint that is handed its trial's first episode
        instead (a living world that holds no snapshot of the trial replays it from the
        start, msg_docs/recovery.md: the file can be one snapshot ahead of the world,
        which had not received it when the learner died) starts the trial afresh, as a
        new learner's row: its table at zeros.  Rows that observed something are no
        longer looked at."""
        ints = self.rows.ints
        for k in list(self.from_file):
            if ints[k, K.LAST_TICK] != K.NONE:
                self.from_file.discard(k)
                self._before.pop(k, None)
            elif rec[k, K.S_TRIAL] == k and rec[k, K.S_EPISODE] == 0 and rec[k, K.S_STEP] == 0 \
                    and not rec[k, K.S_OVER] and not rec[k, K.S_DONE] \
                    and ints[k, K.EPISODE] != K.NONE:
                ints[k, K.TRIAL] = ints[k, K.EPISODE] = K.NONE
                ints[k, K.DECISIONS] = 0
                self.rows.q[k] = 0.0
                self.from_file.discard(k)
                self._before.pop(k, None)
                self._progress_due = True
                self._update_progress()
            elif self._before.get(k) is not None and rec[k, K.S_TRIAL] == k \
                    and rec[k, K.S_EPISODE] == ints[k, K.EPISODE] and rec[k, K.S_STEP] == 0 \
                    and not rec[k, K.S_OVER] and not rec[k, K.S_DONE]:
                # handed the episode that its snapshot ended (the file was one episode
                # end ahead of the others): from the snapshot before, which starts it
                header, table = self._before.pop(k)
                if self.restore(header, table):
                    self.took_before.append((k, int(header["episode"])))

    def on_delta(self, topic_robot: int, data):
        rec = np.array(data, dtype=np.float64)
        if rec.size != self.k * K.N_DELTA:
            self.dropped.add("malformed")
            return
        K.accept_deltas(self._cfg_t, self._rows_t, int(topic_robot),
                        rec.reshape(self.k, K.N_DELTA), self.peer_identity)

    def _stream_keys(self, rec, present):
        """The stream key of each row's trial in ``rec`` (a new trial's: rare)."""
        trials = rec[:, K.S_TRIAL]
        new = present & (trials != self._key_trial)
        if not new.any():
            return
        for k in np.flatnonzero(new & (trials >= 0) & (trials == np.floor(trials))):
            seed = trial_seeds(self.base_seed, int(trials[k]))[1]
            self.rows.next_keys[k] = rng.stream_key(np.uint64(seed), np.uint64(self.robot_id))
            self._key_trial[k] = trials[k]

    def poll(self) -> list:
        """Advance the record in progress for all K rows (one compiled call); once every
        row has processed it, emit its batched command and the rows' snapshots.  Deltas
        go out at once (peers may wait for them within this tick: a shared replica's step
        needs every robot's transition)."""
        out = []
        rows = self.rows
        while True:
            if self._advanced is not None:      # on_step advanced it already
                waiting, made, acts, snap, done = self._advanced
                self._advanced = None
            else:
                begin = self._current is None
                if begin:
                    if not self._records:
                        return out
                    self._current = self._records.popleft()
                    self._stream_keys(*self._current)
                rec, present = self._current
                waiting, made, acts, snap, done = K.advance(self._cfg_t, self._c_t,
                                                            self._rows_t, rec, present, begin)
            if made:
                out.append(BatchDelta(rows.delta.copy()))
            if waiting:
                return out      # a row waits for a peer's delta
            if acts:
                out.append(BatchCommand(rows.cmd.copy()))
            if self._progress_due:
                self._update_progress()
            if snap:
                for k in np.flatnonzero(rows.snapshot):
                    out.append(Snapshot(self._snapshot_header(k), rows.q[k].copy()))
                self._progress_due = True    # the next record starts an episode, or ends
            self._current = None
            self._done = bool(done)

    def progress(self) -> list:
        """Each row's PROGRESS_FIELDS, by the K = 1 rule (``progress_of``): the newest
        episode start the row kept and its tick, or the episode after a restored
        snapshot (tick -1), or -1s; a finished row reports its trial and episode
        ``n_episodes`` (one past the last: the trial is over), with the tick of the
        last episode start it kept (-1 if none: a restarted world can replay that
        episode for it, BatchWorldSim.resume)."""
        n_eps = self.cfg.n_episodes
        out = []
        for k, row in enumerate(self.rows.ints.tolist()):     # plain ints: ~10x faster
            starts = [(row[b + K.ST_TRIAL], row[b + K.ST_EPISODE], row[b + K.ST_TICK])
                      for b in (K.START0, K.START0 + 5) if row[b + K.ST_VALID]]
            if row[K.STAGE] == K.DONE:
                last = [s for s in starts if s[:2] == (k, n_eps - 1)]
                out.append({"identity": self.identity, "trial": k, "episode": n_eps,
                            "tick": last[0][2] if last else -1})
                continue
            memory = None if K.NONE in (row[K.TRIAL], row[K.EPISODE]) \
                else (row[K.TRIAL], row[K.EPISODE])
            out.append(progress_of(self.identity, max(starts) if starts else None, memory,
                                   n_eps))
            if k in self._before and out[-1]["tick"] == -1:
                out[-1]["tick"] = SNAPSHOT_AND_BEFORE    # it can take the episode before too
        return out

    def _update_progress(self):
        self._progress_due = False
        progress = self.progress()
        if progress != self._progress:
            self._progress, self.progress_changed = progress, True

    def take_progress(self):
        """The rows' progress (a list of K PROGRESS_FIELDS dicts) when it changed since
        last taken, else None: what a batched learner publishes on ``progress``."""
        if not self.progress_changed:
            return None
        self.progress_changed = False
        return self._progress

    def _snapshot_header(self, k) -> dict:
        ints = self.rows.ints[k]
        return {"trial": int(ints[K.TRIAL]), "episode": int(ints[K.EPISODE]),
                "robot": self.robot_id, "decisions": int(ints[K.DECISIONS]), "n_tables": 1}


class BatchLoopback:
    """A trial-batched team in memory (as :class:`~.loopback.Loopback`): messages are
    delivered in order, or with ``interleave`` (a ``random.Random``) in a random order
    that keeps each (receiver, topic) stream in order, as a reliable DDS topic does.
    ``tamper(receiver, kind, source, data)`` may return extra (receiver, kind, source,
    data) items to deliver next to each message (duplicates, strays).  ``run()`` returns
    (world, learners, {(robot, trial): table})."""

    def __init__(self, params, algorithm, trials: int, base_seed: int = 0,
                 interleave=None, tamper=None):
        self.world = BatchWorldSim(params, algorithm, trials, base_seed=base_seed)
        n = self.world.spec.n_robots
        self.learners = [BatchLearnerCore(params, algorithm, i, trials, base_seed)
                         for i in range(n)]
        introduce(self.learners)
        self.interleave = interleave
        self.tamper = tamper
        self.queue = []
        self.episodes = []
        self.finals = {}

    def publish_record(self, data):
        for i in range(len(self.learners)):
            self.queue.append((i, "step", None, data))

    def publish_episode(self, summary):
        self.episodes.append(summary)

    def publish_scene(self, k):
        pass

    def _take(self):
        if self.interleave is None:
            return self.queue.pop(0)
        heads = {}
        for k, (dest, kind, src, _data) in enumerate(self.queue):
            heads.setdefault((dest, kind, src), k)
        return self.queue.pop(self.interleave.choice(sorted(heads.values())))

    def run(self):
        self.publish_record(self.world.record())
        return self.drain()

    def drain(self):
        """Deliver until nothing is in flight; returns what ``run`` returns."""
        while self.queue:
            item = self._take()
            deliveries = [item] + (list(self.tamper(*item) or []) if self.tamper else [])
            for dest, kind, src, data in deliveries:
                if kind == "step":
                    self.learners[dest].on_step(data)
                elif kind == "restore":         # the world's hand-back (a Snapshot)
                    self.learners[dest].restore(data.header, data.tables[0], handed_back=True)
                else:
                    self.learners[dest].on_delta(src, data)
            dest = item[0]
            for msg in self.learners[dest].poll():
                if isinstance(msg, BatchCommand):
                    self.on_command(dest, msg.rows)
                elif isinstance(msg, BatchDelta):
                    flat = np.ravel(msg.rows)
                    for j, learner in enumerate(self.learners):
                        if dest in learner.peers:       # its subscribers
                            self.queue.append((j, "delta", dest, flat))
                elif isinstance(msg, Snapshot):
                    self.on_snapshot(dest, msg)
        return self.world, self.learners, self.finals

    def on_command(self, robot, rows):
        status = self.world.submit(robot, rows)
        if any(s not in ("ok", "idle") for s in status):
            raise RuntimeError(f"world rejected robot {robot}'s command: {status}")
        if self.world.ready() and not self.world.done:
            self.world.step(self)

    def on_snapshot(self, robot, snapshot):
        self.finals[(robot, int(snapshot.header["trial"]))] = snapshot.tables[0]
