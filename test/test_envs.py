"""boxpush_ros.envs: the Gymnasium / PettingZoo APIs and their equality with the engine."""

import importlib.util
import pathlib
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, seed_test

import boxpush_ros.envs as E
from boxpush_ros.core import qlearning, rng, world
from boxpush_ros.core.algorithms import get_spec
from boxpush_ros.core.engine import run_batch
from boxpush_ros.core.params import ModelParams
from boxpush_ros.core.trials import trial_seeds

ROOT = pathlib.Path(__file__).resolve().parents[1]
# the only check_env warnings we accept: the raw pose's heading and the ranges' "no
# obstacle" value are unbounded (+-inf) by design
UNBOUNDED = ("minimum value is -infinity", "maximum value is infinity")
# three pushes along +y from here reach the goal (800, 700), radius 30, exactly
NEAR_GOAL = dict(start_x=800.0, start_y=640.0)


def checked(fn):
    """Run fn() and fail on any warning but the accepted ones."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn()
    bad = [str(w.message) for w in caught if not any(u in str(w.message) for u in UNBOUNDED)]
    assert not bad, bad


@pytest.mark.parametrize("observation", ["state", "raw"])
def test_gymnasium_check_env(observation):
    env = gym.make(E.ENV_ID, render_mode="rgb_array", observation=observation)
    assert isinstance(env.unwrapped, E.BoxPushEnv)
    assert env.unwrapped.observation_space == (
        gym.spaces.Discrete(8192) if observation == "state" else env.unwrapped.observation_space)
    checked(lambda: check_env(env.unwrapped))


def test_docstring_has_the_toy_text_sections():
    doc = E.BoxPushEnv.__doc__
    heads = ["Description", "Action Space", "Observation Space", "Rewards", "Starting State",
             "Episode End", "Arguments"]
    at = [doc.find(f"## {h}\n") for h in heads]
    assert -1 not in at and at == sorted(at), dict(zip(heads, at))
    spec = gym.spec(E.ENV_ID)
    assert spec.max_episode_steps is None  # the env truncates itself at max_iterations


def test_make_vec_gives_the_compiled_vector_env():
    envs = gym.make_vec(E.ENV_ID, num_envs=3, vectorization_mode="vector_entry_point")
    assert isinstance(envs, E.BoxPushVectorEnv) and envs.num_envs == 3
    assert envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP


def test_pettingzoo_api_and_seed_tests():
    # a short cap, so that truncation and the dead steps are exercised too
    checked(lambda: api_test(E.aec_env(max_iterations=40), num_cycles=60))
    checked(lambda: parallel_api_test(E.parallel_env(max_iterations=40), num_cycles=60))
    checked(lambda: api_test(E.env(observation="raw", max_iterations=40), num_cycles=20))
    checked(lambda: parallel_api_test(E.parallel_env(observation="raw"), num_cycles=20))
    seed_test(lambda: E.aec_env(max_iterations=40), num_cycles=60)
    parallel_seed_test(lambda: E.parallel_env(max_iterations=40), num_cycles=60)
    assert isinstance(E.raw_env(), E.raw_env.__mro__[0])


def test_layout_seed_semantics():
    p = ModelParams()
    env = E.BoxPushEnv()
    layout = trial_seeds(0, 3)[0]
    _, info = env.reset(seed=layout)
    assert info["layout_seed"] == layout
    assert np.array_equal(env.arena.obstacles, world.generate_obstacles(p, layout))
    env.step(0)
    _, info = env.reset()  # keeps the layout, box back at the start
    assert info["layout_seed"] == layout and env.arena.pose == (0.0, 0.0, 0.0)
    _, info = env.reset(seed=5, options={"layout_seed": 7})
    assert info["layout_seed"] == 7
    assert np.array_equal(env.arena.obstacles, world.generate_obstacles(p, 7))
    fresh = E.BoxPushEnv()
    _, info = fresh.reset()  # unseeded: drawn from np_random
    assert 0 <= info["layout_seed"] < 2 ** 32
    v = E.BoxPushVectorEnv(num_envs=3)
    v.reset(seed=10)
    assert v.layout_seeds == [10, 11, 12]
    v.reset(options={"layout_seeds": [layout, 1, 2]})
    assert np.array_equal(v._obstacles[0], world.generate_obstacles(p, layout))


def test_bad_input_is_one_clear_error():
    env = E.BoxPushEnv()
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(0)
    env.reset(seed=0)
    for bad in (6, -1, 1.5, True):
        with pytest.raises(ValueError, match="action must be an integer in 0..5"):
            env.step(bad)
    with pytest.raises(ValueError, match="observation must be one of"):
        E.BoxPushEnv(observation="pixels")
    with pytest.raises(ValueError, match="unknown parameter 'nope'"):
        E.parallel_env(nope=1)
    with pytest.raises(ValueError, match=r"options\['layout_seed'\] must be an integer >= 0"):
        env.reset(options={"layout_seed": -3})
    par = E.parallel_env()
    par.reset(seed=0)
    with pytest.raises(ValueError, match="no action for robot_2"):
        par.step({"robot_0": 0, "robot_1": 0})
    v = E.BoxPushVectorEnv(num_envs=4)
    v.reset(seed=0)
    before = v.poses
    with pytest.raises(ValueError, match=r"actions\[2\] = 9 is outside 0..5"):
        v.step(np.array([0, 0, 9, 0]))
    assert np.array_equal(v.poses, before)  # nothing stepped
    with pytest.raises(ValueError, match="num_envs must be"):
        E.BoxPushVectorEnv(num_envs=0)


def test_render_rgb_array_draws_the_arena():
    env = E.BoxPushEnv(render_mode="rgb_array")
    env.reset(seed=1)
    first = env.render()
    assert first.ndim == 3 and first.shape[2] == 3 and first.dtype == np.uint8
    assert (first[:, :, 0] > 200).any() and ((first[:, :, 0] > 200) & (first[:, :, 1] < 60)).any()
    for _ in range(20):
        env.step(0)
    assert not np.array_equal(env.render(), first)  # the box moved
    par = E.parallel_env(render_mode="rgb_array")
    par.reset(seed=1)
    assert par.render().shape == first.shape
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert E.BoxPushEnv().render() is None


def test_episode_end_at_the_goal_in_every_env():
    env = E.BoxPushEnv(**NEAR_GOAL)
    env.reset(seed=0)
    out = [env.step(world.PUSH_Y_POS) for _ in range(3)]
    assert [o[2] for o in out] == [False, False, True] and not any(o[3] for o in out)
    assert out[-1][4]["reached_goal"] and out[-1][4]["moves"] == 3

    par = E.parallel_env(**NEAR_GOAL)
    par.reset(seed=0)
    for k in range(3):
        _, _, term, trunc, _ = par.step(dict.fromkeys(E.AGENTS, world.PUSH_Y_POS))
    assert all(term.values()) and not any(trunc.values()) and par.agents == []

    aec = E.aec_env(**NEAR_GOAL)
    aec.reset(seed=0)
    for k in range(3):
        assert aec.agent_selection == E.AGENTS[k]  # turns 0, 1, 2
        aec.step(world.PUSH_Y_POS)
    assert all(aec.terminations.values())
    for agent in aec.agent_iter():
        assert aec.last()[2]
        aec.step(None)
    assert aec.agents == []

    capped = E.BoxPushEnv(max_iterations=2)
    capped.reset(seed=0)
    assert capped.step(0)[3] is False and capped.step(0)[3] is True  # truncated at the cap


def test_vector_env_equals_gymnasiums_sync_vector_env():
    """Gymnasium's own SyncVectorEnv of BoxPushEnv (next-step autoreset, sub-env b seeded
    with seed + b) is the reference: the compiled vector env must equal it step for step."""
    B, steps = 5, 200
    sync = gym.make_vec(E.ENV_ID, num_envs=B, vectorization_mode="sync", max_iterations=37)
    v = E.BoxPushVectorEnv(num_envs=B, max_iterations=37)
    assert sync.metadata["autoreset_mode"] == v.metadata["autoreset_mode"]
    assert np.array_equal(sync.reset(seed=20)[0], v.reset(seed=20)[0])
    actions = np.random.default_rng(1).integers(0, 6, size=(steps, B))
    ended = 0
    for k in range(steps):
        want, got = sync.step(actions[k]), v.step(actions[k])
        for w, g in zip(want[:4], got[:4]):
            assert w.dtype == g.dtype and np.array_equal(w, g), k
        assert [e.unwrapped.arena.pose for e in sync.envs] == [tuple(p) for p in v.poses]
        ended += int(got[3].sum())
    assert ended >= B * 4  # several autoresets per world


def test_vector_env_autoreset_after_the_goal():
    v = E.BoxPushVectorEnv(num_envs=2, **NEAR_GOAL)
    start_obs, _ = v.reset(seed=0)
    for _ in range(3):
        obs, rew, term, trunc, _ = v.step(np.array([world.PUSH_Y_POS, world.PUSH_X_NEG]))
    assert term.tolist() == [True, False] and not trunc.any()
    obs, rew, term, trunc, _ = v.step(np.array([world.PUSH_Y_POS, world.PUSH_X_NEG]))
    assert obs[0] == start_obs[0] and rew[0] == 0.0 and not term[0]
    assert tuple(v.poses[0]) == (800.0, 640.0, 0.0)


def engine_run(algorithm, p, layout, learning):
    return run_batch(p, algorithm, [layout], [learning], record_paths=True)


def random_action(key, decision, epsilon=1.0):
    """The engine's choice with epsilon = 1: uniform from the robot's stream."""
    u_explore, u_pick = rng.decision_uniforms(key, decision)
    return qlearning.select_action(np.zeros(6), u_explore, u_pick, epsilon)


def assert_episode_equal(r, ep, poses, ret, collisions, reached):
    it = len(poses) - 1
    assert r.episodes["iterations"][0, ep] == it
    assert r.episodes["reached_goal"][0, ep] == reached
    assert r.episodes["return"][0, ep] == ret          # same floats summed in the same order
    assert r.episodes["collisions"][0, ep] == collisions
    assert np.array_equal(r.paths[0, ep, :it + 1], np.array(poses))


@pytest.mark.parametrize("algorithm", ["separate", "shared"])
def test_parallel_env_equals_the_engine(algorithm):
    """Same actions (the engine's own, epsilon = 1): same poses, rewards, ends, and the
    same Q-tables when the env's states and rewards drive the engine's TD rule."""
    p = ModelParams(episodes=2, max_iterations=150, epsilon=1.0, greedy_eval=False)
    layout, learning = trial_seeds(0, 1)
    r = engine_run(algorithm, p, layout, learning)
    spec = get_spec(algorithm)
    keys = [rng.stream_key(np.uint64(learning), np.uint64(i)) for i in range(3)]
    q = np.zeros((spec.n_tables, 8192, 6))
    decision = 0
    env = E.parallel_env(params=p, observation="raw")
    for ep in range(p.episodes):
        obs, _ = env.reset(seed=layout)
        poses, ret, coll, term = [tuple(obs["robot_0"]["pose"])], 0.0, 0, {}
        while env.agents:
            acts = {a: random_action(keys[i], decision) for i, a in enumerate(E.AGENTS)}
            decision += 1
            obs2, rew, term, trunc, info = env.step(acts)
            for i, a in enumerate(E.AGENTS):  # robot order, as the engine
                qlearning.td_learn(q, spec.table_of_robot[i], obs[a]["state"], acts[a],
                                   rew[a], obs2[a]["state"], term[a] and p.terminal_at_goal,
                                   p.alpha, p.gamma)
            obs, ret, coll = obs2, ret + rew["robot_0"], coll + info["robot_0"]["collided"]
            poses.append(tuple(obs["robot_0"]["pose"]))
        assert_episode_equal(r, ep, poses, ret, coll, term["robot_0"])
    assert np.array_equal(q, r.q_tables[0, :spec.n_tables])
    assert np.count_nonzero(q) > 20  # the tables did learn


def test_aec_env_equals_the_engine_cooperative():
    """Same actions (epsilon = 1): same poses, rewards, ends; and each agent's own state
    and reward, fed to the engine's TD step and Eq. 4 pooling, give the engine's tables."""
    p = ModelParams(episodes=2, max_iterations=150, epsilon=1.0, greedy_eval=False)
    layout, learning = trial_seeds(0, 2)
    r = engine_run("cooperative", p, layout, learning)
    keys = [rng.stream_key(np.uint64(learning), np.uint64(i)) for i in range(3)]
    decisions = [0, 0, 0]
    q = np.zeros((3, 8192, 6))
    env = E.aec_env(params=p, observation="raw")
    for ep in range(p.episodes):
        env.reset(seed=layout)
        latest_s, latest_a = [0, 0, 0], [-1, -1, -1]  # coop_reset_each_episode
        poses, ret, coll, reached = [tuple(env.observe("robot_0")["pose"])], 0.0, 0, False
        for agent in env.agent_iter():
            if env.terminations[agent] or env.truncations[agent]:
                env.step(None)
                continue
            i = E.AGENTS.index(agent)
            s, a = env.observe(agent)["state"], random_action(keys[i], decisions[i])
            env.step(a)
            decisions[i] += 1
            reward, s2 = env.rewards[agent], env.observe(agent)["state"]
            assert all(env.rewards[x] == 0.0 for x in E.AGENTS if x != agent)
            qlearning.td_learn(q, i, s, a, reward, s2,
                               env.terminations[agent] and p.terminal_at_goal, p.alpha, p.gamma)
            latest_s[i], latest_a[i] = s, a
            have = np.array([j != i and latest_a[j] >= 0 for j in range(3)])
            values = np.array([q[j, latest_s[j], latest_a[j]] for j in range(3)])
            qlearning.pooled_update(q, i, s, a, values, have, p.omega, p.coop_normalize)
            ret, coll = ret + reward, coll + env.infos[agent]["collided"]
            reached = env.infos[agent]["reached_goal"]
            poses.append(tuple(env.observe(agent)["pose"]))
        assert_episode_equal(r, ep, poses, ret, coll, reached)
    assert np.array_equal(q, r.q_tables[0, :3]) and np.count_nonzero(q) > 20


def test_q_learning_example_reproduces_train_single():
    spec = importlib.util.spec_from_file_location("q_learning", ROOT / "examples" / "q_learning.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    p = ModelParams(episodes=3)
    episodes, q = example.q_learning(p, base_seed=0, trial=1)
    layout, learning = trial_seeds(0, 1)
    r = run_batch(p, "single", [layout], [learning])
    assert len(episodes) == 4  # 3 training episodes + the greedy one
    for field in ("iterations", "reached_goal", "return", "collisions"):
        assert [e[field] for e in episodes] == r.episodes[field][0].tolist(), field
    assert any(e["reached_goal"] for e in episodes)  # the goal ends an episode
    assert np.array_equal(q, r.q_tables[0, :1])
    # docs/EXTENDING.md shows this very loop
    source = (ROOT / "examples" / "q_learning.py").read_text()
    loop = source[source.index("def q_learning("):source.index("\n\n\nif __name__")]
    assert loop in (ROOT / "docs" / "EXTENDING.md").read_text()
