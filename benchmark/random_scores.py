"""Measure the return of a uniform random policy, the "random" column of reference_scores.csv.

Each episode samples actions uniformly from the action space until the episode
terminates or is truncated by the environment's time limit.  The mean over K
episodes is what report.py uses as the zero point of the normalised score.

Usage:
    python benchmark/random_scores.py --env-ids Hopper-v4 Walker2d-v4 --episodes 100 --seed 0

Prints a CSV (env_id, random_score, std, episodes, versions) to stdout.
"""

from __future__ import annotations

import argparse
import csv
import sys

import numpy as np


def random_returns(env_id: str, episodes: int, seed: int) -> np.ndarray:
    import gymnasium as gym

    env = gym.make(env_id)
    env.action_space.seed(seed)
    returns = []
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return np.asarray(returns)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env-ids", nargs="+", required=True)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")

    import gymnasium
    import mujoco

    versions = f"gymnasium {gymnasium.__version__}, mujoco {mujoco.__version__}"
    writer = csv.writer(sys.stdout, lineterminator="\n")
    writer.writerow(["env_id", "random_score", "std", "episodes", "versions"])
    for env_id in args.env_ids:
        returns = random_returns(env_id, args.episodes, args.seed)
        writer.writerow([env_id, f"{returns.mean():.4f}", f"{returns.std():.4f}", len(returns), versions])
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
