"""GymnaxWallMountainCarContinuous-v0: Gymnasium's MountainCarContinuous-v0 with the left wall of gymnax's.

gymnax's `continuous_mountain_car.py`, the env of the authors' JAX runs, zeroes the velocity where
`position >= goal_position and velocity < 0`; Gymnasium's, where `position == min_position and velocity < 0`.
So in gymnax's env a car that hits the left wall keeps its leftward velocity and stays pinned there until its
push and gravity turn it, and Gymnasium's stops it. This env is Gymnasium's with that one rule swapped, to
measure what the wall costs VSOP (benchmark/classic.sh with CONTINUOUS_ENV_IDS naming this id; the differences
page has the row). `--env-id benchmark.gymnax_wall:GymnaxWallMountainCarContinuous-v0` imports this module,
which registers the id with Gymnasium's time limit of 999 steps.
"""

import math

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.continuous_mountain_car import Continuous_MountainCarEnv


class GymnaxWallMountainCar(Continuous_MountainCarEnv):
    def step(self, action: np.ndarray):
        position, velocity = float(self.state[0]), float(self.state[1])
        force = min(max(action[0], self.min_action), self.max_action)
        velocity += force * self.power - 0.0025 * math.cos(3 * position)
        velocity = min(max(velocity, -self.max_speed), self.max_speed)
        position = min(max(position + velocity, self.min_position), self.max_position)
        if position >= self.goal_position and velocity < 0:  # gymnax's rule, in place of the wall's
            velocity = 0.0
        terminated = bool(position >= self.goal_position and velocity >= self.goal_velocity)
        reward = (100.0 if terminated else 0.0) - math.pow(action[0], 2) * 0.1
        self.state = np.array([position, velocity], dtype=np.float32)
        return self.state, reward, terminated, False, {}


gym.register(
    "GymnaxWallMountainCarContinuous-v0",
    entry_point=GymnaxWallMountainCar,
    max_episode_steps=999,
    reward_threshold=90.0,
)
