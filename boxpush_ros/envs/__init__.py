"""The box-pushing model through the standard RL APIs (pure: no ROS 2).

* :class:`BoxPushEnv` -- the single robot as a ``gymnasium.Env``, registered as
  ``boxpush_ros/BoxPush-v0`` (``gym.make`` after ``import boxpush_ros.envs``; its
  ``vector_entry_point`` is :class:`BoxPushVectorEnv`, so ``gym.make_vec`` gives the
  compiled vector env).
* :class:`BoxPushVectorEnv` -- B single-robot worlds per ``step()`` in compiled code.
* :func:`parallel_env` -- the three-robot team with joint moves (PettingZoo ``ParallelEnv``).
* :func:`aec_env` / :func:`env` / :class:`raw_env` -- the turn-taking team (PettingZoo
  ``AECEnv``), with PettingZoo's factory conventions.

All of them move the box with the engine's compiled functions (``core.world``,
``core.state``); see :mod:`boxpush_ros.envs.arena` for the layout seed and the random
numbers, docs/EXTENDING.md for a Q-learning loop that reproduces ``train``.
"""

from __future__ import annotations

import gymnasium

from .single import BoxPushEnv
from .team import AGENTS, BoxPushTeamParallelEnv, aec_env, env, parallel_env, raw_env
from .vector import BoxPushVectorEnv

ENV_ID = "boxpush_ros/BoxPush-v0"

__all__ = ["ENV_ID", "AGENTS", "BoxPushEnv", "BoxPushVectorEnv", "BoxPushTeamParallelEnv",
           "parallel_env", "aec_env", "env", "raw_env"]

if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point="boxpush_ros.envs.single:BoxPushEnv",
                       vector_entry_point="boxpush_ros.envs.vector:BoxPushVectorEnv")
