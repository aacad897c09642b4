"""``BoxPushVectorEnv``: B single-robot worlds stepped per call in compiled code.

A ``gymnasium.vector.VectorEnv`` of ``num_envs`` independent :class:`BoxPushEnv` worlds
(each its own layout), stepped by one numba kernel that calls the engine's compiled
``world.combined_effect``, ``world.step_world`` and ``state.robot_state`` for each world.
Autoreset is Gymnasium's default next-step mode (``metadata["autoreset_mode"]``): the
step after a world's episode ended ignores that world's action, puts its box back at the
start pose and returns its first observation with reward 0 and both flags False.
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..core import schedule, state, world
from ..core.jit import njit
from ..core.params import ModelParams, constants
from .arena import check_seed, model_params


@njit
def first_bad_action(actions, done, n_actions):
    """Index of the first action outside 0..n_actions-1 of a world that steps, or -1."""
    for b in range(actions.shape[0]):
        if not done[b] and (actions[b] < 0 or actions[b] >= n_actions):
            return b
    return -1


@njit
def step_worlds(actions, poses, moves, done, obstacles, contact, effects, start, c, obs,
                rewards, terminated, truncated):
    """One step of every world b (next-step autoreset), in one thread: a thread pool
    costs more than it gains on a shared 2-core machine (BENCHMARKS.md).  Actions
    must be valid (``first_bad_action``)."""
    acting = np.ones(1, dtype=np.bool_)
    for b in range(actions.shape[0]):
        if done[b]:
            poses[b, 0], poses[b, 1], poses[b, 2] = start[0], start[1], start[2]
            moves[b] = 0
            done[b] = False
            rewards[b] = 0.0
            terminated[b] = False
            truncated[b] = False
        else:
            tx, ty, rot = world.combined_effect(actions[b:b + 1], acting, effects,
                                                c.combine_mean)
            x, y, phi, r, _, reached = world.step_world(poses[b, 0], poses[b, 1], poses[b, 2],
                                                        tx, ty, rot, obstacles[b], c)
            poses[b, 0], poses[b, 1], poses[b, 2] = x, y, phi
            moves[b] += 1
            rewards[b] = r
            done[b] = schedule.episode_over(moves[b], reached, c.max_iterations)
            terminated[b] = reached
            truncated[b] = done[b] and not reached
        obs[b] = state.robot_state(poses[b, 0], poses[b, 1], poses[b, 2], contact[0],
                                   contact[1], obstacles[b], c)


class BoxPushVectorEnv(VectorEnv):
    """``num_envs`` single-robot box-pushing worlds (observations, actions, reward and
    episode end of :class:`~boxpush_ros.envs.BoxPushEnv`, ``observation="state"``).

    Spaces: ``single_observation_space = Discrete(8192)``, ``single_action_space =
    Discrete(6)``, batched to ``MultiDiscrete``; ``step()`` returns int64 states, float64
    rewards, bool flags and an empty info dict.

    Layouts: ``reset(seed=s)`` seeds ``np_random`` and gives world b the layout seed
    ``s + b`` (Gymnasium's per-sub-env seeds); ``seed`` may also be a list of B layout
    seeds, and ``options={"layout_seeds": [...]}`` sets them alone (e.g. trials'
    ``core.trials.trial_seeds(base, k)[0]``).  ``reset()`` keeps the layouts; the first
    unseeded reset draws them from ``np_random``.  Keyword arguments: ``params`` and model
    parameter overrides, as for ``BoxPushEnv``.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, params: ModelParams | None = None, **overrides):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) \
                or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.num_envs = int(num_envs)
        self.params = model_params(params, **overrides)
        self.render_mode = None
        p = self.params
        self._c = constants(p)
        self._effects = world.action_effects(p)
        self._start = np.array([p.start_x, p.start_y, math.radians(p.start_phi_deg)])
        self._contact = np.asarray(p.single_contact, dtype=np.float64)
        self.single_observation_space = spaces.Discrete(state.N_STATES)
        self.single_action_space = spaces.Discrete(world.N_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        B = self.num_envs
        self.layout_seeds = None
        self._obstacles = np.zeros((B, p.n_obstacles, 2))
        self._poses = np.zeros((B, 3))
        self._moves = np.zeros(B, dtype=np.int64)
        self._done = np.ones(B, dtype=np.bool_)
        self._obs = np.zeros(B, dtype=np.int64)
        self._rewards = np.zeros(B)
        self._terminated = np.zeros(B, dtype=np.bool_)
        self._truncated = np.zeros(B, dtype=np.bool_)
        self._actions = np.zeros(B, dtype=np.int64)

    def reset(self, *, seed=None, options=None):
        B = self.num_envs
        if seed is not None and not isinstance(seed, (int, np.integer)):
            seeds = [check_seed(s, "seed[b]") for s in seed]
            if len(seeds) != B:
                raise ValueError(f"reset(seed=[...]) needs {B} seeds, got {len(seeds)}")
            super().reset(seed=seeds[0])
        else:
            super().reset(seed=seed)
            if seed is not None:
                seeds = [check_seed(seed, "seed") + b for b in range(B)]
            elif self.layout_seeds is None:
                seeds = [int(v) for v in self.np_random.integers(0, 2 ** 32, size=B)]
            else:
                seeds = self.layout_seeds
        if options and options.get("layout_seeds") is not None:
            seeds = [check_seed(s, "options['layout_seeds'][b]")
                     for s in options["layout_seeds"]]
            if len(seeds) != B:
                raise ValueError(f"options['layout_seeds'] needs {B} seeds, got {len(seeds)}")
        if seeds != self.layout_seeds:
            for b, s in enumerate(seeds):
                if self.layout_seeds is None or self.layout_seeds[b] != s:
                    self._obstacles[b] = world.generate_obstacles(self.params, s)
                    world.check_start_pose(self._obstacles[b], self.params, self._c)
            self.layout_seeds = list(seeds)
        self._done[:] = True  # the kernel's autoreset branch starts every world
        self._run(self._actions)
        return self._obs.copy(), {}

    def step(self, actions):
        if self.layout_seeds is None:
            raise RuntimeError("BoxPushVectorEnv.step() called before reset()")
        a = np.asarray(actions)
        if a.shape != (self.num_envs,) or a.dtype.kind not in "iu":
            raise ValueError(f"actions must be {self.num_envs} integers in 0..5, got "
                             f"shape {a.shape} dtype {a.dtype}")
        self._run(a.astype(np.int64, copy=False))
        return (self._obs.copy(), self._rewards.copy(), self._terminated.copy(),
                self._truncated.copy(), {})

    def _run(self, actions):
        bad = first_bad_action(actions, self._done, world.N_ACTIONS)
        if bad >= 0:
            raise ValueError(f"actions[{bad}] = {actions[bad]} is outside 0..5")
        step_worlds(actions, self._poses, self._moves, self._done, self._obstacles,
                    self._contact, self._effects, self._start, self._c, self._obs,
                    self._rewards, self._terminated, self._truncated)

    @property
    def poses(self) -> np.ndarray:
        """(num_envs, 3) current box poses (x, y, phi)."""
        return self._poses.copy()
