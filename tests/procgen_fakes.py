"""A fake of EnvPool's ProcGen vector env (Gymnasium API) whose episode lengths are known.

Like EnvPool, it resets a finished env on that env's next step: the action is ignored, the reward is 0, and
the step returns the first observation of a new episode. Every observation says where it comes from: pixel
(0, 0, 0) is the step within the episode (0 after a reset), (1, 0, 0) the env, (2, 0, 0) the episode's number
and (0, 0, 1) the marker of the vector env.
"""

import gymnasium as gym
import numpy as np

STEP, ENV, EPISODE, MARKER = (0, 0, 0), (1, 0, 0), (2, 0, 0), (0, 0, 1)


class FakeProcgen:
    def __init__(self, lengths: list[int], marker: int = 0, num_actions: int = 15):
        self.lengths = np.asarray(lengths)
        self.num_envs, self.marker = len(lengths), marker
        self.action_space = gym.spaces.Discrete(num_actions)
        self.observation_space = gym.spaces.Box(0, 255, (3, 64, 64), np.uint8)
        self.buffer = np.zeros((self.num_envs, 3, 64, 64), dtype=np.uint8)  # reused, as EnvPool may
        self.reset_steps = 0  # how many steps were reset steps

    def observe(self) -> np.ndarray:
        self.buffer[:] = 0
        self.buffer[(slice(None), *STEP)] = self.t
        self.buffer[(slice(None), *ENV)] = np.arange(self.num_envs)
        self.buffer[(slice(None), *EPISODE)] = self.episode % 256
        self.buffer[(slice(None), *MARKER)] = self.marker
        return self.buffer

    def reset(self):
        self.t = np.zeros(self.num_envs, dtype=np.int64)
        self.episode = np.zeros(self.num_envs, dtype=np.int64)
        self.finished = np.zeros(self.num_envs, dtype=bool)
        return self.observe(), {}

    def step(self, actions: np.ndarray):
        assert actions.shape == (self.num_envs,)
        resetting = self.finished
        self.reset_steps += int(resetting.sum())
        self.t = np.where(resetting, 0, self.t + 1)
        self.episode = self.episode + resetting
        reward = np.where(resetting, 0.0, 1.0).astype(np.float32)
        terminated = ~resetting & (self.t == self.lengths)
        self.finished = terminated
        return self.observe(), reward, terminated, np.zeros(self.num_envs, dtype=bool), {}

    def close(self):
        pass
