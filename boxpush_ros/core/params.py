"""Model and learning parameters, with their origin (paper or our choice) and ranges.

Every number of the model lives here.  ``ModelParams`` is frozen; ``with_overrides``
returns a validated copy, so a bad value fails where it is set, naming the parameter
and the allowed range.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import NamedTuple

ALGORITHMS = ("single", "separate", "shared", "cooperative")
COMBINE_MODES = ("mean", "sum")
EPSILON_SCHEDULES = ("constant", "linear")
ITERATION_UNITS = ("move", "round")
COOP_POOLS = ("neighbor_pairs", "own_pair")
COOP_SCHEDULES = ("turns", "joint")

PAPER = "paper"
OURS = "our choice"


def _p(default, origin, doc, lo=None, hi=None, lo_open=False, hi_open=False, choices=None):
    return field(default=default, metadata=dict(
        origin=origin, doc=doc, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open,
        choices=choices))


@dataclass(frozen=True)
class ModelParams:
    # World (Section 3.1 of the paper).
    arena_width: float = _p(1000.0, PAPER, "arena extent along x", 0, None, lo_open=True)
    arena_height: float = _p(700.0, PAPER, "arena extent along y", 0, None, lo_open=True)
    box_length: float = _p(120.0, PAPER, "box size along its own x-axis", 0, None, lo_open=True)
    box_width: float = _p(80.0, PAPER, "box size along its own y-axis", 0, None, lo_open=True)
    start_x: float = _p(0.0, PAPER, "episode start: box centre x (the paper's 'origin')")
    start_y: float = _p(0.0, PAPER, "episode start: box centre y")
    start_phi_deg: float = _p(0.0, OURS, "episode start: box heading, degrees CCW from +x")
    n_obstacles: int = _p(6, PAPER, "number of obstacle discs (Fig. 3a shows 6)", 0, 64)
    obstacle_radius: float = _p(10.0, PAPER, "obstacle disc radius", 0, None)
    obstacle_x_min: float = _p(100.0, PAPER, "obstacle centres: lower x bound")
    obstacle_x_max: float = _p(700.0, PAPER, "obstacle centres: upper x bound")
    obstacle_y_min: float = _p(100.0, PAPER, "obstacle centres: lower y bound")
    obstacle_y_max: float = _p(600.0, PAPER, "obstacle centres: upper y bound")
    goal_x: float = _p(800.0, PAPER, "goal centre x")
    goal_y: float = _p(700.0, PAPER, "goal centre y")
    goal_radius: float = _p(30.0, PAPER, "goal radius; reached when the box centre is within it",
                            0, None, lo_open=True)
    # Actions (Section 2.3); the paper gives no magnitudes.
    step_length: float = _p(10.0, OURS, "l: translation of actions 1-4", 0, None, lo_open=True)
    rotation_step_deg: float = _p(10.0, OURS, "dAlpha: rotation of actions 5-6, degrees",
                                  0, 180, lo_open=True)
    # Sensing (Section 2.2); the paper gives no radius.
    sensing_radius: float = _p(100.0, OURS, "R_s: radius of each robot's sensing disc",
                               0, None, lo_open=True)
    team_contacts: tuple = _p(((-60.0, 0.0), (0.0, -40.0), (0.0, 40.0)), OURS,
                              "contact points of the 3-robot team in the box frame "
                              "(--set team_contacts='x,y;x,y;x,y')")
    single_contact: tuple = _p((-60.0, 0.0), OURS,
                               "contact point of the single robot in the box frame "
                               "(--set single_contact='x,y')")
    # Reward (Section 2.4, values from Section 3.1).
    w1: float = _p(0.7, PAPER, "weight of R_distance")
    w2: float = _p(0.05, PAPER, "weight of R_rotation")
    w3: float = _p(0.25, PAPER, "weight of R_obstacle")
    c_d: float = _p(0.9, PAPER, "C_d: scale of R_distance")
    rotation_offset: float = _p(0.9, PAPER, "R_rotation = cos(dphi) - rotation_offset")
    r_free: float = _p(1.0, PAPER, "R_obstacle without collision")
    r_collision: float = _p(-9.0, PAPER, "R_obstacle on collision")
    # Learning (Section 3.1).
    alpha: float = _p(0.3, PAPER, "learning rate", 0, 1, lo_open=True)
    gamma: float = _p(0.4, PAPER, "discount factor (the paper's beta/gamma)", 0, 1, hi_open=True)
    epsilon: float = _p(0.3, PAPER, "probability of a uniformly random action", 0, 1)
    epsilon_schedule: str = _p("constant", OURS,
                               "epsilon over training episodes: constant, or linear from "
                               "epsilon to epsilon_final", choices=EPSILON_SCHEDULES)
    epsilon_final: float = _p(0.0, OURS, "last training episode's epsilon when linear", 0, 1)
    omega: float = _p(0.3, PAPER, "cooperative weight of the robot's own Q-value", 0, 1)
    coop_normalize: bool = _p(True, OURS,
                              "cooperative step averages neighbours (1/|N_i|); false = the "
                              "paper's literal sum")
    neighbor_range: float = _p(math.inf, OURS,
                               "detection range between contact points for cooperative "
                               "neighbours (inf = every robot on the box)", 0, None)
    coop_pool: str = _p("neighbor_pairs", OURS,
                        "Eq. 4's pooled values: neighbor_pairs = Q_j(s_j, a_j) at each "
                        "neighbour's latest pair; own_pair = Q_j(s_i, a_i), the neighbours' "
                        "values at robot i's own pair", choices=COOP_POOLS)
    coop_schedule: str = _p("turns", OURS,
                            "who acts in cooperative: turns (one robot per move, 0, 1, 2, "
                            "...) or joint (all at once, as in separate; then each robot's "
                            "Eq. 4 step with its neighbours' values from before the move)",
                            choices=COOP_SCHEDULES)
    coop_reset_each_episode: bool = _p(True, OURS,
                                       "forget neighbours' latest (s, a) at each episode start")
    combine: str = _p("mean", OURS, "joint move of separate/shared (and cooperative with "
                      "coop_schedule=joint): mean or sum of the robots' action effects",
                      choices=COMBINE_MODES)
    terminal_at_goal: bool = _p(True, OURS, "the goal transition's TD target is r alone")
    # Protocol (Section 3.1).
    episodes: int = _p(80, PAPER, "training episodes per run", 1, 100000)
    max_iterations: int = _p(2000, PAPER, "iteration cap per episode", 1, 10**7)
    iteration_unit: str = _p("move", OURS,
                             "one iteration of cooperative (turn-taking), for the counted "
                             "iterations and the cap: move (one robot's turn) or round "
                             "(every robot acted once: a capped episode takes up to "
                             "3 x max_iterations moves)", choices=ITERATION_UNITS)
    greedy_eval: bool = _p(True, OURS, "run one greedy (epsilon = 0) episode after training")
    eval_learn: bool = _p(False, OURS, "whether the greedy evaluation episode also learns")

    def __post_init__(self):
        validate(self)

    # --- derived quantities -------------------------------------------------------
    @property
    def rotation_step(self) -> float:
        return math.radians(self.rotation_step_deg)

    @property
    def start_phi(self) -> float:
        return math.radians(self.start_phi_deg)

    def contacts(self, algorithm: str) -> tuple:
        """Contact points (box frame) of the robots running ``algorithm``."""
        return (self.single_contact,) if algorithm == "single" else self.team_contacts

    def with_overrides(self, overrides: dict) -> "ModelParams":
        """Copy with ``{name: value}`` applied; string values are parsed."""
        values = {}
        fields = {f.name: f for f in dataclasses.fields(self)}
        for name, raw in overrides.items():
            if name not in fields:
                raise ValueError(f"unknown parameter '{name}' (known: {', '.join(fields)})")
            values[name] = parse_value(name, getattr(self, name), raw)
        return dataclasses.replace(self, **values)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def parameter_table():
    """(name, default, origin, doc) for every parameter: MODEL.md and --help use it."""
    return [(f.name, f.default, f.metadata["origin"], f.metadata["doc"])
            for f in dataclasses.fields(ModelParams)]


def parameter_table_markdown() -> str:
    """docs/MODEL.md's "All parameters" table, rendered from :func:`parameter_table`.

    Regenerate the docs after changing a parameter:
    ``python -m boxpush_ros.core.params --write docs/MODEL.md``."""
    rows = ["| name | default | origin | meaning |", "|---|---|---|---|"]
    rows += [f"| `{name}` | `{default}` | {origin} | {doc.replace('|', chr(92) + '|')} |"
             for name, default, origin, doc in parameter_table()]
    return "\n".join(rows) + "\n"


def replace_parameter_table(markdown: str) -> str:
    """``markdown`` (docs/MODEL.md) with its parameter table replaced by the generated one."""
    start = markdown.index("| name | default | origin | meaning |")
    end = markdown.find("\n\n", start)
    end = len(markdown) if end < 0 else end + 1
    return markdown[:start] + parameter_table_markdown() + markdown[end:]


def parse_value(name, current, raw):
    """Parse ``raw`` (usually a string from --set or a ROS parameter) to ``current``'s type."""
    if not isinstance(raw, str):
        if not isinstance(current, tuple):
            return raw
        try:
            raw = _tuple_to_str(raw)
        except TypeError:   # not a sequence (of sequences) of numbers
            raise ValueError(f"parameter '{name}': cannot parse {raw!r} as "
                             f"{type(current).__name__}") from None
    text = raw.strip()
    try:
        if isinstance(current, bool):
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if isinstance(current, int):
            return int(text)
        if isinstance(current, float):
            return float(text)
        if isinstance(current, tuple):
            if current and isinstance(current[0], tuple):
                return tuple(tuple(float(v) for v in pt.split(",")) for pt in text.split(";"))
            return tuple(float(v) for v in text.split(","))
        return text
    except ValueError:
        raise ValueError(f"parameter '{name}': cannot parse {raw!r} as "
                         f"{type(current).__name__}") from None


def _tuple_to_str(value):
    value = tuple(value)
    if value and isinstance(value[0], (tuple, list)):
        return ";".join(",".join(str(v) for v in pt) for pt in value)
    return ",".join(str(v) for v in value)


def _range_text(m):
    lo = "-inf" if m["lo"] is None else m["lo"]
    hi = "inf" if m["hi"] is None else m["hi"]
    return f"{'(' if m['lo_open'] else '['}{lo}, {hi}{')' if m['hi_open'] or m['hi'] is None else ']'}"


def validate(p: ModelParams) -> None:
    """Raise ValueError naming the first parameter outside its allowed range."""
    for f in dataclasses.fields(p):
        value, m = getattr(p, f.name), f.metadata
        kind = type(f.default)
        if kind is bool:
            if not isinstance(value, bool):
                raise ValueError(f"parameter '{f.name}' must be true or false, got {value!r}")
            continue
        if m["choices"] is not None:
            if value not in m["choices"]:
                raise ValueError(f"parameter '{f.name}' must be one of "
                                 f"{', '.join(m['choices'])}, got {value!r}")
            continue
        if kind is tuple:
            _validate_points(f.name, value, 3 if f.name == "team_contacts" else None)
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"parameter '{f.name}' must be a number, got {value!r}")
        if kind is int and not isinstance(value, int):
            raise ValueError(f"parameter '{f.name}' must be an integer, got {value!r}")
        if math.isnan(value):
            raise ValueError(f"parameter '{f.name}' is NaN")
        lo, hi = m["lo"], m["hi"]
        bad = ((lo is not None and (value < lo or (m["lo_open"] and value == lo)))
               or (hi is not None and (value > hi or (m["hi_open"] and value == hi))))
        if bad:
            raise ValueError(f"parameter '{f.name}' = {value} is outside {_range_text(m)}")
    if p.obstacle_x_min > p.obstacle_x_max or p.obstacle_y_min > p.obstacle_y_max:
        raise ValueError("parameters 'obstacle_x_min..obstacle_x_max' / "
                         "'obstacle_y_min..obstacle_y_max' must be non-empty ranges")
    for name, v, hi in (("start_x", p.start_x, p.arena_width), ("start_y", p.start_y, p.arena_height),
                        ("goal_x", p.goal_x, p.arena_width), ("goal_y", p.goal_y, p.arena_height)):
        if not 0 <= v <= hi:
            raise ValueError(f"parameter '{name}' = {v} is outside the arena [0, {hi}]")


def _validate_points(name, value, count):
    pts = value if (value and isinstance(value[0], (tuple, list))) else (value,)
    if count is not None and len(pts) != count:
        raise ValueError(f"parameter '{name}' needs {count} points 'x,y;x,y;x,y', got {len(pts)}")
    for pt in pts:
        if len(pt) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in pt):
            raise ValueError(f"parameter '{name}' needs finite 'x,y' points, got {value!r}")


def check_algorithm(name: str) -> str:
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm '{name}' (allowed: {', '.join(ALGORITHMS)})")
    return name


class Constants(NamedTuple):
    """The numbers the compiled step functions need, flattened from ModelParams."""
    arena_width: float
    arena_height: float
    half_length: float
    half_width: float
    obstacle_radius: float
    goal_x: float
    goal_y: float
    goal_radius: float
    sensing_radius: float
    w1: float
    w2: float
    w3: float
    c_d: float
    rotation_offset: float
    r_free: float
    r_collision: float
    alpha: float
    gamma: float
    omega: float
    coop_normalize: bool
    combine_mean: bool
    terminal_at_goal: bool
    max_iterations: int
    round_unit: bool        # iteration_unit == "round"
    own_pair: bool          # coop_pool == "own_pair"


def constants(p: ModelParams) -> Constants:
    return Constants(
        float(p.arena_width), float(p.arena_height), 0.5 * p.box_length, 0.5 * p.box_width,
        float(p.obstacle_radius), float(p.goal_x), float(p.goal_y), float(p.goal_radius),
        float(p.sensing_radius), float(p.w1), float(p.w2), float(p.w3), float(p.c_d),
        float(p.rotation_offset), float(p.r_free), float(p.r_collision), float(p.alpha),
        float(p.gamma), float(p.omega), bool(p.coop_normalize), p.combine == "mean",
        bool(p.terminal_at_goal), int(p.max_iterations), p.iteration_unit == "round",
        p.coop_pool == "own_pair")


if __name__ == "__main__":
    import sys
    if sys.argv[1:2] == ["--write"] and len(sys.argv) == 3:
        with open(sys.argv[2], encoding="utf-8") as fh:
            text = fh.read()
        with open(sys.argv[2], "w", encoding="utf-8") as fh:
            fh.write(replace_parameter_table(text))
    else:
        print(parameter_table_markdown(), end="")
