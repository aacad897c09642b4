"""The 13-bit state of one robot (Section 2.2 of the paper).

Bits 0-4: FLOOR(theta / 11.25 deg), theta = bearing of the goal seen from the box
centre, counter-clockwise from the box x-axis, in [0, 360).
Bits 5-12: the 8 obstacle sectors (45 deg each, CCW from the box x-axis) of the
robot's sensing disc, centred on its contact point; sector 0 is the most significant
bit, so the paper's example code ``01000110`` means sectors 1, 5 and 6.

state = theta_bits + 32 * sector_code, 8192 states.

The heading enters ``theta_bits`` through the quaternion (qz, qw) that the world
publishes, so the engine and a learner decoding a ``PoseStamped`` get the same bits.
"""

from __future__ import annotations

import math

import numpy as np

from .jit import njit

N_THETA_BINS = 32
N_SECTORS = 8
N_STATES = N_THETA_BINS * 2 ** N_SECTORS
TWO_PI = 2.0 * math.pi


@njit
def quaternion_from_yaw(phi):
    """(qz, qw) of the rotation by ``phi`` about +z."""
    return math.sin(0.5 * phi), math.cos(0.5 * phi)


@njit
def yaw_from_quaternion(qz, qw):
    return 2.0 * math.atan2(qz, qw)


@njit
def angle_bin(angle, n_bins):
    """Index of the CCW bin of width 2 pi / n_bins from 0 that holds ``angle``."""
    a = angle % TWO_PI
    k = int(math.floor(a * (n_bins / TWO_PI)))
    return min(max(k, 0), n_bins - 1)


@njit
def theta_bits(x, y, qz, qw, goal_x, goal_y):
    """Bits 0-4: the goal bearing in the box frame, in 32 bins."""
    bearing = math.atan2(goal_y - y, goal_x - x)
    return angle_bin(bearing - yaw_from_quaternion(qz, qw), N_THETA_BINS)


@njit
def contact_point(x, y, phi, cx, cy):
    """World position of the box-frame point (cx, cy)."""
    c, s = math.cos(phi), math.sin(phi)
    return x + c * cx - s * cy, y + s * cx + c * cy


@njit
def obstacle_in_sector(px, py, phi, ox, oy, obstacle_radius, sensing_radius):
    """(sector, in_range, centre distance squared) of one obstacle seen from (px, py).

    An obstacle counts when its disc reaches into the sensing disc
    (centre distance < R_s + r); its sector is the one holding its centre, -1 when it
    is out of range (the bearing is only computed for obstacles in range: most are not,
    and their atan2 was 60% of a state's cost).
    """
    dx, dy = ox - px, oy - py
    d2 = dx * dx + dy * dy
    reach = sensing_radius + obstacle_radius
    hit = d2 < reach * reach
    sector = angle_bin(math.atan2(dy, dx) - phi, N_SECTORS) if hit else -1
    return sector, hit, d2


@njit
def sector_code(px, py, phi, obstacles, obstacle_radius, sensing_radius):
    """8-bit obstacle code of a robot at (px, py); sector 0 is the most significant bit."""
    code = 0
    for k in range(obstacles.shape[0]):
        sector, hit, _ = obstacle_in_sector(px, py, phi, obstacles[k, 0], obstacles[k, 1],
                                            obstacle_radius, sensing_radius)
        if hit:
            code |= 1 << (N_SECTORS - 1 - sector)
    return code


@njit
def sector_ranges(px, py, phi, obstacles, obstacle_radius, sensing_radius, out):
    """Fill ``out`` (8,) with the distance to the nearest obstacle surface per sector.

    +inf where no obstacle reaches into the sensing disc: a beam is finite exactly
    when its bit of ``sector_code`` is 1.  This is a robot's 8-beam LaserScan.
    """
    out[:] = np.inf
    for k in range(obstacles.shape[0]):
        sector, hit, d2 = obstacle_in_sector(px, py, phi, obstacles[k, 0], obstacles[k, 1],
                                             obstacle_radius, sensing_radius)
        if hit:
            out[sector] = min(out[sector], max(math.sqrt(d2) - obstacle_radius, 0.0))
    return out


@njit
def robot_state(x, y, phi, cx, cy, obstacles, c):
    """The 13-bit state of the robot at box-frame contact (cx, cy); ``c`` = Constants."""
    qz, qw = quaternion_from_yaw(phi)
    theta = theta_bits(x, y, qz, qw, c.goal_x, c.goal_y)
    px, py = contact_point(x, y, phi, cx, cy)
    return encode_state(theta, sector_code(px, py, phi, obstacles, c.obstacle_radius,
                                           c.sensing_radius))


@njit
def encode_state(theta, code):
    return theta + N_THETA_BINS * code


@njit
def sector_code_of(ranges):
    """8-bit code from 8 beam ranges (a float64 array), sector 0 first: a finite beam is
    a 1 bit.  The one home of the rule (a learner's state from its scan)."""
    code = 0
    for k in range(N_SECTORS):
        if math.isfinite(ranges[k]):
            code |= 1 << (N_SECTORS - 1 - k)
    return code


def sector_code_from_ranges(ranges) -> int:
    """:func:`sector_code_of` of any sequence of 8 ranges (checked)."""
    ranges = np.asarray(ranges, dtype=np.float64)
    if ranges.shape != (N_SECTORS,):
        raise ValueError(f"expected {N_SECTORS} sector ranges, got shape {ranges.shape}")
    return int(sector_code_of(ranges))


def decode_state(s: int):
    """(theta_bits, sector_code) of a state index."""
    return int(s) % N_THETA_BINS, int(s) // N_THETA_BINS


def sector_code_string(code) -> str:
    """The paper's notation, sector 0 first: e.g. '01000110'."""
    return format(int(code), "08b")
