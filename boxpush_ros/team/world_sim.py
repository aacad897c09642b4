"""WorldSim: the simulation authority of the distributed run, without rclpy.

It owns the box, obstacles and goal, runs trials and episodes, says which robots act
in each step, takes their actions and applies them with the same compiled functions
as the headless engine.  The ``world_sim`` node only moves its outputs to topics.

Driving it (the node, ``team.loopback`` and ``testing.team_bag`` all do exactly this):
publish ``observation()``; ``submit`` each acting robot's action; once ``ready()``,
call ``step(sink)``, which applies the move and, at an episode's end, crosses the
episode boundary, telling ``sink`` (a :class:`WorldSink`) what to publish in order.

A world's episode-start state is fully determined by (trial, episode) and the tick at
which the episode began (``episode_start_tick``): ``_start_trial``/``_start_episode``
rebuild it, so returning to an episode's start needs no saved pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..core import schedule, state, world
from ..core.algorithms import get_spec
from ..core.params import ModelParams, constants
from ..core.trials import trial_seeds
from . import protocol as P
from .learner import snapshot_gap


@dataclass
class Observation:
    """What the world publishes for one tick."""
    stamp_ns: int
    step: dict                 # STEP_FIELDS values
    pose: tuple                # x, y, qz, qw
    phi: float
    ranges: np.ndarray         # (n_robots, 8) sector ranges, +inf where empty


class WorldSink(Protocol):
    """Where :meth:`WorldSim.step` sends what the world publishes, in this order."""

    def publish_observation(self, obs: Observation) -> None:
        """Every observation (the step record and the tools' topics)."""

    def publish_episode(self, summary: dict) -> None:
        """An episode's summary (EPISODE_FIELDS), after its episode_over observation."""

    def publish_scene(self) -> None:
        """A new trial's layout, before its first observation."""


@dataclass
class WorldSim:
    params: ModelParams
    algorithm: str
    trials: int = 1
    first_trial: int = 0
    base_seed: int = 0
    tick_ns: int = 100_000_000
    episodes_done: list = field(default_factory=list)

    def __post_init__(self):
        self.spec = get_spec(self.algorithm)
        self.turn_taking = schedule.takes_turns(self.spec, self.params)
        self._acting = (-1, [])     # (step index, its acting robots): acting_robots
        self.c = constants(self.params)
        self.effects = world.action_effects(self.params)
        self.contacts = np.asarray(self.params.contacts(self.algorithm), dtype=np.float64) \
            .reshape(self.spec.n_robots, 2)
        self.n_episodes = schedule.n_episodes(self.params)
        self.tick = 0
        self.trial = self.first_trial
        self.done = False
        self._start_trial()
        self.episode_start_tick = self.tick   # the tick of the episode's first observation
        # (robot, trial) -> the earliest episode of the trial that robot can still return
        # to, as a replay left it (plan_replay)
        self.reach = {}

    # --- lifecycle ---------------------------------------------------------------
    def _start_trial(self):
        self.layout_seed, self.learning_seed = trial_seeds(self.base_seed, self.trial)
        self.obstacles = np.ascontiguousarray(world.generate_obstacles(self.params, self.layout_seed))
        world.check_start_pose(self.obstacles, self.params, self.c)
        self.episode = 0
        self._start_episode()

    def _start_episode(self):
        p = self.params
        self.x, self.y, self.phi = float(p.start_x), float(p.start_y), float(np.radians(p.start_phi_deg))
        self.step_index = 0
        self.ret, self.coll = 0.0, 0
        self.last = {"reward": 0.0, "collided": 0, "reached_goal": 0}
        self.over = False
        self.actions = {}

    def episode_after(self, trial: int, episode: int):
        """(trial, episode) that follows ``episode`` of ``trial`` (None after the last)."""
        if episode + 1 < self.n_episodes:
            return trial, episode + 1
        if trial + 1 < self.first_trial + self.trials:
            return trial + 1, 0
        return None

    def replay_for_restarted(self, restarted, held: "HeldSnapshots"):
        """Learners came back with new identities (msg_docs/recovery.md, "A learner
        restarts", "Several learners lost at once"): ``restarted`` the robots, planned
        together; ``held`` the snapshots the world keeps.  The world goes back to the
        start of the earliest episode of its trial any restarted robot can return to,
        at a fresh tick, and names the snapshots to hand back (:func:`plan_replay`, the
        rule the batched world applies to each of its rows).  Returns ((trial,
        episode), [(robot, trial, payload handed back)], None); (None, [], None) when the
        run is done (nothing to replay); (None, [], reason) when the replay would not be
        exact.  Nothing changes unless it replays."""
        if self.done:
            return None, [], None
        episode, hand, reach, reason = plan_replay(self.params, self.algorithm, restarted,
                                                   self.trial, self.episode, held,
                                                   self.reach)
        if reason:
            return None, [], reason
        if episode == 0 and self.trial > self.first_trial:
            # a trial's first episode: a restarted learner that restored a snapshot of
            # this trial from its own checkpoint (one the world never got) begins it from
            # its snapshot that ends the trial before, which the world hands back
            last = (self.trial - 1, self.n_episodes - 1)
            hand = [(r, last[0], got[1]) for r in sorted(set(restarted))
                    if (got := held.ending(r, *last)) is not None]
        self.rewind_to(self.trial, episode, self.tick + 1)    # a fresh stamp
        self.reach.update(reach)
        return (self.trial, episode), hand, None

    def rewind_to(self, trial: int, episode: int, tick: int):
        """Return to the start of ``episode`` of ``trial`` (recovery, msg_docs/recovery.md),
        its first observation at ``tick`` (later than any published: stamps never repeat).

        An episode's start is fully determined by its trial and index; the summaries of
        the episodes from there on are forgotten: they will be run again.
        """
        if not (self.first_trial <= trial < self.first_trial + self.trials
                and 0 <= episode < self.n_episodes):
            raise ValueError(f"cannot rewind to trial {trial} episode {episode}")
        self.done = False
        if trial != self.trial or not hasattr(self, "obstacles"):
            self.trial = trial
            self._start_trial()
        self.episode = episode
        self._start_episode()
        self.tick = self.episode_start_tick = tick
        self.episodes_done[:] = [e for e in self.episodes_done
                                 if (e["trial"], e["episode"]) < (trial, episode)]

    def resume_point(self, progress: list):
        """Where a (re)started world continues, from every learner's progress record
        (:func:`resume_point`, the rule for one world)."""
        return resume_point(progress, episode_ticks(self.params, self.spec.n_robots,
                                                    self.turn_taking))

    @property
    def phase(self) -> int:
        return P.PHASE_EVAL if schedule.is_eval_episode(self.params, self.episode) \
            else P.PHASE_TRAIN

    def acting_robots(self) -> list:
        if self.done or self.over:
            return []
        # (asked several times a tick: the observation, each submit, ready)
        if self._acting[0] != self.step_index:
            n = self.spec.n_robots
            self._acting = (self.step_index, [r for r in range(n) if schedule.acts(
                r, self.step_index, n, self.turn_taking)])
        return self._acting[1]

    # --- outputs -----------------------------------------------------------------
    def observation(self) -> Observation:
        sec, nsec = P.split_stamp(self.tick * self.tick_ns)
        acting = self.acting_robots()
        qz, qw = state.quaternion_from_yaw(self.phi)
        if not acting:
            who = P.NO_ROBOT
        else:
            who = acting[0] if self.turn_taking else P.ALL_ROBOTS
        step = {"stamp_sec": sec, "stamp_nanosec": nsec, "tick": self.tick, "trial": self.trial,
                "episode": self.episode, "step": self.step_index, "phase": self.phase,
                "acting_robot": who, "episode_over": int(self.over), "done": int(self.done),
                "x": self.x, "y": self.y, "qz": qz, "qw": qw, **self.last}
        ranges = np.empty((self.spec.n_robots, state.N_SECTORS))
        for i, (cx, cy) in enumerate(self.contacts):
            px, py = state.contact_point(self.x, self.y, self.phi, cx, cy)
            state.sector_ranges(px, py, self.phi, self.obstacles, self.c.obstacle_radius,
                                self.c.sensing_radius, ranges[i])
        return Observation(self.tick * self.tick_ns, step, (self.x, self.y, qz, qw), self.phi, ranges)

    # --- inputs ------------------------------------------------------------------
    def action_of_effect(self, tx: float, ty: float, rot: float):
        """Action index whose effect is exactly (tx, ty, rot), or None."""
        for a in range(world.N_ACTIONS):
            if (self.effects[a, 0], self.effects[a, 1], self.effects[a, 2]) == (tx, ty, rot):
                return a
        return None

    def submit(self, robot: int, stamp: int, action) -> str:
        """Take robot's action for the step stamped ``stamp``: 'ok' or why it was dropped."""
        if not 0 <= robot < self.spec.n_robots:
            return "unknown_robot"
        if stamp != self.tick * self.tick_ns:
            return "stale" if stamp < self.tick * self.tick_ns else "future"
        if robot not in self.acting_robots():
            return "not_acting"
        if robot in self.actions:
            return "duplicate"
        if action is None:
            return "bad_action"
        self.actions[robot] = action
        return "ok"

    def ready(self) -> bool:
        acting = self.acting_robots()
        return bool(acting) and all(r in self.actions for r in acting)

    def missing(self) -> list:
        return [r for r in self.acting_robots() if r not in self.actions]

    def step(self, sink: WorldSink):
        """The team driver's one call per step, once ``ready()``: apply the move and publish the next observation; if that ended the
        episode, publish its summary, cross the boundary (:meth:`end_episode`), publish
        a new trial's scene and the next episode's first observation (or 'done').
        Returns the summary of the episode that ended, else None."""
        summary = self.move()
        sink.publish_observation(self.observation())
        if summary is not None:
            sink.publish_episode(summary)
            if self.end_episode():
                sink.publish_scene()
            sink.publish_observation(self.observation())
        return summary

    def advance(self):
        """Apply the step's actions (or, with an episode over, start the next one).

        Returns an episode summary dict when an episode ended, else None.
        """
        if self.over:
            self.end_episode()
            return None
        return self.move()

    def move(self):
        """Apply the acting robots' actions: one tick.  Returns the episode's summary
        when this move ended it (``over``), else None."""
        summary = self._move()
        self.tick += 1
        return summary

    def end_episode(self) -> bool:
        """The episode boundary (after the episode_over observation): one tick to the
        next episode, the next trial, or done.  True when a new trial (a new layout)
        began."""
        if not self.over:
            raise RuntimeError(f"end_episode at tick {self.tick}: the episode is not over")
        trial = self.trial
        self._next_episode()
        self.tick += 1
        self.episode_start_tick = self.tick
        return self.trial != trial and not self.done

    def _move(self):
        n = self.spec.n_robots
        acts = np.zeros(n, dtype=np.int64)
        acting = np.zeros(n, dtype=np.bool_)
        for r in self.acting_robots():
            if r in self.actions:
                acts[r], acting[r] = self.actions[r], True
            else:   # (on_timeout 'skip', which stepped without them, was removed)
                raise RuntimeError(f"robot {r} has not acted at tick {self.tick}")
        tx, ty, rot = world.combined_effect(acts, acting, self.effects, self.c.combine_mean)
        self.x, self.y, self.phi, reward, collided, reached = world.step_world(
            self.x, self.y, self.phi, tx, ty, rot, self.obstacles, self.c)
        self.step_index += 1
        self.ret += reward
        self.coll += int(collided)
        self.last = {"reward": reward, "collided": int(collided), "reached_goal": int(reached)}
        self.actions = {}
        cap = schedule.move_cap(self.c.max_iterations, self.turn_taking, n,
                                self.c.round_unit)
        if schedule.episode_over(self.step_index, reached, cap):
            self.over = True
            summary = {"trial": self.trial, "episode": self.episode, "phase": self.phase,
                       "iterations": schedule.iterations_of(
                           self.step_index, self.turn_taking, n, self.c.round_unit),
                       "rounds": schedule.rounds_of(self.step_index, self.turn_taking, n),
                       "reached_goal": int(reached), "return": self.ret,
                       "collisions": self.coll, "layout_seed": self.layout_seed,
                       "learning_seed": self.learning_seed}
            self.episodes_done.append(summary)
            return summary
        return None

    def _next_episode(self):
        self.episode += 1
        if self.episode < self.n_episodes:
            self._start_episode()
            return
        self.trial += 1
        if self.trial < self.first_trial + self.trials:
            self._start_trial()
        else:
            self.done = True
            self.over = False


# --- learners restarted while the world lives (msg_docs/recovery.md): one rule, used by
# WorldSim (K = 1) and by each row of BatchWorldSim (team/batch.py) ----------------------
class HeldSnapshots:
    """What a world keeps of each robot's ``q_table`` snapshots for restarted learners
    (msg_docs/recovery.md): per robot and trial the newest and the newest of an
    earlier episode, each as (header, payload) -- the payload is what the world hands
    back (the node: the message's bytes; in memory: the Snapshot).  Two, because
    learners lost at once can need the snapshot before a robot's newest
    (:func:`plan_replay`)."""

    def __init__(self):
        self._kept = {}         # (robot, trial) -> [(header, payload)], newest first

    def add(self, robot: int, header: dict, payload) -> None:
        """Keep a snapshot of ``robot`` (its header's trial and episode; one of an
        episode held replaces it, one older than both held is not kept)."""
        key, episode = (int(robot), int(header["trial"])), header["episode"]
        others = [h for h in self._kept.get(key, ()) if h[0]["episode"] != episode]
        self._kept[key] = sorted(others + [(header, payload)],
                                 key=lambda h: -h[0]["episode"])[:2]

    def forget_before(self, trial: int) -> None:
        """Drop what is held of the trials before ``trial`` (a K = 1 world runs its
        trials in sequence: it needs the current one's and the one before's only)."""
        for key in [k for k in self._kept if k[1] < trial]:
            del self._kept[key]

    def newest(self, robot: int, trial: int):
        """(header, payload) of the robot's newest snapshot of the trial, or None."""
        kept = self._kept.get((robot, trial))
        return kept[0] if kept else None

    def ending(self, robot: int, trial: int, episode: int):
        """(header, payload) of the robot's snapshot of the trial that ends ``episode``,
        or None when the world does not hold it."""
        return next((h for h in self._kept.get((robot, trial), ())
                     if h[0]["episode"] == episode), None)


def plan_replay(params: ModelParams, algorithm: str, restarted, trial: int, episode: int,
                held: HeldSnapshots, reach: dict):
    """Where one trial, now in ``episode``, goes back to for the ``restarted`` robots
    (planned together), and what the world hands back (msg_docs/recovery.md, "Several
    learners lost at once").  The trial goes back to the **earliest** episode any
    restarted robot can return to: the episode after the newest snapshot of the trial
    ``held`` has of it (the trial's first episode without one), or ``episode`` when that
    is earlier (an earlier replay took it back).  Each robot that cannot return to that
    episode's start by itself is handed the snapshot that ends the episode before it
    (not always its newest): every restarted robot, and one whose learner began later
    than that episode in an earlier replay or lost the older start in one (``reach``:
    (robot, trial) -> the earliest episode a replay left it able to return to; a living
    learner keeps its current and previous episode's start).  A trial's first episode
    needs no snapshot: it is begun afresh.  Returns (episode, [(robot, trial, payload)],
    {(robot, trial): the earliest episode it can return to after this replay}, None), or
    (episode, [], {}, reason) when the replay would not be exact: the world holds no
    such snapshot, or a snapshot does not hold all the learner carries into that episode
    (``snapshot_gap``)."""
    restarted = set(restarted)
    newest = [held.newest(r, trial) for r in sorted(restarted)]
    target = min([episode] + [0 if h is None else int(h[0]["episode"]) + 1 for h in newest])
    hand, left = [], {}
    for r in range(get_spec(algorithm).n_robots):
        can = max(reach.get((r, trial), -1), episode - 1)
        if r not in restarted and can <= target:
            left[(r, trial)] = can          # it goes back there by itself
            continue
        left[(r, trial)] = target
        if target == 0:
            continue                        # a trial's first episode: afresh
        got = held.ending(r, trial, target - 1)
        if got is None:
            return target, [], {}, (
                f"trial {trial} goes back to episode {target}, and the world holds no "
                f"snapshot of robot {r}'s episode {target - 1} (it "
                f"{'restarted' if r in restarted else f'can return to episode {can}'} only)")
        hand.append((r, trial, got[1]))
    gap = snapshot_gap(params, algorithm, target)
    if gap:
        return target, [], {}, f"cannot rejoin trial {trial} episode {target} exactly: {gap}"
    return target, hand, left, None


# --- a restarted world resumes (msg_docs/recovery.md): one rule for a world, used by
# WorldSim (K = 1) and by each row of BatchWorldSim (team/batch.py) ---------------------
def episode_ticks(params: ModelParams, n_robots: int, turn_taking: bool) -> int:
    """The most ticks an episode takes: its moves (``schedule.move_cap``) and the tick
    that crosses its boundary."""
    c = constants(params)
    return schedule.move_cap(c.max_iterations, turn_taking, n_robots, c.round_unit) + 1


# a progress record's tick when the learner was restored from a snapshot and holds the
# snapshot before it too (msg_docs/recovery.md): it can return to the reported episode
# or the one before; -1: to the reported one only
SNAPSHOT_AND_BEFORE = -2


def resume_point(progress: list, ticks_per_episode: int):
    """Where a (re)started world continues, from every learner's progress record
    (PROGRESS_FIELDS) for it: None for a fresh team, else (trial, episode, tick);
    ValueError (the reason) when no episode start is one every learner can return to.

    A learner that reports an episode from its memory can return to that episode's
    start and the previous one's (it keeps both); one restored from a snapshot
    (tick -1) only to the reported one, or also to the previous one when it holds the
    snapshot before too (tick -2: a batched row restored from its checkpoint journal,
    which keeps two); a new learner (trial -1) only to a trial's first episode.  The latest start they all can return to; a tick past anything the
    previous world can have published to them (two episodes past the newest reported
    start), so no learner takes it as stale.
    """
    known = [p for p in progress if p["trial"] >= 0]
    if not known:
        return None
    common = None
    for p in known:
        t, e = int(p["trial"]), int(p["episode"])
        back = p["tick"] >= 0 or p["tick"] == SNAPSHOT_AND_BEFORE
        starts = {(t, e), (t, e - 1)} if back and e > 0 else {(t, e)}
        common = starts if common is None else common & starts
    fresh = len(known) < len(progress)
    if fresh:
        common = {c for c in common if c[1] == 0}
    if not common:
        reached = ", ".join(f"trial {int(p['trial'])} episode {int(p['episode'])}"
                            + (" (from a snapshot)" if p["tick"] < 0 else "")
                            for p in known)
        raise ValueError(f"the learners can return to no common episode start (they "
                         f"report {reached}" + ("; a new learner, without a checkpoint "
                                                "of this run, can start a trial only"
                                                if fresh else "") + ")")
    trial, episode = max(common)
    last = max(int(p["tick"]) for p in known)
    return trial, episode, max(last, 0) + 2 * ticks_per_episode + 1


def resume_gap(params: ModelParams, algorithm: str, progress: dict, episode: int):
    """Why the learners (robot -> progress record) cannot take a restarted world to
    ``episode`` exactly: one was restored from a snapshot that does not hold all it
    carries (``snapshot_gap``); None when they can."""
    for robot, p in sorted(progress.items()):
        if p["trial"] >= 0 and p["tick"] < 0:   # restored from a snapshot
            gap = snapshot_gap(params, algorithm, episode)
            if gap:
                return f"robot {robot} was restored from a snapshot, and {gap}"
    return None
