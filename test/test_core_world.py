"""Unit tests of the world: actions, movement (Eq. 6), collision, reward, goal.

docs/MODEL.md "World" to "Reward".  Expected numbers are worked out by hand in each test.
"""

import math

import numpy as np
import pytest

from boxpush_ros.core import world
from boxpush_ros.core.params import ModelParams, constants

P = ModelParams()
C = constants(P)
L = 10.0
DA = math.radians(10.0)
W1, W2, W3, CD = 0.7, 0.05, 0.25, 0.9
NO_OBS = np.zeros((0, 2))
GOAL = (800.0, 700.0)


def obstacles(*pts):
    return np.array(pts, dtype=np.float64).reshape(-1, 2)


def dist_to_goal(x, y):
    return math.hypot(GOAL[0] - x, GOAL[1] - y)


def effects():
    return world.action_effects(P)


# ----------------------------------------------------------------------------- actions


def test_action_constants_and_effects():
    assert (world.PUSH_X_POS, world.PUSH_X_NEG, world.PUSH_Y_POS, world.PUSH_Y_NEG,
            world.ROTATE_CCW, world.ROTATE_CW, world.N_ACTIONS) == (0, 1, 2, 3, 4, 5, 6)
    expected = np.array([[L, 0, 0], [-L, 0, 0], [0, L, 0], [0, -L, 0], [0, 0, DA],
                         [0, 0, -DA]])
    np.testing.assert_allclose(effects(), expected, rtol=0, atol=1e-15)


def test_action_effects_follow_params():
    p = P.with_overrides({"step_length": 4.0, "rotation_step_deg": 30.0})
    e = world.action_effects(p)
    assert e[0, 0] == 4.0 and e[3, 1] == -4.0
    assert e[4, 2] == pytest.approx(math.pi / 6) and e[5, 2] == pytest.approx(-math.pi / 6)


# ----------------------------------------------------------------------------- movement


def eq6(x0, y0, phi, sign, l=L):
    m = math.tan(phi)
    k = math.sqrt(1.0 / (1.0 + m * m))
    return x0 + sign * l * k, y0 + sign * m * l * k


def test_move_action0_phi30_matches_eq6_plus_branch():
    phi = math.radians(30.0)
    x, y, nphi = world.move_pose(500.0, 300.0, phi, L, 0.0, 0.0)
    ex, ey = eq6(500.0, 300.0, phi, +1)
    assert x == pytest.approx(ex, abs=1e-12) and y == pytest.approx(ey, abs=1e-12)
    assert nphi == phi


def test_move_action1_phi30_matches_eq6_minus_branch():
    phi = math.radians(30.0)
    x, y, _ = world.move_pose(500.0, 300.0, phi, -L, 0.0, 0.0)
    ex, ey = eq6(500.0, 300.0, phi, -1)
    assert x == pytest.approx(ex, abs=1e-12) and y == pytest.approx(ey, abs=1e-12)


def test_move_action0_phi150_takes_eq6_minus_branch():
    # heading 150 deg points to -x: the + push along the box axis is Eq. 6's - branch
    phi = math.radians(150.0)
    x, y, _ = world.move_pose(500.0, 300.0, phi, L, 0.0, 0.0)
    ex, ey = eq6(500.0, 300.0, phi, -1)
    assert x == pytest.approx(ex, abs=1e-12) and y == pytest.approx(ey, abs=1e-12)
    assert x < 500.0 and y > 300.0


def test_move_action2_phi30_moves_along_box_y_axis():
    # box y-axis at heading 30 deg is the direction 120 deg: (-sin 30, cos 30)
    phi = math.radians(30.0)
    x, y, _ = world.move_pose(500.0, 300.0, phi, 0.0, L, 0.0)
    assert x == pytest.approx(500.0 - 5.0, abs=1e-12)
    assert y == pytest.approx(300.0 + 10.0 * math.sqrt(3) / 2, abs=1e-12)
    x, y, _ = world.move_pose(500.0, 300.0, phi, 0.0, -L, 0.0)
    assert x == pytest.approx(505.0, abs=1e-12)
    assert y == pytest.approx(300.0 - 5.0 * math.sqrt(3), abs=1e-12)


def test_rotation_leaves_centre():
    phi = math.radians(30.0)
    assert world.move_pose(500.0, 300.0, phi, 0.0, 0.0, DA) == (500.0, 300.0, phi + DA)
    assert world.move_pose(500.0, 300.0, phi, 0.0, 0.0, -DA) == (500.0, 300.0, phi - DA)


def test_step_world_applies_eq6_move_without_collision():
    phi = math.radians(30.0)
    x, y, nphi, r, coll, goal = world.step_world(500.0, 300.0, phi, L, 0.0, 0.0, NO_OBS, C)
    ex, ey = eq6(500.0, 300.0, phi, +1)
    assert (x, y) == pytest.approx((ex, ey), abs=1e-12)
    assert not coll and not goal


# ----------------------------------------------------------------------------- combined


def test_combined_effect_mean_of_three():
    tx, ty, rot = world.combined_effect(np.array([0, 2, 4]), np.array([True, True, True]),
                                        effects(), True)
    assert tx == pytest.approx(L / 3, abs=1e-14)
    assert ty == pytest.approx(L / 3, abs=1e-14)
    assert rot == pytest.approx(DA / 3, abs=1e-14)


def test_combined_effect_opposite_actions_cancel():
    tx, ty, rot = world.combined_effect(np.array([0, 1, 5]), np.array([True, True, True]),
                                        effects(), True)
    assert tx == 0.0 and ty == 0.0 and rot == pytest.approx(-DA / 3, abs=1e-14)


def test_combined_effect_sum_mode():
    tx, ty, rot = world.combined_effect(np.array([0, 2, 4]), np.array([True, True, True]),
                                        effects(), False)
    assert (tx, ty) == pytest.approx((L, L), abs=1e-14)
    assert rot == pytest.approx(DA, abs=1e-14)


def test_combined_effect_single_acting_robot_is_its_own_action():
    for acting_idx, (etx, ety, erot) in ((0, (L, 0, 0)), (1, (0, -L, 0)), (2, (0, 0, -DA))):
        acting = np.array([i == acting_idx for i in range(3)])
        tx, ty, rot = world.combined_effect(np.array([0, 3, 5]), acting, effects(), True)
        assert (tx, ty, rot) == pytest.approx((etx, ety, erot), abs=1e-14)
    tx, ty, rot = world.combined_effect(np.array([2]), np.array([True]), effects(), True)
    assert (tx, ty, rot) == (0.0, L, 0.0)


# ----------------------------------------------------------------------------- collision

HL, HW, RAD = 60.0, 40.0, 10.0


def hits(x, y, phi, ox, oy):
    return world.box_hits_obstacle(x, y, phi, ox, oy, HL, HW, RAD)


def test_disc_touching_edges():
    # right edge x = 560, top edge y = 340 of the box at (500, 300, 0)
    assert hits(500.0, 300.0, 0.0, 570.0, 300.0)
    assert not hits(500.0, 300.0, 0.0, 570.001, 300.0)
    assert hits(500.0, 300.0, 0.0, 500.0, 350.0)
    assert not hits(500.0, 300.0, 0.0, 500.0, 350.001)
    assert hits(500.0, 300.0, 0.0, 430.0, 280.0)        # left edge x = 440, 10 away
    assert not hits(500.0, 300.0, 0.0, 429.999, 280.0)
    assert hits(500.0, 300.0, 0.0, 520.0, 310.0)        # centre inside the box


def test_disc_near_corner_uses_diagonal_distance():
    # corner (560, 340); offset (6, 8) is exactly 10 away
    assert hits(500.0, 300.0, 0.0, 566.0, 348.0)
    assert not hits(500.0, 300.0, 0.0, 566.0, 348.001)
    # (8, 8) off the corner: within 10 of both edge lines but 11.3 from the corner
    assert not hits(500.0, 300.0, 0.0, 568.0, 348.0)
    assert hits(500.0, 300.0, 0.0, 565.0, 345.0)        # 7.07 from the corner


def test_rotated_box_collision():
    phi = math.radians(30.0)
    c, s = math.cos(phi), math.sin(phi)

    def world_pt(lx, ly):
        return 500.0 + c * lx - s * ly, 300.0 + s * lx + c * ly

    # along the box x-axis, edge at local x = 60
    assert hits(500.0, 300.0, phi, *world_pt(69.999, 0.0))
    assert not hits(500.0, 300.0, phi, *world_pt(70.001, 0.0))
    # along the box y-axis, edge at local y = -40
    assert hits(500.0, 300.0, phi, *world_pt(0.0, -49.999))
    assert not hits(500.0, 300.0, phi, *world_pt(0.0, -50.001))
    # corner (60, 40) local, diagonal offset (6, 8) * 0.9999 and * 1.0001
    assert hits(500.0, 300.0, phi, *world_pt(60 + 6 * 0.9999, 40 + 8 * 0.9999))
    assert not hits(500.0, 300.0, phi, *world_pt(60 + 6 * 1.0001, 40 + 8 * 1.0001))


def test_rotation_changes_what_collides():
    # disc at (565, 335): local (65, 35) for phi = 0 -> 5 from the right edge: hit.
    assert hits(500.0, 300.0, 0.0, 565.0, 335.0)
    # at phi = 45 deg: local ((65+35)/sqrt2, (35-65)/sqrt2) = (70.7, -21.2): 10.7 away
    assert not hits(500.0, 300.0, math.pi / 4, 565.0, 335.0)
    # phi = 90 deg: the long side is along world y; disc 70 above the centre touches
    assert hits(500.0, 300.0, math.pi / 2, 500.0, 370.0)
    assert not hits(500.0, 300.0, math.pi / 2, 550.001, 300.0)  # width side at x = 540
    assert hits(500.0, 300.0, math.pi / 2, 549.999, 300.0)


def test_collides_arena_bounds():
    assert not world.collides(0.0, 0.0, 0.0, NO_OBS, C)
    assert world.collides(-0.001, 100.0, 0.0, NO_OBS, C)
    assert world.collides(100.0, -0.001, 0.0, NO_OBS, C)
    assert not world.collides(1000.0, 700.0, 0.0, NO_OBS, C)
    assert world.collides(1000.001, 100.0, 0.0, NO_OBS, C)
    assert world.collides(100.0, 700.001, 0.0, NO_OBS, C)


def test_collides_with_any_obstacle():
    obs = obstacles((100.0, 100.0), (570.0, 300.0))
    assert world.collides(500.0, 300.0, 0.0, obs, C)
    obs = obstacles((100.0, 100.0), (570.5, 300.0))
    assert not world.collides(500.0, 300.0, 0.0, obs, C)


def test_colliding_move_not_applied_arena():
    # from the origin, -x leaves the arena
    x, y, phi, r, coll, goal = world.step_world(0.0, 0.0, 0.0, -L, 0.0, 0.0, NO_OBS, C)
    assert coll and not goal
    assert (x, y, phi) == (0.0, 0.0, 0.0)
    assert r == pytest.approx(W2 * (1.0 - 0.9) + W3 * (-9.0), abs=1e-12)
    assert r == pytest.approx(-2.245, abs=1e-12)


def test_colliding_move_not_applied_obstacle():
    obs = obstacles((575.0, 300.0))   # +10 along x brings the edge to 570: 5 away
    phi = 0.0
    x, y, nphi, r, coll, goal = world.step_world(500.0, 300.0, phi, L, 0.0, 0.0, obs, C)
    assert coll and (x, y, nphi) == (500.0, 300.0, 0.0)
    assert r == pytest.approx(-2.245, abs=1e-12)
    # a rotation that swings a corner into a disc is not applied either
    obs = obstacles((560.0 - 3.0, 340.0 + 12.0))  # 12.4 from the corner at phi = 0
    assert not world.collides(500.0, 300.0, 0.0, obs, C)
    x, y, nphi, r, coll, _ = world.step_world(500.0, 300.0, 0.0, 0.0, 0.0, DA, obs, C)
    assert coll and nphi == 0.0 and r == pytest.approx(-2.245, abs=1e-12)


# ----------------------------------------------------------------------------- reward


def test_reward_distance_term_pure_x_move():
    x, y, phi, r, coll, _ = world.step_world(100.0, 100.0, 0.0, L, 0.0, 0.0, NO_OBS, C)
    assert (x, y, phi) == (110.0, 100.0, 0.0) and not coll
    d_old, d_new = math.hypot(700.0, 600.0), math.hypot(690.0, 600.0)
    r_dist = W1 * (d_old - d_new) * CD
    assert r_dist == pytest.approx(0.63 * 7.5692, abs=1e-3)   # 921.954 - 914.385
    assert r == pytest.approx(r_dist + W2 * (1.0 - 0.9) + W3 * 1.0, abs=1e-12)


def test_reward_moving_away_is_negative_distance_term():
    x, y, phi, r, coll, _ = world.step_world(100.0, 100.0, 0.0, 0.0, -L, 0.0, NO_OBS, C)
    assert (x, y) == (100.0, 90.0)
    r_dist = W1 * (math.hypot(700.0, 600.0) - math.hypot(700.0, 610.0)) * CD
    assert r_dist < 0
    assert r == pytest.approx(r_dist + 0.005 + 0.25, abs=1e-12)


def test_reward_rotation_term():
    x, y, phi, r, coll, _ = world.step_world(500.0, 300.0, 0.2, 0.0, 0.0, DA, NO_OBS, C)
    assert (x, y) == (500.0, 300.0) and phi == pytest.approx(0.2 + DA)
    expected = W2 * (math.cos(math.radians(10.0)) - 0.9) + W3 * 1.0
    assert r == pytest.approx(expected, abs=1e-12)
    assert r == pytest.approx(0.05 * 0.0848077530 + 0.25, abs=1e-9)
    _, _, _, r2, _, _ = world.step_world(500.0, 300.0, 0.2, 0.0, 0.0, -DA, NO_OBS, C)
    assert r2 == pytest.approx(expected, abs=1e-12)


def test_reward_weights_follow_params():
    p = P.with_overrides({"w1": 1.0, "w2": 0.0, "w3": 0.0, "c_d": 1.0})
    c = constants(p)
    _, _, _, r, _, _ = world.step_world(100.0, 100.0, 0.0, L, 0.0, 0.0, NO_OBS, c)
    assert r == pytest.approx(math.hypot(700.0, 600.0) - math.hypot(690.0, 600.0), abs=1e-12)


# ----------------------------------------------------------------------------- goal


def test_goal_reached_at_exactly_30():
    # (772, 676) + 10 along x = (782, 676): (18, 24) from the goal -> 30
    *_, coll, goal = world.step_world(772.0, 676.0, 0.0, L, 0.0, 0.0, NO_OBS, C)
    assert goal and not coll
    *_, goal = world.step_world(800.0, 660.0, 0.0, 0.0, L, 0.0, NO_OBS, C)
    assert goal                                           # 670: 30 below the goal


def test_goal_not_reached_at_30_01():
    x, y, _, _, _, goal = world.step_world(800.0, 659.99, 0.0, 0.0, L, 0.0, NO_OBS, C)
    assert dist_to_goal(x, y) == pytest.approx(30.01, abs=1e-9)
    assert not goal
    x, y, _, _, _, goal = world.step_world(800.0, 700.0 - 35.0 - L, 0.0, 0.0, L, 0.0,
                                           NO_OBS, C)
    assert not goal


def test_goal_distance():
    assert world.goal_distance(0.0, 0.0, C) == pytest.approx(math.hypot(800.0, 700.0))


# ----------------------------------------------------------------------------- layout


def test_generate_obstacles_layout():
    a = world.generate_obstacles(P, 7)
    assert a.shape == (6, 2)
    assert ((a[:, 0] >= 100) & (a[:, 0] <= 700)).all()
    assert ((a[:, 1] >= 100) & (a[:, 1] <= 600)).all()
    np.testing.assert_array_equal(a, world.generate_obstacles(P, 7))
    assert not np.array_equal(a, world.generate_obstacles(P, 8))


def test_generate_obstacles_spread_over_the_rectangle():
    pts = np.concatenate([world.generate_obstacles(P, s) for s in range(300)])
    assert pts.shape == (1800, 2)
    assert pts[:, 0].min() < 110 and pts[:, 0].max() > 690
    assert pts[:, 1].min() < 110 and pts[:, 1].max() > 590
    assert pts[:, 0].mean() == pytest.approx(400.0, abs=15.0)
    assert pts[:, 1].mean() == pytest.approx(350.0, abs=15.0)


def test_generate_obstacles_count_param():
    assert world.generate_obstacles(P.with_overrides({"n_obstacles": 0}), 1).shape == (0, 2)
    assert world.generate_obstacles(P.with_overrides({"n_obstacles": 11}), 1).shape == (11, 2)


def test_check_start_pose():
    world.check_start_pose(obstacles((300.0, 300.0)), P, C)   # far away: fine
    with pytest.raises(ValueError, match="start_x"):
        world.check_start_pose(obstacles((65.0, 5.0)), P, C)  # 5 from the box edge
