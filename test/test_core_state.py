"""Unit tests of the 13-bit robot state (paper Section 2.2; docs/MODEL.md "State").

Expectations are computed by hand from docs/MODEL.md: theta = goal bearing seen from the
box centre, CCW from the box x-axis, 32 bins of 11.25 deg; 8 obstacle sectors of 45
deg around the robot's contact point, sector 0 the most significant bit.
"""

import math

import numpy as np
import pytest

from boxpush_ros.core import state
from boxpush_ros.core.params import ModelParams, constants

P = ModelParams()
C = constants(P)
R = P.obstacle_radius      # 10
RS = P.sensing_radius      # 100


def quat(phi):
    return math.sin(phi / 2.0), math.cos(phi / 2.0)


def theta_at(box_x, box_y, phi, goal_x, goal_y):
    qz, qw = quat(phi)
    return state.theta_bits(box_x, box_y, qz, qw, goal_x, goal_y)


def goal_in_direction(box_x, box_y, deg, dist=100.0):
    a = math.radians(deg)
    return box_x + dist * math.cos(a), box_y + dist * math.sin(a)


def obstacles(*pts):
    return np.array(pts, dtype=np.float64).reshape(-1, 2)


# ----------------------------------------------------------------------------- theta


def test_theta_goal_straight_ahead_is_bin_0():
    assert theta_at(100.0, 100.0, 0.0, 300.0, 100.0) == 0


def test_theta_boundary_11_25_deg_both_sides():
    gx, gy = goal_in_direction(100.0, 100.0, 11.25 + 1e-6)
    assert theta_at(100.0, 100.0, 0.0, gx, gy) == 1
    gx, gy = goal_in_direction(100.0, 100.0, 11.25 - 1e-6)
    assert theta_at(100.0, 100.0, 0.0, gx, gy) == 0


@pytest.mark.parametrize("deg", [5.0, 50.0, 100.0, 179.0, 181.0, 200.0, 300.0, 350.0])
def test_theta_bins_match_floor_of_angle(deg):
    gx, gy = goal_in_direction(400.0, 300.0, deg)
    assert theta_at(400.0, 300.0, 0.0, gx, gy) == math.floor(deg / 11.25)


def test_theta_359_9_deg_is_bin_31():
    gx, gy = goal_in_direction(100.0, 100.0, 359.9)
    assert theta_at(100.0, 100.0, 0.0, gx, gy) == 31


def test_theta_just_below_zero_wraps_to_bin_31():
    # bearing -1e-12 rad: theta = 360 deg - tiny, must stay in [0, 360) -> bin 31
    assert theta_at(100.0, 100.0, 0.0, 300.0, 100.0 - 2e-10) == 31


def test_theta_rotated_box_phi_90_goal_plus_x_is_270_deg():
    # goal straight +x of the box; box x-axis points +y; goal is 270 deg CCW -> bin 24
    assert theta_at(100.0, 100.0, math.pi / 2, 300.0, 100.0) == 24
    # goal straight +y: along the box x-axis -> 0
    assert theta_at(100.0, 100.0, math.pi / 2, 100.0, 100.0 + 200.0) == 0
    # phi = 180 deg, goal +x and a hair above the axis: bearing +eps, theta =
    # eps - 180 deg = 180 deg + eps -> bin 16
    assert theta_at(100.0, 100.0, math.pi, 300.0, 100.0 + 1e-6) == 16


def test_theta_rotated_box_general_heading():
    # box heading 30 deg, goal at bearing 100 deg -> theta 70 deg -> bin 6
    gx, gy = goal_in_direction(500.0, 300.0, 100.0)
    assert theta_at(500.0, 300.0, math.radians(30.0), gx, gy) == 6
    # box heading 120 deg, goal at bearing 10 deg -> theta -110 = 250 deg -> bin 22
    gx, gy = goal_in_direction(500.0, 300.0, 10.0)
    assert theta_at(500.0, 300.0, math.radians(120.0), gx, gy) == 22


def test_theta_quaternion_input_full_turn_and_sign():
    # phi = 270 deg as (qz, qw) = (sin 135, cos 135): goal +x -> theta = -270 = 90 deg
    qz, qw = math.sin(math.radians(135.0)), math.cos(math.radians(135.0))
    assert state.theta_bits(0.0, 0.0, qz, qw, 100.0, 1e-6) == 8
    # (-qz, -qw) is the same rotation
    assert state.theta_bits(0.0, 0.0, -qz, -qw, 100.0, 1e-6) == 8


def test_theta_at_default_start_pose():
    # (0, 0) -> (800, 700): atan2(700, 800) = 41.19 deg -> bin 3
    assert theta_at(0.0, 0.0, 0.0, 800.0, 700.0) == 3


# ----------------------------------------------------------------------------- contacts


def test_contact_points_team_rotated_90():
    x, y, phi = 500.0, 300.0, math.pi / 2
    expected = {(-60.0, 0.0): (500.0, 240.0), (0.0, -40.0): (540.0, 300.0),
                (0.0, 40.0): (460.0, 300.0)}
    for (cx, cy), (ex, ey) in expected.items():
        px, py = state.contact_point(x, y, phi, cx, cy)
        assert px == pytest.approx(ex, abs=1e-9) and py == pytest.approx(ey, abs=1e-9)


def test_contact_point_single_robot_phi_30():
    phi = math.radians(30.0)
    px, py = state.contact_point(400.0, 300.0, phi, -60.0, 0.0)
    assert px == pytest.approx(400.0 - 60.0 * math.cos(phi), abs=1e-12)
    assert py == pytest.approx(300.0 - 60.0 * math.sin(phi), abs=1e-12)


# ----------------------------------------------------------------------------- sectors


def paper_example_layout(x, y, phi, cx=-60.0, cy=0.0):
    """Discs in sectors 1, 5, 6 of the robot at contact (cx, cy), plus distractors.

    Returns (obstacles, contact point, expected ranges per sector)."""
    c, s = math.cos(phi), math.sin(phi)
    px, py = x + c * cx - s * cy, y + s * cx + c * cy
    placed = [(67.5, 50.0),    # sector 1, surface distance 40
              (247.5, 80.0),   # sector 5, surface distance 70
              (292.5, 105.0),  # sector 6, reaches in (105 < 110), surface 95
              (250.0, 30.0),   # sector 5 again, nearer: range 20
              (10.0, 150.0)]   # sector 0 but out of range (150 > 110)
    pts = [(px + d * math.cos(phi + math.radians(a)), py + d * math.sin(phi + math.radians(a)))
           for a, d in placed]
    ranges = [math.inf] * 8
    ranges[1], ranges[5], ranges[6] = 40.0, 20.0, 95.0
    return obstacles(*pts), (px, py), ranges


@pytest.mark.parametrize("phi_deg", [0.0, 30.0, 120.0, -100.0])
def test_sector_code_reproduces_paper_example(phi_deg):
    phi = math.radians(phi_deg)
    obs, (px, py), _ = paper_example_layout(400.0, 320.0, phi)
    code = state.sector_code(px, py, phi, obs, R, RS)
    assert code == 0b01000110 == 70
    assert state.sector_code_string(code) == "01000110"


@pytest.mark.parametrize("phi_deg,theta", [(0.0, 3), (30.0, 1), (120.0, 25)])
def test_robot_state_of_paper_example(phi_deg, theta):
    # goal bearing from (400, 320): atan2(380, 400) = 43.53 deg; minus heading:
    # 0 -> 43.53 (bin 3), 30 -> 13.53 (bin 1), 120 -> 283.53 (bin 25)
    phi = math.radians(phi_deg)
    obs, _, _ = paper_example_layout(400.0, 320.0, phi)
    s = state.robot_state(400.0, 320.0, phi, -60.0, 0.0, obs, C)
    assert s == theta + 32 * 0b01000110
    assert state.decode_state(s) == (theta, 0b01000110)
    assert 0 <= s < 8192 == state.N_STATES


@pytest.mark.parametrize("phi_deg", [0.0, 30.0, 120.0])
def test_sector_ranges_finite_where_bits_are_one(phi_deg):
    phi = math.radians(phi_deg)
    obs, (px, py), expected = paper_example_layout(400.0, 320.0, phi)
    out = np.zeros(8)
    state.sector_ranges(px, py, phi, obs, R, RS, out)
    for k in range(8):
        if math.isinf(expected[k]):
            assert math.isinf(out[k]), (k, out)
        else:
            assert out[k] == pytest.approx(expected[k], abs=1e-9), (k, out)
    assert state.sector_code_from_ranges(out) == 0b01000110


@pytest.mark.parametrize("k", range(8))
@pytest.mark.parametrize("phi_deg", [0.0, 75.0])
def test_each_sector_maps_to_its_bit(k, phi_deg):
    phi = math.radians(phi_deg)
    px, py = 400.0, 300.0
    a = phi + math.radians(45.0 * k + 22.5)
    obs = obstacles((px + 60.0 * math.cos(a), py + 60.0 * math.sin(a)))
    assert state.sector_code(px, py, phi, obs, R, RS) == 1 << (7 - k)


def test_sector_is_relative_to_box_heading():
    # box heading 90 deg, obstacle straight +x (world) of the robot: relative angle
    # -90 = 270 deg -> sector 6 -> code 00000010
    obs = obstacles((450.0, 300.0 + 1e-9))
    code = state.sector_code(400.0, 300.0, math.pi / 2, obs, R, RS)
    assert state.sector_code_string(code) == "00000010"


def test_obstacle_just_inside_and_outside_sensing_reach():
    px, py = 400.0, 300.0
    a = math.radians(22.5)
    inside = obstacles((px + 109.999 * math.cos(a), py + 109.999 * math.sin(a)))
    outside = obstacles((px + 110.001 * math.cos(a), py + 110.001 * math.sin(a)))
    assert state.sector_code(px, py, 0.0, inside, R, RS) == 0b10000000
    assert state.sector_code(px, py, 0.0, outside, R, RS) == 0
    # exactly R_s + r: centre distance < R_s + r is required -> not detected
    assert state.sector_code(px, py, 0.0, obstacles((px + 110.0, py)), R, RS) == 0
    out = np.zeros(8)
    state.sector_ranges(px, py, 0.0, inside, R, RS, out)
    assert out[0] == pytest.approx(99.999, abs=1e-9)
    assert np.isinf(out[1:]).all()


def test_state_uses_robots_own_contact_point():
    # an obstacle 60 behind the (-60, 0) contact (340, 300) of a box at (400, 300, 0),
    # slightly below the axis: seen by robot 0 in sector 4 (180 deg + tiny), out of
    # range for the side robots at (400, 300 -+ 40): hypot(120, 40) = 126 > 110
    obs = obstacles((280.0, 300.0 - 1e-6))
    # bearing to goal from (400, 300): atan2(400, 400) = 45 deg: avoid the boundary
    # by comparing the sector parts only
    s0 = state.robot_state(400.0, 300.0, 0.0, -60.0, 0.0, obs, C)
    s1 = state.robot_state(400.0, 300.0, 0.0, 0.0, -40.0, obs, C)
    s2 = state.robot_state(400.0, 300.0, 0.0, 0.0, 40.0, obs, C)
    assert s0 // 32 == 0b00001000
    assert s1 // 32 == 0 and s2 // 32 == 0
    assert s0 % 32 == s1 % 32 == s2 % 32


def test_no_obstacles_gives_zero_code():
    assert state.sector_code(10.0, 10.0, 0.3, np.zeros((0, 2)), R, RS) == 0
    assert state.robot_state(0.0, 0.0, 0.0, -60.0, 0.0, np.zeros((0, 2)), C) == 3


def test_encode_state_and_code_helpers():
    assert state.encode_state(7, 0b01000110) == 7 + 32 * 70
    assert state.encode_state(31, 255) == 8191
    assert state.sector_code_string(0b10000001) == "10000001"
    ranges = [1.0, np.inf, np.inf, 3.0, np.inf, np.inf, np.inf, 0.0]
    assert state.sector_code_from_ranges(ranges) == 0b10010001
    with pytest.raises(ValueError):
        state.sector_code_from_ranges([1.0, 2.0])
