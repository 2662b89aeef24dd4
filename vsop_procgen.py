# /// script
# requires-python = ">=3.11"
# dependencies = ["torch>=2.4", "numpy>=2", "tyro>=0.8", "tensorboard>=2.10", "tqdm>=4.60", "gymnasium>=1.1",
#     "envpool>=1.2.5"]
# ///
"""VSOP for ProcGen (EnvPool): the generalisation benchmark of the paper's Appendix E.3 and Table 8.

"ReLU to the Rescue: Improve Your On-Policy Actor-Critic with Positive Advantages",
Jesson, Lu, Gupta, Beltran-Velez, Filos, Foerster, Gal (ICML 2024), arXiv:2306.01460.

VSOP is A3C-style on-policy actor-critic with three changes:
  1. the policy gradient uses only positive advantages, relu(A) * grad log pi (no ratio, no clipping);
  2. spectral normalisation of the dense layer of the shared torso;
  3. dropout as approximate Bayesian inference, so acting with a freshly sampled dropout mask is Thompson
     sampling (Table 8: N = inf, i.e. no weight decay).

The network is the IMPALA CNN of CleanRL's ppo_procgen.py with one torso for actor and critic. The protocol
is the "easy" one of Cobbe et al. (2020): train on levels 0..199, test on the full level distribution with a
second vector env stepped alongside training (the policy in eval mode; its transitions never enter a batch).

Usage:
    python vsop_procgen.py --env-id starpilot
    python vsop_procgen.py --config configs/procgen/vsop.toml --env-id coinrun --seed 2
    python vsop_procgen.py --resume runs/starpilot__vsop_procgen__1__1700000000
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
import torch.nn.functional as F
import tyro
from gymnasium.wrappers.utils import RunningMeanStd
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

SCRIPT = Path(__file__).stem
# what a checkpoint names: the algorithm, not the file (a renamed copy still reads its runs)
ALGORITHM = "vsop_procgen"


@dataclass
class Args:
    exp_name: Annotated[
        str, tyro.conf.arg(help_behavior_hint=f"(default: the --config file's name, else {SCRIPT})")
    ] = SCRIPT
    """the name of this experiment; part of the run folder's name"""
    seed: int = 1
    """seed of the experiment"""
    config: str | None = None
    """a TOML file of Args fields (presets: the project's configs/); flags given on the command line override it"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """use CUDA when it is available"""
    torch_threads: int = 1
    """CPU threads for torch; more can speed up the CNN on an idle CPU of many cores, and slow it down on a busy one"""
    compile: bool = True
    """compile the loss with torch.compile (10 to 30 s at the start; the project's README: when it pays on a CPU)"""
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

    # Checkpoints
    checkpoint_every: int = 163_840
    """write runs/{run_name}/checkpoint.pt every this many steps (and at the end; 0 disables)"""
    resume: str | None = None
    """continue the run of this checkpoint (the file or its run folder)"""
    save_model: bool = False
    """write runs/{run_name}/model.pt at the end"""

    # Protocol (Cobbe et al. 2020, "easy": train on 200 levels, test on the full distribution)
    env_id: str = "starpilot"
    """the ProcGen game: bigfish, bossfight, caveflyer, chaser, climber, coinrun, dodgeball, fruitbot, heist,
    jumper, leaper, maze, miner, ninja, plunder or starpilot"""
    distribution_mode: Literal["easy", "hard"] = "easy"
    """the difficulty of the levels"""
    num_levels: int = 200
    """the number of training levels (0: the full distribution)"""
    start_level: int = 0
    """the seed of the first training level"""
    test_envs: bool = True
    """step num_envs test envs on the full level distribution alongside training, logged as test/"""

    # Algorithm (defaults: the paper's Table 8, VSOP column; the rest as the authors' ProcGen code)
    total_timesteps: int = 25_000_000
    """total timesteps of the experiment"""
    learning_rate: float = 4.5e-4
    """the learning rate of the optimizer"""
    adam_eps: float = 1e-5
    """the epsilon of the optimizer"""
    num_envs: int = 64
    """the number of parallel environments"""
    num_steps: int = 256
    """the number of steps to run in each environment per rollout"""
    anneal_lr: bool = False
    """anneal the learning rate linearly to 0"""
    gamma: float = 0.999
    """the discount factor gamma"""
    gae_lambda: float = 0.88
    """the lambda of generalised advantage estimation"""
    num_minibatches: int = 8
    """the number of minibatches per epoch"""
    update_epochs: int = 3
    """the number of epochs over each rollout"""
    relu_advantage: bool = True
    """weight the policy gradient by relu(A); --no-relu-advantage uses A (the paper's "no ReLU" ablation)"""
    ent_coef: float = 1e-5
    """coefficient of the entropy bonus"""
    vf_coef: float = 0.5
    """coefficient of the value loss 0.5 * mean((V - R)^2)"""
    max_grad_norm: float = 0.5
    """the maximum norm for gradient clipping"""
    norm_reward: bool = True
    """scale rewards by the running std of the discounted return (clipped to +-10)"""
    value_chunk_size: int = 2048
    """observations per forward pass when computing the values for GAE (bounds memory)"""

    # Approximate Bayesian inference
    dropout_rate: float = 0.075
    """dropout rate after the flatten-ReLU and after the dense layer's ReLU"""
    spectral_norm: bool = True
    """spectrally normalise the dense layer of the torso"""
    num_weight_decay: float = math.inf
    """N in the weight decay (1 - p) / (2 N) of the dropout prior; inf gives Adam without decay"""
    thompson: bool = True
    """act with a freshly sampled dropout mask (Thompson sampling); --no-thompson acts with dropout off"""
    posterior_values: bool = False
    """compute the values for GAE as posterior samples (dropout on, one mask across the value chunks); by default
    they are deterministic (dropout off), which is what the authors' code computed for the published curves"""
    num_advantage_samples: int = 1
    """the number of posterior value samples averaged for GAE (with --posterior-values)"""
    value_bias_from_returns: bool = False
    """after the first rollout, shift the critic's output bias so that the mean value is the rollout's mean
    discounted return; for tasks whose returns are all negative (see FEW_POSITIVE_NOTE)"""


def validate_algorithm_args(args: Args) -> None:
    """Reject settings of this algorithm that cannot train (validate_args checks the ones all scripts share)."""
    if args.num_advantage_samples <= 0:
        raise UsageError(f"--num-advantage-samples must be positive, got {args.num_advantage_samples}")
    if args.num_advantage_samples > 1 and not args.posterior_values:
        raise UsageError("--num-advantage-samples > 1 needs --posterior-values (deterministic values are all alike)")
    if not args.num_weight_decay > 0:
        raise UsageError(f"--num-weight-decay must be positive, got {args.num_weight_decay}")
    if not 0 <= args.dropout_rate < 1:
        raise UsageError(f"--dropout-rate must be in [0, 1), got {args.dropout_rate}")


# ---------------------------------------------------------------- network


class ConsistentDropout(nn.Module):
    """Dropout with one Bernoulli mask per forward call, shared by every row of the batch.

    A mask is one sample of the network's weights from the approximate posterior, so a whole batch is
    evaluated under one sampled network. Identity in eval mode. presample(n) draws the masks of the next
    n calls (a rollout's steps) in one Bernoulli call instead of n; calls beyond n draw their own. Within
    held_masks() every call uses the same mask (one posterior sample over several chunks of a batch).
    """

    def __init__(self, num_features: int, p: float):
        super().__init__()
        self.num_features, self.p = num_features, p
        self.presampled = None  # an iterator over masks drawn by presample()
        self.held = None  # the mask of every call within held_masks()

    def sample(self, n: int, device: torch.device, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """n masks, scaled by 1 / (1 - p)."""
        keep = 1.0 - self.p
        return torch.empty(n, self.num_features, device=device, dtype=dtype).bernoulli_(keep).div_(keep)

    def presample(self, n: int, device: torch.device) -> None:
        self.presampled = iter(self.sample(n, device))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0:
            return x
        mask = self.held
        if mask is None and self.presampled is not None:
            mask = next(self.presampled, None)
        if mask is None:
            mask = self.sample(1, x.device, x.dtype)[0]
        return x * mask


@contextlib.contextmanager
def presampled_masks(net: nn.Module, num_calls: int, device: torch.device):
    """Within, each dropout layer of net (in training mode) uses masks drawn on entry, one per call."""
    layers = [m for m in net.modules() if isinstance(m, ConsistentDropout) and m.training and m.p > 0]
    for m in layers:
        m.presample(num_calls, device)
    try:
        yield
    finally:
        for m in layers:
            m.presampled = None


@contextlib.contextmanager
def held_masks(net: nn.Module, device: torch.device):
    """Within, each dropout layer of net (in training mode) uses one mask, drawn on entry, for every call."""
    layers = [m for m in net.modules() if isinstance(m, ConsistentDropout) and m.training and m.p > 0]
    for m in layers:
        m.held = m.sample(1, device)[0]
    try:
        yield
    finally:
        for m in layers:
            m.held = None


def layer_init(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class ResidualBlock(nn.Module):
    """x + conv(relu(conv(relu(x)))), two 3x3 convolutions that keep the shape."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv0 = nn.Conv2d(channels, channels, kernel_size=3, padding=1)
        self.conv1 = nn.Conv2d(channels, channels, kernel_size=3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv1(F.relu(self.conv0(F.relu(x))))


class ConvSequence(nn.Sequential):
    """A 3x3 convolution, a 3x3 max-pool of stride 2 (halving height and width) and two residual blocks."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__(
            nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1),
            nn.MaxPool2d(kernel_size=3, stride=2, padding=1),
            ResidualBlock(out_channels),
            ResidualBlock(out_channels),
        )


class SpectralNorm(nn.Module):
    """A linear layer with weight W / sigma, sigma the largest singular value of W (Miyato et al., 2018).

    The estimate of torch.nn.utils.parametrizations.spectral_norm: sigma = u^T W v, with u and v from
    power iteration and no gradient through them; one power iteration per forward in training mode, none
    in eval mode. x (W / sigma)^T + b is computed as (x W^T) / sigma + b, the same map with the division
    on the output instead of the weight, which is cheaper in the backward pass and compiles where torch's
    parametrization does not.
    """

    def __init__(self, layer: nn.Linear, eps: float = 1e-12):
        super().__init__()
        self.layer, self.eps = layer, eps
        self.register_buffer("u", F.normalize(layer.weight.new_empty(layer.out_features).normal_(), dim=0, eps=eps))
        self.register_buffer("v", F.normalize(layer.weight.new_empty(layer.in_features).normal_(), dim=0, eps=eps))
        self.fixed_weight = None  # W / sigma while fixed_spectral_norm() holds the network fixed
        for _ in range(15):  # as torch does, so that the first sigma is already accurate
            self.power_iteration()

    @torch.no_grad()
    def power_iteration(self) -> None:
        self.u.copy_(F.normalize(torch.mv(self.layer.weight, self.v), dim=0, eps=self.eps))
        self.v.copy_(F.normalize(torch.mv(self.layer.weight.t(), self.u), dim=0, eps=self.eps))

    def sigma(self) -> torch.Tensor:
        return torch.dot(self.u, torch.mv(self.layer.weight, self.v))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fixed_weight is not None:
            return F.linear(x, self.fixed_weight, self.layer.bias)
        if self.training:
            self.power_iteration()
        return torch.addcdiv(self.layer.bias, F.linear(x, self.layer.weight), self.sigma())


@contextlib.contextmanager
def fixed_spectral_norm(agent: nn.Module):
    """Hold the spectrally normalised weights fixed, e.g. for a rollout, during which the parameters do not
    change: each layer runs one power iteration (in training mode) and divides its weight once, on entry."""
    layers = [m for m in agent.modules() if isinstance(m, SpectralNorm)]
    with torch.no_grad():
        for m in layers:
            if m.training:
                m.power_iteration()
            m.fixed_weight = m.layer.weight / m.sigma()
    try:
        yield
    finally:
        for m in layers:
            m.fixed_weight = None


def torso(args: Args) -> nn.Sequential:
    """The IMPALA CNN, its flatten-ReLU and dense layer followed by consistent dropout; the dense layer
    spectrally normalised."""
    dense = nn.Linear(32 * 8 * 8, 256)
    return nn.Sequential(
        ConvSequence(3, 16),
        ConvSequence(16, 32),
        ConvSequence(32, 32),
        nn.Flatten(),
        nn.ReLU(),
        ConsistentDropout(32 * 8 * 8, args.dropout_rate),
        SpectralNorm(dense) if args.spectral_norm else dense,
        nn.ReLU(),
        ConsistentDropout(256, args.dropout_rate),
    )


class Agent(nn.Module):
    """One torso for actor and critic (observations [..., 3, 64, 64] of bytes, scaled by 1/255); a categorical
    actor head (orthogonal, gain 0.01) and a value head (gain 1).

    The convolutions run in the channels-last memory format, the same computation about twice as fast on
    the CPU (a forward and backward pass over a minibatch, 1 thread).
    """

    def __init__(self, num_actions: int, args: Args):
        super().__init__()
        self.torso = torso(args).to(memory_format=torch.channels_last)
        self.actor = layer_init(nn.Linear(256, num_actions), 0.01)
        self.critic = layer_init(nn.Linear(256, 1), 1.0)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        return self.torso((obs.to(torch.float32) / 255.0).contiguous(memory_format=torch.channels_last))

    def get_value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(self.features(obs)).squeeze(-1)

    def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample an action; also return the logits it was drawn from."""
        logits = self.actor(self.features(obs))
        return torch.multinomial(F.softmax(logits, dim=-1), 1).squeeze(-1), logits

    def log_prob_entropy_value(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """log pi(action|obs), the policy's entropy and V(obs), from one pass through the torso."""
        hidden = self.features(obs)
        return *categorical_log_prob_entropy(self.actor(hidden), action), self.critic(hidden).squeeze(-1)


def categorical_log_prob_entropy(logits: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """log softmax(logits)[action], and the entropy -sum(pi log pi) of the policy pi = softmax(logits)."""
    log_probs = F.log_softmax(logits, dim=-1)
    entropy = -(log_probs.exp() * log_probs).sum(-1)
    return log_probs.gather(-1, action.unsqueeze(-1)).squeeze(-1), entropy


def make_optimizer(agent: Agent, args: Args) -> torch.optim.Optimizer:
    """AdamW with weight decay (1 - p) / (2 N): the Gaussian prior under which dropout is approximate
    Bayesian inference. N = inf means no prior, i.e. plain Adam."""
    weight_decay = (1 - args.dropout_rate) / (2 * args.num_weight_decay)
    return torch.optim.AdamW(
        agent.parameters(), lr=args.learning_rate, eps=args.adam_eps, weight_decay=weight_decay, fused=True
    )


# ---------------------------------------------------------------- loss and advantages


def vsop_loss(
    logprob: torch.Tensor,
    entropy: torch.Tensor,
    value: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    args: Args,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """-mean(relu(A) log pi) + vf_coef * 0.5 mean((V - R)^2) - ent_coef * entropy.

    No probability ratio, no clipping, no advantage normalisation: actions with negative advantage
    contribute no policy gradient.
    """
    weight = F.relu(advantages) if args.relu_advantage else advantages
    pg_loss = -(weight * logprob).mean()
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
    """One rollout, shaped [num_steps, num_envs, ...], and the values and advantages computed from it.

    Row t of env e is that env's t-th transition of the rollout; EnvPool's reset steps are not among them.
    """

    obs: torch.Tensor  # bytes, [num_steps, num_envs, 3, 64, 64]
    actions: torch.Tensor
    logprobs: torch.Tensor  # under the policy each action was sampled from
    rewards: np.ndarray  # scaled, as the update sees them
    dones: np.ndarray  # the episode ended at this step (terminated or truncated)
    next_obs: torch.Tensor  # each env's observation after its last transition of the rollout
    values: np.ndarray | None = None  # V(obs), set with the advantages by rollout_and_advantages
    advantages: np.ndarray | None = None

    @property
    def returns(self) -> np.ndarray:
        """The lambda-returns, the critic's regression targets."""
        return self.advantages + self.values


def collect_rollout(
    agent: Agent, envs: "EnvPoolVector", test_envs: "EnvPoolVector | None", args: Args, device, on_episode
) -> Batch:
    """Step every env until each has num_steps transitions, with actions sampled from the agent's policy.

    A step that EnvPool spends resetting an env (the step after the end of its episode) is no transition and
    is left out, so an env with a reset in the rollout takes one step more; an env that has its num_steps
    already steps on (its surplus steps are not used). The test envs step alongside, with actions sampled
    from the policy in eval mode (no dropout); they only report their episodes, as on_episode("test", ...).
    """
    T, E = args.num_steps, args.num_envs
    obs = torch.empty((T, E) + envs.obs.shape[1:], dtype=torch.uint8, device=device)
    actions = torch.empty((T, E), dtype=torch.long, device=device)
    logits = torch.empty((T, E, envs.num_actions), device=device)
    rewards, dones = np.zeros((T, E)), np.zeros((T, E))
    next_obs = torch.empty((E,) + envs.obs.shape[1:], dtype=torch.uint8, device=device)
    count = np.zeros(E, dtype=np.int64)  # transitions so far of each env
    step = 0
    while (count < T).any():
        current = torch.from_numpy(envs.obs).to(device)
        action, logit = agent.act(current)
        if test_envs is not None:
            training = agent.training
            agent.eval()
            test_action, _ = agent.act(torch.from_numpy(test_envs.obs).to(device))
            agent.train(training)
            for _, episodic_return, length in test_envs.step(test_action.cpu().numpy())[3]:
                on_episode("test", step, episodic_return, length)
        # record before stepping: envs may reuse their observation buffer
        record = np.flatnonzero(~envs.resetting & (count < T))
        rows, cols = torch.from_numpy(count[record]).to(device), torch.from_numpy(record).to(device)
        obs[rows, cols], actions[rows, cols], logits[rows, cols] = current[cols], action[cols], logit[cols]
        _, reward, done, episodes = envs.step(action.cpu().numpy())
        rewards[count[record], record], dones[count[record], record] = reward[record], done[record]
        count[record] += 1
        full = record[count[record] == T]
        next_obs[full] = torch.from_numpy(envs.obs[full]).to(device)
        for _, episodic_return, length in episodes:
            on_episode("charts", step, episodic_return, length)
        step += 1
    logprobs, _ = categorical_log_prob_entropy(logits, actions)
    return Batch(obs, actions, logprobs, rewards, dones, next_obs)


def values_for_gae(batch: Batch, value_fn) -> tuple[np.ndarray, np.ndarray]:
    """Values of every state in the batch and of the state after each step (0 where that state is terminal).

    value_fn maps a tensor of observations to their values; it sees every state of the batch in one call.
    """
    T, E = batch.rewards.shape
    v = value_fn(torch.cat([batch.obs.reshape((T * E,) + batch.obs.shape[2:]), batch.next_obs])).cpu().numpy()
    values = v[: T * E].reshape(T, E)
    next_values = np.concatenate([values[1:], v[None, T * E :]])
    next_values[batch.dones == 1] = 0.0
    return values, next_values


def chunked(fn, obs: torch.Tensor, chunk_size: int) -> torch.Tensor:
    """fn(obs), computed chunk_size observations at a time, which bounds the memory of a pass over a batch."""
    return torch.cat([fn(chunk) for chunk in obs.split(chunk_size)])


def posterior_value(agent: Agent, obs: torch.Tensor, args: Args) -> torch.Tensor:
    """The mean of num_advantage_samples posterior samples of the value function at obs.

    Each sample is one dropout mask for every state, also when obs is passed through the network in chunks
    of value_chunk_size. GAE is linear in the values, so averaging K samples of values is averaging K
    samples of advantages.
    """
    samples = []
    for _ in range(args.num_advantage_samples):
        with held_masks(agent, obs.device):
            samples.append(chunked(agent.get_value, obs, args.value_chunk_size))
    return torch.stack(samples).mean(0)


def shift_value_bias(agent: Agent, batch: Batch, args: Args) -> None:
    """Add to the critic's output bias the gap between the batch's mean discounted return (its rewards summed to
    the end of their episode or of the rollout) and its mean value; then compute the batch's values and
    advantages again, in the mode rollout_and_advantages computes them in (dropout off, or --posterior-values).

    The critic starts near 0. Where every return is negative it sits above them all: nearly every advantage is
    negative, and relu(A) leaves the policy almost no gradient until the critic has caught up.
    """
    zeros = np.zeros_like(batch.rewards)
    discounted_returns = gae(batch.rewards, zeros, zeros, batch.dones, args.gamma, 1.0)
    agent.train(args.posterior_values)
    with torch.inference_mode(), fixed_spectral_norm(agent):
        agent.critic.bias += float(discounted_returns.mean() - batch.values.mean())
        batch.values, next_values = values_for_gae(batch, lambda obs: posterior_value(agent, obs, args))
    batch.advantages = gae(batch.rewards, batch.values, next_values, batch.dones, args.gamma, args.gae_lambda)


def rollout_and_advantages(
    agent: Agent, envs: "EnvPoolVector", test_envs: "EnvPoolVector | None", args: Args, device, on_episode
) -> Batch:
    """Collect a rollout and its GAE advantages.

    With Thompson sampling the network stays in training mode, so each step acts under a freshly sampled
    dropout mask, i.e. a fresh sample of the policy from the posterior. The values are computed with dropout
    off (the mode the authors' loop leaves the network in after each step's test-env action), or as posterior
    samples with --posterior-values.
    """
    agent.train(args.thompson)
    # one power iteration of the normalised layer for the whole rollout and its value samples
    with torch.inference_mode(), fixed_spectral_norm(agent):
        # the dropout masks of every step, drawn at once
        with presampled_masks(agent, args.num_steps, device):
            batch = collect_rollout(agent, envs, test_envs, args, device, on_episode)
        agent.train(args.posterior_values)
        batch.values, next_values = values_for_gae(batch, lambda obs: posterior_value(agent, obs, args))
    batch.advantages = gae(batch.rewards, batch.values, next_values, batch.dones, args.gamma, args.gae_lambda)
    return batch


def minibatch_loss(
    agent: Agent, obs: torch.Tensor, actions: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor, args: Args
) -> tuple[torch.Tensor, ...]:
    """vsop_loss of one minibatch, and the log-probabilities."""
    logprob, entropy, value = agent.log_prob_entropy_value(obs, actions)
    return *vsop_loss(logprob, entropy, value, advantages, returns, args), logprob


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
    obs = batch.obs.reshape((-1,) + batch.obs.shape[2:])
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
    """What is logged as histograms/: the advantages, and what the policy gradient sees of them."""
    return {"advantages": batch.advantages, "relu_advantages": np.maximum(batch.advantages, 0.0)}


# ---------------------------------------------------------------- diagnostic: few positive advantages

# relu(A) leaves the policy a gradient only where A > 0. Where every return is negative, the critic starts near 0,
# above them all, and few advantages are positive until it catches up: fewer than FEW_POSITIVE for 14 to 28
# iterations in a row on MountainCarContinuous-v0, Acrobot-v1 and Pendulum-v1 with the Classic Control preset,
# which then learn; for at most 4 on Hopper-v4, Walker2d-v4 and HalfCheetah-v4 over 3M steps. The note comes when
# this holds in 9 of 10 of the last tenth of the run's iterations (at least 10): what the catch-up costs a long
# run, and the whole of a short one. 9 of 10, not all: where every episode ends in the same iteration (EnvPool's
# Pusher-v4 with 10-step rollouts), that iteration's unbootstrapped ends make most of its advantages positive.
FEW_POSITIVE = 0.15
FEW_POSITIVE_NOTE = (
    "note: fewer than {share:.0%} of the advantages were positive in {count} of the last {window} iterations, so "
    "relu(A) gave the policy almost no gradient. This happens when every return is negative and the critic, "
    "starting near 0, sits above them until it catches up. The remedy we measured is --value-bias-from-returns "
    "--gae-lambda 0.95: see the README's section 'VSOP on your own task'."
)


# ---------------------------------------------------------------- main


def main(args: Args) -> int:
    """Train; returns the exit code: 0 when the run has finished, EXIT_STOPPED when a signal stopped it early
    (its checkpoint resumes it)."""
    run = Run(args)  # checks the arguments, reads --resume's checkpoint, seeds every RNG, picks the device
    # a resumed run's envs start from a fresh reset, under seeds of their own
    envs = make_envs(args, args.num_levels, args.seed + run.iteration, scale_rewards=args.norm_reward)
    test_envs = make_envs(args, 0, args.seed + 10_000 + run.iteration) if args.test_envs else None
    agent = Agent(envs.num_actions, args).to(run.device)
    optimizer = make_optimizer(agent, args)
    gradient_fn = compile_gradient(args)
    # restores --resume's checkpoint; the summary line, signal handlers, progress
    writer = run.start(agent, optimizer, envs, compiled=gradient_fn is not loss_and_gradient, test_envs=test_envs)
    if writer is None:  # the run had already finished
        return 0

    envs.reset()
    if test_envs is not None:
        test_envs.reset()
    # whether fewer than FEW_POSITIVE of the advantages were positive, in each of the last tenth of the iterations
    few_positive, noted = collections.deque(maxlen=max(10, run.num_iterations // 10)), False
    with run.guard():  # on divergence, names the last checkpoint; closes the envs and the logs
        for iteration in range(run.iteration + 1, run.num_iterations + 1):
            if args.anneal_lr:
                optimizer.param_groups[0]["lr"] = run.lr_at(iteration)
            batch = rollout_and_advantages(agent, envs, test_envs, args, run.device, run.on_episode)
            if iteration == 1 and args.value_bias_from_returns:  # a remedy where every return is negative
                shift_value_bias(agent, batch, args)
            run.global_step += run.batch_size
            positive = float(np.mean(batch.advantages > 0))
            few_positive.append(positive < FEW_POSITIVE)
            if len(few_positive) == few_positive.maxlen and sum(few_positive) >= 0.9 * len(few_positive) and not noted:
                run.print(
                    FEW_POSITIVE_NOTE.format(share=FEW_POSITIVE, count=sum(few_positive), window=len(few_positive))
                )
                noted = True
            stats = update(agent, optimizer, batch, args, iteration, gradient_fn)
            step = run.global_step
            writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], step)
            for name, value in stats.items():
                writer.add_scalar(f"losses/{name}", value, step)
            writer.add_scalar("losses/explained_variance", explained_variance(batch), step)
            writer.add_scalar("charts/positive_advantage_fraction", positive, step)
            writer.add_scalar("charts/mean_advantage", batch.advantages.mean(), step)
            for name, values in advantage_histograms(batch).items():
                writer.add_histogram(f"histograms/{name}", values, step)
            if run.end_iteration(iteration):  # progress and checkpoints; True on a stop signal
                return EXIT_STOPPED
    run.finish()  # model.pt with --save-model
    return 0


# ==================================================================================================
# Plumbing: configuration, environments, checkpoints, signals, progress. The same in every script of
# the family (in the project this file comes from, tests/test_script_family.py keeps it so).
# ==================================================================================================


class UsageError(Exception):
    """Bad input: reported as one line and exit code 2, before any training."""


class Diverged(Exception):
    """A loss, gradient norm or parameter became non-finite: reported with exit code 3."""


EXIT_STOPPED = 75  # a run that a signal stopped, its checkpoint written (sysexits' EX_TEMPFAIL: try again later)
CHECKPOINT_VERSION = 1  # of the dict save_checkpoint writes
# settings of this invocation, never taken over from the run being resumed
PER_INVOCATION = ("config", "resume", "progress", "print_episodes")


def parse_args(argv: list[str] | None = None) -> Args:
    """Command-line flags over a --config file over the arguments of a resumed run over the defaults. The file's
    keys become flags before the user's own, so that tyro checks them; a new run takes its name as exp name."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = tyro.cli(Args, args=argv)
    defaults = Args()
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


GAMES = (
    "bigfish bossfight caveflyer chaser climber coinrun dodgeball fruitbot heist jumper leaper maze miner ninja "
    "plunder starpilot"
).split()


def validate_args(args: Args) -> None:
    """Reject settings that cannot train, before anything is built; the env id first."""
    if args.env_id not in GAMES:
        raise UsageError(f"unknown game {args.env_id!r}; --env-id is one of {', '.join(GAMES)}")
    positive = "total_timesteps num_envs num_steps num_minibatches update_epochs torch_threads value_chunk_size"
    for names, ok, what in [
        (positive + " learning_rate max_grad_norm adam_eps", lambda v: v > 0, "must be positive"),
        ("gamma gae_lambda", lambda v: 0 <= v <= 1, "must be in [0, 1]"),
        ("num_levels start_level checkpoint_every", lambda v: v >= 0, "must not be negative"),
    ]:
        for name in names.split():  # the first field whose value is not ok
            if not ok(getattr(args, name)):
                raise UsageError(f"--{name.replace('_', '-')} {what}, got {getattr(args, name)}")
    batch = args.num_envs * args.num_steps
    if batch % args.num_minibatches:
        raise UsageError(f"num_envs * num_steps = {batch} is not divisible by --num-minibatches {args.num_minibatches}")
    if args.total_timesteps < batch:
        raise UsageError(f"--total-timesteps {args.total_timesteps} is smaller than one batch (num_envs * num_steps)")
    if args.track and importlib.util.find_spec("wandb") is None:
        raise UsageError("--track needs wandb: pip install wandb (with uv: uv run --extra wandb ...)")
    validate_algorithm_args(args)


class EnvPoolVector:
    """An EnvPool vector env (its Gymnasium API), with its reset steps marked and its rewards scaled. EnvPool resets
    a finished env on that env's next step: the action is ignored and the step returns the first observation of a
    new episode. `resetting` marks the envs whose next step is such a reset step; it is no transition, so it is
    neither counted in an episode nor scaled, and the rollout leaves it out. With scale_rewards, rewards are divided
    by the running std of the discounted return (as Gymnasium's NormalizeReward, over all envs) and clipped to +-10.
    Episode returns and lengths are the raw ones."""

    def __init__(self, env, num_envs: int, gamma: float, scale_rewards: bool):
        self.env, self.num_envs, self.gamma, self.scale_rewards = env, num_envs, gamma, scale_rewards
        self.num_actions = int(env.action_space.n)
        self.return_rms = RunningMeanStd()

    def reset(self) -> None:
        self.obs, _ = self.env.reset()
        self.resetting = np.zeros(self.num_envs, dtype=bool)
        self.episode_return, self.discounted_return = np.zeros(self.num_envs), np.zeros(self.num_envs)
        self.episode_length = np.zeros(self.num_envs, dtype=np.int64)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[int, float, int]]]:
        """Observations, (scaled) rewards, ends of episodes, and the finished episodes' (env, return, length)."""
        self.obs, reward, terminated, truncated, _ = self.env.step(actions)
        valid = ~self.resetting
        done = (np.asarray(terminated) | np.asarray(truncated)) & valid
        reward = np.where(valid, reward, 0.0)
        self.episode_return += reward
        self.episode_length += valid
        episodes = [(int(e), float(self.episode_return[e]), int(self.episode_length[e])) for e in np.flatnonzero(done)]
        self.episode_return[done], self.episode_length[done] = 0.0, 0
        if self.scale_rewards:
            self.discounted_return[valid] = self.discounted_return[valid] * self.gamma + reward[valid]
            if valid.any():  # gymnasium's RunningMeanStd takes no empty batch
                self.return_rms.update(self.discounted_return[valid])
            reward = np.clip(reward / np.sqrt(self.return_rms.var + 1e-8), -10, 10)
            self.discounted_return[done] = 0.0
        self.resetting = done
        return self.obs, reward, done, episodes

    def close(self) -> None:
        self.env.close()


def make_envs(args: Args, num_levels: int, seed: int, scale_rewards: bool = False) -> EnvPoolVector:
    """num_envs envs of the game on num_levels levels from start_level (0: all levels); env i has the seed seed + i."""
    try:
        import envpool
    except ModuleNotFoundError:
        raise UsageError("ProcGen needs EnvPool: pip install envpool (with uv: uv run --extra procgen ...)") from None
    task_id = f"{args.env_id.capitalize()}{args.distribution_mode.capitalize()}-v0"
    levels = {"num_levels": num_levels, "start_level": args.start_level if num_levels else 0}
    try:
        env = envpool.make_gymnasium(task_id, num_envs=args.num_envs, seed=seed, **levels)
    except ImportError as e:
        # EnvPool 1.2.5's message names dev packages; its cause, the loader's error, names the missing library
        if "Qt 5" in str(e) or "libQt5" in str(e):
            raise UsageError(
                f"EnvPool's ProcGen needs the Qt 5 runtime ({e.__cause__ or e}); on Debian or Ubuntu: "
                "apt-get install libqt5gui5 (Fedora: dnf install qt5-qtbase)"
            ) from None
        raise UsageError(f"cannot make environment {task_id!r}: {type(e).__name__}: {e}") from None
    return EnvPoolVector(env, args.num_envs, args.gamma, scale_rewards)


def save_checkpoint(path: Path, agent: Agent, optimizer, envs: EnvPoolVector, args: Args, step: int, iteration=0):
    """Write atomically, if the parameters are finite (Diverged if not): a run killed while saving keeps its previous
    checkpoint. The env statistics are those of the reward scaling. With optimizer=None, a model.pt: the policy."""
    if not all(torch.isfinite(p).all() for p in agent.parameters()):
        raise Diverged(f"non-finite parameters at iteration {iteration}")
    state = {
        "version": CHECKPOINT_VERSION,
        "algorithm": ALGORITHM,
        "args": dataclasses.asdict(args),
        "agent": agent.state_dict(),
        "env_statistics": {"return_rms": dict(vars(envs.return_rms))} if args.norm_reward else {},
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
        if torch.cuda.is_initialized() and state["rng"]["cuda"] is not None:  # the run uses a GPU, as it did
            torch.cuda.set_rng_state(state["rng"]["cuda"])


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


def load_policy(path: str, device: str | torch.device = "cpu"):
    """The policy of a run (its model.pt, checkpoint.pt or folder) for Python: numpy observations in (one [3, 64, 64]
    frame of bytes, or a batch), numpy actions out, the network in eval mode (no dropout) as on the test envs;
    deterministic=True takes the most probable action, False samples one. A file of another algorithm, or of a
    network that does not fit, is refused with the command line's error (a UsageError)."""
    _, state = load_checkpoint(path)
    known = {f.name for f in dataclasses.fields(Args)}
    args = dataclasses.replace(Args(), **{k: v for k, v in state["args"].items() if k in known})
    agent = Agent(state["agent"]["actor.weight"].shape[0], args).to(device).eval()
    restore_checkpoint(state, agent, None, path)

    def policy(obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        obs = np.asarray(obs)
        with torch.inference_mode():
            x = torch.as_tensor(obs.reshape((-1,) + obs.shape[-3:]), device=device)
            action = agent.actor(agent.features(x)).argmax(-1) if deterministic else agent.act(x)[0]
        return action.cpu().numpy().reshape(obs.shape[:-3])

    return policy


def explained_variance(batch: Batch) -> float:
    """1 - Var(R - V) / Var(R): the share of the returns' variance that the critic explains (nan if R is constant)."""
    var_returns = np.var(batch.returns)
    return np.nan if var_returns == 0 else float(1 - np.var(batch.returns - batch.values) / var_returns)


class Run:
    """A training run's bookkeeping, so that main holds only the algorithm's loop: its folder, the checkpoint
    it resumes, the seeds and device, its checkpoints, signals, progress and its end."""

    def __init__(self, args: Args):
        validate_args(args)
        self.args, self.checkpoint = args, None
        if args.resume is not None:
            checkpoint_path, self.checkpoint = load_checkpoint(args.resume)
            if "optimizer" not in self.checkpoint:
                raise UsageError(f"--resume {args.resume}: a saved model, not a checkpoint")
            self.dir = checkpoint_path.parent
        else:  # runs/{env_id}__{exp_name}__{seed}__{time}, never an existing run's folder
            name, stamp = f"{args.env_id}__{args.exp_name}__{args.seed}__", int(time.time())
            while Path("runs", f"{name}{stamp}").exists():
                stamp += 1
            self.dir = Path("runs", f"{name}{stamp}")
        self.checkpoint_path = self.dir / "checkpoint.pt"
        self.batch_size = args.num_envs * args.num_steps
        self.num_iterations = args.total_timesteps // self.batch_size
        saved = self.checkpoint or {"global_step": 0, "iteration": 0}  # at the end of the last iteration done
        self.global_step, self.iteration = saved["global_step"], saved["iteration"]
        random.seed(args.seed)
        np.random.seed(args.seed)
        torch.manual_seed(args.seed)
        torch.backends.cudnn.deterministic = args.torch_deterministic
        torch.set_num_threads(args.torch_threads)
        if not args.cuda:  # hidden from the env workers too; torch's optimisers would initialise CUDA all the same
            os.environ["CUDA_VISIBLE_DEVICES"] = ""
        self.device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")

    def start(self, agent: Agent, optimizer, envs: EnvPoolVector, compiled: bool, test_envs=None):
        """Take over what the run trains, restored from --resume's checkpoint; the summary line, the learning rate,
        wandb, signals, progress, a first checkpoint. Returns the TensorBoard writer; None if the run had finished."""
        args, state = self.args, self.checkpoint
        self.agent, self.optimizer, self.envs = agent, optimizer, envs
        self.all_envs = [envs] if test_envs is None else [envs, test_envs]
        if state is not None:
            restore_checkpoint(state, agent, optimizer, args.resume)
            vars(envs.return_rms).update(state["env_statistics"].get("return_rms", {}))
            if self.iteration >= self.num_iterations:
                print(f"{self.dir} already finished at global_step={self.global_step}; nothing to do")
                for vector_env in self.all_envs:
                    vector_env.close()
                return None
        config = args.config or (state["args"].get("config") if state else None)
        batch, n = self.batch_size, self.num_iterations
        steps = f"{n * batch:,} steps"  # whole iterations, as many as the budget holds
        if n * batch != args.total_timesteps:
            steps += f" ({n:,} whole iterations of {batch:,}; --total-timesteps {args.total_timesteps:,})"
        print(
            f"{SCRIPT}.py: {args.env_id} for {steps} | exp_name {args.exp_name} | config {config or 'none'} | "
            f"run folder {self.dir} | device {self.device.type} | compile {'on' if compiled else 'off'}",
            flush=True,
        )
        if state is not None:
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
        self.writer = SummaryWriter(str(self.dir), purge_step=self.global_step + 1 if state else None)
        self.stop_requested_at = None  # the time of the first SIGINT or SIGTERM, which may come before any checkpoint
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self.on_signal)
        if state is None:
            table = "\n".join(f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items())
            self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
            if args.checkpoint_every:  # a finite state to go back to, should the first iterations diverge
                save_checkpoint(self.checkpoint_path, agent, optimizer, envs, args, 0)
        # the progress: tqdm's bar with --progress, else plain lines
        self.bar = tqdm(total=n * batch, initial=self.global_step, unit="step", disable=not args.progress)
        self.returns = collections.deque(maxlen=20)  # of the last training episodes
        self.sps_start = None  # (time, global_step) at the end of this invocation's first iteration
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

    def on_episode(self, kind: str, step: int, episodic_return: float, length: int) -> None:
        """An episode that ended at the rollout's step `step` of this iteration; kind: "charts" (training) or "test"."""
        episode_step = self.global_step + min(step + 1, self.args.num_steps) * self.args.num_envs
        self.writer.add_scalar(f"{kind}/episodic_return", episodic_return, episode_step)
        self.writer.add_scalar(f"{kind}/episodic_length", length, episode_step)
        if kind == "charts":
            if self.args.print_episodes:
                self.print(f"global_step={episode_step}, episodic_return={episodic_return:.2f}")
            self.returns.append(episodic_return)

    def end_iteration(self, iteration: int) -> bool:
        """The progress, the SPS and the checkpoints of an iteration's end; True if a signal stopped the run (saved)."""
        args, step, last = self.args, self.global_step, iteration == self.num_iterations
        self.iteration = iteration
        stopping = self.stop_requested_at is not None and not last
        # the SPS from the end of this invocation's first iteration on: that one includes torch.compile's compilation
        self.sps_start = self.sps_start or (time.time(), step)
        elapsed, steps = time.time() - self.sps_start[0], step - self.sps_start[1]
        sps = int(steps / elapsed) if steps else None
        mean_return = f"{np.mean(self.returns):.1f}" if self.returns else "n/a"
        self.bar.update(step - self.bar.n)
        self.bar.set_postfix_str(f"mean_return={mean_return}")
        if self.bar.disable:
            eta = datetime.timedelta(seconds=(self.bar.total - step) // sps) if sps else "n/a"
            self.print(
                f"iteration {iteration}/{self.num_iterations}, global_step={step}, SPS={sps or 'n/a'}, "
                f"mean_return(last 20)={mean_return}, ETA={eta}"
            )
        if sps is not None:
            self.writer.add_scalar("charts/SPS", sps, step)
        every = args.checkpoint_every  # in steps: when this iteration's steps passed a multiple of it
        if stopping or (every and (last or step // every > (step - self.batch_size) // every)):
            save_checkpoint(self.checkpoint_path, self.agent, self.optimizer, self.envs, args, step, iteration)
        if stopping:
            self.bar.close()  # tqdm draws the bar once more when it closes: before the message, not after
            print(
                f"stopped at global_step={step}; checkpoint saved to {self.checkpoint_path}; "
                f"continue with --resume {self.dir}"
            )
        return stopping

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
            for vector_env in self.all_envs:
                vector_env.close()

    def finish(self) -> None:
        """The end of a finished run: model.pt with --save-model, and a line that says where everything went."""
        args, step = self.args, self.global_step
        if args.save_model:
            save_checkpoint(self.dir / "model.pt", self.agent, None, self.envs, args, step, self.iteration)
            print(f"model saved to {self.dir / 'model.pt'}")
        mean = f"{np.mean(self.returns):.1f}" if self.returns else "n/a"
        kept = ["TensorBoard logs"] + ["checkpoint.pt"] * bool(args.checkpoint_every) + ["model.pt"] * args.save_model
        print(f"finished at global_step={step}, mean_return(last 20)={mean}; {', '.join(kept)} in {self.dir}/")


def compile_gradient(args: Args):
    """loss_and_gradient under torch.compile unless --no-compile: the loss, the backward pass and the clipping in one
    graph (the optimiser's step stays out: torch.optim breaks a graph). If the first call fails (torch.compile needs
    a C++ compiler on the CPU; a C compiler and Python's headers on CUDA), a warning, and uncompiled from then on."""
    if not args.compile:
        return loss_and_gradient
    import torch._inductor.config

    # on CUDA, compiled code would draw random numbers (dropout masks) from a generator of its own; this
    # keeps torch's, as on the CPU, so that a seed gives the same results with and without --compile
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
    """Raise Diverged if the loss or the gradient norm of a minibatch was non-finite, naming the first one.
    Checked once per update, not per minibatch, where it would make the CPU wait for the GPU."""
    finite = torch.isfinite(torch.stack([torch.stack(losses), torch.stack(grad_norms)]))
    if not finite.all():
        first = int((~finite.all(0)).nonzero()[0])
        raise Diverged(f"non-finite {'loss' if not finite[0, first] else 'gradient norm'} at iteration {iteration}")


if __name__ == "__main__":
    try:
        sys.exit(main(parse_args()))
    except (UsageError, Diverged) as e:
        print(f"{SCRIPT}.py: error: {e}", file=sys.stderr)
        sys.exit(2 if isinstance(e, UsageError) else 3)
    except KeyboardInterrupt as e:  # a second signal (Run.on_signal says what is kept), or one during start-up
        print(f"{SCRIPT}.py: interrupted" + (f"; {e}" if str(e) else ""), file=sys.stderr)
        sys.exit(130)
