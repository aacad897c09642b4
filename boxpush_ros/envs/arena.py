"""The world behind every env of :mod:`boxpush_ros.envs`: one box, its layout, its robots.

``Arena`` holds what a trial of the engine fixes (parameters, layout, contact points)
and what an episode changes (pose, moves), and moves the box with the engine's own
compiled functions: ``world.combined_effect`` (the robots' actions -> one move),
``world.step_world`` (movement, collision, reward, goal) and ``state.robot_state``
(each robot's 13-bit state from its contact point).  Nothing here is a second model.

Layout seed and random numbers (shared by all the envs):

* ``reset(seed=s)`` seeds the env's ``np_random`` with ``s`` *and* makes ``s`` the layout
  seed: the obstacles are ``world.generate_obstacles(params, s)``, the engine's layout
  for that seed.  Trial k of ``train --seed B`` has layout seed
  ``core.trials.trial_seeds(B, k)[0]``.
* ``reset(options={"layout_seed": s})`` sets the layout seed alone.
* ``reset()`` keeps the current layout (the episodes of a trial share it).  The first
  reset without a seed draws a layout seed from ``np_random`` (OS entropy unless seeded).
* The dynamics draw no random numbers: the start pose is fixed and moves are
  deterministic.  The learner's random numbers are its own; the engine's are
  ``core.rng.decision_uniforms`` (two per decision, see examples/q_learning.py).
"""

from __future__ import annotations

import math

import numpy as np

from ..core import schedule, state, world
from ..core.params import ModelParams, constants

OBSERVATIONS = ("state", "raw")


def model_params(params: ModelParams | None = None, **overrides) -> ModelParams:
    """``params`` (default: the paper's) with ``{name: value}`` overrides, validated."""
    p = params if params is not None else ModelParams()
    if not isinstance(p, ModelParams):
        raise TypeError(f"params must be a ModelParams, got {type(p).__name__}")
    return p.with_overrides(overrides) if overrides else p


def check_render_mode(render_mode, modes):
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"render_mode must be None or one of {', '.join(modes)}, "
                         f"got {render_mode!r}")
    return render_mode


def check_observation(observation: str) -> str:
    if observation not in OBSERVATIONS:
        raise ValueError(f"observation must be one of {', '.join(OBSERVATIONS)}, "
                         f"got {observation!r}")
    return observation


def observation_space(observation: str, spaces, params: ModelParams):
    """``Discrete(8192)``; with ``observation="raw"`` a Dict adding the pose (x, y within
    the arena, phi unbounded) and the robot's 8 sector ranges (+inf where no obstacle is
    in range)."""
    if check_observation(observation) == "state":
        return spaces.Discrete(state.N_STATES)
    return spaces.Dict({
        "state": spaces.Discrete(state.N_STATES),
        "pose": spaces.Box(np.array([0.0, 0.0, -np.inf]),
                           np.array([params.arena_width, params.arena_height, np.inf]),
                           dtype=np.float64),
        "ranges": spaces.Box(0.0, np.inf, shape=(state.N_SECTORS,), dtype=np.float64),
    })


def layout_seed_for(seed, options, np_random, current):
    """The layout seed a reset uses (see the module docstring); ``current`` is the layout
    seed in force (None before the first reset)."""
    if options and options.get("layout_seed") is not None:
        return check_seed(options["layout_seed"], "options['layout_seed']")
    if seed is not None:
        return check_seed(seed, "seed")
    if current is None:
        return int(np_random.integers(0, 2 ** 32))
    return current


def check_seed(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{what} must be an integer >= 0, got {value!r}")
    return int(value)


class Arena:
    """One box pushed by ``len(contacts)`` robots at box-frame ``contacts``."""

    def __init__(self, params: ModelParams, contacts):
        self.params = params
        self.c = constants(params)
        self.effects = world.action_effects(params)
        self.contacts = np.asarray(contacts, dtype=np.float64).reshape(-1, 2)
        self.n_robots = len(self.contacts)
        self.start_pose = (float(params.start_x), float(params.start_y),
                           math.radians(params.start_phi_deg))
        self.layout_seed = None
        self.obstacles = np.zeros((0, 2))
        self.pose = self.start_pose
        self.moves = 0
        self.reached = False
        self.path = [self.pose]
        self._actions = np.zeros(self.n_robots, dtype=np.int64)
        self._acting = np.zeros(self.n_robots, dtype=np.bool_)

    def set_layout(self, layout_seed: int) -> None:
        if layout_seed != self.layout_seed:
            obstacles = world.generate_obstacles(self.params, layout_seed)
            world.check_start_pose(obstacles, self.params, self.c)
            self.obstacles, self.layout_seed = obstacles, layout_seed

    def start(self) -> None:
        """Start an episode: the box at the start pose."""
        self.pose, self.moves, self.reached = self.start_pose, 0, False
        self.path = [self.pose]

    def move(self, actions, acting):
        """One box move from the actions of the robots flagged in ``acting``.

        Returns (reward, collided, reached_goal)."""
        self._actions[:] = actions
        self._acting[:] = acting
        tx, ty, rot = world.combined_effect(self._actions, self._acting, self.effects,
                                            self.c.combine_mean)
        x, y, phi, reward, collided, reached = world.step_world(
            *self.pose, tx, ty, rot, self.obstacles, self.c)
        self.pose = (x, y, phi)
        self.moves += 1
        self.reached = bool(reached)
        self.path.append(self.pose)
        return float(reward), bool(collided), self.reached

    @property
    def truncated(self) -> bool:
        """The episode is over (``schedule.episode_over``) without the goal: the cap."""
        return not self.reached and schedule.episode_over(self.moves, self.reached,
                                                          self.c.max_iterations)

    def state_of(self, robot: int) -> np.int64:
        """The robot's 13-bit state as an ``np.int64`` (the dtype of ``Discrete``)."""
        cx, cy = self.contacts[robot]
        return np.int64(state.robot_state(*self.pose, cx, cy, self.obstacles, self.c))

    def ranges_of(self, robot: int) -> np.ndarray:
        x, y, phi = self.pose
        px, py = state.contact_point(x, y, phi, *self.contacts[robot])
        return state.sector_ranges(px, py, phi, self.obstacles, self.c.obstacle_radius,
                                   self.c.sensing_radius, np.empty(state.N_SECTORS))

    def observe(self, robot: int, observation: str):
        s = self.state_of(robot)
        if observation == "state":
            return s
        return {"state": s, "pose": np.array(self.pose, dtype=np.float64),
                "ranges": self.ranges_of(robot)}

    def check_action(self, action, who: str) -> int:
        if isinstance(action, np.ndarray) and action.shape == ():
            action = action[()]
        if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)) \
                or not 0 <= action < world.N_ACTIONS:
            raise ValueError(f"{who}: action must be an integer in 0..{world.N_ACTIONS - 1}, "
                             f"got {action!r}")
        return int(action)
