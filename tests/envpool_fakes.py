"""A fake of EnvPool's MuJoCo vector env (Gymnasium API) whose episode lengths and rewards are known.

Like EnvPool, it resets a finished env on that env's next step: the action is ignored, the reward is 0, and
the step returns the first observation of a new episode. Each observation says where it comes from: (the step
within the episode, 0 after a reset; the env; the episode's number). Env e earns the reward 1 + e at each step
of an episode, so an episode of length L returns L * (1 + e).
"""

import gymnasium as gym
import numpy as np


class FakeMujoco:
    def __init__(self, lengths: list[int], act_dim: int = 2):
        self.lengths = np.asarray(lengths)
        self.num_envs = len(lengths)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float64)
        self.reset_steps = 0  # how many steps were reset steps
        self.observations = []  # every batch of observations returned
        self.actions = []  # every batch of actions received

    def observe(self) -> np.ndarray:
        obs = np.stack([self.t, np.arange(self.num_envs), self.episode], axis=1).astype(np.float64)
        self.observations.append(obs)
        return obs

    def reset(self):
        self.t = np.zeros(self.num_envs, dtype=np.int64)
        self.episode = np.zeros(self.num_envs, dtype=np.int64)
        self.finished = np.zeros(self.num_envs, dtype=bool)
        return self.observe(), {}

    def step(self, actions: np.ndarray):
        self.actions.append(np.array(actions))
        resetting = self.finished
        self.reset_steps += int(resetting.sum())
        self.t = np.where(resetting, 0, self.t + 1)
        self.episode = self.episode + resetting
        reward = np.where(resetting, 0.0, 1.0 + np.arange(self.num_envs))
        terminated = ~resetting & (self.t == self.lengths)
        self.finished = terminated
        return self.observe(), reward, terminated, np.zeros(self.num_envs, dtype=bool), {}

    def close(self):
        pass
