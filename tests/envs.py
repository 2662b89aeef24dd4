"""Tiny deterministic environments for the tests; `gym.make("tests.envs:Counting-v0")` registers them."""

import gymnasium as gym
import numpy as np


class Counting(gym.Env):
    """Observation = [time in episode]; reward 1 per step; every episode ends after `length` steps,
    terminated if `terminate` else truncated."""

    def __init__(self, length: int = 3, terminate: bool = True, reward: float = 1.0):
        self.length, self.terminate, self.reward = length, terminate, reward
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0]), {}

    def step(self, action):
        self.t += 1
        end = self.t >= self.length
        return np.array([float(self.t)]), self.reward, end and self.terminate, end and not self.terminate, {}


gym.register("Counting-v0", entry_point=Counting)
gym.register("CountingTruncated-v0", entry_point=Counting, kwargs={"terminate": False})
gym.register("NanReward-v0", entry_point=Counting, kwargs={"length": 50, "reward": float("nan")})
# every return negative: the critic, starting near 0, sits above them all (VSOP's few-positive-advantages note)
gym.register("NegativeReward-v0", entry_point=Counting, kwargs={"length": 50, "reward": -1.0, "terminate": False})
gym.register("DiscreteObservations-v0", entry_point="tests.envs:DiscreteObservations")


class DiscreteObservations(Counting):
    def __init__(self):
        super().__init__()
        self.observation_space = gym.spaces.Discrete(4)


class DictObservations(Counting):
    """The counting env with its observation split into a Dict of two Boxes: t and 2t."""

    def __init__(self):
        super().__init__()
        box = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
        self.observation_space = gym.spaces.Dict({"t": box, "twice_t": box})

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed)
        return {"t": obs, "twice_t": 2 * obs}, info

    def step(self, action):
        obs, *rest = super().step(action)
        return {"t": obs, "twice_t": 2 * obs}, *rest


gym.register("DictObservations-v0", entry_point="tests.envs:DictObservations")
