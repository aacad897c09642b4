"""The run's schedule, one home for each rule: episodes, who acts at a move, when an
episode ends, rounds, and what an episode reports.

The headless engine (compiled), the protocol (``team.world_sim``, ``team.learner``)
and the analysis all call these functions, so a change of schedule is made here once.
A *move* is one box move (one call of ``world.step_world``); with turn-taking one
robot acts per move, otherwise every robot acts in every move.
"""

from __future__ import annotations

from .jit import njit

# What every episode reports, in this order: the engine's result arrays and the
# protocol's episode record (``team.protocol.EPISODE_FIELDS`` adds ids and seeds).
EPISODE_MEASURES = ("iterations", "rounds", "reached_goal", "return", "collisions")


def n_episodes(params) -> int:
    """Episodes of one trial: the training episodes plus the greedy one (greedy_eval)."""
    return params.episodes + (1 if params.greedy_eval else 0)


def is_eval_episode(params, episode: int) -> bool:
    """Episode ``episode`` (0-based) is the greedy evaluation, not training."""
    return episode >= params.episodes


def learns_in_episode(params, episode: int) -> bool:
    """Whether the tables are updated in episode ``episode``: always in training; in the
    greedy evaluation only with eval_learn."""
    return not is_eval_episode(params, episode) or bool(params.eval_learn)


def takes_turns(spec, params=None) -> bool:
    """Whether the robots of ``spec``'s algorithm act one at a time: the turn-taking
    algorithm (cooperative) unless coop_schedule = joint."""
    return bool(spec.turn_taking) and (params is None or params.coop_schedule == "turns")


@njit
def turn_of(move, n_robots):
    """With turn-taking: the robot that acts at move ``move`` (0, 1, 2, 0, ...)."""
    return move % n_robots


@njit
def acts(robot, move, n_robots, turn_taking):
    """Whether ``robot`` acts at move ``move``."""
    return robot == move % n_robots if turn_taking else True


@njit
def answers(robot, move, n_robots, turn_taking):
    """Whether a trial-batched world waits for ``robot``'s command row at move ``move``:
    it acts, or the move is an episode's first (every robot answers an episode's start,
    an acknowledgement where it does not act: its checkpoint journal then holds the end
    of the episode before, msg_docs/recovery.md, "The batched learner's checkpoint")."""
    return move == 0 or acts(robot, move, n_robots, turn_taking)


@njit
def last_turn_before(robot, move, n_robots, turn_taking=True):
    """The latest move before ``move`` at which ``robot`` acted (negative when it has not
    acted yet in the episode).  ``move`` may be an episode's length: then it is the
    robot's last turn of that episode.  Without turn-taking every robot acts every move."""
    if not turn_taking:
        return move - 1
    back = (move - robot) % n_robots
    return move - (back if back != 0 else n_robots)


@njit
def episode_over(moves, reached, max_moves):
    """An episode ends at the goal or after ``max_moves`` moves."""
    return reached or moves >= max_moves


@njit
def rounds_of(moves, turn_taking, n_robots):
    """Rounds (every robot acted once) in an episode of ``moves`` box moves."""
    return -(-moves // n_robots) if turn_taking else moves


@njit
def move_cap(max_iterations, turn_taking, n_robots, per_round):
    """Moves an episode may take: the iteration cap, in rounds of n_robots turns when
    iterations are rounds (iteration_unit = round) and robots take turns."""
    return max_iterations * n_robots if per_round and turn_taking else max_iterations


@njit
def iterations_of(moves, turn_taking, n_robots, per_round):
    """Counted iterations of an episode of ``moves`` box moves (iteration_unit)."""
    return rounds_of(moves, turn_taking, n_robots) if per_round else moves
