"""Tabular Q-learning over ``BoxPushEnv`` that reproduces ``train --algorithm single``.

The env gives the world (states, rewards, episode end); this loop is the learner.  It
uses the engine's documented random numbers -- robot 0's stream of the trial's learning
seed, two draws per decision (``core.rng.decision_uniforms``), the epsilon-greedy rule
``core.qlearning.select_action`` -- and the same TD update, so its episodes are the
engine's episodes for that trial, number for number.

    python examples/q_learning.py --trial 0 --episodes 5
"""

import argparse

import gymnasium as gym
import numpy as np

import boxpush_ros.envs  # noqa: F401  (registers boxpush_ros/BoxPush-v0)
from boxpush_ros.core import qlearning, rng, schedule
from boxpush_ros.core.params import ModelParams
from boxpush_ros.core.trials import trial_seeds


def q_learning(params=ModelParams(), base_seed=0, trial=0):
    """Train one trial; returns (episodes: list of dicts, Q-table (1, 8192, 6))."""
    layout_seed, learning_seed = trial_seeds(base_seed, trial)
    env = gym.make("boxpush_ros/BoxPush-v0", params=params)
    q = qlearning.new_q_table(1)  # (1, 8192, 6): one table
    key = rng.stream_key(np.uint64(learning_seed), np.uint64(0))  # robot 0's stream
    decision, episodes = 0, []
    for episode in range(schedule.n_episodes(params)):  # training + the greedy episode
        epsilon = qlearning.epsilon_for_episode(params, episode)
        learn = schedule.learns_in_episode(params, episode)
        s, _ = env.reset(seed=layout_seed)
        ret, collisions, done = 0.0, 0, False
        while not done:
            u_explore, u_pick = rng.decision_uniforms(key, decision)
            decision += 1
            a = qlearning.select_action(q[0, s], u_explore, u_pick, epsilon)
            s2, r, terminated, truncated, info = env.step(a)
            if learn:  # the engine's TD step on table 0 (Eq. 1)
                qlearning.td_learn(q, 0, s, a, r, s2, terminated and params.terminal_at_goal,
                                   params.alpha, params.gamma)
            s, ret, collisions = s2, ret + r, collisions + info["collided"]
            done = terminated or truncated
        episodes.append({"iterations": info["moves"], "reached_goal": terminated,
                         "return": ret, "collisions": collisions})
    return episodes, q


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trial", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0, help="base seed, as train --seed")
    ap.add_argument("--episodes", type=int, default=80)
    args = ap.parse_args()
    try:
        p = ModelParams().with_overrides({"episodes": args.episodes})
        episodes = q_learning(p, args.seed, args.trial)[0]
    except ValueError as e:  # a bad value: one line, exit 2
        ap.error(str(e))
    for k, e in enumerate(episodes):
        print(k, e)
