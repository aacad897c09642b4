"""The team protocol (WorldSim + LearnerCore, no DDS) equals the headless engine."""

import random

import numpy as np
import pytest

from boxpush_ros.core.params import ALGORITHMS, ModelParams
from boxpush_ros.core.trials import run_comparison
from boxpush_ros.team import protocol as P
from boxpush_ros.team.learner import LearnerCore
from boxpush_ros.team.loopback import run_loopback

SHORT = dict(episodes=4, max_iterations=400)


def assert_equivalent(params, algorithm, trials=2, interleave=None, tamper=None):
    world, learners, finals = run_loopback(params, algorithm, trials=trials,
                                           interleave=interleave, tamper=tamper)
    ref = run_comparison(params, [algorithm], trials, 0)
    iterations = np.array([e["iterations"] for e in world.episodes_done]).reshape(trials, -1)
    assert np.array_equal(iterations, ref.episodes["iterations"])
    returns = np.array([e["return"] for e in world.episodes_done]).reshape(trials, -1)
    assert np.array_equal(returns, ref.episodes["return"])
    for i in range(world.spec.n_robots):   # last trial's final tables
        assert np.array_equal(finals[i], ref.q_tables[trials - 1, world.spec.table_of_robot[i]])
    return learners


# interleaved delivery (below) is the harder case and runs in the fast suite for every
# algorithm; in order, single there and the others in the full suite
@pytest.mark.parametrize("algorithm", [a if a == "single" else pytest.param(a, marks=pytest.mark.slow)
                                       for a in ALGORITHMS])
def test_in_order_delivery_equals_engine(algorithm):
    learners = assert_equivalent(ModelParams().with_overrides(SHORT), algorithm)
    assert all(not l.dropped for l in learners)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_interleaved_delivery_equals_engine(algorithm):
    assert_equivalent(ModelParams().with_overrides(SHORT), algorithm, interleave=random.Random(7))


@pytest.mark.slow
@pytest.mark.parametrize("overrides", [
    dict(coop_reset_each_episode="false"), dict(coop_normalize="false", omega="0.6"),
    dict(neighbor_range="75"), dict(combine="sum"), dict(eval_learn="true"),
])
def test_model_choices_stay_equivalent(overrides):
    params = ModelParams().with_overrides({**SHORT, **overrides})
    for algorithm in ("shared", "cooperative"):
        assert_equivalent(params, algorithm, interleave=random.Random(3))


def test_duplicates_and_strays_are_dropped_and_counted():
    """Duplicated deltas and steps, and a delta claiming another robot, change nothing."""
    def tamper(dest, kind, payload):
        key, value = payload
        if kind == "delta":
            forged = list(value)
            forged[P.DELTA_FIELDS.index("robot")] = (key + 1) % 3   # claims another robot
            unknown = list(value)
            unknown[P.DELTA_FIELDS.index("robot")] = 7
            return [(dest, kind, payload), (dest, kind, (key, forged)), (dest, kind, (key, unknown))]
        if kind == "step":
            return [(dest, kind, payload)]
        return []
    # one trial of two short episodes: every delivery is tripled, and thousands of deltas
    # are enough to count each kind of drop
    learners = assert_equivalent(ModelParams().with_overrides(dict(episodes=2,
                                                                   max_iterations=200)),
                                 "cooperative", trials=1, interleave=random.Random(5),
                                 tamper=tamper)
    totals = sum((l.dropped for l in learners), start=__import__("collections").Counter())
    assert totals["duplicate"] > 0 and totals["foreign"] > 0 and totals["unknown_robot"] > 0


def test_malformed_inputs_are_counted():
    core = LearnerCore(ModelParams(), "cooperative", 1)
    fields = [0.0] * 16 + [1.0]
    ranges = [np.inf] * 24
    core.on_step([1.0, 2.0])                                    # wrong length
    core.on_step(fields + ranges[:16])                          # 2 robots' ranges, not 3
    core.on_step([0.0] * 13 + [float("nan")] * 4 + ranges)      # NaN pose
    core.on_step(fields + [np.inf] * 8 + [1.0, -1.0] + [np.inf] * 14)  # own range negative
    core.on_step(fields + [np.inf] * 8 + [float("nan")] + [np.inf] * 15)  # own range NaN
    core.on_step(fields + [-1.0] + [np.inf] * 23)               # robot 0's range: not checked
    core.set_peer_identity(0, 77)
    bad_value = [0, 0, 0, 0, 0, 0, 3, 1, 3, 0.5, 0, float("nan"), 77]
    core.on_delta(0, bad_value)                    # NaN value from a cooperative peer
    core.on_delta(1, [0, 0, 0, 0, 0, 1, 3, 1, 3, 0.5, 0, 0.0, core.identity])  # claims to be me
    assert core.dropped == {"malformed": 6, "foreign": 1}
    assert list(core._obs.values())[0][1] == [np.inf] * 8
    assert core.on_snapshot([0, 0, 0, 0, 1] + [0.0] * 10) is None
    table = np.zeros(8192 * 6)
    table[5] = np.nan
    assert core.on_snapshot([0, 0, 0, 0, 1, *table]) is None
    assert core.dropped["bad_table"] == 2


def test_unknown_robot_id_is_an_error():
    with pytest.raises(ValueError, match="robot_id"):
        LearnerCore(ModelParams(), "separate", 3)


def test_world_rejects_duplicate_stale_unknown_and_non_acting_commands():
    from boxpush_ros.team.world_sim import WorldSim
    w = WorldSim(ModelParams().with_overrides(SHORT), "cooperative")
    stamp = w.observation().stamp_ns
    assert w.submit(5, stamp, 0) == "unknown_robot"
    assert w.submit(1, stamp, 0) == "not_acting"          # robot 0's turn
    assert w.submit(0, stamp, None) == "bad_action"
    assert w.submit(0, stamp, 2) == "ok"
    assert w.submit(0, stamp, 2) == "duplicate"
    w.advance()
    assert w.submit(1, stamp, 0) == "stale"
    assert w.submit(1, w.observation().stamp_ns, 0) == "ok"
