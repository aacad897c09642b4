"""The four algorithms as data: how many robots, which table each robot uses, who acts.

Adding an algorithm that fits this shape is one entry here; see docs/EXTENDING.md.
"""

from __future__ import annotations

from dataclasses import dataclass

from .params import check_algorithm


@dataclass(frozen=True)
class AlgorithmSpec:
    name: str
    n_robots: int
    table_of_robot: tuple  # robot i reads and writes table table_of_robot[i]
    turn_taking: bool      # robots act one at a time (0, 1, 2, 0, ...) instead of jointly
    cooperative: bool      # Eq. 4 averaging after each TD update
    equation: str

    @property
    def n_tables(self) -> int:
        return max(self.table_of_robot) + 1

    def robots_per_iteration(self) -> int:
        return 1 if self.turn_taking else self.n_robots


ALGORITHM_SPECS = {
    "single": AlgorithmSpec("single", 1, (0,), False, False, "Eq. 1"),
    "separate": AlgorithmSpec("separate", 3, (0, 1, 2), False, False, "Eq. 2"),
    "shared": AlgorithmSpec("shared", 3, (0, 0, 0), False, False, "Eq. 3"),
    "cooperative": AlgorithmSpec("cooperative", 3, (0, 1, 2), True, True, "Eqs. 2 and 4"),
}


def get_spec(name: str) -> AlgorithmSpec:
    return ALGORITHM_SPECS[check_algorithm(name)]
