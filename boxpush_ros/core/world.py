"""The box-pushing world: obstacle layout, actions, movement, collision, reward, goal.

Description
    A 120 x 80 box starts at the origin of a 1000 x 700 arena and is pushed to a goal
    disc of radius 30 at (800, 700), past 6 obstacle discs of radius 10 (Section 3.1).

Action Space
    ``Discrete(6)``; indices 0..5 are the paper's actions 1..6 (constants below).
    Translations of ``step_length`` along the box's own axes; rotations of
    ``rotation_step_deg`` about the box centre, which does not move (Section 2.3).

Observation Space
    Per robot, the 13-bit state of :mod:`boxpush_ros.core.state` (8192 states).

Rewards
    R = w1 (D_old - D_new) c_d + w2 (cos(phi_new - phi_old) - 0.9) + w3 R_obstacle,
    D from the goal centre to the box centre; R_obstacle = +1 without collision and
    -9 with one, and a colliding move is not applied (Section 2.4).

Episode End
    The box centre within the goal radius (a terminal transition), or the iteration
    cap (2000) reached.
"""

from __future__ import annotations

import math

import numpy as np

from .jit import njit
from .params import ModelParams

PUSH_X_POS = 0   # paper's action 1: +l along the box x-axis
PUSH_X_NEG = 1   # action 2: -l along the box x-axis
PUSH_Y_POS = 2   # action 3: +l along the box y-axis
PUSH_Y_NEG = 3   # action 4: -l along the box y-axis
ROTATE_CCW = 4   # action 5: +dAlpha about the centre
ROTATE_CW = 5    # action 6: -dAlpha about the centre
N_ACTIONS = 6


def generate_obstacles(params: ModelParams, layout_seed: int) -> np.ndarray:
    """(n_obstacles, 2) obstacle centres, uniform in the placement rectangle.

    The layout has a seed of its own so that all algorithms of a trial share it.
    """
    rng = np.random.default_rng(int(layout_seed))
    low = (params.obstacle_x_min, params.obstacle_y_min)
    high = (params.obstacle_x_max, params.obstacle_y_max)
    return rng.uniform(low, high, size=(params.n_obstacles, 2))


def action_effects(params: ModelParams) -> np.ndarray:
    """(6, 3): per action the box-frame translation (tx, ty) and the rotation (rad)."""
    l, da = params.step_length, math.radians(params.rotation_step_deg)
    return np.array([[l, 0.0, 0.0], [-l, 0.0, 0.0], [0.0, l, 0.0], [0.0, -l, 0.0],
                     [0.0, 0.0, da], [0.0, 0.0, -da]])


@njit
def combined_effect(actions, acting, effects, mean):
    """One move (tx, ty, rot) from the actions of the robots flagged in ``acting``.

    Effects are summed in robot order, then divided by the number of acting robots
    when ``mean`` (the team's joint move); a lone robot's move is its own action's.
    """
    tx = ty = rot = 0.0
    k = 0
    for i in range(actions.shape[0]):
        if acting[i]:
            a = actions[i]
            tx += effects[a, 0]
            ty += effects[a, 1]
            rot += effects[a, 2]
            k += 1
    if mean and k > 1:
        tx, ty, rot = tx / k, ty / k, rot / k
    return tx, ty, rot


@njit
def move_pose(x, y, phi, tx, ty, rot):
    """Translate by (tx, ty) in the box frame and rotate about the centre.

    This is the paper's Eq. 6 with m = tan(phi); the direction vector (cos phi,
    sin phi) fixes the sign that the slope alone leaves open.
    """
    c, s = math.cos(phi), math.sin(phi)
    return x + c * tx - s * ty, y + s * tx + c * ty, phi + rot


@njit
def box_hits_obstacle(x, y, phi, ox, oy, half_length, half_width, radius):
    """True when the box rectangle at (x, y, phi) touches the disc at (ox, oy).

    The disc centre is taken into the box frame and clamped to the rectangle: the
    clamped point is the rectangle's closest point, exact at edges and corners.
    """
    c, s = math.cos(phi), math.sin(phi)
    dx, dy = ox - x, oy - y
    lx, ly = c * dx + s * dy, c * dy - s * dx
    ex = lx - min(max(lx, -half_length), half_length)
    ey = ly - min(max(ly, -half_width), half_width)
    return ex * ex + ey * ey <= radius * radius


@njit
def collides(x, y, phi, obstacles, c):
    """A pose collides when its centre leaves the arena or the box touches an obstacle."""
    if x < 0.0 or x > c.arena_width or y < 0.0 or y > c.arena_height:
        return True
    for k in range(obstacles.shape[0]):
        if box_hits_obstacle(x, y, phi, obstacles[k, 0], obstacles[k, 1], c.half_length,
                             c.half_width, c.obstacle_radius):
            return True
    return False


@njit
def goal_distance(x, y, c):
    dx, dy = c.goal_x - x, c.goal_y - y
    return math.sqrt(dx * dx + dy * dy)


@njit
def step_world(x, y, phi, tx, ty, rot, obstacles, c):
    """One box move.  Returns (x, y, phi, reward, collided, reached_goal).

    A colliding move is not applied: the box stays, R_distance = 0 and
    R_rotation = cos(0) - 0.9.
    """
    nx, ny, nphi = move_pose(x, y, phi, tx, ty, rot)
    collided = collides(nx, ny, nphi, obstacles, c)
    if collided:
        nx, ny, nphi = x, y, phi
    d_old, d_new = goal_distance(x, y, c), goal_distance(nx, ny, c)
    r_obstacle = c.r_collision if collided else c.r_free
    reward = (c.w1 * ((d_old - d_new) * c.c_d)
              + c.w2 * (math.cos(nphi - phi) - c.rotation_offset)
              + c.w3 * r_obstacle)
    return nx, ny, nphi, reward, collided, d_new <= c.goal_radius


def check_start_pose(obstacles: np.ndarray, params: ModelParams, consts) -> None:
    """Raise ValueError when the start pose already collides with an obstacle."""
    if collides(float(params.start_x), float(params.start_y), math.radians(params.start_phi_deg),
                np.ascontiguousarray(obstacles, dtype=np.float64), consts):
        raise ValueError(f"start pose ({params.start_x}, {params.start_y}, "
                         f"{params.start_phi_deg} deg) collides with an obstacle; change "
                         "'start_x'/'start_y' or the layout seed")
