"""The three-robot team as PettingZoo environments.

* :func:`parallel_env` -- :class:`BoxPushTeamParallelEnv`, a ``ParallelEnv``: the three
  robots act together and the box makes one joint move, the mean of their action
  effects (``combine="sum"`` adds them): the dynamics of the separate and shared
  algorithms.
* :func:`aec_env` (also :func:`env`) -- :class:`raw_env` wrapped as PettingZoo wraps its
  AEC envs: an ``AECEnv`` in which the robots act in turn, ``robot_0, robot_1, robot_2,
  robot_0, ...``, each turn one box move of the acting robot's action alone: the
  dynamics of the cooperative algorithm.  The two are different teams, so neither is a
  conversion of the other (``is_parallelizable`` is False).

Agents are ``robot_0..robot_2`` at the box-frame contact points ``team_contacts``
(rear, left, right).  Each agent observes its own 13-bit state (``Discrete(8192)``)
from its own contact point (``observation="raw"`` adds the pose and that robot's 8
sector ranges) and has ``Discrete(6)`` actions.  Every robot that acted in a move gets
that move's reward (the reward that the algorithms' TD updates use): in the parallel env
all three, in the AEC env the acting robot (the others get 0 for that move).  All agents
terminate when the box reaches the goal and are truncated at ``max_iterations`` moves.
Layout seed and ``reset(seed=...)`` as in :mod:`boxpush_ros.envs.arena`.  Keyword
options: ``render_mode``, ``observation``, ``params`` and model parameter overrides,
e.g. ``parallel_env(combine="sum", max_iterations=500)``.
"""

from __future__ import annotations

import gymnasium
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils import wrappers

from ..core import schedule, world
from ..core.params import ModelParams
from .arena import (Arena, check_observation, check_render_mode, layout_seed_for,
                    model_params, observation_space)

N_TEAM = 3
AGENTS = tuple(f"robot_{i}" for i in range(N_TEAM))


class _TeamBase:
    """What both team envs share: parameters, arena, spaces, seeding, rendering."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def _setup(self, render_mode, observation, params, overrides):
        self.render_mode = check_render_mode(render_mode, self.metadata["render_modes"])
        self.observation = check_observation(observation)
        self.params = model_params(params, **overrides)
        self.arena = Arena(self.params, self.params.team_contacts)
        self.possible_agents = list(AGENTS)
        self.agents = []
        self.robot_of = {a: i for i, a in enumerate(self.possible_agents)}
        self._observation_spaces = {a: observation_space(self.observation, spaces, self.params)
                                    for a in self.possible_agents}
        self._action_spaces = {a: spaces.Discrete(world.N_ACTIONS) for a in self.possible_agents}
        self.np_random, self.np_random_seed = seeding.np_random()

    def observation_space(self, agent):
        return self._observation_spaces[agent]

    def action_space(self, agent):
        return self._action_spaces[agent]

    def _start(self, seed, options):
        if seed is not None:
            self.np_random, self.np_random_seed = seeding.np_random(seed)
        layout = layout_seed_for(seed, options, self.np_random, self.arena.layout_seed)
        self.arena.set_layout(layout)
        self.arena.start()
        self.agents = list(self.possible_agents)
        return layout

    def _info(self, collided, reached):
        return {"collided": collided, "reached_goal": reached, "moves": self.arena.moves}

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn(f"{type(self).__name__}.render() without a render_mode; "
                                  "use render_mode='rgb_array'")
            return None
        from .render import arena_frame
        return arena_frame(self.arena)

    def close(self):
        pass


class BoxPushTeamParallelEnv(_TeamBase, ParallelEnv):
    """Joint moves of the three-robot team (see the module docstring)."""

    metadata = dict(_TeamBase.metadata, name="boxpush_team_v0")

    def __init__(self, render_mode: str | None = None, observation: str = "state",
                 params: ModelParams | None = None, **overrides):
        self._setup(render_mode, observation, params, overrides)

    def reset(self, seed=None, options=None):
        layout = self._start(seed, options)
        obs = {a: self.arena.observe(self.robot_of[a], self.observation) for a in self.agents}
        return obs, {a: {"layout_seed": layout} for a in self.agents}

    def step(self, actions):
        if not self.agents:
            raise RuntimeError("step() after the episode ended (or before reset())")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"step(): no action for {', '.join(missing)} (every robot acts "
                             "in every joint move)")
        acts = [self.arena.check_action(actions[a], f"step(): {a}") for a in self.agents]
        reward, collided, reached = self.arena.move(acts, (True,) * N_TEAM)
        truncated = self.arena.truncated
        agents = self.agents
        obs = {a: self.arena.observe(self.robot_of[a], self.observation) for a in agents}
        info = self._info(collided, reached)
        out = (obs, dict.fromkeys(agents, reward), dict.fromkeys(agents, reached),
               dict.fromkeys(agents, truncated), {a: dict(info) for a in agents})
        if reached or truncated:
            self.agents = []
        return out


class raw_env(_TeamBase, AECEnv):
    """Turn-taking moves of the three-robot team (see the module docstring)."""

    metadata = dict(_TeamBase.metadata, name="boxpush_cooperative_v0",
                    is_parallelizable=False)

    def __init__(self, render_mode: str | None = None, observation: str = "state",
                 params: ModelParams | None = None, **overrides):
        AECEnv.__init__(self)
        self._setup(render_mode, observation, params, overrides)

    def observe(self, agent):
        return self.arena.observe(self.robot_of[agent], self.observation)

    def reset(self, seed=None, options=None):
        layout = self._start(seed, options)
        self.agent_selection = self._turn()
        self.rewards = dict.fromkeys(self.agents, 0.0)
        self._cumulative_rewards = dict.fromkeys(self.agents, 0.0)
        self.terminations = dict.fromkeys(self.agents, False)
        self.truncations = dict.fromkeys(self.agents, False)
        self.infos = {a: {"layout_seed": layout} for a in self.agents}

    def step(self, action):
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        a = self.arena.check_action(action, f"step(): {agent}")
        move = self.arena.moves
        acting = [schedule.acts(i, move, N_TEAM, True) for i in range(N_TEAM)]
        assert acting[self.robot_of[agent]]
        reward, collided, reached = self.arena.move([a] * N_TEAM, acting)
        truncated = self.arena.truncated
        self._cumulative_rewards[agent] = 0.0
        self.rewards = dict.fromkeys(self.agents, 0.0)
        self.rewards[agent] = reward
        info = self._info(collided, reached)
        self.infos = {x: dict(info) for x in self.agents}
        if reached or truncated:
            self.terminations = dict.fromkeys(self.agents, reached)
            self.truncations = dict.fromkeys(self.agents, truncated)
        self.agent_selection = self._turn()
        self._accumulate_rewards()

    def _turn(self):
        """The agent whose turn the next move is (``schedule.turn_of``)."""
        return self.possible_agents[schedule.turn_of(self.arena.moves, N_TEAM)]


def parallel_env(**options) -> BoxPushTeamParallelEnv:
    """The joint-move team as a PettingZoo ``ParallelEnv``."""
    return BoxPushTeamParallelEnv(**options)


def aec_env(**options):
    """The turn-taking team as a PettingZoo ``AECEnv``, with PettingZoo's usual wrappers
    (actions checked against the action space, calls checked for order)."""
    e = raw_env(**options)
    e = wrappers.AssertOutOfBoundsWrapper(e)
    return wrappers.OrderEnforcingWrapper(e)


env = aec_env
