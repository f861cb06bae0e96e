"""Reference rollout of Gymnasium's HalfCheetah-v5 for the parity test.

Reads {"actions": [[a0..a5], ...]} on stdin, resets HalfCheetah-v5 with the
reset noise off, applies the actions in order and prints, as JSON on stdout,
the initial observation and, per step, the observation, the reward, the
forward reward and the root x position, all as float64.
"""
import json
import sys

import gymnasium as gym
import numpy as np

request = json.load(sys.stdin)
env = gym.make("HalfCheetah-v5", reset_noise_scale=0.0, max_episode_steps=len(request["actions"]) + 1)
obs, info = env.reset(seed=0)
out = {"obs0": obs.tolist(), "obs": [], "reward": [], "reward_forward": [], "x_position": []}
for action in request["actions"]:
    obs, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float64))
    assert not terminated and not truncated
    out["obs"].append(obs.tolist())
    out["reward"].append(float(reward))
    out["reward_forward"].append(float(info["reward_forward"]))
    out["x_position"].append(float(info["x_position"]))
json.dump(out, sys.stdout)
