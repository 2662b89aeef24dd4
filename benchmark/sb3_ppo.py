"""Stable-Baselines3 PPO set up like CleanRL's ppo_continuous_action.py, as a training script of this repo.

Usage (needs the `sb3` extra):
    uv run --extra sb3 python benchmark/sb3_ppo.py --env-id Hopper-v4 --seed 1 --total-timesteps 1000000

It follows the same contract as the training scripts at the repository root,
so run.py, report.py and sps.py take it as it is: it names its run folder on
stdout (`... run folder runs/NAME ...`), writes
`runs/{env_id}__{exp_name}__{seed}__{unix_time}/` with `charts/episodic_return`
and `charts/episodic_length` (one point per finished episode, at its global
step) and `charts/SPS` (at the end of every iteration), and prints
`global_step=N, episodic_return=R` lines.  It has no checkpoints: stopped, it
starts afresh when run.py starts it again.

The hyperparameters are CleanRL's PPO defaults for MuJoCo: 1 env, 2048 steps per
rollout, minibatches of 64, 10 epochs, separate 64x64 tanh networks for policy
and value with SB3's orthogonal initialisation (gain sqrt(2), 0.01 for the
action mean, 1 for the value), a state-independent log std starting at 0, Adam
with lr 3e-4 annealed linearly to 0 and eps 1e-5, gamma 0.99, GAE lambda 0.95,
clip 0.2, no entropy bonus, value coefficient 0.5, gradient norm clip 0.5,
advantages normalised per minibatch, observations and rewards normalised by
VecNormalize (clipped at 10).  Differences that remain: SB3 does not clip the
value loss as CleanRL does, and it bootstraps the value of time-limit
truncations.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def parse_args(argv: list[str] | None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="Hopper-v4")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--exp-name", default=Path(__file__).stem)
    p.add_argument("--total-timesteps", type=int, default=1_000_000)
    p.add_argument("--num-steps", type=int, default=2048, help="env steps per rollout")
    p.add_argument("--batch-size", type=int, default=64, help="minibatch size")
    p.add_argument("--update-epochs", type=int, default=10)
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--cuda", action=argparse.BooleanOptionalAction, default=False, help="train on the GPU")
    p.add_argument("--torch-threads", type=int, default=0, help="torch intra-op threads; 0 leaves torch's default")
    args = p.parse_args(argv)
    if args.total_timesteps < 1 or args.num_steps < 1 or args.batch_size < 1:
        p.error("--total-timesteps, --num-steps and --batch-size must be positive")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        import gymnasium as gym
        import torch
        from stable_baselines3 import PPO
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.logger import Logger
        from stable_baselines3.common.monitor import Monitor
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as e:
        print(f"error: {e.name} is not installed; run with the sb3 extra (uv run --extra sb3 ...)", file=sys.stderr)
        return 2
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)

    run_dir = Path("runs") / f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    # the line run.py reads to learn the run folder
    steps = f"{args.total_timesteps:,}"
    print(f"sb3_ppo.py: {args.env_id} for {steps} steps | exp_name {args.exp_name} | run folder {run_dir}", flush=True)
    writer = SummaryWriter(str(run_dir))
    writer.add_text(
        "hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
    )

    class Charts(BaseCallback):
        """Logs the scripts' scalars: returns of finished episodes, and SPS at the end of each iteration."""

        def _on_training_start(self) -> None:
            self.start = time.time()

        def _log_sps(self) -> None:
            sps = int(self.num_timesteps / (time.time() - self.start))
            writer.add_scalar("charts/SPS", sps, self.num_timesteps)

        def _on_rollout_start(self) -> None:
            if self.num_timesteps > 0:  # the previous iteration (rollout and update) has just ended
                self._log_sps()

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:  # from Monitor, which sits below VecNormalize: raw returns
                    r, length = float(info["episode"]["r"]), int(info["episode"]["l"])
                    print(f"global_step={self.num_timesteps}, episodic_return={r:.2f}", flush=True)
                    writer.add_scalar("charts/episodic_return", r, self.num_timesteps)
                    writer.add_scalar("charts/episodic_length", length, self.num_timesteps)
            return True

        def _on_training_end(self) -> None:
            self._log_sps()

    try:
        env = DummyVecEnv([lambda: Monitor(gym.make(args.env_id))])
    except gym.error.Error as e:
        print(f"error: cannot make {args.env_id}: {e}", file=sys.stderr)
        return 2
    env = VecNormalize(env, norm_obs=True, norm_reward=True, clip_obs=10.0, clip_reward=10.0, gamma=0.99)
    lr = args.learning_rate
    model = PPO(
        "MlpPolicy",
        env,
        learning_rate=lambda progress_remaining: lr * progress_remaining,
        n_steps=args.num_steps,
        batch_size=args.batch_size,
        n_epochs=args.update_epochs,
        gamma=0.99,
        gae_lambda=0.95,
        clip_range=0.2,
        normalize_advantage=True,
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=0.5,
        policy_kwargs=dict(
            net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh, ortho_init=True, log_std_init=0.0
        ),
        device="cuda" if args.cuda else "cpu",
        seed=args.seed,
        verbose=0,
    )
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's default logger would make a folder in the temp dir
    try:
        model.learn(total_timesteps=args.total_timesteps, callback=Charts(), log_interval=None)
    finally:
        writer.close()
        env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
