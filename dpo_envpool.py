# /// script
# requires-python = ">=3.11"
# dependencies = ["torch>=2.4", "numpy>=2", "envpool>=1.2.5", "tyro>=0.8", "tensorboard>=2.10", "tqdm>=4.60"]
# ///
"""DPO on thousands of MuJoCo envs at once (EnvPool): ppo_envpool.py with the actor loss of DPO.

Discovered Policy Optimisation (Lu et al., 2022, "Discovered Policy Optimisation", NeurIPS): PPO's clipped
surrogate replaced by the drift functional that their meta-learning found, as the authors of "ReLU to the
Rescue: Improve Your On-Policy Actor-Critic with Positive Advantages" (Jesson et al., ICML 2024,
arXiv:2306.01460) compute it in their dpo_*.py. `diff ppo_envpool.py dpo_envpool.py` shows the loss and the
hyperparameters.

The defaults are Table 6's DPO column, tuned on Brax's MuJoCo tasks in JAX (2048 envs x 10 steps), and, where
the table is silent, the authors' Brax DPO and its tuning config: no value clipping, and their unclipped value
loss mean((V - R)^2). EnvPool steps the Gymnasium MuJoCo tasks in C++ threads; the rollout, the normalisation
of observations and rewards (over all envs, as PureJaxRL's) and GAE are batched tensors on the device.

Usage:
    python dpo_envpool.py --env-id Hopper-v4
    python dpo_envpool.py --env-id Ant-v4 --num-envs 256 --seed 2
    python dpo_envpool.py --resume runs/Hopper-v4__dpo_envpool__1__1700000000
    python dpo_envpool.py --eval-only --resume runs/Hopper-v4__dpo_envpool__1__1700000000 --eval-episodes 10
"""

import collections
import contextlib
import dataclasses
import datetime
import importlib.util
import math
import os
import random
import signal
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import torch.nn as nn
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

SCRIPT = Path(__file__).stem
# what a checkpoint names: the algorithm, not the file (a renamed copy still reads its runs)
ALGORITHM = "dpo_envpool"


@dataclass
class Args:
    exp_name: Annotated[
        str, tyro.conf.arg(help_behavior_hint=f"(default: the --config file's name, else {SCRIPT})")
    ] = SCRIPT
    """the name of this experiment; part of the run folder's name"""
    seed: int = 1
    """seed of the experiment"""
    config: str | None = None
    """a TOML file of Args fields (the project's configs/); flags given on the command line override it"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """use CUDA when it is available"""
    torch_threads: Annotated[int, tyro.conf.arg(help_behavior_hint="(default: 0, one per core)")] = 0
    """CPU threads for torch; 0: one per core (the rollout alternates between torch and EnvPool, so each can
    have every core)"""
    env_threads: Annotated[int, tyro.conf.arg(help_behavior_hint="(default: 0, one per core)")] = 0
    """EnvPool's worker threads; 0: one per core"""
    compile: bool = True
    """compile the loss and its gradient with torch.compile (10 to 30 s at start-up, repaid over a longer run)"""
    track: bool = False
    """track the run with Weights and Biases"""
    wandb_project_name: str = "vsop"
    """the wandb project name"""
    wandb_entity: str | None = None
    """the wandb entity (team)"""
    progress: Annotated[bool, tyro.conf.arg(help_behavior_hint="(default: when stdout is a terminal)")] = field(
        default_factory=lambda: sys.stdout.isatty()  # the stdout of the moment, not that of the import
    )
    """show a progress bar; plain log lines otherwise"""
    print_episodes: bool = False
    """print a line for every finished episode, as CleanRL does (the progress shows the mean return of the last 20)"""

    log_every: int = 256
    """log the losses, learning rate and SPS and show the progress every this many steps (and at the end)"""

    # Checkpoints and evaluation
    checkpoint_every: int = 1_024_000
    """write runs/{run_name}/checkpoint.pt every this many steps (and at the end; 0 disables)"""
    resume: str | None = None
    """continue the run of this checkpoint (the file or its run folder)"""
    save_model: bool = False
    """write runs/{run_name}/model.pt at the end"""
    eval_episodes: Annotated[int, tyro.conf.arg(help_behavior_hint="(default: 0, with --eval-only 10)")] = 0
    """evaluate the final policy deterministically for this many episodes"""
    eval_only: bool = False
    """only evaluate the policy of --resume, no training"""

    # Algorithm (defaults: the paper's Table 6, DPO column; the rest as the authors' tune_dpo_mujoco.py)
    env_id: str = "Hopper-v4"
    """the id of the environment: one of EnvPool's Gymnasium MuJoCo tasks (Hopper-v4, Ant-v4, ...)"""
    total_timesteps: int = 50_000_000
    """total timesteps of the experiment"""
    learning_rate: float = 2e-4
    """the learning rate of the optimizer"""
    adam_eps: float = 1e-5
    """the epsilon of the optimizer"""
    num_envs: int = 2048
    """the number of parallel environments"""
    num_steps: int = 10
    """the number of steps to run in each environment per rollout"""
    anneal_lr: bool = True
    """anneal the learning rate linearly to 0"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.942
    """the lambda of generalised advantage estimation"""
    num_minibatches: int = 32
    """the number of minibatches per epoch"""
    update_epochs: int = 6
    """the number of epochs over each rollout"""
    norm_adv: bool = True
    """normalise the advantages of each minibatch to mean 0 and std 1"""
    clip_coef: float = 0.2
    """the clipping range epsilon of --clip-vloss (DPO's actor loss has no clip)"""
    clip_vloss: bool = False
    """clip the value loss to +-epsilon around the values of the rollout"""
    alpha: float = 2.0
    """DPO's drift scale where the advantage is >= 0"""
    beta: float = 0.6
    """DPO's drift scale where the advantage is < 0"""
    ent_coef: float = 0.0
    """coefficient of the entropy bonus"""
    vf_coef: float = 0.5
    """coefficient of the value loss mean((V - R)^2) (with --clip-vloss: PPO's, with its 0.5)"""
    max_grad_norm: float = 0.4
    """the maximum norm for gradient clipping"""
    target_kl: float | None = None
    """stop the epochs of an update early once the approximate KL divergence exceeds this"""
    norm_obs: bool = True
    """normalise observations by the running mean and variance over all envs"""
    norm_reward: bool = True
    """scale rewards by the running std of the discounted return over all envs"""

    # Network
    width: int = 512
    """width of the hidden layers"""
    activation: Literal["relu", "tanh"] = "relu"
    """activation of the hidden layers"""


def validate_algorithm_args(args: Args) -> None:
    """Reject settings of this algorithm that cannot train (validate_args checks the ones all scripts share)."""
    if not args.clip_coef > 0:
        raise UsageError(f"--clip-coef must be positive, got {args.clip_coef}")
    if not (args.alpha > 0 and args.beta > 0):
        raise UsageError(f"--alpha and --beta must be positive, got {args.alpha} and {args.beta}")
    if args.target_kl is not None and not args.target_kl > 0:
        raise UsageError(f"--target-kl must be positive, got {args.target_kl}")


# ---------------------------------------------------------------- network


def layer_init(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(in_dim: int, out_dim: int, out_gain: float, args: Args) -> nn.Sequential:
    """Two hidden layers, each followed by the activation; a linear output layer."""
    activation = {"relu": nn.ReLU, "tanh": nn.Tanh}[args.activation]
    layers = []
    for d_in in (in_dim, args.width):
        layers += [layer_init(nn.Linear(d_in, args.width), math.sqrt(2)), activation()]
    layers.append(layer_init(nn.Linear(args.width, out_dim), out_gain))
    return nn.Sequential(*layers)


class Agent(nn.Module):
    """Separate actor and critic; a diagonal Gaussian policy with a state-independent log-std."""

    def __init__(self, obs_dim: int, act_dim: int, args: Args):
        super().__init__()
        self.critic = mlp(obs_dim, 1, 1.0, args)
        self.actor_mean = mlp(obs_dim, act_dim, 0.01, args)
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample an action; also return the mean it was drawn around."""
        mean = self.actor_mean(obs)
        return mean + self.actor_logstd.exp() * torch.randn_like(mean), mean

    def log_prob_entropy(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logprob = gaussian_log_prob(action, self.actor_mean(obs), self.actor_logstd)
        entropy = (0.5 + 0.5 * math.log(2 * math.pi) + self.actor_logstd).sum(-1).expand_as(logprob)
        return logprob, entropy


def gaussian_log_prob(action: torch.Tensor, mean: torch.Tensor, logstd: torch.Tensor) -> torch.Tensor:
    """log N(action; mean, exp(logstd)^2), summed over the action dimensions."""
    return (-0.5 * ((action - mean) / logstd.exp()).square() - logstd - 0.5 * math.log(2 * math.pi)).sum(-1)


def make_optimizer(agent: Agent, args: Args) -> torch.optim.Optimizer:
    """Adam, without weight decay."""
    return torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=args.adam_eps, fused=True)


# ---------------------------------------------------------------- loss and advantages


def dpo_loss(
    logprob: torch.Tensor,
    old_logprob: torch.Tensor,
    entropy: torch.Tensor,
    value: torch.Tensor,
    old_value: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    args: Args,
) -> tuple[torch.Tensor, ...]:
    """DPO's loss: -mean(r A - drift(r, A)) + vf_coef * value loss - ent_coef * entropy.

    r = pi(a|s) / pi_old(a|s), pi_old the policy the action was sampled from. The drift penalises moving
    pi away from pi_old: relu((r - 1) A - alpha tanh((r - 1) A / alpha)) where A >= 0, relu(log(r) A - beta
    tanh(log(r) A / beta)) where A < 0; it is 0 at r = 1 and never negative. With --norm-adv the advantages
    are normalised per minibatch; the value loss is mean((V - R)^2), with --clip-vloss PPO's 0.5 * mean(max((V
    - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2)). Also returns the diagnostics old_approx_kl,
    approx_kl (Schulman's k3 estimator) and clipfrac (the fraction of ratios outside [1 - eps, 1 + eps]).
    """
    logratio = logprob - old_logprob
    ratio = logratio.exp()
    if args.norm_adv:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    gain_pos, gain_neg = (ratio - 1) * advantages, logratio * advantages
    drift = torch.where(
        advantages >= 0,
        torch.relu(gain_pos - args.alpha * torch.tanh(gain_pos / args.alpha)),
        torch.relu(gain_neg - args.beta * torch.tanh(gain_neg / args.beta)),
    )
    pg_loss = -(ratio * advantages - drift).mean()
    if args.clip_vloss:
        clipped_value = old_value + (value - old_value).clamp(-args.clip_coef, args.clip_coef)
        v_loss = 0.5 * torch.max((value - returns).square(), (clipped_value - returns).square()).mean()
    else:
        v_loss = (value - returns).square().mean()
    entropy_loss = entropy.mean()
    loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss
    logratio, ratio = logratio.detach(), ratio.detach()
    old_approx_kl = (-logratio).mean()
    approx_kl = ((ratio - 1) - logratio).mean()
    clipfrac = ((ratio - 1).abs() > args.clip_coef).float().mean()
    return loss, pg_loss, v_loss, entropy_loss, old_approx_kl, approx_kl, clipfrac


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    dones: torch.Tensor,
    gamma: float,
    lam: float,
) -> torch.Tensor:
    """Generalised advantage estimates, tensors shaped [num_steps, num_envs]; the loop runs over the steps only.

    next_values[t] is the value of the state reached by step t, already 0 where it is terminal;
    dones[t] marks the end of an episode at step t, which cuts the lambda-return there.
    """
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(len(rewards))):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        last = delta + gamma * lam * (1.0 - dones[t]) * last
        advantages[t] = last
    return advantages


# ---------------------------------------------------------------- rollout and update


@dataclass
class Batch:
    """One rollout, tensors shaped [num_steps, num_envs, ...] on the device, and the values and advantages
    computed from it.

    Row t of env e is that env's t-th transition of the rollout; EnvPool's reset steps are not among them.
    """

    obs: torch.Tensor  # normalised, as the network sees them
    actions: torch.Tensor
    logprobs: torch.Tensor  # under the policy each action was sampled from
    rewards: torch.Tensor  # scaled, as the update sees them
    dones: torch.Tensor  # 1.0 where the episode ended at this step (terminated or truncated)
    next_obs: torch.Tensor  # each env's observation after its last transition of the rollout
    values: torch.Tensor | None = None  # V(obs), set with the advantages by rollout_and_advantages
    advantages: torch.Tensor | None = None

    @property
    def returns(self) -> torch.Tensor:
        """The lambda-returns, the critic's regression targets."""
        return self.advantages + self.values


def collect_rollout(
    agent: Agent, envs: "EnvPoolVector", args: Args, device: torch.device, on_episode, timings: dict
) -> Batch:
    """Step every env until each has num_steps transitions, with actions sampled from the agent's policy.

    A step that EnvPool spends resetting an env (the step after the end of its episode) is no transition and
    is left out, so an env with a reset in the rollout takes one step more; an env that has its num_steps
    waits (EnvPool steps only the others), so that every transition an env makes is in a batch. timings["env"]
    and timings["act"] add the seconds spent in EnvPool's step (with the normalisation) and in acting (the
    forward pass and the bookkeeping).
    """
    T, E = args.num_steps, args.num_envs
    obs = torch.empty((T, E, envs.obs_dim), device=device)
    actions = torch.empty((T, E, envs.act_dim), device=device)
    means = torch.empty_like(actions)
    rewards, dones = torch.zeros((T, E), device=device), torch.zeros((T, E), device=device)
    next_obs = torch.empty((E, envs.obs_dim), device=device)
    count = torch.zeros(E, dtype=torch.long, device=device)  # transitions so far of each env
    step, env_seconds, start = 0, 0.0, time.perf_counter()
    while bool((count < T).any()):
        current = envs.obs
        action, mean = agent.act(current)
        # record before stepping: the step replaces envs.obs and envs.resetting
        active = count < T
        record = (~envs.resetting & active).nonzero().squeeze(1)
        rows = count[record]
        obs[rows, record], actions[rows, record], means[rows, record] = current[record], action[record], mean[record]
        action_np, active_np = action.cpu().numpy(), active.nonzero().squeeze(1).cpu().numpy()
        stepped = time.perf_counter()
        reward, done, episodes = envs.step(action_np, active_np)
        env_seconds += time.perf_counter() - stepped
        rewards[rows, record], dones[rows, record] = reward[record], done[record].float()
        count[record] += 1
        full = record[count[record] == T]
        next_obs[full] = envs.obs[full]
        for episodic_return, length in episodes:
            on_episode(step, episodic_return, length)
        step += 1
    timings["env"] += env_seconds
    timings["act"] += time.perf_counter() - start - env_seconds
    # log-probabilities under the policy each action was sampled from, computed once for the whole rollout
    logprobs = gaussian_log_prob(actions, means, agent.actor_logstd)
    return Batch(obs, actions, logprobs, rewards, dones, next_obs)


def values_for_gae(batch: Batch, value_fn) -> tuple[torch.Tensor, torch.Tensor]:
    """Values of every state in the batch and of the state after each step (0 where that state is terminal).

    value_fn maps a tensor of observations to their values; it sees every state of the batch in one call.
    """
    T, E = batch.rewards.shape
    v = value_fn(torch.cat([batch.obs.reshape(T * E, -1), batch.next_obs]))
    values = v[: T * E].reshape(T, E)
    next_values = torch.cat([values[1:], v[None, T * E :]]) * (1.0 - batch.dones)
    return values, next_values


def rollout_and_advantages(
    agent: Agent, envs: "EnvPoolVector", args: Args, device: torch.device, on_episode, timings: dict
) -> Batch:
    """Collect a rollout and its GAE advantages; timings["values"] adds the seconds of the values and GAE (on
    CUDA, of queuing them: the GPU's work shows in the next phase that waits for it)."""
    with torch.inference_mode():
        batch = collect_rollout(agent, envs, args, device, on_episode, timings)
        start = time.perf_counter()
        batch.values, next_values = values_for_gae(batch, agent.get_value)
    batch.advantages = gae(batch.rewards, batch.values, next_values, batch.dones, args.gamma, args.gae_lambda)
    timings["values"] += time.perf_counter() - start
    return batch


def minibatch_loss(
    agent: Agent,
    obs: torch.Tensor,
    actions: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    old_values: torch.Tensor,
    args: Args,
) -> tuple[torch.Tensor, ...]:
    """dpo_loss of one minibatch."""
    logprob, entropy = agent.log_prob_entropy(obs, actions)
    value = agent.get_value(obs)
    return dpo_loss(logprob, old_logprobs, entropy, value, old_values, advantages, returns, args)


def loss_and_gradient(agent: Agent, *minibatch, args: Args) -> tuple[torch.Tensor, ...]:
    """The minibatch step but the optimiser's: minibatch_loss(agent, *minibatch, args), optimizer.zero_grad(),
    loss.backward() and the gradient clipped to a global norm of max_grad_norm. --compile compiles it as one
    graph, the backward pass included; torch.optim's step would break the graph, so update takes it right after.
    Returns the loss and the rest of what minibatch_loss returns, detached, and the gradient's norm before clipping."""
    loss, *stats = minibatch_loss(agent, *minibatch, args)
    for p in agent.parameters():  # optimizer.zero_grad(), which torch.compile does not trace
        p.grad = None
    loss.backward()
    grad_norm = nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm, foreach=True)
    return loss.detach(), *(stat.detach() for stat in stats), grad_norm


def update(
    agent: Agent,
    optimizer: torch.optim.Optimizer,
    batch: Batch,
    args: Args,
    iteration: int,
    gradient_fn=loss_and_gradient,
) -> dict[str, torch.Tensor]:
    """update_epochs passes of minibatch SGD over the flattened batch; Diverged on a non-finite loss or gradient.

    With --target-kl, no further epoch starts once the last minibatch's approx_kl exceeds it. gradient_fn is
    loss_and_gradient or its compiled version (compile_gradient). Returns the statistics that
    main logs as losses/: to log one more, add an entry to this dict.
    """
    agent.train()
    device = batch.obs.device
    obs = batch.obs.reshape(-1, batch.obs.shape[-1])
    actions = batch.actions.reshape(-1, batch.actions.shape[-1])
    advantages = torch.as_tensor(batch.advantages.reshape(-1), dtype=torch.float32, device=device)
    returns = torch.as_tensor(batch.returns.reshape(-1), dtype=torch.float32, device=device)
    old_values = torch.as_tensor(batch.values.reshape(-1), dtype=torch.float32, device=device)
    old_logprobs = batch.logprobs.reshape(-1)
    batch_size = obs.shape[0]
    minibatch_size = batch_size // args.num_minibatches
    losses, grad_norms = [], []  # of every minibatch, for check_finite
    clipfracs = []
    for _ in range(args.update_epochs):
        # shuffle once per epoch; the minibatches are then contiguous slices (views, no gathers)
        perm = torch.randperm(batch_size, device=device)
        shuffled = [t[perm] for t in (obs, actions, old_logprobs, advantages, returns, old_values)]
        for start in range(0, batch_size, minibatch_size):
            minibatch = (t[start : start + minibatch_size] for t in shuffled)
            # the loss, zero_grad, backward and clipping (loss_and_gradient), then the optimiser's step
            loss, pg_loss, v_loss, entropy_loss, old_approx_kl, approx_kl, clipfrac, grad_norm = gradient_fn(
                agent, *minibatch, args=args
            )
            clipfracs.append(clipfrac)
            losses.append(loss)
            grad_norms.append(grad_norm)
            optimizer.step()
        if args.target_kl is not None and approx_kl > args.target_kl:
            break
    check_finite(losses, grad_norms, iteration)
    return {
        "value_loss": v_loss,
        "policy_loss": pg_loss,
        "entropy": entropy_loss,
        "old_approx_kl": old_approx_kl,
        "approx_kl": approx_kl,
        "clipfrac": torch.stack(clipfracs).mean(),
    }


def advantage_histograms(batch: Batch) -> dict[str, torch.Tensor]:
    """What is logged as histograms/: the advantages."""
    return {"advantages": batch.advantages.cpu()}


# ---------------------------------------------------------------- main


def main(args: Args) -> int:
    """Train, or with --eval-only evaluate; returns the exit code: 0 when the run has finished, EXIT_STOPPED
    when a signal stopped it early (its checkpoint resumes it)."""
    run = Run(args)  # checks the arguments, reads --resume's checkpoint, seeds every RNG, picks the device
    envs = make_envs(args, run.device, args.seed + run.iteration)  # a resumed run's envs: seeds of their own
    agent = Agent(envs.obs_dim, envs.act_dim, args).to(run.device)
    optimizer = make_optimizer(agent, args)
    gradient_fn = compile_gradient(args)
    # restores --resume's checkpoint; the summary line, logs, signals, progress, checkpoint 0
    if not run.start(agent, optimizer, envs, compiled=gradient_fn is not loss_and_gradient):
        return 0  # --eval-only has evaluated, or the run had already finished

    envs.reset()
    with run.guard():  # on divergence, names the last checkpoint; closes the envs and the logs
        for iteration in range(run.iteration + 1, run.num_iterations + 1):
            if args.anneal_lr:
                for group in optimizer.param_groups:
                    group["lr"] = run.lr_at(iteration)
            timings = dict.fromkeys(("env", "act", "values", "update"), 0.0)  # seconds of each phase
            batch = rollout_and_advantages(agent, envs, args, run.device, run.on_episode, timings)
            run.global_step += run.batch_size
            start = time.perf_counter()
            stats = update(agent, optimizer, batch, args, iteration, gradient_fn)
            timings["update"] = time.perf_counter() - start
            if run.log_now(iteration):  # every log_every steps, and at the end
                for name, value in stats.items():
                    run.writer.add_scalar(f"losses/{name}", value.item(), run.global_step)
                run.log(batch, timings)  # the learning rate, explained variance, histograms, timings, SPS
            if run.end_iteration():  # checkpoints; True on a stop signal
                return EXIT_STOPPED
    run.finish()  # model.pt with --save-model, the evaluation with --eval-episodes
    return 0


# ==================================================================================================
# Plumbing: configuration, envs, checkpoints, signals, progress, evaluation; the same in every script of the family.
# ==================================================================================================


class UsageError(Exception):
    """Bad input: reported as one line and exit code 2, before any training."""


class Diverged(Exception):
    """A loss, gradient norm or parameter became non-finite: reported with exit code 3."""


EXIT_STOPPED = 75  # a signal stopped the run, its checkpoint written (sysexits' EX_TEMPFAIL): resume it
CHECKPOINT_VERSION = 1  # of the dict save_checkpoint writes
PER_INVOCATION = ("config", "resume", "eval_only", "eval_episodes", "progress", "print_episodes")  # never resumed


def parse_args(argv: list[str] | None = None) -> Args:
    """Flags over --config's (as flags before the user's: tyro checks them) over a resumed run's over the defaults."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = tyro.cli(Args, args=argv)
    defaults = dataclasses.replace(Args(), eval_episodes=10) if args.eval_only else Args()
    if args.resume is not None:
        saved = load_checkpoint(args.resume)[1]["args"]
        known = {f.name for f in dataclasses.fields(Args)} - set(PER_INVOCATION)
        defaults = dataclasses.replace(defaults, **{k: v for k, v in saved.items() if k in known})
    if "--cuda" in argv and not torch.cuda.is_available():
        print("warning: CUDA is not available; running on the CPU", file=sys.stderr)
    preset = [] if args.config is None else config_flags(args.config, new_run=args.resume is None)
    try:
        return tyro.cli(Args, args=preset + argv, default=defaults)
    except SystemExit as e:
        if e.code and preset:
            print(f"(the flags before yours are those of {args.config}: {' '.join(preset)})", file=sys.stderr)
        raise


def config_flags(path: str, new_run: bool) -> list[str]:
    """A TOML file of Args fields as flags: `key = value` is --key value, and a boolean is --key or --no-key."""
    try:
        with open(path, "rb") as f:
            values = tomllib.load(f)
    except OSError as e:
        raise UsageError(f"cannot read config file {path}: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"malformed config file {path}: {e}") from None
    flags = ["--exp-name", Path(path).stem] if new_run else []
    for key, value in values.items():
        name = key.replace("_", "-")
        flags += [f"--{name}" if value else f"--no-{name}"] if isinstance(value, bool) else [f"--{name}", str(value)]
    return flags


def validate_args(args: Args) -> None:
    """Reject settings that cannot train, before anything is built; the env id first."""
    if args.env_id not in MUJOCO_TASKS:
        raise UsageError(f"{args.env_id!r} is not one of EnvPool's MuJoCo tasks: {', '.join(MUJOCO_TASKS)}")
    positive = "total_timesteps num_envs num_steps num_minibatches update_epochs width log_every learning_rate"
    for names, ok, what in [
        (positive + " max_grad_norm adam_eps", lambda v: v > 0, "must be positive"),
        ("gamma gae_lambda", lambda v: 0 <= v <= 1, "must be in [0, 1]"),
        ("checkpoint_every eval_episodes torch_threads env_threads", lambda v: v >= 0, "must not be negative"),
    ]:
        for name in names.split():  # the first field whose value is not ok
            if not ok(getattr(args, name)):
                raise UsageError(f"--{name.replace('_', '-')} {what}, got {getattr(args, name)}")
    batch = args.num_envs * args.num_steps
    if batch % args.num_minibatches:
        raise UsageError(f"--num-minibatches {args.num_minibatches} does not divide num_envs * num_steps = {batch}")
    if args.total_timesteps < batch:
        raise UsageError(f"--total-timesteps {args.total_timesteps} is less than num_envs * num_steps = {batch}")
    if args.eval_only and args.resume is None:
        raise UsageError("--eval-only needs --resume PATH (a checkpoint, a model.pt or their run folder)")
    if args.eval_only and not args.eval_episodes:
        raise UsageError("--eval-only needs --eval-episodes N with N > 0")
    if args.track and importlib.util.find_spec("wandb") is None:
        raise UsageError("--track needs wandb: pip install wandb")
    validate_algorithm_args(args)


# EnvPool's Gymnasium MuJoCo tasks, the versions of the paper's MuJoCo experiments
MUJOCO_TASKS = tuple(
    f"{name}-v4"
    for name in "Ant HalfCheetah Hopper Humanoid HumanoidStandup InvertedDoublePendulum InvertedPendulum Pusher "
    "Reacher Swimmer Walker2d".split()
)


class RunningMeanStd:
    """The running mean and variance of batches of vectors (Chan et al.'s parallel update), as float64 tensors on
    the device; it starts from mean 0, variance 1 and a count of 1e-4, as PureJaxRL's and Gymnasium's do."""

    def __init__(self, shape: tuple[int, ...], device: torch.device):
        self.mean = torch.zeros(shape, dtype=torch.float64, device=device)
        self.var = torch.ones(shape, dtype=torch.float64, device=device)
        self.count = 1e-4

    def update(self, x: torch.Tensor) -> None:
        n = x.shape[0]
        if n == 0:
            return
        mean, var = x.mean(0), x.var(0, unbiased=False)
        delta, total = mean - self.mean, self.count + n
        self.mean = self.mean + delta * n / total
        self.var = (self.var * self.count + var * n + delta.square() * self.count * n / total) / total
        self.count = total

    def state(self) -> dict:
        return {"mean": self.mean.cpu(), "var": self.var.cpu(), "count": self.count}

    def load_state(self, state: dict) -> None:
        self.mean, self.var = state["mean"].to(self.mean.device), state["var"].to(self.var.device)
        self.count = state["count"]


class EnvPoolVector:
    """An EnvPool vector env of a MuJoCo task (its Gymnasium API) as tensors on the device, its reset steps marked.

    EnvPool resets a finished env on that env's next step: the action is ignored and the step returns the first
    observation of a new episode with reward 0. `resetting` marks the envs whose next step is such a reset step,
    no transition: it counts in no episode or statistics, and the rollout leaves it out. Actions are clipped to
    the action box. As PureJaxRL's NormalizeVecObservation and NormalizeVecReward (unclipped), over all envs:
    norm_obs updates the running mean and variance with each batch of observations and normalises it by them;
    norm_reward divides the rewards by the running std of the discounted return G <- G * gamma * (1 - done) + r
    of every env that made a transition. Episode returns and lengths are raw.
    """

    def __init__(self, env, num_envs: int, args: Args, device: torch.device):
        self.env, self.num_envs, self.device, self.gamma = env, num_envs, device, args.gamma
        self.norm_obs, self.norm_reward = args.norm_obs, args.norm_reward
        self.obs_dim = int(np.prod(env.observation_space.shape))
        self.act_dim = int(np.prod(env.action_space.shape))
        self.low, self.high = env.action_space.low, env.action_space.high
        self.obs_rms = RunningMeanStd((self.obs_dim,), device)
        self.return_rms = RunningMeanStd((), device)

    def reset(self) -> torch.Tensor:
        obs, _ = self.env.reset()
        self.obs = self.normalize(obs)
        self.resetting = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        self.episode_return = torch.zeros(self.num_envs, dtype=torch.float64, device=self.device)
        self.episode_length = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        self.discounted_return = torch.zeros(self.num_envs, dtype=torch.float64, device=self.device)
        return self.obs

    def normalize(self, obs: np.ndarray) -> torch.Tensor:
        x = torch.as_tensor(obs, dtype=torch.float64, device=self.device).reshape(len(obs), -1)
        if self.norm_obs:
            self.obs_rms.update(x)
            x = (x - self.obs_rms.mean) / torch.sqrt(self.obs_rms.var + 1e-8)
        return x.float()

    def step(self, actions: np.ndarray, env_ids: np.ndarray) -> tuple:
        """Step the envs env_ids, the others wait; returns every env's (scaled) reward and end of episode (0 for an
        env that waited or reset) and the finished episodes' raw (return, length). The observations are in .obs."""
        actions = np.clip(actions[env_ids], self.low, self.high)
        obs, reward, terminated, truncated, info = self.env.step(actions, env_ids)
        ids = torch.as_tensor(info["env_id"], dtype=torch.long, device=self.device)  # the order EnvPool answers in
        self.obs = self.obs.index_put((ids,), self.normalize(obs))
        valid = torch.zeros_like(self.resetting).index_fill_(0, ids, True) & ~self.resetting
        ended = torch.as_tensor(np.logical_or(terminated, truncated), device=self.device)
        done = torch.zeros_like(valid).index_put_((ids,), ended) & valid
        raw = torch.as_tensor(reward, dtype=torch.float64, device=self.device)
        reward = torch.zeros(self.num_envs, dtype=torch.float64, device=self.device).index_put_((ids,), raw) * valid
        self.episode_return += reward
        self.episode_length += valid
        episodes = list(zip(self.episode_return[done].tolist(), self.episode_length[done].tolist()))
        self.episode_return.masked_fill_(done, 0.0)
        self.episode_length.masked_fill_(done, 0)
        if self.norm_reward:
            discounted = self.discounted_return * self.gamma * (~done) + reward
            self.discounted_return = torch.where(valid, discounted, self.discounted_return)
            self.return_rms.update(self.discounted_return[valid])
            reward = reward / torch.sqrt(self.return_rms.var + 1e-8)
        self.resetting = self.resetting.index_put((ids,), done[ids])
        return reward.float(), done, episodes

    def close(self) -> None:
        self.env.close()


def make_pool(env_id: str, num_envs: int, seed: int, threads: int):
    """EnvPool's vector env of num_envs envs of the task, env i seeded with seed + i."""
    try:
        import envpool
    except ModuleNotFoundError:
        raise UsageError("these scripts need EnvPool: pip install envpool") from None
    return envpool.make(env_id, env_type="gymnasium", num_envs=num_envs, seed=seed, num_threads=min(threads, num_envs))


def cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0))  # EnvPool runs on Linux only


def make_envs(args: Args, device: torch.device, seed: int) -> EnvPoolVector:
    """The training envs, env i seeded with seed + i, on --env-threads threads or one per core (as torch's threads)."""
    pool = make_pool(args.env_id, args.num_envs, seed, args.env_threads or cores())
    return EnvPoolVector(pool, args.num_envs, args, device)


def task_spaces(env_id: str):
    """The observation and action spaces of a task, from EnvPool's spec (no env is made)."""
    import envpool

    spec = envpool.make_spec(env_id)
    return spec.observation_space, spec.action_space


def save_checkpoint(path: Path, agent: Agent, optimizer, envs: EnvPoolVector, args: Args, step: int, iteration=0):
    """Write atomically (a kill keeps the last file), Diverged on a non-finite parameter; optimizer=None: a model.pt."""
    if not all(torch.isfinite(p).all() for p in agent.parameters()):
        raise Diverged(f"non-finite parameters at iteration {iteration}")
    normalised = {"obs_rms": args.norm_obs, "return_rms": args.norm_reward}  # their running statistics, on the CPU
    state = {
        "version": CHECKPOINT_VERSION,
        "algorithm": ALGORITHM,
        "args": dataclasses.asdict(args),
        "agent": agent.state_dict(),
        "env_statistics": {name: getattr(envs, name).state() for name, on in normalised.items() if on},
        "global_step": step,
    }
    if optimizer is not None:
        state["optimizer"], state["iteration"] = optimizer.state_dict(), iteration
        state["rng"] = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
        # the generator of the GPU the run uses, if it uses one: asking otherwise would initialise CUDA
        state["rng"]["cuda"] = torch.cuda.get_rng_state() if torch.cuda.is_initialized() else None
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def restore_checkpoint(state: dict, agent: Agent, optimizer, path: str) -> None:
    """The network of what save_checkpoint wrote and, unless optimizer=None (a model.pt has none), the optimiser and RNG
    states; a network that does not fit is a UsageError with torch's lines, naming each parameter and its shapes."""
    try:
        agent.load_state_dict(state["agent"])
    except RuntimeError as e:
        details = "; ".join(line.strip().rstrip(".") for line in str(e).splitlines()[1:] if line.strip())
        raise UsageError(f"--resume {path}: the saved network does not fit this script's ({details})") from None
    if optimizer is not None:
        optimizer.load_state_dict(state["optimizer"])
        random.setstate(state["rng"]["python"])
        np.random.set_state(state["rng"]["numpy"])
        torch.set_rng_state(state["rng"]["torch"])
        if torch.cuda.is_initialized():  # the run uses a GPU
            if state["rng"]["cuda"] is not None:
                torch.cuda.set_rng_state(state["rng"]["cuda"])
            else:  # saved on the CPU: a seed drawn from its CPU state (the run's seed would replay its first numbers)
                cpu = torch.Generator().set_state(state["rng"]["torch"])
                torch.cuda.manual_seed(int(torch.randint(2**63 - 1, (), generator=cpu)))


def load_checkpoint(path: str) -> tuple[Path, dict]:
    """Find and read a checkpoint (or a model.pt) given the file or its run folder."""
    p = Path(path)
    if p.is_dir():
        p = next((p / name for name in ("checkpoint.pt", "model.pt") if (p / name).exists()), p / "checkpoint.pt")
    if not p.is_file():
        raise UsageError(f"--resume {path}: no checkpoint found")
    try:
        state = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as e:
        raise UsageError(f"--resume {path}: not a readable checkpoint ({type(e).__name__})") from None
    version = state.get("version") if isinstance(state, dict) else None
    if version != CHECKPOINT_VERSION:
        raise UsageError(f"--resume {path}: a checkpoint of format version {version}, not {CHECKPOINT_VERSION}")
    if state["algorithm"] != ALGORITHM:
        raise UsageError(f"--resume {path}: a checkpoint of {state['algorithm']}, not of {ALGORITHM}")
    return p, state


def compile_gradient(args: Args):
    """loss_and_gradient in one graph unless --no-compile (the optimiser's step breaks a graph); a failing first call
    (torch.compile needs a C++ compiler; on CUDA, a C compiler and Python's headers) warns once, then runs eager."""
    if not args.compile:
        return loss_and_gradient
    import torch._inductor.config

    # on CUDA, compiled code would draw random numbers (dropout masks) from a generator of its own; this
    # keeps torch's, as on the CPU, so that a seed gives the same results with and without --compile
    torch._inductor.config.fallback_random = True
    torch._dynamo.config.trace_autograd_ops = True  # trace loss.backward() into the graph
    compiled, tried = torch.compile(loss_and_gradient, dynamic=False), False

    def gradient_fn(*inputs, **kwargs):
        nonlocal compiled, tried
        if tried:
            return compiled(*inputs, **kwargs)
        tried = True
        try:
            return compiled(*inputs, **kwargs)
        except Exception as e:
            why = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
            print(f"warning: torch.compile failed ({why}); running uncompiled (or pass --no-compile)", file=sys.stderr)
            compiled = loss_and_gradient
            return compiled(*inputs, **kwargs)

    return gradient_fn


def check_finite(losses: list[torch.Tensor], grad_norms: list[torch.Tensor], iteration: int) -> None:
    """Diverged on the first non-finite loss or gradient norm of the minibatches: one check (a sync) per update."""
    finite = torch.isfinite(torch.stack([torch.stack(losses), torch.stack(grad_norms)]))
    if not finite.all():
        first = int((~finite.all(0)).nonzero()[0])
        raise Diverged(f"non-finite {'loss' if not finite[0, first] else 'gradient norm'} at iteration {iteration}")


class Policy:
    """A trained policy (load_policy reads one): numpy observations in (one, or a batch), clipped numpy actions out, as
    the evaluation acts: obs_rms frozen, no dropout; deterministic=True takes the Gaussian mean, False samples one."""

    def __init__(self, agent: Agent, args: Args, obs_rms: dict | None, device: torch.device):
        self.agent, self.device = agent.eval(), device
        self.obs_rms = obs_rms if args.norm_obs else None
        self.action_space = task_spaces(args.env_id)[1]

    def __call__(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        obs = np.asarray(obs)
        batch = obs.reshape(-1, obs.shape[-1])
        if self.obs_rms is not None:  # what EnvPoolVector's normalisation computes
            batch = (batch - self.obs_rms["mean"].numpy()) / np.sqrt(self.obs_rms["var"].numpy() + 1e-8)
        with torch.inference_mode():
            x = torch.as_tensor(batch, dtype=torch.float32, device=self.device)
            action = self.agent.actor_mean(x) if deterministic else self.agent.act(x)[0]
        action = np.clip(action.cpu().numpy(), self.action_space.low, self.action_space.high)
        return action.reshape(obs.shape[:-1] + action.shape[-1:])


def load_policy(path: str, device: str | torch.device = "cpu") -> Policy:
    """The policy of a run, from its model.pt, its checkpoint.pt or its folder (refused as on the command line)."""
    _, state = load_checkpoint(path)
    known = {f.name for f in dataclasses.fields(Args)}
    args = dataclasses.replace(Args(), **{k: v for k, v in state["args"].items() if k in known})
    obs_space, action_space = task_spaces(args.env_id)
    agent = Agent(obs_space.shape[0], action_space.shape[0], args).to(device)
    restore_checkpoint(state, agent, None, path)
    return Policy(agent, args, state["env_statistics"].get("obs_rms"), torch.device(device))


def evaluate(policy: Policy, args: Args, run_dir: Path, global_step: int) -> None:
    """The returns of the first episode of each of eval_episodes envs, on raw observations, logged and summed up."""
    env = make_pool(args.env_id, args.eval_episodes, args.seed + 10_000, args.env_threads or 1)
    returns, running = np.zeros(args.eval_episodes), np.ones(args.eval_episodes, dtype=bool)
    obs, _ = env.reset()
    while running.any():
        obs, reward, terminated, truncated, _ = env.step(policy(obs))
        returns += np.where(running, reward, 0.0)
        running &= ~(terminated | truncated)
    env.close()
    # every episode at the global step of the evaluated policy: a later resume's purge step keeps them all
    with SummaryWriter(str(run_dir)) as writer:
        for episodic_return in returns:
            writer.add_scalar("eval/episodic_return", episodic_return, global_step)
    print(
        f"eval: mean episodic_return={np.mean(returns):.2f} over {len(returns)} episodes "
        f"(min {np.min(returns):.2f}, max {np.max(returns):.2f})"
    )


class Run:
    """A run's bookkeeping, so that main holds only the algorithm's loop and what it logs."""

    def __init__(self, args: Args):
        validate_args(args)
        self.args, self.checkpoint = args, None
        if args.resume is not None:
            checkpoint_path, self.checkpoint = load_checkpoint(args.resume)
            if not args.eval_only and "optimizer" not in self.checkpoint:
                raise UsageError(f"--resume {args.resume}: a model.pt, not a checkpoint; evaluate it with --eval-only")
            self.dir = checkpoint_path.parent
        else:  # runs/{env_id}__{exp_name}__{seed}__{time}, never an existing run folder
            name, stamp = f"{args.env_id}__{args.exp_name}__{args.seed}", int(time.time())
            while Path("runs", f"{name}__{stamp}").exists():
                stamp += 1
            self.dir = Path("runs", f"{name}__{stamp}")
        self.checkpoint_path = self.dir / "checkpoint.pt"
        self.batch_size = args.num_envs * args.num_steps
        self.num_iterations = args.total_timesteps // self.batch_size
        saved = self.checkpoint or {"global_step": 0}  # at the end of the last iteration done (a model.pt has none)
        self.global_step, self.iteration = saved["global_step"], saved.get("iteration", 0)
        random.seed(args.seed)
        np.random.seed(args.seed)
        torch.manual_seed(args.seed)
        torch.backends.cudnn.deterministic = args.torch_deterministic
        torch.set_num_threads(args.torch_threads or cores())
        if not args.cuda:  # hidden from EnvPool's threads too; torch's optimisers would initialise CUDA all the same
            os.environ["CUDA_VISIBLE_DEVICES"] = ""
        self.device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")

    def start(self, agent: Agent, optimizer: torch.optim.Optimizer, envs: EnvPoolVector, compiled: bool) -> bool:
        """Restore --resume's checkpoint; the summary line, logs, signals, progress; False if nothing is to train."""
        self.agent, self.optimizer, self.envs, args, checkpoint = agent, optimizer, envs, self.args, self.checkpoint
        batch, n = self.batch_size, self.num_iterations
        if checkpoint is not None:
            restore_checkpoint(checkpoint, agent, None if args.eval_only else optimizer, args.resume)
            for name, stats in checkpoint["env_statistics"].items():
                getattr(envs, name).load_state(stats)
            if args.eval_only or self.iteration >= n:
                envs.close()
                if args.eval_only:
                    evaluate(Policy(agent, args, envs.obs_rms.state(), self.device), args, self.dir, self.global_step)
                else:
                    print(f"{self.dir} already finished at global_step={self.global_step}; nothing to do")
                return False
        config = args.config or (checkpoint["args"].get("config") if checkpoint else None)
        steps = f"{n * batch:,} steps"  # whole iterations, as many as the budget holds
        if n * batch != args.total_timesteps:
            steps += f" ({n:,} whole iterations of {batch:,}; --total-timesteps {args.total_timesteps:,})"
        print(
            f"{SCRIPT}.py: {args.env_id} for {steps} | exp_name {args.exp_name} | config {config or 'none'} | "
            f"run folder {self.dir} | device {self.device.type} | compile {'on' if compiled else 'off'}",
            flush=True,
        )
        if checkpoint is not None:
            print(f"resuming {self.dir} at global_step={self.global_step}; episodes restart from a fresh reset")
        # the learning rate under --anneal-lr: linear, reaching 0 just after the last iteration; a resumed run continues
        # the line from its last learning rate (a larger --total-timesteps stretches the rest)
        first, lr = (self.iteration, optimizer.param_groups[0]["lr"]) if self.iteration > 0 else (1, args.learning_rate)
        self.lr_at = lambda iteration: lr * (n + 1 - iteration) / (n + 1 - first)
        if args.track:
            import wandb

            wandb.init(
                project=args.wandb_project_name,
                entity=args.wandb_entity,
                sync_tensorboard=True,
                config=dataclasses.asdict(args),
                name=self.dir.name,
                id=self.dir.name,
                resume="allow",
                save_code=True,
            )
        # purge_step hides what a killed run logged after its last checkpoint, so no step is logged twice
        self.writer = SummaryWriter(str(self.dir), purge_step=self.global_step + 1 if checkpoint else None)
        self.stop_requested_at = None  # the time of the first SIGINT or SIGTERM
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self.on_signal)
        self.returns = collections.deque(maxlen=20)  # of the last episodes, for the progress
        self.sps_start = None  # (time, global_step) at the end of this invocation's first iteration, which compiles
        total = n * batch
        self.bar = tqdm(total=total, initial=self.global_step, unit="step", file=sys.stdout, disable=not args.progress)
        self.print = self.bar.write if args.progress else lambda message: print(message, flush=True)
        if checkpoint is None:
            table = "\n".join(f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items())
            self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
            if args.checkpoint_every:  # a finite state to go back to, should the first iterations diverge
                save_checkpoint(self.checkpoint_path, agent, optimizer, envs, args, 0)
        return True

    def on_signal(self, signum, frame):
        """SIGINT or SIGTERM: stop at the end of the iteration; a second signal a second or more later stops at once."""
        if self.stop_requested_at is None:
            self.stop_requested_at = time.monotonic()
            name = signal.Signals(signum).name
            print(f"\n{name}: stopping after this iteration (again to stop now)", file=sys.stderr, flush=True)
        elif time.monotonic() - self.stop_requested_at > 1.0:  # sooner: the first again, as `uv run` forwards it
            path = self.checkpoint_path
            kept = "no checkpoint had been written yet: there is nothing to resume"
            raise KeyboardInterrupt(f"the last checkpoint written, {path}, is kept" if path.exists() else kept)

    def on_episode(self, step: int, episodic_return: float, length: int) -> None:
        """An episode that ended at the rollout's step `step` of the iteration under way."""
        episode_step = self.global_step + min(step + 1, self.args.num_steps) * self.args.num_envs
        if self.args.print_episodes:
            self.print(f"global_step={episode_step}, episodic_return={episodic_return:.2f}")
        self.writer.add_scalar("charts/episodic_return", episodic_return, episode_step)
        self.writer.add_scalar("charts/episodic_length", length, episode_step)
        self.returns.append(episodic_return)

    def log_now(self, iteration: int) -> bool:
        """Whether the iteration just done logs and shows the progress: every log_every steps, at the end, on a stop."""
        self.iteration, last, step = iteration, iteration == self.num_iterations, self.global_step
        self.stopping = self.stop_requested_at is not None and not last
        self.sps_start = self.sps_start or (time.time(), step)
        if not (self.stopping or last or self.crossed(self.args.log_every)):
            return False
        elapsed, steps = time.time() - self.sps_start[0], step - self.sps_start[1]
        self.sps = int(steps / elapsed) if steps else None
        mean_return = f"{np.mean(self.returns):.1f}" if self.returns else "n/a"
        self.bar.update(step - self.bar.n)
        self.bar.set_postfix_str(f"mean_return={mean_return}")
        if self.bar.disable:
            eta = datetime.timedelta(seconds=(self.bar.total - step) // self.sps) if self.sps else "n/a"
            self.print(
                f"iteration {iteration}/{self.num_iterations}, global_step={step}, SPS={self.sps or 'n/a'}, "
                f"mean_return(last 20)={mean_return}, ETA={eta}"
            )
        return True

    def log(self, batch: Batch, timings: dict) -> None:
        """The learning rate, the critic's explained variance, the advantages' histograms, timings and the SPS."""
        step = self.global_step
        self.writer.add_scalar("charts/learning_rate", self.optimizer.param_groups[0]["lr"], step)
        # 1 - Var(R - V) / Var(R): the share of the returns' variance that the critic explains (nan if R is constant)
        var = float(batch.returns.var(unbiased=False))
        explained = math.nan if var == 0 else 1 - float((batch.returns - batch.values).var(unbiased=False)) / var
        self.writer.add_scalar("losses/explained_variance", explained, step)
        for name, values in advantage_histograms(batch).items():
            self.writer.add_histogram(f"histograms/{name}", values, step)
        for name, seconds in timings.items():
            self.writer.add_scalar(f"time/{name}", seconds, step)
        if self.sps is not None:
            self.writer.add_scalar("charts/SPS", self.sps, step)

    def crossed(self, every: int) -> bool:
        """Whether this iteration's steps passed a multiple of `every`: logs and checkpoints are paced in steps."""
        return self.global_step // every > (self.global_step - self.batch_size) // every

    def end_iteration(self) -> bool:
        """Checkpoints every checkpoint_every steps and at the end; True if a signal stopped the run (checkpointed)."""
        args, step, every = self.args, self.global_step, self.args.checkpoint_every
        if self.stopping or (every and (self.iteration == self.num_iterations or self.crossed(every))):
            save_checkpoint(self.checkpoint_path, self.agent, self.optimizer, self.envs, args, step, self.iteration)
        if self.stopping:
            self.bar.close()  # tqdm draws the bar once more when it closes: before the message, not after
            print(f"stopped at global_step={step}, checkpoint saved; continue with --resume {self.dir}")
        return self.stopping

    @contextlib.contextmanager
    def guard(self):
        """Around the training loop: a Diverged names the last checkpoint; everything is closed however it ends."""
        try:
            yield
        except Diverged as e:
            kept = f"the last checkpoint, {self.checkpoint_path}, holds finite parameters"
            raise Diverged(f"{e}; {kept if self.checkpoint_path.exists() else 'no checkpoint was written'}") from None
        finally:
            self.bar.close()
            self.writer.close()
            self.envs.close()

    def finish(self) -> None:
        """model.pt with --save-model, an evaluation with --eval-episodes, and a line that says where all went."""
        args, step = self.args, self.global_step
        if args.save_model:
            save_checkpoint(self.dir / "model.pt", self.agent, None, self.envs, args, step)
            print(f"model saved to {self.dir / 'model.pt'}")
        if args.eval_episodes:
            evaluate(Policy(self.agent, args, self.envs.obs_rms.state(), self.device), args, self.dir, step)
        mean = f"{np.mean(self.returns):.1f}" if self.returns else "n/a"
        kept = ["TensorBoard logs"] + ["checkpoint.pt"] * bool(args.checkpoint_every) + ["model.pt"] * args.save_model
        print(f"finished at global_step={step}, mean_return(last 20)={mean}; {', '.join(kept)} in {self.dir}/")


if __name__ == "__main__":
    try:
        sys.exit(main(parse_args()))
    except (UsageError, Diverged) as e:  # bad input: exit code 2; a non-finite loss or parameter: 3
        print(f"{SCRIPT}.py: error: {e}", file=sys.stderr)
        sys.exit(2 if isinstance(e, UsageError) else 3)
    except KeyboardInterrupt as e:  # a second signal (Run.on_signal says what is kept), or one during start-up
        print(f"{SCRIPT}.py: interrupted" + (f"; {e}" if str(e) else ""), file=sys.stderr)
        sys.exit(130)
