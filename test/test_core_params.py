"""Parameters: paper defaults, derived constants, and validation errors (ValueError
naming the parameter and its allowed range)."""

import dataclasses
import math
import pathlib

import pytest

from boxpush_ros.core import algorithms, engine, world
from boxpush_ros.core.params import (ALGORITHMS, ModelParams, check_algorithm, constants,
                                     parameter_table, parameter_table_markdown,
                                     replace_parameter_table)

P = ModelParams()


def test_paper_defaults():
    assert (P.arena_width, P.arena_height) == (1000.0, 700.0)
    assert (P.box_length, P.box_width) == (120.0, 80.0)
    assert (P.start_x, P.start_y, P.start_phi_deg) == (0.0, 0.0, 0.0)
    assert (P.n_obstacles, P.obstacle_radius) == (6, 10.0)
    assert (P.obstacle_x_min, P.obstacle_x_max, P.obstacle_y_min, P.obstacle_y_max) == \
        (100.0, 700.0, 100.0, 600.0)
    assert (P.goal_x, P.goal_y, P.goal_radius) == (800.0, 700.0, 30.0)
    assert (P.step_length, P.rotation_step_deg, P.sensing_radius) == (10.0, 10.0, 100.0)
    assert P.single_contact == (-60.0, 0.0)
    assert P.team_contacts == ((-60.0, 0.0), (0.0, -40.0), (0.0, 40.0))
    assert (P.w1, P.w2, P.w3, P.c_d) == (0.7, 0.05, 0.25, 0.9)
    assert (P.rotation_offset, P.r_free, P.r_collision) == (0.9, 1.0, -9.0)
    assert (P.alpha, P.gamma, P.epsilon, P.omega) == (0.3, 0.4, 0.3, 0.3)
    assert P.coop_normalize is True and P.combine == "mean"
    assert (P.episodes, P.max_iterations) == (80, 2000)
    assert P.greedy_eval is True and P.eval_learn is False
    assert P.terminal_at_goal is True
    assert P.rotation_step == pytest.approx(math.radians(10.0))


def test_contacts_per_algorithm():
    assert P.contacts("single") == ((-60.0, 0.0),)
    for a in ("separate", "shared", "cooperative"):
        assert P.contacts(a) == P.team_contacts


def test_constants_flattening():
    c = constants(P)
    assert (c.half_length, c.half_width) == (60.0, 40.0)
    assert (c.goal_x, c.goal_y, c.goal_radius, c.obstacle_radius) == (800.0, 700.0, 30.0, 10.0)
    assert (c.alpha, c.gamma, c.omega, c.sensing_radius) == (0.3, 0.4, 0.3, 100.0)
    assert c.combine_mean is True and c.coop_normalize is True
    assert constants(P.with_overrides({"combine": "sum"})).combine_mean is False
    assert c.max_iterations == 2000


def test_algorithm_specs():
    assert ALGORITHMS == ("single", "separate", "shared", "cooperative")
    s = algorithms.get_spec("single")
    assert (s.n_robots, s.n_tables, s.turn_taking, s.cooperative) == (1, 1, False, False)
    s = algorithms.get_spec("separate")
    assert (s.n_robots, s.n_tables, s.table_of_robot, s.turn_taking) == (3, 3, (0, 1, 2), False)
    s = algorithms.get_spec("shared")
    assert (s.n_robots, s.n_tables, s.table_of_robot) == (3, 1, (0, 0, 0))
    s = algorithms.get_spec("cooperative")
    assert (s.n_robots, s.n_tables, s.turn_taking, s.cooperative) == (3, 3, True, True)
    assert s.robots_per_iteration() == 1
    assert algorithms.get_spec("shared").robots_per_iteration() == 3


def test_with_overrides_copies_and_parses():
    p = P.with_overrides({"alpha": "0.5", "episodes": "7", "coop_normalize": "false",
                          "team_contacts": "-60,0;0,-30;0,30", "single_contact": "-50,5"})
    assert (p.alpha, p.episodes, p.coop_normalize) == (0.5, 7, False)
    assert p.team_contacts == ((-60.0, 0.0), (0.0, -30.0), (0.0, 30.0))
    assert p.single_contact == (-50.0, 5.0)
    assert P.alpha == 0.3 and P.episodes == 80        # original untouched
    with pytest.raises(dataclasses.FrozenInstanceError):
        P.alpha = 0.9                                  # type: ignore[misc]
    assert {row[0] for row in parameter_table()} >= {"alpha", "gamma", "epsilon", "omega"}


def test_model_md_parameter_table_is_the_generated_one():
    """docs/MODEL.md's table is parameter_table_markdown()'s output, row for row."""
    path = pathlib.Path(__file__).resolve().parents[1] / "docs" / "MODEL.md"
    text = path.read_text(encoding="utf-8")
    table = parameter_table_markdown()
    assert len(table.splitlines()) == 2 + len(dataclasses.fields(ModelParams))
    assert "| `coop_normalize` | `True` | our choice |" in table
    assert replace_parameter_table(text) == text, (
        "docs/MODEL.md's parameter table is stale: run "
        "python -m boxpush_ros.core.params --write docs/MODEL.md")


# ----------------------------------------------------------------------------- invalid


def test_unknown_algorithm():
    with pytest.raises(ValueError, match="unknown algorithm 'dqn'.*single"):
        check_algorithm("dqn")
    with pytest.raises(ValueError, match="unknown algorithm 'Single'"):
        algorithms.get_spec("Single")
    with pytest.raises(ValueError, match="unknown algorithm 'ppo'"):
        engine.run_batch(P.with_overrides({"episodes": 1, "max_iterations": 1}),
                         ["ppo"], [0], [0])


@pytest.mark.parametrize("value", [0.0, -0.1, 1.5])
def test_alpha_outside_range(value):
    with pytest.raises(ValueError, match=r"'alpha'.*\(0, 1\]"):
        P.with_overrides({"alpha": value})
    with pytest.raises(ValueError, match="'alpha'"):
        ModelParams(alpha=value)


def test_alpha_one_is_allowed():
    assert P.with_overrides({"alpha": 1.0}).alpha == 1.0


def test_gamma_one_rejected():
    with pytest.raises(ValueError, match=r"'gamma'.*\[0, 1\)"):
        P.with_overrides({"gamma": 1.0})
    assert P.with_overrides({"gamma": 0.0}).gamma == 0.0


def test_epsilon_out_of_range():
    with pytest.raises(ValueError, match=r"'epsilon'.*\[0, 1\]"):
        P.with_overrides({"epsilon": 1.5})
    with pytest.raises(ValueError, match="'epsilon'"):
        P.with_overrides({"epsilon": -0.01})
    assert P.with_overrides({"epsilon": 1.0}).epsilon == 1.0


@pytest.mark.parametrize("name", ["box_length", "box_width", "arena_width", "arena_height",
                                  "step_length", "sensing_radius", "goal_radius",
                                  "obstacle_radius", "n_obstacles"])
def test_negative_sizes_rejected(name):
    value = -1 if name == "n_obstacles" else -1.0
    with pytest.raises(ValueError, match=f"'{name}'.*outside"):
        P.with_overrides({name: value})


@pytest.mark.parametrize("name", ["box_length", "step_length", "sensing_radius",
                                  "rotation_step_deg"])
def test_zero_sizes_rejected(name):
    with pytest.raises(ValueError, match=f"'{name}'"):
        P.with_overrides({name: 0.0})


def test_counts_rejected():
    with pytest.raises(ValueError, match="'episodes'"):
        P.with_overrides({"episodes": 0})
    with pytest.raises(ValueError, match="'max_iterations'"):
        P.with_overrides({"max_iterations": 0})
    with pytest.raises(ValueError, match="'episodes'.*integer"):
        P.with_overrides({"episodes": 2.5})


def test_wrong_number_of_team_contacts():
    with pytest.raises(ValueError, match="'team_contacts'.*3.*got 2"):
        P.with_overrides({"team_contacts": "-60,0;0,-40"})
    with pytest.raises(ValueError, match="'team_contacts'"):
        P.with_overrides({"team_contacts": ((-60.0, 0.0),) * 4})
    with pytest.raises(ValueError, match="'single_contact'"):
        P.with_overrides({"single_contact": "1,2,3"})


def test_unknown_parameter_name():
    with pytest.raises(ValueError, match="unknown parameter 'alpah'"):
        P.with_overrides({"alpah": 0.2})


def test_unparsable_and_nan_values():
    with pytest.raises(ValueError, match="'alpha'.*cannot parse"):
        P.with_overrides({"alpha": "abc"})
    with pytest.raises(ValueError, match="'omega'"):
        P.with_overrides({"omega": float("nan")})
    with pytest.raises(ValueError, match="'combine'"):
        P.with_overrides({"combine": "median"})
    with pytest.raises(ValueError, match="'greedy_eval'"):
        P.with_overrides({"greedy_eval": "maybe"})


def test_start_and_goal_must_be_in_arena():
    with pytest.raises(ValueError, match="'start_x'"):
        P.with_overrides({"start_x": -1.0})
    with pytest.raises(ValueError, match="'goal_y'"):
        P.with_overrides({"goal_y": 701.0})


def test_start_pose_inside_obstacle_check_start_pose():
    layout = world.generate_obstacles(P, 11)
    ox, oy = layout[0]
    p = P.with_overrides({"start_x": str(ox), "start_y": str(oy)})
    with pytest.raises(ValueError, match="start_x"):
        world.check_start_pose(layout, p, constants(p))


def test_start_pose_inside_obstacle_run_batch():
    layout = world.generate_obstacles(P, 11)
    ox, oy = layout[2]
    p = P.with_overrides({"start_x": f"{ox + 30.0}", "start_y": f"{oy}",
                          "episodes": "1", "max_iterations": "5"})
    with pytest.raises(ValueError, match="start_x"):
        engine.run_batch(p, "single", [11], [0])
    # the same start with another layout that leaves it free is fine
    free = p.with_overrides({"n_obstacles": 0})
    res = engine.run_batch(free, "single", [11], [0])
    assert res.episodes["iterations"].shape == (1, 2)


def test_run_batch_length_mismatch():
    with pytest.raises(ValueError):
        engine.run_batch(P.with_overrides({"episodes": 1, "max_iterations": 1}),
                         ["single", "shared"], [0, 1], [0])
