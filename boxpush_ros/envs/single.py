"""``BoxPushEnv``: the paper's single robot as a ``gymnasium.Env`` (``boxpush_ros/BoxPush-v0``)."""

from __future__ import annotations

import gymnasium as gym
from gymnasium import spaces

from ..core import world
from ..core.params import ModelParams
from .arena import (Arena, check_observation, check_render_mode, layout_seed_for,
                    model_params, observation_space)


class BoxPushEnv(gym.Env):
    """
    One robot pushes a box past obstacles to a goal (single-agent Q-learning of Rahimi,
    Gibb, Shen and La, "A Comparison of Various Approaches to Reinforcement Learning
    Algorithms for Multi-robot Box Pushing").

    ## Description
    A 120 x 80 box starts at the origin (0, 0) of a 1000 x 700 arena, heading +x, and is
    pushed to a goal disc of radius 30 at (800, 700) past 6 obstacle discs of radius 10
    placed uniformly in [100, 700] x [100, 600] by the layout seed.  The robot sits at the
    middle of the box's rear face (``single_contact``, box frame (-60, 0)).  Each step is
    one box move, computed by the same compiled functions as the headless engine
    (``core.world.combined_effect`` and ``step_world``, ``core.state.robot_state``);
    docs/MODEL.md is the exact model, every number a parameter.

    ## Action Space
    ``Discrete(6)``, the paper's actions 1-6 (``core.world.PUSH_X_POS`` .. ``ROTATE_CW``):

    - 0: push +l along the box's x-axis
    - 1: push -l along the box's x-axis
    - 2: push +l along the box's y-axis
    - 3: push -l along the box's y-axis
    - 4: rotate +dAlpha (counter-clockwise) about the box centre
    - 5: rotate -dAlpha (clockwise)

    with l = ``step_length`` (10) and dAlpha = ``rotation_step_deg`` (10 degrees).

    ## Observation Space
    ``Discrete(8192)``: the robot's 13-bit state, ``theta_bits + 32 * sector_code``.
    ``theta_bits`` (0-31) is the goal bearing seen from the box centre, counter-clockwise
    from the box's x-axis, in 11.25-degree bins; ``sector_code`` (8 bits, sector 0 the most
    significant) flags the 45-degree sectors of the robot's sensing disc (radius
    ``sensing_radius`` = 100 around its contact point) that an obstacle reaches into.
    Returned as an ``np.int64``.

    With ``observation="raw"`` the observation is a ``Dict`` of ``"state"`` (as above),
    ``"pose"`` (box centre x, y and heading phi in radians, float64; phi is not wrapped)
    and ``"ranges"`` (8 float64 distances from the contact point to the nearest obstacle
    surface per sector, +inf where none is in range: the robot's 8-beam LaserScan).

    ## Rewards
    The paper's reward (Section 2.4) of each move:
    ``R = w1 (D_old - D_new) c_d + w2 (cos(phi_new - phi_old) - 0.9) + w3 R_obstacle``
    with w1, w2, w3 = 0.7, 0.05, 0.25, c_d = 0.9, D the distance from the box centre to the
    goal centre and R_obstacle = +1, or -9 when the move would collide (the box leaving
    the arena or touching an obstacle); a colliding move is not applied.

    ## Starting State
    The box at (``start_x``, ``start_y``) = (0, 0) with heading ``start_phi_deg`` = 0 in
    every episode; the obstacle layout stays until the layout seed changes.

    ## Episode End
    - Termination: the box centre is within the goal radius (``info["reached_goal"]``).
    - Truncation: ``max_iterations`` (2000) moves without reaching the goal (the env
      truncates itself; it is registered without a ``TimeLimit``).

    ## Information
    ``reset()`` returns ``{"layout_seed": int}``; ``step()`` returns
    ``{"collided": bool, "reached_goal": bool, "moves": int}``.

    ## Seeding
    ``reset(seed=s)`` seeds ``np_random`` and makes ``s`` the layout seed: the obstacles
    are ``core.world.generate_obstacles(params, s)``, the engine's layout for that seed
    (trial k of ``train --seed B`` has layout seed ``core.trials.trial_seeds(B, k)[0]``).
    ``reset(options={"layout_seed": s})`` sets the layout alone; ``reset()`` keeps the
    current layout (the first unseeded reset draws one from ``np_random``).  The dynamics
    draw no random numbers.  To reproduce ``train --algorithm single`` a learner draws its
    decisions with ``core.rng.decision_uniforms`` (examples/q_learning.py).

    ## Arguments
    ```python
    import gymnasium as gym
    import boxpush_ros.envs  # registers boxpush_ros/BoxPush-v0
    env = gym.make("boxpush_ros/BoxPush-v0", render_mode="rgb_array",
                   observation="state", params=None, step_length=5.0)
    ```
    - ``render_mode``: None or ``"rgb_array"`` (the arena as the path figures draw it,
      the path so far, the box and the sensing disc).
    - ``observation``: ``"state"`` (default) or ``"raw"``.
    - ``params``: a ``core.params.ModelParams`` (default: the paper's).
    - any other keyword: a model parameter override (``ModelParams.with_overrides``),
      e.g. ``max_iterations=500``, ``sensing_radius=80``.

    ## Version History
    - v0: initial version
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, observation: str = "state",
                 params: ModelParams | None = None, **overrides):
        self.render_mode = check_render_mode(render_mode, self.metadata["render_modes"])
        self.observation = check_observation(observation)
        self.params = model_params(params, **overrides)
        self.arena = Arena(self.params, [self.params.single_contact])
        self.action_space = spaces.Discrete(world.N_ACTIONS)
        self.observation_space = observation_space(self.observation, spaces, self.params)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        layout = layout_seed_for(seed, options, self.np_random, self.arena.layout_seed)
        self.arena.set_layout(layout)
        self.arena.start()
        return self.arena.observe(0, self.observation), {"layout_seed": layout}

    def step(self, action):
        if self.arena.layout_seed is None:
            raise RuntimeError("BoxPushEnv.step() called before reset()")
        a = self.arena.check_action(action, "BoxPushEnv.step")
        reward, collided, reached = self.arena.move((a,), (True,))
        info = {"collided": collided, "reached_goal": reached, "moves": self.arena.moves}
        return (self.arena.observe(0, self.observation), reward, reached,
                self.arena.truncated, info)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("BoxPushEnv.render() without a render_mode; use "
                            "render_mode='rgb_array'")
            return None
        from .render import arena_frame
        return arena_frame(self.arena)
