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
        self.stepped = []  # the envs of every step

    def observe(self, ids: np.ndarray) -> np.ndarray:
        """The observations of envs ids, recorded in that order."""
        obs = np.stack([self.t, np.arange(self.num_envs), self.episode], axis=1).astype(np.float64)[ids]
        self.observations.append(obs)
        return obs

    def reset(self):
        self.t = np.zeros(self.num_envs, dtype=np.int64)
        self.episode = np.zeros(self.num_envs, dtype=np.int64)
        self.finished = np.zeros(self.num_envs, dtype=bool)
        return self.observe(np.arange(self.num_envs)), {}

    def step(self, actions: np.ndarray, env_id: np.ndarray | None = None):
        """Step the envs env_id (default: all) with one row of actions each, as EnvPool: the others wait, and
        the results are those of env_id's envs, in the order of info["env_id"] (here reversed, which EnvPool
        is free to do)."""
        ids = np.arange(self.num_envs) if env_id is None else np.asarray(env_id)
        self.actions.append(np.array(actions))
        self.stepped.append(ids)
        resetting = self.finished[ids]
        self.reset_steps += int(resetting.sum())
        self.t[ids] = np.where(resetting, 0, self.t[ids] + 1)
        self.episode[ids] += resetting
        reward = np.where(resetting, 0.0, 1.0 + ids)
        terminated = ~resetting & (self.t[ids] == self.lengths[ids])
        self.finished[ids] = terminated
        order = ids.argsort()[::-1]
        obs = self.observe(ids)[order]
        truncated = np.zeros(len(ids), dtype=bool)
        return obs, reward[order], terminated[order], truncated, {"env_id": ids[order].astype(np.int32)}

    def close(self):
        pass
