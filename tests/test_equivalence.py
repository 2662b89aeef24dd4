"""One training iteration of each continuous script against a reference that shares nothing with it but torch.

The reference below builds its own networks from the arguments alone (torch.nn.Linear, spectral normalisation
by torch.nn.utils.parametrizations.spectral_norm on the hidden layers, torch.distributions.Normal), copies the
script's initial weights into them by the names of its checkpoints (so a script whose network has another
structure fails the copy, or the comparison), and trains them the obvious way: per-step tensor writes, a
CleanRL-style GAE loop, per-minibatch index gathers, each loss as CleanRL writes it, torch's own (unfused)
optimisers and gradient clipping. It consumes the random number generator in the same order as the scripts
(at the start of the rollout: the actor's dropout masks of every step, first layer then second; per rollout
step: the action noise; then the critic's masks for the values; per epoch: the permutation, then per
minibatch the actor's and the critic's masks), so that both compute one and the same iteration. The method's
own choices are spelled out: the normalised weights of a rollout come from one power iteration at its start;
every forward pass of the update does one power iteration.

The iterations are long enough to test what a short one cannot: PPO's probability ratio leaves
[1 - eps, 1 + eps], so the clamp acts (the test asserts it does), and one case has a weight decay strong
enough that a wrong coefficient moves the weights by more than the tolerance. RMPG's two-phase update has a
reference of its own (reference_rmpg_update): an AdamW per network instead of one with a parameter group each.
"""

import copy
import dataclasses
import math
import os
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.nn.utils.parametrizations import spectral_norm

from tests.harness import load_script


class ReferenceMLP(torch.nn.Module):
    """Two hidden layers of `width` (spectrally normalised if asked), each followed by the activation and, in
    training mode with p > 0, a dropout mask shared by the batch; a linear output layer."""

    def __init__(self, in_dim, out_dim, args):
        super().__init__()
        self.normalised = getattr(args, "spectral_norm", False)
        hidden = [torch.nn.Linear(in_dim, args.width), torch.nn.Linear(args.width, args.width)]
        self.hidden = torch.nn.ModuleList(spectral_norm(h) if self.normalised else h for h in hidden)
        self.out = torch.nn.Linear(args.width, out_dim)

    def layers(self):
        return [*self.hidden, self.out]

    def weights(self):
        """(W / sigma, b) per layer; reading a spectrally normalised weight in train mode runs one power iteration."""
        return [(m.weight, m.bias) for m in self.layers()]


def reference_forward(x, weights, args, train, masks=None):
    """The MLP on (weight, bias) pairs; masks, if given, are the two 0/1 masks to use."""
    p = getattr(args, "dropout_rate", 0.0)
    for i, (weight, bias) in enumerate(weights):
        x = F.linear(x, weight, bias)
        if i < len(weights) - 1:
            x = torch.relu(x) if args.activation == "relu" else torch.tanh(x)
            if train and p > 0:
                mask = torch.empty(1, x.shape[-1]).bernoulli_(1 - p) if masks is None else masks[i]
                x = x * (mask / (1 - p))
    return x


def checkpoint_names(net, args):
    """The names a script's checkpoint gives the layers of `net` (its nn.Sequential): index 0 and the index after
    each hidden layer's activation (and dropout, for the scripts that have it)."""
    stride = 3 if hasattr(args, "dropout_rate") else 2
    return [f"{net}.{i * stride}" for i in range(3)]


def reference_tensors(ref, net, args):
    """{checkpoint name: tensor} of one ReferenceMLP."""
    state = {}
    for i, (name, layer) in enumerate(zip(checkpoint_names(net, args), ref.layers())):
        if i < 2 and ref.normalised:
            estimate = layer.parametrizations.weight[0]
            state[f"{name}.layer.weight"] = layer.parametrizations.weight.original
            state[f"{name}.layer.bias"] = layer.bias
            state[f"{name}.u"], state[f"{name}.v"] = estimate._u, estimate._v
        else:
            state[f"{name}.weight"], state[f"{name}.bias"] = layer.weight, layer.bias
    return state


class ReferenceAgent(torch.nn.Module):
    def __init__(self, obs_dim, act_dim, args, critic_in=None):
        super().__init__()
        self.actor = ReferenceMLP(obs_dim, act_dim, args)
        self.critic = ReferenceMLP(obs_dim if critic_in is None else critic_in, 1, args)
        self.actor_logstd = torch.nn.Parameter(torch.zeros(1, act_dim))
        self.args = args

    def tensors(self):
        """Every tensor of the agent under the name the script's checkpoint gives it."""
        return {
            "actor_logstd": self.actor_logstd,
            **reference_tensors(self.actor, "actor_mean", self.args),
            **reference_tensors(self.critic, "critic", self.args),
        }

    def load_script_state(self, state):
        tensors = self.tensors()
        assert tensors.keys() == state.keys()  # the same layers, normalised where the reference's are
        with torch.no_grad():
            for name, tensor in tensors.items():
                tensor.copy_(state[name])


def reference_gae(rewards, values, next_values, dones, gamma, lam):
    advantages = np.zeros_like(rewards)
    lastgaelam = 0.0
    for t in reversed(range(len(rewards))):
        nonterminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_values[t] - values[t]
        lastgaelam = delta + gamma * lam * nonterminal * lastgaelam
        advantages[t] = lastgaelam
    return advantages


def reference_losses(name, args, newlogprob, oldlogprob, entropy, newvalue, oldvalue, adv, ret):
    """The policy and value losses of the algorithm, CleanRL style."""
    if name == "vsop_continuous":
        pg_loss = -(F.relu(adv) * newlogprob).mean()
        v_loss = 0.5 * ((newvalue - ret) ** 2).mean()
    elif name == "a3c_continuous":  # the plain advantage
        pg_loss = -(adv * newlogprob).mean()
        v_loss = 0.5 * ((newvalue - ret) ** 2).mean()
    else:  # PPO's clipped surrogate and value losses
        ratio = (newlogprob - oldlogprob).exp()
        if args.norm_adv:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg_loss = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)).mean()
        if args.clip_vloss:
            v_clipped = oldvalue + torch.clamp(newvalue - oldvalue, -args.clip_coef, args.clip_coef)
            v_loss = 0.5 * torch.max((newvalue - ret) ** 2, (v_clipped - ret) ** 2).mean()
        else:
            v_loss = 0.5 * ((newvalue - ret) ** 2).mean()
    return pg_loss, v_loss, pg_loss - args.ent_coef * entropy.mean() + args.vf_coef * v_loss


def reference_envs(args, seed):
    """Gymnasium's own wrappers, in the order the README lists them."""

    def make(i):
        env = gym.wrappers.RecordEpisodeStatistics(gym.make(args.env_id))
        env = gym.wrappers.ClipAction(env)
        env = gym.wrappers.NormalizeObservation(env)
        env = gym.wrappers.TransformObservation(env, lambda o: np.clip(o, -10, 10), env.observation_space)
        env = gym.wrappers.NormalizeReward(env, gamma=args.gamma)
        return gym.wrappers.TransformReward(env, lambda r: np.clip(r, -10, 10))

    envs = gym.vector.SyncVectorEnv(
        [lambda i=i: make(i) for i in range(args.num_envs)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )
    return envs, envs.reset(seed=seed)[0]


def reference_iteration(name, agent, args, seed):
    """One iteration of a ReferenceAgent."""
    envs, next_obs = reference_envs(args, seed)
    T, E = args.num_steps, args.num_envs
    p = getattr(args, "dropout_rate", 0.0)
    obs = torch.zeros((T, E, envs.single_observation_space.shape[0]))
    actions = torch.zeros((T, E, envs.single_action_space.shape[0]))
    logprobs = torch.zeros((T, E))
    rewards, dones = np.zeros((T, E)), np.zeros((T, E))
    agent.train()
    std = agent.actor_logstd.detach().exp()
    with torch.no_grad():
        actor_weights = agent.actor.weights()  # one power iteration per layer for the whole rollout
        # the actor's masks of every step, layer by layer, drawn at the start of the rollout
        masks = [torch.empty(T, args.width).bernoulli_(1 - p) for _ in range(2)] if p > 0 else None
        for t in range(T):
            obs[t] = torch.tensor(next_obs, dtype=torch.float32)
            step_masks = [m[t] for m in masks] if masks else None
            mean = reference_forward(obs[t], actor_weights, args, train=True, masks=step_masks)
            dist = torch.distributions.Normal(mean, std)
            action = mean + std * torch.randn_like(mean)
            actions[t], logprobs[t] = action, dist.log_prob(action).sum(-1)
            next_obs, reward, term, trunc, _ = envs.step(action.numpy())
            rewards[t], dones[t] = reward, np.logical_or(term, trunc)
        critic_weights = agent.critic.weights()
        all_obs = torch.cat([obs.reshape(T * E, -1), torch.tensor(next_obs, dtype=torch.float32)])
        v = reference_forward(all_obs, critic_weights, args, train=True).squeeze(-1).numpy()
    envs.close()
    values = v[: T * E].reshape(T, E)
    next_values = np.concatenate([values[1:], v[None, T * E :]]) * (1.0 - dones)
    advantages = reference_gae(rewards, values, next_values, dones, args.gamma, args.gae_lambda)
    returns = advantages + values

    if hasattr(args, "num_weight_decay"):
        decay = (1 - args.dropout_rate) / (2 * args.num_weight_decay)
        optimizer = torch.optim.AdamW(agent.parameters(), lr=args.learning_rate, eps=args.adam_eps, weight_decay=decay)
    elif name == "a3c_continuous":
        optimizer = torch.optim.RMSprop(agent.parameters(), lr=args.learning_rate, eps=args.adam_eps, alpha=0.99)
    else:
        optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=args.adam_eps)
    b_obs, b_actions = obs.reshape(T * E, -1), actions.reshape(T * E, -1)
    b_logprobs = logprobs.reshape(-1)
    b_adv = torch.tensor(advantages, dtype=torch.float32).reshape(-1)
    b_ret = torch.tensor(returns, dtype=torch.float32).reshape(-1)
    b_values = torch.tensor(values, dtype=torch.float32).reshape(-1)
    minibatch_size = T * E // args.num_minibatches
    losses, largest_ratio_change = [], 0.0
    for _ in range(args.update_epochs):
        perm = torch.randperm(T * E)
        for start in range(0, T * E, minibatch_size):
            mb = perm[start : start + minibatch_size]
            mean = reference_forward(b_obs[mb], agent.actor.weights(), args, train=True)
            dist = torch.distributions.Normal(mean, agent.actor_logstd.exp())
            newlogprob = dist.log_prob(b_actions[mb]).sum(-1)
            entropy = dist.entropy().sum(-1)
            newvalue = reference_forward(b_obs[mb], agent.critic.weights(), args, train=True).squeeze(-1)
            pg_loss, v_loss, loss = reference_losses(
                name, args, newlogprob, b_logprobs[mb], entropy, newvalue, b_values[mb], b_adv[mb], b_ret[mb]
            )
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            optimizer.step()
            losses.append((pg_loss.item(), v_loss.item()))
            ratio_change = ((newlogprob - b_logprobs[mb]).exp() - 1).abs().max().item()
            largest_ratio_change = max(largest_ratio_change, ratio_change)
    with torch.no_grad():
        logratio = newlogprob - b_logprobs[mb]
        approx_kl = ((logratio.exp() - 1) - logratio).mean().item()
    return {
        "obs": b_obs,
        "logprobs": b_logprobs,
        "advantages": advantages,
        "losses": losses[-1],
        "approx_kl": approx_kl,
        "largest_ratio_change": largest_ratio_change,
    }


def script_iteration(script, agent, args, seed):
    envs = script.make_envs(args, args.num_envs)
    next_obs, _ = envs.reset(seed=seed)
    optimizer = script.make_optimizer(agent, args)
    cpu = torch.device("cpu")
    batch, _ = script.rollout_and_advantages(agent, envs, next_obs, args, cpu, lambda *episode: None)
    stats = script.update(agent, optimizer, batch, args, 1, script.compile_gradient(args))
    envs.close()
    return {
        "obs": batch.obs.reshape(-1, batch.obs.shape[-1]),
        "logprobs": batch.logprobs.reshape(-1),
        "advantages": batch.advantages,
        "losses": (stats["policy_loss"].item(), stats["value_loss"].item()),
        "approx_kl": stats["approx_kl"].item(),
    }


CASES = [
    ("vsop_continuous", 1, True, {}),
    # a weight decay of (1 - p) / (2 * 4) ~ 0.12: a coefficient off by a factor moves the weights visibly
    ("vsop_continuous", 2, False, {"num_weight_decay": 4.0}),
    ("vsppo_continuous", 1, True, {}),
    ("vsppo_continuous", 2, False, {"norm_adv": True, "clip_vloss": True}),
    ("ppo_continuous", 1, True, {}),
    ("ppo_continuous", 2, False, {"norm_adv": False, "clip_vloss": False}),
    ("a3c_continuous", 1, True, {}),
    ("a3c_continuous", 2, False, {"ent_coef": 0.01}),
]


def needs_compiler(compile):
    if compile and shutil.which(os.environ.get("CXX", "g++")) is None:
        pytest.skip("torch.compile on the CPU needs a C++ compiler")


@pytest.mark.parametrize("name, num_envs, compile, overrides", CASES)
def test_script_iteration_equals_reference_iteration(name, num_envs, compile, overrides):
    needs_compiler(compile)
    script = load_script(name)
    args = dataclasses.replace(
        script.Args(progress=False, cuda=False),
        env_id="Hopper-v4",
        num_envs=num_envs,
        num_steps=128,
        num_minibatches=4,
        update_epochs=5,
        learning_rate=1e-3,
        adam_eps=1e-5,  # at 1e-8, Adam turns float noise in a near-zero gradient into whole steps of lr
        compile=compile,
        **overrides,
    )
    torch.manual_seed(3)
    agent = script.Agent(11, 3, args)
    reference = ReferenceAgent(11, 3, args)
    reference.load_script_state(agent.state_dict())
    initial = copy.deepcopy(agent.state_dict())

    torch.manual_seed(11)
    fast = script_iteration(script, agent, args, seed=5)
    torch.manual_seed(11)
    plain = reference_iteration(name, reference, args, seed=5)

    assert torch.allclose(fast["obs"], plain["obs"], atol=1e-5)  # the same actions were taken, step by step
    assert torch.allclose(fast["logprobs"], plain["logprobs"], atol=1e-5)
    assert np.allclose(fast["advantages"], plain["advantages"], atol=1e-5)
    assert fast["losses"] == pytest.approx(plain["losses"], rel=1e-3, abs=1e-6)
    assert fast["approx_kl"] == pytest.approx(plain["approx_kl"], rel=1e-3, abs=1e-7)
    fast_state, plain_tensors = agent.state_dict(), reference.tensors()
    for key in fast_state:  # weights, biases, log-std and the power-iteration vectors u, v
        assert torch.allclose(fast_state[key], plain_tensors[key].detach(), rtol=1e-4, atol=1e-5), key
    assert all(not torch.allclose(initial[n], fast_state[n]) for n in fast_state if n.endswith("weight"))  # it learned
    if hasattr(args, "clip_coef"):  # the epochs went far enough for the clamp to act
        assert plain["largest_ratio_change"] > args.clip_coef


@pytest.mark.parametrize("name", ["vsop_continuous", "vsppo_continuous", "rmpg_continuous", "vsop_procgen"])
def test_weight_decay_shrinks_each_parameter_by_lr_times_the_dropout_prior(name):
    # with zero gradients AdamW's step is the decoupled decay alone: p <- p * (1 - lr * (1 - p_drop) / (2 N))
    script = load_script(name)
    args = dataclasses.replace(script.Args(progress=False, cuda=False), num_weight_decay=512.0, learning_rate=0.1)
    agent = script.Agent(15, args) if name.endswith("procgen") else script.Agent(3, 2, args)
    optimizer = script.make_optimizer(agent, args)
    before = [p.detach().clone() for p in agent.parameters()]
    for p in agent.parameters():
        p.grad = torch.zeros_like(p)
    optimizer.step()
    factor = 1 - args.learning_rate * (1 - args.dropout_rate) / (2 * args.num_weight_decay)
    for old, p in zip(before, agent.parameters()):
        assert torch.allclose(p.detach(), old * factor, rtol=1e-6, atol=1e-9)


def reference_rmpg_update(agent, batch, args, low, high):
    """rmpg_continuous.py's update written the obvious way: an AdamW per network, index gathers,
    torch.distributions.Normal, per-network gradient clipping; the same order of random numbers (per critic
    epoch the permutation; then the uniform actions, one set for every state, and the policy's actions for V(s)
    one sample at a time; per actor epoch the permutation). Each network's normalised weights are read once per
    minibatch (one power iteration), once for the weights of the actor's loss, and once for the closing KL."""
    decay = (1 - args.dropout_rate) / (2 * args.num_weight_decay)
    critic_params = list(agent.critic.parameters())
    actor_params = [*agent.actor.parameters(), agent.actor_logstd]
    critic_optimizer = torch.optim.AdamW(critic_params, lr=args.learning_rate, eps=args.adam_eps, weight_decay=decay)
    actor_optimizer = torch.optim.AdamW(actor_params, lr=args.learning_rate, eps=args.adam_eps, weight_decay=decay)
    obs, actions = batch.obs.reshape(-1, batch.obs.shape[-1]), batch.actions.reshape(-1, batch.actions.shape[-1])
    returns = torch.tensor(batch.returns.reshape(-1), dtype=torch.float32)
    n, k = obs.shape[0], args.mc_samples
    minibatch_size = n // args.num_minibatches
    agent.train()
    for _ in range(args.update_epochs):
        perm = torch.randperm(n)
        for start in range(0, n, minibatch_size):
            mb = perm[start : start + minibatch_size]
            q = reference_forward(torch.cat([obs[mb], actions[mb]], 1), agent.critic.weights(), args, True)
            loss = args.vf_coef * 0.5 * ((q.squeeze(-1) - returns[mb]) ** 2).mean()
            critic_optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(critic_params, args.max_grad_norm)
            critic_optimizer.step()
    with torch.no_grad():
        actor_weights, critic_weights = agent.actor.weights(), agent.critic.weights()
        uniform = low + (high - low) * torch.rand(k, low.shape[0])
        mean = reference_forward(obs, actor_weights, args, True)
        std = agent.actor_logstd.exp()
        value = torch.zeros(n)
        for _ in range(k):
            sample = mean + std * torch.randn_like(mean)
            value += reference_forward(torch.cat([obs, sample], 1), critic_weights, args, True).squeeze(-1) / k
        q = torch.stack(
            [reference_forward(torch.cat([obs, a.expand(n, -1)], 1), critic_weights, args, True) for a in uniform], 1
        ).squeeze(-1)
        advantages = q - value[:, None]
    volume = torch.prod(high - low)
    for _ in range(args.update_epochs):
        perm = torch.randperm(n)
        for start in range(0, n, minibatch_size):
            mb = perm[start : start + minibatch_size]
            mean = reference_forward(obs[mb], agent.actor.weights(), args, True)
            dist = torch.distributions.Normal(mean.unsqueeze(1), agent.actor_logstd.exp())
            density = dist.log_prob(uniform.expand(len(mb), -1, -1)).sum(-1).exp()
            pg_loss = -volume * (F.relu(advantages[mb]) * density).mean()
            loss = pg_loss - args.ent_coef * dist.entropy().sum(-1).mean()
            actor_optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(actor_params, args.max_grad_norm)
            actor_optimizer.step()
    with torch.no_grad():
        agent.actor.weights()  # the closing KL's actor pass
    return pg_loss.item()


def test_rmpg_update_equals_reference_update():
    # compiled where it can be, as it runs by default (its two parts are two graphs)
    compile = shutil.which(os.environ.get("CXX", "g++")) is not None
    script = load_script("rmpg_continuous")
    args = dataclasses.replace(
        script.Args(progress=False, cuda=False),
        env_id="Hopper-v4",
        num_steps=64,
        num_minibatches=4,
        update_epochs=2,
        mc_samples=16,
        value_samples=8,
        ent_coef=0.01,
        compile=compile,
    )
    torch.manual_seed(3)
    agent = script.Agent(11, 3, args)
    envs = script.make_envs(args, 1)
    next_obs, _ = envs.reset(seed=5)
    batch, _ = script.rollout_and_advantages(agent, envs, next_obs, args, torch.device("cpu"), lambda *episode: None)
    envs.close()
    reference = ReferenceAgent(11, 3, args, critic_in=14)
    reference.load_script_state(agent.state_dict())
    initial = copy.deepcopy(agent.state_dict())

    torch.manual_seed(11)
    optimizer = script.make_optimizer(agent, args)
    stats = script.update(agent, optimizer, batch, args, 1, script.compile_gradient(args))
    torch.manual_seed(11)
    low, high = (torch.as_tensor(b, dtype=torch.float32) for b in script.action_box("Hopper-v4"))
    pg_loss = reference_rmpg_update(reference, batch, args, low, high)

    assert stats["policy_loss"].item() == pytest.approx(pg_loss, rel=1e-4, abs=1e-7)
    fast, plain = agent.state_dict(), reference.tensors()
    for key in fast:
        assert torch.allclose(fast[key], plain[key].detach(), rtol=1e-4, atol=1e-6), key
    assert all(not torch.allclose(initial[n], fast[n]) for n in fast if n.endswith("weight"))  # both networks learned
    assert math.isfinite(pg_loss)
