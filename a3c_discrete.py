# /// script
# requires-python = ">=3.11"
# dependencies = ["torch>=2.4", "numpy>=2", "gymnasium>=1.1", "tyro>=0.8", "tensorboard>=2.10", "tqdm>=4.60"]
# ///
"""A3C for discrete actions (any Gymnasium env with a Discrete action space and a Box observation): advantage
actor-critic, synchronous or asynchronous.

Asynchronous Advantage Actor-Critic (Mnih et al., 2016), the algorithm that VSOP changes in three ways in
"ReLU to the Rescue: Improve Your On-Policy Actor-Critic with Positive Advantages", Jesson et al. (ICML
2024), arXiv:2306.01460: the policy gradient -mean(A log pi) with the plain advantage (no ratio, no
clipping of the objective), the value loss 0.5 * mean((V - R)^2), n-step returns (GAE with lambda 1) of
5-step rollouts, RMSprop (Adam with --optimizer adam, as the paper's gymnax runs), separate actor and critic
networks.

By default one synchronous worker, which is how the paper's A3C numbers were made. `--num-workers N` with
N > 1 runs N asynchronous worker processes that apply their updates lock-free (Hogwild) to one shared model
with shared optimiser statistics, as a3c_continuous.py describes.

a3c_continuous.py with a categorical policy over the actor's logits; observations are flattened. The
defaults other than the env id are still a3c_continuous.py's (the paper's Table 3, for MuJoCo: RMSprop);
configs/classic/a3c.toml holds the settings of the paper's Classic Control runs (Adam).
`diff a3c_discrete.py vsop_discrete.py` shows what VSOP changes (and these workers).

Usage:
    python a3c_discrete.py --config configs/classic/a3c.toml --env-id CartPole-v1
    python a3c_discrete.py --config configs/classic/a3c.toml --env-id Acrobot-v1 --seed 2
    python a3c_discrete.py --config configs/classic/a3c.toml --env-id CartPole-v1 --num-workers 2
    python a3c_discrete.py --resume runs/CartPole-v1__a3c__1__1700000000
    python a3c_discrete.py --eval-only --resume runs/CartPole-v1__a3c__1__1700000000 --eval-episodes 10
"""

import collections
import contextlib
import dataclasses
import datetime
import functools
import importlib.util
import math
import multiprocessing
import os
import queue
import random
import re
import signal
import sys
import time
import tomllib
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from gymnasium.vector import AutoresetMode
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

SCRIPT = Path(__file__).stem
# what a checkpoint names: the algorithm, not the file (a renamed copy still reads its runs)
ALGORITHM = "a3c_discrete"


@dataclass
class Args:
    exp_name: Annotated[
        str, tyro.conf.arg(help_behavior_hint=f"(default: the --config file's name, else {SCRIPT})")
    ] = SCRIPT
    """the name of this experiment; part of the run folder's name"""
    seed: int = 1
    """seed of the experiment"""
    config: str | None = None
    """a TOML file of Args fields (the project's configs/ holds the paper's); flags on the command line override it"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """use CUDA when it is available"""
    torch_threads: int = 1
    """CPU threads for torch; one is fastest for these small networks"""
    compile: bool = True
    """compile the loss and its gradient with torch.compile (10 to 30 s at start-up, repaid over a longer run)"""
    track: bool = False
    """track the run with Weights and Biases"""
    wandb_project_name: str = "vsop"
    """the wandb project name"""
    wandb_entity: str | None = None
    """the wandb entity (team)"""
    capture_video: bool = False
    """record videos of the evaluation episodes (and of training env 0) to videos/{run_name}/"""
    progress: Annotated[bool, tyro.conf.arg(help_behavior_hint="(default: when stdout is a terminal)")] = field(
        default_factory=lambda: sys.stdout.isatty()  # the stdout of the moment, not that of the import
    )
    """show a progress bar; plain log lines otherwise"""
    print_episodes: bool = False
    """print a line for every finished episode, as CleanRL does (the progress shows the mean return of the last 20)"""

    log_every: int = 256
    """log the losses, learning rate and SPS and show the progress every this many steps (and at the end)"""

    # Checkpoints and evaluation
    checkpoint_every: int = 20480
    """write runs/{run_name}/checkpoint.pt every this many steps (and at the end; 0 disables)"""
    resume: str | None = None
    """continue the run of this checkpoint (the file or its run folder)"""
    save_model: bool = False
    """write runs/{run_name}/model.pt at the end"""
    eval_episodes: Annotated[int, tyro.conf.arg(help_behavior_hint="(default: 0, with --eval-only 10)")] = 0
    """evaluate the final policy deterministically for this many episodes"""
    eval_only: bool = False
    """only evaluate the policy of --resume, no training"""

    # Algorithm (defaults: the paper's Table 7, A3C column, Classic Control, as configs/classic/a3c.toml)
    env_id: str = "CartPole-v1"
    """the id of the environment; an env of your own: module:EnvName-v0 (importing module registers it)"""
    total_timesteps: int = 500_000
    """total timesteps of the experiment"""
    learning_rate: float = 5.5e-4
    """the learning rate of the optimizer"""
    optimizer: Literal["rmsprop", "adam"] = "adam"
    """the optimizer: RMSprop, as in A3C and the paper's MuJoCo runs, or Adam, as in its gymnax runs"""
    adam_eps: float = 1e-5
    """the epsilon of the optimizer (RMSprop or Adam)"""
    num_workers: int = 1
    """worker processes: 1 trains synchronously (the paper's A3C), N > 1 asynchronously (Hogwild)"""
    num_envs: int = 8
    """the number of parallel environments (of each worker)"""
    async_envs: bool = False
    """step the environments in subprocesses (AsyncVectorEnv)"""
    num_steps: int = 4
    """the number of steps to run in each environment per rollout"""
    anneal_lr: bool = True
    """anneal the learning rate linearly to 0"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.13
    """the lambda of generalised advantage estimation; 1 gives A3C's n-step returns"""
    num_minibatches: int = 8
    """the number of minibatches per epoch"""
    update_epochs: int = 1
    """the number of epochs over each rollout"""
    ent_coef: float = 0.01
    """coefficient of the entropy bonus"""
    vf_coef: float = 1.0
    """coefficient of the value loss 0.5 * mean((V - R)^2)"""
    max_grad_norm: float = 3.8
    """the maximum norm for gradient clipping"""
    norm_obs: bool = False
    """normalise observations by running mean and variance (clipped to +-10)"""
    norm_reward: bool = False
    """scale rewards by the running std of the discounted return (clipped to +-10)"""
    bootstrap_truncated: bool = False
    """bootstrap truncated episodes with the critic's value of the final observation instead of treating them as ends"""

    # Network
    width: int = 64
    """width of the hidden layers"""
    activation: Literal["relu", "tanh"] = "tanh"
    """activation of the hidden layers"""


def validate_algorithm_args(args: Args) -> None:
    """Reject settings of this algorithm that cannot train (validate_args checks the ones all scripts share)."""
    if args.num_workers <= 0:
        raise UsageError(f"--num-workers must be positive, got {args.num_workers}")
    if args.num_workers > 1 and args.async_envs:
        raise UsageError("--async-envs needs --num-workers 1: each asynchronous worker steps its own envs")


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
    """Separate actor and critic; a categorical policy over the actor's logits."""

    def __init__(self, obs_dim: int, num_actions: int, args: Args):
        super().__init__()
        self.critic = mlp(obs_dim, 1, 1.0, args)
        self.actor = mlp(obs_dim, num_actions, 0.01, args)

    def get_value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample an action; also return the logits it was drawn from."""
        logits = self.actor(obs)
        return torch.multinomial(F.softmax(logits, dim=-1), 1).squeeze(-1), logits

    def log_prob_entropy(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return categorical_log_prob_entropy(self.actor(obs), action)


def categorical_log_prob_entropy(logits: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """log softmax(logits)[action], and the entropy -sum(pi log pi) of the policy pi = softmax(logits)."""
    log_probs = F.log_softmax(logits, dim=-1)
    entropy = -(log_probs.exp() * log_probs).sum(-1)
    return log_probs.gather(-1, action.unsqueeze(-1)).squeeze(-1), entropy


def make_optimizer(agent: Agent, args: Args) -> torch.optim.Optimizer:
    """RMSprop, as in A3C, with torch's smoothing constant alpha = 0.99, or Adam without weight decay. Fused Adam
    (one kernel for all parameters) or foreach RMSprop (one per operation; torch has no fused RMSprop), not one
    kernel per parameter and operation: the step's overhead decides the speed at a few steps an update."""
    if args.optimizer == "adam":
        return torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=args.adam_eps, fused=True)
    return torch.optim.RMSprop(agent.parameters(), lr=args.learning_rate, eps=args.adam_eps, alpha=0.99, foreach=True)


# ---------------------------------------------------------------- loss and advantages


def a3c_loss(
    logprob: torch.Tensor,
    entropy: torch.Tensor,
    value: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    args: Args,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """-mean(A log pi) + vf_coef * 0.5 mean((V - R)^2) - ent_coef * entropy.

    The policy gradient with the plain advantage: no probability ratio, no clipping, no advantage
    normalisation. VSOP's loss is this one with relu(A) in place of A.
    """
    pg_loss = -(advantages * logprob).mean()
    v_loss = 0.5 * (value - returns).square().mean()
    entropy_loss = entropy.mean()
    loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss
    return loss, pg_loss, v_loss, entropy_loss


def gae(
    rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray, dones: np.ndarray, gamma: float, lam: float
) -> np.ndarray:
    """Generalised advantage estimates, arrays shaped [num_steps, num_envs].

    next_values[t] is the value of the state reached by step t, already 0 where it is terminal;
    dones[t] marks the end of an episode at step t, which cuts the lambda-return there.
    """
    advantages = np.zeros_like(rewards)
    last = np.zeros_like(rewards[0])
    for t in reversed(range(len(rewards))):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        last = delta + gamma * lam * (1.0 - dones[t]) * last
        advantages[t] = last
    return advantages


# ---------------------------------------------------------------- rollout and update


@dataclass
class Batch:
    """One rollout, shaped [num_steps, num_envs, ...], and the values and advantages computed from it."""

    obs: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor  # under the policy each action was sampled from
    rewards: np.ndarray
    dones: np.ndarray  # the episode ended at this step (terminated or truncated)
    terminated: np.ndarray
    next_obs: torch.Tensor  # the observation after the last step
    final_obs: list[tuple[int, int, np.ndarray]]  # (step, env, final observation) of bootstrapped truncations
    values: np.ndarray | None = None  # V(obs), set with the advantages by rollout_and_advantages
    advantages: np.ndarray | None = None

    @property
    def returns(self) -> np.ndarray:
        """The lambda-returns, the critic's regression targets."""
        return self.advantages + self.values


def collect_rollout(
    agent: Agent, envs: gym.vector.VectorEnv, next_obs: np.ndarray, args: Args, device: torch.device, on_episode
) -> tuple[Batch, np.ndarray]:
    """Run num_steps steps in every env with actions sampled from the agent's policy."""
    T, E = args.num_steps, args.num_envs
    obs = np.empty((T,) + next_obs.shape, dtype=np.float32)
    actions, logits = [], []
    rewards, dones, terminated = np.zeros((T, E)), np.zeros((T, E)), np.zeros((T, E))
    final_obs = []
    for step in range(T):
        obs[step] = next_obs  # a copy: envs reuse their buffer
        action, logit = agent.act(torch.from_numpy(obs[step]).to(device))
        actions.append(action)
        logits.append(logit)
        next_obs, rewards[step], term, trunc, infos = envs.step(action.cpu().numpy())
        dones[step], terminated[step] = term | trunc, term
        if args.bootstrap_truncated:
            final_obs += [(step, e, infos["final_obs"][e]) for e in np.flatnonzero(trunc & ~term)]
        if "final_info" in infos and "episode" in infos["final_info"]:
            episode = infos["final_info"]["episode"]
            for e in np.flatnonzero(infos["final_info"]["_episode"]):
                on_episode(step, float(episode["r"][e]), int(episode["l"][e]))
    obs, actions = torch.from_numpy(obs).to(device), torch.stack(actions)
    # log-probabilities under the policy each action was sampled from, computed once for the whole rollout
    logprobs, _ = categorical_log_prob_entropy(torch.stack(logits), actions)
    next_obs_t = torch.tensor(next_obs, dtype=torch.float32, device=device)
    return Batch(obs, actions, logprobs, rewards, dones, terminated, next_obs_t, final_obs), next_obs


def values_for_gae(batch: Batch, value_fn) -> tuple[np.ndarray, np.ndarray]:
    """Values of every state in the batch and of the state after each step (0 where that state is terminal).

    value_fn maps a tensor of observations to their values; it sees every state of the batch in one call.
    """
    T, E = batch.rewards.shape
    rows = [batch.obs.reshape(T * E, -1), batch.next_obs]
    if batch.final_obs:
        rows.append(
            torch.as_tensor(np.stack([o for _, _, o in batch.final_obs]), dtype=torch.float32, device=batch.obs.device)
        )
    v = value_fn(torch.cat(rows)).cpu().numpy()
    values = v[: T * E].reshape(T, E)
    next_values = np.concatenate([values[1:], v[None, T * E : T * E + E]])
    next_values[batch.dones == 1] = 0.0
    for i, (step, env, _) in enumerate(batch.final_obs):
        next_values[step, env] = v[T * E + E + i]
    return values, next_values


def rollout_and_advantages(
    agent: Agent, envs: gym.vector.VectorEnv, next_obs: np.ndarray, args: Args, device: torch.device, on_episode
) -> tuple[Batch, np.ndarray]:
    """Collect a rollout and its GAE advantages; returns the batch and the next observation."""
    with torch.inference_mode():
        batch, next_obs = collect_rollout(agent, envs, next_obs, args, device, on_episode)
        batch.values, next_values = values_for_gae(batch, agent.get_value)
    batch.advantages = gae(batch.rewards, batch.values, next_values, batch.dones, args.gamma, args.gae_lambda)
    return batch, next_obs


def minibatch_loss(
    agent: Agent, obs: torch.Tensor, actions: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor, args: Args
) -> tuple[torch.Tensor, ...]:
    """a3c_loss of one minibatch, and the log-probabilities."""
    logprob, entropy = agent.log_prob_entropy(obs, actions)
    value = agent.get_value(obs)
    return *a3c_loss(logprob, entropy, value, advantages, returns, args), logprob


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

    gradient_fn is loss_and_gradient or its compiled version (compile_gradient). Returns the statistics that
    main logs as losses/: to log one more, add an entry to this dict.
    """
    agent.train()
    device = batch.obs.device
    obs = batch.obs.reshape(-1, batch.obs.shape[-1])
    actions = batch.actions.reshape(-1)
    advantages = torch.as_tensor(batch.advantages.reshape(-1), dtype=torch.float32, device=device)
    returns = torch.as_tensor(batch.returns.reshape(-1), dtype=torch.float32, device=device)
    old_logprobs = batch.logprobs.reshape(-1)
    batch_size = obs.shape[0]
    minibatch_size = batch_size // args.num_minibatches
    losses, grad_norms = [], []  # of every minibatch, for check_finite
    for _ in range(args.update_epochs):
        # shuffle once per epoch; the minibatches are then contiguous slices (views, no gathers)
        perm = torch.randperm(batch_size, device=device)
        shuffled = [t[perm] for t in (obs, actions, advantages, returns, old_logprobs)]
        for start in range(0, batch_size, minibatch_size):
            mb_obs, mb_actions, mb_advantages, mb_returns, mb_old_logprobs = (
                t[start : start + minibatch_size] for t in shuffled
            )
            # the loss, zero_grad, backward and clipping (loss_and_gradient), then the optimiser's step
            loss, pg_loss, v_loss, entropy_loss, logprob, grad_norm = gradient_fn(
                agent, mb_obs, mb_actions, mb_advantages, mb_returns, args=args
            )
            losses.append(loss)
            grad_norms.append(grad_norm)
            optimizer.step()
    check_finite(losses, grad_norms, iteration)
    with torch.no_grad():
        logratio = logprob - mb_old_logprobs
        approx_kl = ((logratio.exp() - 1) - logratio).mean()
    return {"value_loss": v_loss, "policy_loss": pg_loss, "entropy": entropy_loss, "approx_kl": approx_kl}


def advantage_histograms(batch: Batch) -> dict[str, np.ndarray]:
    """What is logged as histograms/: the advantages."""
    return {"advantages": batch.advantages}


# ---------------------------------------------------------------- asynchronous workers (--num-workers N > 1)


def train_asynchronously(run: "Run") -> int:
    """Train with num_workers asynchronous workers (async_worker) on agent and optimizer, moved to shared memory.

    The workers claim the iterations 1, 2, ..., num_iterations one at a time from a shared counter, the only
    thing they synchronise on. This process logs what they report (episodes at the global step at which they
    ended, the statistics of the iterations that end a log_every interval, as main does), writes checkpoints of
    the shared state every checkpoint_every steps and tells the workers to stop after a signal. Returns the exit
    code, as main does.
    """
    agent, optimizer, envs, args, checkpoint = run.agent, run.optimizer, run.envs, run.args, run.checkpoint
    num_iterations, writer = run.num_iterations, run.writer
    # fork is unsafe in a process with threads (tensorboard's writer); a fork server is a fresh process that forks
    # the workers, each with this script and torch's optimisers (torch._dynamo) already imported, in a fraction
    # of the seconds it would take each of them to import these (spawn, where there is no fork server)
    forkserver = "forkserver" in multiprocessing.get_all_start_methods()
    ctx = torch.multiprocessing.get_context("forkserver" if forkserver else "spawn")
    if forkserver:
        ctx.set_forkserver_preload(["__main__", "torch._dynamo"])
    agent.share_memory()
    share_optimizer_state(optimizer)
    start = run.iteration
    claimed, finished = ctx.Value("q", start), ctx.Value("q", start)  # iterations started, iterations done
    messages, halt = ctx.Queue(), ctx.Event()
    batch_size = args.num_envs * args.num_steps
    saved_stats = checkpoint["env_statistics"] if checkpoint is not None else env_statistics(envs, args)
    envs.close()  # the workers step envs of their own; checkpoints and Run.finish read their statistics
    run.envs = worker_stats = WorkerEnvs(
        worker_statistics(saved_stats, w, args.num_envs) for w in range(args.num_workers)
    )
    shared_state = [optimizer.state[p] for p in agent.parameters()]
    workers = [
        ctx.Process(
            target=async_worker,
            args=(w, agent, shared_state, claimed, finished, messages, halt, args, num_iterations, run.lr_at)
            + (worker_stats[w], run.train_video_dir if w == 0 else None),
        )
        for w in range(args.num_workers)
    ]
    run.print(f"{args.num_workers} asynchronous workers (Hogwild) on the CPU")
    global_step = start * batch_size
    running, iterations_of, failure = set(range(args.num_workers)), [0] * args.num_workers, None
    shown = start  # the furthest iteration the progress has shown
    for worker in workers:
        worker.start()
    with run.guard():  # on divergence, names the last checkpoint; closes the logs
        try:
            while running:
                if run.stop_requested_at is not None:
                    halt.set()
                try:
                    kind, worker, *message = messages.get(timeout=0.1)
                except queue.Empty:
                    dead = [w for w in running if not workers[w].is_alive()]
                    if dead:
                        raise RuntimeError(f"worker {dead[0]} died (exit code {workers[dead[0]].exitcode})") from None
                    continue
                if kind == "episode":
                    run.log_episode(*message)
                elif kind == "losses":  # what main writes every log_every steps
                    iteration, lr, stats, histograms = message
                    step = iteration * batch_size
                    writer.add_scalar("charts/learning_rate", lr, step)
                    for name, value in stats.items():
                        writer.add_scalar(f"losses/{name}", value, step)
                    for name, values in histograms.items():
                        writer.add_histogram(f"histograms/{name}", values, step)
                    shown = max(shown, iteration)  # iterations end out of order: the progress of the furthest
                    run.global_step = shown * batch_size
                    if run.log_now(shown) and run.sps is not None:  # it logs: shown is an iteration that logs
                        writer.add_scalar("charts/SPS", run.sps, step)
                elif kind == "statistics":
                    worker_stats[worker] = message[0]
                elif kind == "done":
                    running.discard(worker)
                    iterations_of[worker], worker_stats[worker] = message
                else:  # "diverged" or "failed": the others finish their iteration and stop
                    running.discard(worker)
                    failure = failure or (Diverged if kind == "diverged" else RuntimeError)(message[0])
                    halt.set()
                previous, global_step = global_step, finished.value * batch_size
                if crossed_multiple(args.checkpoint_every, global_step, global_step - previous) and running:
                    if args.anneal_lr:  # the learning rate a resumed schedule goes on from
                        optimizer.param_groups[0]["lr"] = run.lr_at(finished.value)
                    save_checkpoint(
                        run.checkpoint_path, agent, optimizer, worker_stats, args, global_step, finished.value
                    )
            if failure is not None:
                raise failure
            done = finished.value
            global_step = done * batch_size
            run.print(
                f"the workers ran {' + '.join(map(str, iterations_of))} = {sum(iterations_of)} iterations of "
                f"{batch_size} steps"
            )
            if args.anneal_lr:
                optimizer.param_groups[0]["lr"] = run.lr_at(done)
            if done < num_iterations or args.checkpoint_every:
                save_checkpoint(run.checkpoint_path, agent, optimizer, worker_stats, args, global_step, done)
            if done < num_iterations:
                run.bar.close()  # tqdm draws the bar once more when it closes: before the message, not after
                print(
                    f"stopped at global_step={global_step}; checkpoint saved to {run.checkpoint_path}; "
                    f"continue with --resume {run.dir}"
                )
                return EXIT_STOPPED
        finally:
            end_workers(workers)
        run.global_step = global_step
        run.finish()
    return 0


def async_worker(
    worker: int,
    agent: Agent,
    shared_state: list[dict],
    claimed,
    finished,
    messages,
    halt,
    args: Args,
    num_iterations: int,
    lr_at,
    env_stats: dict,
    video_dir: str | None,
) -> None:
    """One asynchronous worker, a process of its own: until the budget is spent or halt is set, it claims the next
    iteration, runs it on the shared agent with its own envs and applies the update, lock-free, to the shared
    parameters with the shared optimiser statistics (Hogwild: the parameters it reads may change under it).

    It sends train_asynchronously its episodes, the losses of the iterations that end a log_every interval, its
    envs' normalisation statistics once per checkpoint_every interval and when it stops, or its error.
    """
    for sig in (signal.SIGINT, signal.SIGTERM):  # the main process takes the signals and sets halt
        signal.signal(sig, signal.SIG_IGN)
    parent = os.getppid()
    # a random stream of its own, different for every worker and for every resumption of the run
    seeds = np.random.SeedSequence([args.seed, worker, claimed.value]).generate_state(4)
    random.seed(int(seeds[0]))
    np.random.seed(seeds[1])
    torch.manual_seed(int(seeds[2]))
    torch.set_num_threads(args.torch_threads)
    device, batch_size = torch.device("cpu"), args.num_envs * args.num_steps
    envs = make_envs(args, args.num_envs, video_dir)
    set_env_statistics(envs, env_stats)
    optimizer = make_optimizer(agent, args)
    for p, state in zip(agent.parameters(), shared_state):  # the shared statistics, not fresh ones
        optimizer.state[p] = state
    gradient_fn = compile_gradient(args)
    iteration, iterations_run = claimed.value, 0

    def on_episode(step: int, episodic_return: float, length: int) -> None:
        messages.put(
            ("episode", worker, (iteration - 1) * batch_size + (step + 1) * args.num_envs, episodic_return, length)
        )

    next_obs, _ = envs.reset(seed=int(seeds[3]))
    try:
        while os.getppid() == parent:  # an orphan stops
            previous = iteration
            with claimed.get_lock():
                if halt.is_set() or claimed.value >= num_iterations:
                    break
                claimed.value += 1
                iteration = claimed.value
            if args.anneal_lr:
                for group in optimizer.param_groups:
                    group["lr"] = lr_at(iteration)
            batch, next_obs = rollout_and_advantages(agent, envs, next_obs, args, device, on_episode)
            stats = update(agent, optimizer, batch, args, iteration, gradient_fn)
            with finished.get_lock():
                finished.value += 1
            iterations_run += 1
            global_step = iteration * batch_size
            if iteration == num_iterations or crossed_multiple(args.log_every, global_step, batch_size):
                stats = {name: value.item() for name, value in stats.items()}
                stats["explained_variance"] = explained_variance(batch)
                lr = optimizer.param_groups[0]["lr"]
                messages.put(("losses", worker, iteration, lr, stats, advantage_histograms(batch)))
            # a checkpoint is due between this worker's previous iteration and this one
            if crossed_multiple(args.checkpoint_every, global_step, (iteration - previous) * batch_size):
                messages.put(("statistics", worker, env_statistics(envs, args)))
        messages.put(("done", worker, iterations_run, env_statistics(envs, args)))
    except Diverged as e:
        messages.put(("diverged", worker, str(e)))
    except Exception:
        messages.put(("failed", worker, f"worker {worker} failed:\n{traceback.format_exc()}"))
    finally:
        envs.close()


def share_optimizer_state(optimizer: torch.optim.Optimizer) -> None:
    """Move the optimiser's statistics to shared memory, creating them first as its first step would (RMSprop: no
    momentum, not centred; Adam: not AMSGrad): torch creates them lazily, in the memory of the process that takes
    the first step."""
    moments = ["square_avg"] if isinstance(optimizer, torch.optim.RMSprop) else ["exp_avg", "exp_avg_sq"]
    for group in optimizer.param_groups:
        for p in group["params"]:
            state = optimizer.state[p]
            if not state:
                state["step"] = torch.zeros(())
                for name in moments:
                    state[name] = torch.zeros_like(p, memory_format=torch.preserve_format)
            for value in state.values():
                value.share_memory_()


def worker_statistics(env_stats: dict, worker: int, num_envs: int) -> dict:
    """The normalisation statistics of one worker's envs in those of all workers' envs (WorkerEnvs' order), or
    all of them where they are fewer, e.g. those of a synchronous run: set_env_statistics then starts every env
    from the first."""
    lo, hi = worker * num_envs, (worker + 1) * num_envs
    return {name: values[lo:hi] if len(values) >= hi else values for name, values in env_stats.items()}


class WorkerEnvs(list):
    """The normalisation statistics of each worker's envs (a dict per worker), read as those of one vector env by
    save_checkpoint and Run.finish: every env of every worker, worker by worker, as a checkpoint keeps them."""

    def get_attr(self, name: str) -> list:
        return [value for stats in self for value in stats[name]]

    def close(self) -> None:
        """Nothing to close: each worker closes its envs."""


def end_workers(workers: list) -> None:
    """Kill the workers still running (they ignore SIGTERM, which is for the main process) and wait for them."""
    for worker in workers:
        if worker.is_alive():
            worker.kill()
        if worker.pid is not None:
            worker.join()


# ---------------------------------------------------------------- main


def main(args: Args) -> int:
    """Train, or with --eval-only evaluate; returns the exit code: 0 when the run has finished, EXIT_STOPPED
    when a signal stopped it early (its checkpoint resumes it)."""
    run = Run(args)  # checks the arguments, reads --resume's checkpoint, seeds every RNG, picks the device
    if args.num_workers > 1:  # the workers share the model in CPU memory
        run.device = torch.device("cpu")
    envs = make_envs(args, args.num_envs, run.train_video_dir)
    obs_dim, act_dim = gym.spaces.flatdim(envs.single_observation_space), gym.spaces.flatdim(envs.single_action_space)
    agent = Agent(obs_dim, act_dim, args).to(run.device)
    optimizer = make_optimizer(agent, args)
    gradient_fn = compile_gradient(args)
    saved_optimizer = run.checkpoint["args"].get("optimizer", "rmsprop") if run.checkpoint else args.optimizer
    if not args.eval_only and saved_optimizer != args.optimizer:
        envs.close()
        raise UsageError(
            f"--resume {args.resume}: the run trains with --optimizer {saved_optimizer}, whose state does not "
            f"carry over to --optimizer {args.optimizer}"
        )
    # restores --resume's checkpoint; the summary line, signal handlers, progress
    writer = run.start(agent, optimizer, envs, compiled=gradient_fn is not loss_and_gradient)
    if writer is None:  # --eval-only has evaluated, or the run had already finished
        return 0
    if args.num_workers > 1:
        return train_asynchronously(run)

    next_obs, _ = envs.reset(seed=args.seed + run.iteration)
    with run.guard():  # on divergence, names the last checkpoint; closes the envs and the logs
        for iteration in range(run.iteration + 1, run.num_iterations + 1):
            if args.anneal_lr:
                for group in optimizer.param_groups:
                    group["lr"] = run.lr_at(iteration)
            batch, next_obs = rollout_and_advantages(agent, envs, next_obs, args, run.device, run.on_episode)
            run.global_step += run.batch_size
            stats = update(agent, optimizer, batch, args, iteration, gradient_fn)
            if run.log_now(iteration):  # every log_every steps, and the progress: reading statistics makes a GPU wait
                step = run.global_step
                writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], step)
                if run.sps is not None:  # from this invocation's second iteration on
                    writer.add_scalar("charts/SPS", run.sps, step)
                for name, value in stats.items():
                    writer.add_scalar(f"losses/{name}", value, step)
                writer.add_scalar("losses/explained_variance", explained_variance(batch), step)
                for name, values in advantage_histograms(batch).items():
                    writer.add_histogram(f"histograms/{name}", values, step)
            if run.end_iteration():  # checkpoints; True on a stop signal (its checkpoint written)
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


EXIT_STOPPED = 75  # a run that a signal stopped, its checkpoint written (sysexits' EX_TEMPFAIL: try again later)
CHECKPOINT_VERSION = 1  # of the dict save_checkpoint writes
# settings of this invocation, never taken over from the run being resumed
PER_INVOCATION = ("config", "resume", "eval_only", "eval_episodes", "progress", "print_episodes", "capture_video")


def parse_args(argv: list[str] | None = None) -> Args:
    """Flags over a --config file (its keys become flags before the user's, so that tyro checks them; its name is a
    new run's exp name) over a resumed run's arguments over the defaults; --eval-only defaults to 10 episodes."""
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
    env_spaces(args.env_id)
    positive = "total_timesteps num_envs num_steps num_minibatches update_epochs width torch_threads log_every"
    for names, ok, what in [
        (positive + " learning_rate max_grad_norm adam_eps", lambda v: v > 0, "must be positive"),
        ("gamma gae_lambda", lambda v: 0 <= v <= 1, "must be in [0, 1]"),
        ("checkpoint_every eval_episodes", lambda v: v >= 0, "must not be negative"),
    ]:
        for name in names.split():  # the first field whose value is not ok
            if not ok(getattr(args, name)):
                raise UsageError(f"--{name.replace('_', '-')} {what}, got {getattr(args, name)}")
    batch = args.num_envs * args.num_steps
    if batch % args.num_minibatches:
        raise UsageError(f"num_envs * num_steps = {batch} is not divisible by --num-minibatches {args.num_minibatches}")
    if args.total_timesteps < batch:
        raise UsageError(f"--total-timesteps {args.total_timesteps} is smaller than one batch (num_envs * num_steps)")
    if args.eval_only and args.resume is None:
        raise UsageError("--eval-only needs --resume PATH (a checkpoint, a model.pt or their run folder)")
    if args.eval_only and not args.eval_episodes:
        raise UsageError("--eval-only needs --eval-episodes N with N > 0")
    if args.track and importlib.util.find_spec("wandb") is None:
        raise UsageError("--track needs wandb: pip install wandb")
    if args.capture_video and importlib.util.find_spec("moviepy") is None:
        raise UsageError("--capture-video needs moviepy: pip install moviepy")
    validate_algorithm_args(args)


def make_env(env_id: str, idx: int, args: Args, video_dir: str | None = None, evaluation: bool = False):
    """A thunk building one env, with its own normalisation statistics; logged returns are raw. Evaluation envs
    record every episode (training: env 0, at gymnasium's capped-cubic schedule) and do not scale rewards."""

    def thunk():
        if multiprocessing.parent_process() is not None:
            # an AsyncVectorEnv worker: Ctrl-C and SIGTERM are the main process's, which stops the run and the workers
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, signal.SIG_IGN)
            quiet_library_notices()
        # minatar_settings registers MinAtar's ids: a worker started by spawn or forkserver knows only Gymnasium's
        settings = minatar_settings(env_id) | ({"render_mode": "rgb_array"} if video_dir else {})
        env = gym.make(env_id, **settings)
        if len(env.observation_space.shape or ()) != 1:  # a Dict or a many-dimensional Box
            env = gym.wrappers.FlattenObservation(env)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        if video_dir and idx == 0:
            record = (lambda episode: episode < args.eval_episodes) if evaluation else None  # None: capped cubic
            env = gym.wrappers.RecordVideo(env, video_dir, episode_trigger=record)
        if args.norm_obs:
            env = gym.wrappers.NormalizeObservation(env)
            env = gym.wrappers.TransformObservation(env, lambda obs: np.clip(obs, -10, 10), env.observation_space)
        if args.norm_reward and not evaluation:
            env = gym.wrappers.NormalizeReward(env, gamma=args.gamma)
            env = gym.wrappers.TransformReward(env, lambda reward: np.clip(reward, -10, 10))
        return env

    return thunk


def make_envs(args: Args, num_envs: int, video_dir: str | None = None, evaluation: bool = False):
    """A vector env that resets a finished env within the same step, so no reset step enters a batch."""
    spaces = env_spaces(args.env_id)
    if isinstance(spaces[1], gym.spaces.Box):
        raise UsageError(
            f"{args.env_id} has a Box action space; {SCRIPT} needs a Discrete one "
            f"(for Box actions: {SCRIPT.replace('_discrete', '_continuous')}.py)"
        )
    if not isinstance(spaces[1], gym.spaces.Discrete) or spaces[1].start != 0:
        raise UsageError(f"{args.env_id} has a {spaces[1]} action space; {SCRIPT} needs a Discrete one from 0")
    leaves = spaces[0].spaces.values() if isinstance(spaces[0], gym.spaces.Dict) else [spaces[0]]
    if not all(isinstance(leaf, gym.spaces.Box) for leaf in leaves):  # a Dict of Boxes is flattened into a Box
        raise UsageError(f"{args.env_id} has a {type(spaces[0]).__name__} observation space; {SCRIPT} needs a Box")
    thunks = [make_env(args.env_id, i, args, video_dir, evaluation) for i in range(num_envs)]
    vector_env = gym.vector.AsyncVectorEnv if args.async_envs else gym.vector.SyncVectorEnv
    # copy=False: each observation is copied into the rollout buffer at once, a defensive copy is wasted work
    return vector_env(thunks, autoreset_mode=AutoresetMode.SAME_STEP, copy=False)


def minatar_settings(env_id: str) -> dict:
    """gym.make's arguments that make a MinAtar env of the minatar package the gymnax one of the paper's runs ({}
    for other envs): no sticky actions (the package repeats the previous action with probability 0.1), and an
    episode cut at gymnax's 1000 steps (Freeway ends itself at 2500 steps in both). The package's ids
    (MinAtar/Breakout-v1, ...) are registered here, on first use: importing the package takes seconds."""
    if not env_id.startswith("MinAtar/"):
        return {}
    if env_id not in gym.registry:
        if importlib.util.find_spec("minatar") is None:
            raise UsageError(f"{env_id} needs the minatar package: pip install minatar")
        import minatar.gym

        minatar.gym.register_envs()
    settings = {"sticky_action_prob": 0.0}
    return settings if "Freeway" in env_id else settings | {"max_episode_steps": 1000}


def env_spaces(env_id: str) -> tuple[gym.Space, gym.Space]:
    """The spaces of env_id, from an env made and closed; one that cannot be made is a UsageError: Gymnasium's words."""
    settings = minatar_settings(env_id)  # outside the try: its UsageError says what to install
    quiet_library_notices()
    try:
        probe = gym.make(env_id, **settings)
    except Exception as e:
        raise UsageError(f"cannot make environment {env_id!r}: {type(e).__name__}: {e}") from None
    spaces = probe.observation_space, probe.action_space
    probe.close()
    return spaces


def quiet_library_notices() -> None:
    """Silence two notices that repeat for every env made and say nothing about the run: Gymnasium's "out of
    date" notice for the v4 MuJoCo envs (the paper's versions) and MuJoCo's settotalmass notice (HalfCheetah)."""
    warnings.filterwarnings("ignore", message=r".*The environment \S+ is out of date", category=DeprecationWarning)
    if importlib.util.find_spec("mujoco") is None:
        return
    import mujoco

    def on_warning(message: str) -> None:
        if "settotalmass" not in message:
            print(f"WARNING: {message}", file=sys.stderr)

    mujoco.set_mju_user_warning(on_warning)


def env_statistics(envs: gym.vector.VectorEnv, args: Args) -> dict:
    """The running normalisation statistics of every env."""
    normalised = {"obs_rms": args.norm_obs, "return_rms": args.norm_reward}
    return {name: list(envs.get_attr(name)) for name, on in normalised.items() if on}


def set_env_statistics(envs: gym.vector.VectorEnv, stats: dict) -> None:
    for name, values in stats.items():  # envs of another count (evaluation) start from the first env's statistics
        envs.set_attr(name, values if len(values) == envs.num_envs else [values[0]] * envs.num_envs)


def save_checkpoint(path: Path, agent: Agent, optimizer, envs, args: Args, step: int, iteration: int = 0) -> None:
    """Write atomically (a kill keeps the last file), Diverged on a non-finite parameter; optimizer=None: a model.pt."""
    if not all(torch.isfinite(p).all() for p in agent.parameters()):
        raise Diverged(f"non-finite parameters at iteration {iteration}")
    state = {
        "version": CHECKPOINT_VERSION,
        "algorithm": ALGORITHM,
        "args": dataclasses.asdict(args),
        "agent": agent.state_dict(),
        "env_statistics": env_statistics(envs, args),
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
        details = "; ".join(line.strip() for line in str(e).splitlines()[1:])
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


def new_video_dir(run_name: str, kind: str, global_step: int) -> str:
    """videos/{run_name}/{kind}-{global_step}, never an existing folder: a resumed run keeps its earlier videos."""
    path, n = Path("videos", run_name, f"{kind}-{global_step}"), 1
    while path.exists():
        n += 1
        path = Path("videos", run_name, f"{kind}-{global_step}-{n}")
    return str(path)


def crossed_multiple(every: int, global_step: int, steps: int) -> bool:
    """Whether the `steps` steps up to global_step passed a multiple of `every` (never for 0): logs and checkpoints
    are paced in steps, whatever the steps of an iteration."""
    return every > 0 and global_step // every > (global_step - steps) // every


def linear_lr(start_lr: float, start_iteration: int, num_iterations: int, iteration: int) -> float:
    """The line from start_lr at start_iteration to 0 just after num_iterations, at iteration."""
    return start_lr * (num_iterations + 1 - iteration) / (num_iterations + 1 - start_iteration)


def explained_variance(batch: Batch) -> float:
    """1 - Var(R - V) / Var(R): the share of the returns' variance that the critic explains (nan if R is constant)."""
    var_returns = np.var(batch.returns)
    return np.nan if var_returns == 0 else float(1 - np.var(batch.returns - batch.values) / var_returns)


def compile_gradient(args: Args):
    """loss_and_gradient (loss, backward pass, clipping) in one graph unless --no-compile (the optimiser's step breaks
    graphs); if compiling fails (it takes a C++ compiler; CUDA: a C compiler, Python's headers), warns, runs eager."""
    if not args.compile:
        return loss_and_gradient
    import torch._inductor.config

    # dropout masks from torch's generator on CUDA too, as on the CPU: a seed gives the same results with --compile
    torch._inductor.config.fallback_random = True
    torch._dynamo.config.trace_autograd_ops = True  # trace loss.backward() into the graph
    compiled = torch.compile(loss_and_gradient, dynamic=False)

    def gradient_fn(*inputs, **kwargs):
        nonlocal compiled
        try:
            return compiled(*inputs, **kwargs)
        except Exception as e:
            if compiled is loss_and_gradient:  # an error of the step itself, not of compilation
                raise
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
    """A trained policy (load_policy reads one): numpy observations in (one, or a batch), numpy actions out, as the
    evaluation acts: obs_rms frozen, no dropout; deterministic=True takes the most probable action, False samples."""

    def __init__(self, agent: Agent, args: Args, env_stats: dict, device: torch.device):
        self.agent, self.device = agent.eval(), device
        self.obs_rms = env_stats["obs_rms"][0] if args.norm_obs else None  # env 0's, as every evaluation env

    def __call__(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        obs = np.asarray(obs)
        batch = obs.reshape(-1, obs.shape[-1])
        if self.obs_rms is not None:  # what make_env's NormalizeObservation and clipping compute
            batch = np.float32((batch - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + 1e-8)).clip(-10, 10)
        with torch.inference_mode():
            x = torch.as_tensor(batch, dtype=torch.float32, device=self.device)
            action = self.agent.actor(x).argmax(-1) if deterministic else self.agent.act(x)[0]
        return action.cpu().numpy().reshape(obs.shape[:-1])


def load_policy(path: str, device: str | torch.device = "cpu") -> Policy:
    """The policy of a run, from its model.pt, checkpoint.pt or folder; refused as on the command line (UsageError)."""
    _, state = load_checkpoint(path)
    known = {f.name for f in dataclasses.fields(Args)}
    args = dataclasses.replace(Args(), **{k: v for k, v in state["args"].items() if k in known})
    obs_space, action_space = env_spaces(args.env_id)
    agent = Agent(gym.spaces.flatdim(obs_space), gym.spaces.flatdim(action_space), args).to(device)
    restore_checkpoint(state, agent, None, path)
    return Policy(agent, args, state["env_statistics"], torch.device(device))


def evaluate(policy: Policy, args: Args, run_dir: Path, global_step: int) -> list[float]:
    """Returns of eval_episodes deterministic episodes (raw observations: the policy normalises them), logged."""
    video_dir = new_video_dir(run_dir.name, "eval", global_step) if args.capture_video else None
    envs = make_envs(dataclasses.replace(args, async_envs=False, norm_obs=False), 1, video_dir, evaluation=True)
    returns = []
    obs, _ = envs.reset(seed=args.seed + 10_000)
    while len(returns) < args.eval_episodes:
        obs, _, _, _, infos = envs.step(policy(obs))
        if "final_info" in infos and "episode" in infos["final_info"]:
            returns.append(float(infos["final_info"]["episode"]["r"][0]))
    envs.close()
    if video_dir is not None:
        print(f"videos of the evaluation episodes saved to {video_dir}/")
    # every episode at the global step of the evaluated policy: a later resume's purge step keeps them all
    with SummaryWriter(str(run_dir)) as writer:
        for episodic_return in returns:
            writer.add_scalar("eval/episodic_return", episodic_return, global_step)
    print(
        f"eval: mean episodic_return={np.mean(returns):.2f} over {len(returns)} episodes "
        f"(min {np.min(returns):.2f}, max {np.max(returns):.2f})"
    )
    return returns


class Run:
    """A run's folder, checkpoints, seeds, device, signals and progress, so that main holds only the algorithm."""

    def __init__(self, args: Args):
        validate_args(args)
        self.args, self.checkpoint = args, None
        if args.resume is not None:
            path, self.checkpoint = load_checkpoint(args.resume)
            if not args.eval_only and "optimizer" not in self.checkpoint:
                raise UsageError(f"--resume {path}: a saved model, not a checkpoint; evaluate it with --eval-only")
            self.dir = path.parent
        else:
            # runs/{env_id}__{exp_name}__{seed}__{time}, never an existing run folder; the characters of the env id
            # that file systems or scp mishandle ("/" of MinAtar/Breakout-v1, ":" of module:Env-v0) are "_"
            env_id, stamp = re.sub(r"[^\w.-]", "_", args.env_id), int(time.time())
            name = f"{env_id}__{args.exp_name}__{args.seed}"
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
        torch.set_num_threads(args.torch_threads)
        if not args.cuda:  # hidden from the env workers too; torch's optimisers would initialise CUDA all the same
            os.environ["CUDA_VISIBLE_DEVICES"] = ""
        self.device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
        self.train_video_dir = None  # where training env 0 records (gymnasium's capped-cubic schedule)
        if args.capture_video:
            os.environ.setdefault("MUJOCO_GL", "egl")  # renders without a display, also on a CPU-only machine
            if not args.eval_only:
                self.train_video_dir = new_video_dir(self.dir.name, "train", self.global_step)

    def start(self, agent: Agent, optimizer: torch.optim.Optimizer, envs: gym.vector.VectorEnv, compiled: bool):
        """Restore --resume's checkpoint; the summary line, learning rate, wandb, signals, progress, a first checkpoint.
        Returns the TensorBoard writer; None if there is nothing to train (--eval-only, or a finished run)."""
        self.agent, self.optimizer, self.envs, args, checkpoint = agent, optimizer, envs, self.args, self.checkpoint
        if checkpoint is not None:
            restore_checkpoint(checkpoint, agent, None if args.eval_only else optimizer, args.resume)
            set_env_statistics(envs, checkpoint["env_statistics"])
            if args.eval_only or self.iteration >= self.num_iterations:
                envs.close()
                if args.eval_only:
                    policy = Policy(agent, args, checkpoint["env_statistics"], self.device)
                    evaluate(policy, args, self.dir, self.global_step)
                else:
                    print(f"{self.dir} already finished at global_step={self.global_step}; nothing to do")
                return None
        config = args.config or (checkpoint["args"].get("config") if checkpoint else None)
        batch, n = self.batch_size, self.num_iterations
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
        if self.train_video_dir is not None:
            print(f"recording episodes of training env 0 to {self.train_video_dir}/")
        # the learning rate under --anneal-lr: linear, reaching 0 just after the last iteration; a resumed run goes on
        # from its last learning rate (a larger --total-timesteps stretches the rest); a partial goes to a process
        first, lr = (self.iteration, optimizer.param_groups[0]["lr"]) if self.iteration > 0 else (1, args.learning_rate)
        self.lr_at = functools.partial(linear_lr, lr, first, self.num_iterations)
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
        self.writer = SummaryWriter(str(self.dir), purge_step=self.global_step + 1 if self.checkpoint else None)
        self.stop_requested_at = None  # the time of the first SIGINT or SIGTERM, which may come before any checkpoint
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self.on_signal)
        if self.checkpoint is None:
            table = "\n".join(f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items())
            self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
            if args.checkpoint_every:  # a finite state to go back to, should the first iterations diverge
                save_checkpoint(self.checkpoint_path, agent, optimizer, envs, args, 0)
        # the progress: tqdm's bar with --progress, else plain lines
        self.bar = tqdm(total=n * batch, initial=self.global_step, unit="step", disable=not args.progress)
        self.returns = collections.deque(maxlen=20)  # of the last training episodes
        self.sps_start = None  # (time, global_step) at the end of this invocation's first iteration, which compiles
        self.print = self.bar.write if args.progress else lambda message: print(message, flush=True)
        return self.writer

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
        self.log_episode(self.global_step + (step + 1) * self.args.num_envs, episodic_return, length)

    def log_episode(self, episode_step: int, episodic_return: float, length: int) -> None:
        if self.args.print_episodes:
            self.print(f"global_step={episode_step}, episodic_return={episodic_return:.2f}")
        self.writer.add_scalar("charts/episodic_return", episodic_return, episode_step)
        self.writer.add_scalar("charts/episodic_length", length, episode_step)
        self.returns.append(episodic_return)

    def log_now(self, iteration: int) -> bool:
        """Whether the iteration just done logs: every log_every steps (not every iteration, which costs more than
        A3C's 5 steps), the last one and one a signal stops. If so, shows the progress and sets .sps (None at first)."""
        self.iteration, last, step = iteration, iteration == self.num_iterations, self.global_step
        self.stopping = self.stop_requested_at is not None and not last
        self.sps_start, self.sps = self.sps_start or (time.time(), step), None
        if not (self.stopping or last or crossed_multiple(self.args.log_every, step, self.batch_size)):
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

    def end_iteration(self) -> bool:
        """The checkpoints; True if a signal stopped the run (checkpointed)."""
        args, step, last = self.args, self.global_step, self.iteration == self.num_iterations
        every = args.checkpoint_every  # in steps
        if self.stopping or (every and last) or crossed_multiple(every, step, self.batch_size):
            save_checkpoint(self.checkpoint_path, self.agent, self.optimizer, self.envs, args, step, self.iteration)
        if self.stopping:
            self.bar.close()  # tqdm draws the bar once more when it closes: before the message, not after
            print(
                f"stopped at global_step={step}; checkpoint saved to {self.checkpoint_path}; "
                f"continue with --resume {self.dir}"
            )
        return self.stopping

    @contextlib.contextmanager
    def guard(self):
        """Around the training loop: a Diverged names the last checkpoint; the bar, the writer and the envs close."""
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
        """A finished run's end, in guard (the envs open): model.pt, the evaluation, a line that says where all went."""
        args, step = self.args, self.global_step
        self.bar.close()  # before the lines that follow
        if args.save_model:
            save_checkpoint(self.dir / "model.pt", self.agent, None, self.envs, args, step, self.iteration)
            print(f"model saved to {self.dir / 'model.pt'}")
        if args.eval_episodes:
            evaluate(Policy(self.agent, args, env_statistics(self.envs, args), self.device), args, self.dir, step)
        mean = f"{np.mean(self.returns):.1f}" if self.returns else "n/a"
        kept = ["TensorBoard logs"] + ["checkpoint.pt"] * bool(args.checkpoint_every) + ["model.pt"] * args.save_model
        print(f"finished at global_step={step}, mean_return(last 20)={mean}; {', '.join(kept)} in {self.dir}/")


if __name__ == "__main__":
    try:
        sys.exit(main(parse_args()))
    except (UsageError, Diverged) as e:
        print(f"{SCRIPT}.py: error: {e}", file=sys.stderr)
        sys.exit(2 if isinstance(e, UsageError) else 3)
    except KeyboardInterrupt as e:  # a second signal (Run.on_signal says what is kept), or one during start-up
        print(f"{SCRIPT}.py: interrupted" + (f"; {e}" if str(e) else ""), file=sys.stderr)
        sys.exit(130)
