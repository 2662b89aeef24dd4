"""PointMass-v0: a task whose returns are all negative, for VSOP's few-positive-advantages note and its remedy.

A point in the plane starts uniformly in [-1, 1]^2, and an action a in [-1, 1]^2 moves it by 0.1 a. The reward
is minus its distance to the origin, and episodes are truncated after 50 steps. Random actions return -42 on
average, heading straight home -3 (200 episodes). `--env-id benchmark.point_mass:PointMass-v0` imports this
module, which registers the id.
"""

import gymnasium as gym
import numpy as np


class PointMass(gym.Env):
    observation_space = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self.position.copy(), {}

    def step(self, action):
        self.position = np.clip(self.position + 0.1 * np.clip(action, -1, 1), -10, 10).astype(np.float32)
        return self.position.copy(), -float(np.linalg.norm(self.position)), False, False, {}


gym.register("PointMass-v0", entry_point=PointMass, max_episode_steps=50)
