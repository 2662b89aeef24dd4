"""The optimised training iteration of each continuous script against a plain version of the same computation.

The plain version below is written the obvious way: per-step tensor writes, torch.distributions.Normal,
a CleanRL-style GAE loop, per-minibatch index gathers, torch's own spectral_norm parametrization, the
default (unfused) optimisers and gradient clipping, and each loss as CleanRL writes it. It consumes the
random number generator in the same order (at the start of the rollout: the actor's dropout masks of every
step, first layer then second; per rollout step: the action noise; then the critic's masks for the value
samples; per epoch: the permutation, then per minibatch the actor's and the critic's masks), so that both
compute one and the same iteration. The method's own choices are spelled out: the normalised weights of a
rollout come from one power iteration at its start; every forward pass of the update does one power
iteration. RMPG's two-phase update, which no other script shares, has a plain version of its own
(plain_rmpg_update): an AdamW per network instead of one with a parameter group each.
"""

import copy
import dataclasses
import os
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.nn.utils.parametrizations import spectral_norm

from tests.harness import load_script


class PlainAgent(torch.nn.Module):
    """The script's networks written with torch's own layers, weights copied from `agent`."""

    def __init__(self, agent, script):
        super().__init__()
        self.actor, self.critic = (
            torch.nn.ModuleList(plain_layers(net, script)) for net in (agent.actor_mean, agent.critic)
        )
        self.positions = {
            "actor": linear_positions(agent.actor_mean, script),
            "critic": linear_positions(agent.critic, script),
        }
        self.actor_logstd = torch.nn.Parameter(agent.actor_logstd.detach().clone())


def is_normalised(m, script):
    return hasattr(script, "SpectralNorm") and isinstance(m, script.SpectralNorm)


def linear_positions(net, script):
    return [i for i, m in enumerate(net) if isinstance(m, torch.nn.Linear) or is_normalised(m, script)]


def plain_layers(net, script):
    layers = []
    for m in net:
        if is_normalised(m, script):
            layer = spectral_norm(torch.nn.Linear(m.layer.in_features, m.layer.out_features))
            with torch.no_grad():
                layer.parametrizations.weight.original.copy_(m.layer.weight)
                layer.bias.copy_(m.layer.bias)
                layer.parametrizations.weight[0]._u.copy_(m.u)
                layer.parametrizations.weight[0]._v.copy_(m.v)
            layers.append(layer)
        elif isinstance(m, torch.nn.Linear):
            layers.append(copy.deepcopy(m))
    return layers


def plain_state(plain):
    """The plain agent's tensors under the names the script's Agent gives them."""
    state = {"actor_logstd": plain.actor_logstd}
    for name, key, layers in (("actor_mean", "actor", plain.actor), ("critic", "critic", plain.critic)):
        for position, layer in zip(plain.positions[key], layers):
            prefix = f"{name}.{position}"
            if hasattr(layer, "parametrizations"):
                estimate = layer.parametrizations.weight[0]
                state[f"{prefix}.layer.weight"] = layer.parametrizations.weight.original
                state[f"{prefix}.layer.bias"] = layer.bias
                state[f"{prefix}.u"], state[f"{prefix}.v"] = estimate._u, estimate._v
            else:
                state.update({f"{prefix}.weight": layer.weight, f"{prefix}.bias": layer.bias})
    return state


def plain_mlp_forward(x, layers, args, train, masks=None):
    """Hidden layers (activation, then one dropout mask for the whole batch) and a linear output; layers are
    (weight, bias) pairs; masks, if given, are the two 0/1 masks to use."""
    p = getattr(args, "dropout_rate", 0.0)
    for i, (weight, bias) in enumerate(layers):
        x = F.linear(x, weight, bias)
        if i < len(layers) - 1:
            x = torch.relu(x) if args.activation == "relu" else torch.tanh(x)
            if train and p > 0:
                mask = torch.empty(1, x.shape[-1]).bernoulli_(1 - p) if masks is None else masks[i]
                x = x * (mask / (1 - p))
    return x


def weights(layers):
    """(W / sigma, b) per layer; reading a spectrally normalised weight in train mode runs one power iteration."""
    return [(m.weight, m.bias) for m in layers]


def plain_gae(rewards, values, next_values, dones, gamma, lam):
    advantages = np.zeros_like(rewards)
    lastgaelam = 0.0
    for t in reversed(range(len(rewards))):
        nonterminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_values[t] - values[t]
        lastgaelam = delta + gamma * lam * nonterminal * lastgaelam
        advantages[t] = lastgaelam
    return advantages


def plain_losses(name, args, newlogprob, oldlogprob, entropy, newvalue, oldvalue, adv, ret):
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


def plain_iteration(name, script, agent, args, seed):
    """One iteration of a PlainAgent."""
    envs = gym.vector.SyncVectorEnv(
        [script.make_env(args.env_id, i, args) for i in range(args.num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    next_obs, _ = envs.reset(seed=seed)
    T, E = args.num_steps, args.num_envs
    p = getattr(args, "dropout_rate", 0.0)
    obs = torch.zeros((T, E, envs.single_observation_space.shape[0]))
    actions = torch.zeros((T, E, envs.single_action_space.shape[0]))
    logprobs = torch.zeros((T, E))
    rewards, dones = np.zeros((T, E)), np.zeros((T, E))
    agent.train()
    std = agent.actor_logstd.detach().exp()
    with torch.no_grad():
        actor_layers = weights(agent.actor)  # one power iteration per layer for the whole rollout
        # the actor's masks of every step, layer by layer, drawn at the start of the rollout
        masks = [torch.empty(T, args.width).bernoulli_(1 - p) for _ in range(2)] if p > 0 else None
        for t in range(T):
            obs[t] = torch.tensor(next_obs, dtype=torch.float32)
            step_masks = [m[t] for m in masks] if masks else None
            mean = plain_mlp_forward(obs[t], actor_layers, args, train=True, masks=step_masks)
            dist = torch.distributions.Normal(mean, std)
            action = mean + std * torch.randn_like(mean)
            actions[t], logprobs[t] = action, dist.log_prob(action).sum(-1)
            next_obs, reward, term, trunc, _ = envs.step(action.numpy())
            rewards[t], dones[t] = reward, np.logical_or(term, trunc)
        critic_layers = weights(agent.critic)
        all_obs = torch.cat([obs.reshape(T * E, -1), torch.tensor(next_obs, dtype=torch.float32)])
        v = plain_mlp_forward(all_obs, critic_layers, args, train=True).squeeze(-1).numpy()
    envs.close()
    values = v[: T * E].reshape(T, E)
    next_values = np.concatenate([values[1:], v[None, T * E :]]) * (1.0 - dones)
    advantages = plain_gae(rewards, values, next_values, dones, args.gamma, args.gae_lambda)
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
    losses = []
    for _ in range(args.update_epochs):
        perm = torch.randperm(T * E)
        for start in range(0, T * E, minibatch_size):
            mb = perm[start : start + minibatch_size]
            mean = plain_mlp_forward(b_obs[mb], weights(agent.actor), args, train=True)
            dist = torch.distributions.Normal(mean, agent.actor_logstd.exp())
            newlogprob = dist.log_prob(b_actions[mb]).sum(-1)
            entropy = dist.entropy().sum(-1)
            newvalue = plain_mlp_forward(b_obs[mb], weights(agent.critic), args, train=True).squeeze(-1)
            pg_loss, v_loss, loss = plain_losses(
                name, args, newlogprob, b_logprobs[mb], entropy, newvalue, b_values[mb], b_adv[mb], b_ret[mb]
            )
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            optimizer.step()
            losses.append((pg_loss.item(), v_loss.item()))
    with torch.no_grad():
        logratio = newlogprob - b_logprobs[mb]
        approx_kl = ((logratio.exp() - 1) - logratio).mean().item()
    return {
        "obs": b_obs,
        "logprobs": b_logprobs,
        "advantages": advantages,
        "losses": losses[-1],
        "approx_kl": approx_kl,
    }


def optimised_iteration(script, agent, args, seed):
    envs = script.make_envs(args, args.num_envs)
    next_obs, _ = envs.reset(seed=seed)
    optimizer = script.make_optimizer(agent, args)
    cpu = torch.device("cpu")
    batch, _ = script.rollout_and_advantages(agent, envs, next_obs, args, cpu, lambda *episode: None)
    stats = script.update(agent, optimizer, batch, args, 1, script.compile_loss(args, cpu))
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
    ("vsop_continuous", 2, False, {}),
    ("vsppo_continuous", 1, True, {}),
    ("vsppo_continuous", 2, False, {"norm_adv": True, "clip_vloss": True}),
    ("ppo_continuous", 1, True, {}),
    ("ppo_continuous", 2, False, {"norm_adv": False, "clip_vloss": False}),
    ("a3c_continuous", 1, True, {}),
    ("a3c_continuous", 2, False, {"ent_coef": 0.01}),
]


@pytest.mark.parametrize("name, num_envs, compile, overrides", CASES)
def test_optimised_iteration_equals_plain_iteration(name, num_envs, compile, overrides):
    if compile and shutil.which(os.environ.get("CXX", "g++")) is None:
        pytest.skip("torch.compile on the CPU needs a C++ compiler")
    script = load_script(name)
    args = dataclasses.replace(
        script.Args(progress=False, cuda=False),
        env_id="Hopper-v4",
        num_envs=num_envs,
        num_steps=128,
        num_minibatches=4,
        update_epochs=2,
        compile=compile,
        **overrides,
    )
    torch.manual_seed(3)
    agent = script.Agent(11, 3, args)
    plain_agent = PlainAgent(agent, script)
    initial = copy.deepcopy(agent.state_dict())

    torch.manual_seed(11)
    fast = optimised_iteration(script, agent, args, seed=5)
    torch.manual_seed(11)
    plain = plain_iteration(name, script, plain_agent, args, seed=5)

    assert torch.allclose(fast["obs"], plain["obs"], atol=1e-5)  # the same actions were taken, step by step
    assert torch.allclose(fast["logprobs"], plain["logprobs"], atol=1e-5)
    assert np.allclose(fast["advantages"], plain["advantages"], atol=1e-5)
    assert fast["losses"] == pytest.approx(plain["losses"], rel=1e-4, abs=1e-6)
    assert fast["approx_kl"] == pytest.approx(plain["approx_kl"], rel=1e-3, abs=1e-7)
    fast_state, plain_tensors = agent.state_dict(), plain_state(plain_agent)
    assert fast_state.keys() == plain_tensors.keys()
    for key in fast_state:  # weights, biases, log-std and the power-iteration vectors u, v
        assert torch.allclose(fast_state[key], plain_tensors[key].detach(), rtol=1e-4, atol=1e-6), key
    assert all(not torch.allclose(initial[n], fast_state[n]) for n in fast_state if n.endswith("weight"))  # it learned


def plain_rmpg_update(agent, batch, args, low, high):
    """rmpg_continuous.py's update written the obvious way: an AdamW per network, index gathers,
    torch.distributions.Normal, per-network gradient clipping; the same order of random numbers (per critic
    epoch the permutation; then the uniform actions, the policy's actions for V(s) one sample at a time; per
    actor epoch the permutation)."""
    decay = (1 - args.dropout_rate) / (2 * args.num_weight_decay)
    critic_params = list(agent.critic.parameters())
    actor_params = [*agent.actor_mean.parameters(), agent.actor_logstd]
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
            q = agent.critic(torch.cat([obs[mb], actions[mb]], 1)).squeeze(-1)
            loss = args.vf_coef * 0.5 * ((q - returns[mb]) ** 2).mean()
            critic_optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(critic_params, args.max_grad_norm)
            critic_optimizer.step()
    with torch.no_grad():
        uniform = (low + (high - low) * torch.rand(k, low.shape[0])).expand(n, -1, -1)
        mean, std = agent.actor_mean(obs), agent.actor_logstd.exp()
        value = torch.zeros(n)
        for _ in range(k):
            value += agent.critic(torch.cat([obs, mean + std * torch.randn_like(mean)], 1)).squeeze(-1) / k
        q = torch.stack([agent.critic(torch.cat([obs, uniform[:, i]], 1)).squeeze(-1) for i in range(k)], 1)
        advantages = q - value[:, None]
    volume = torch.prod(high - low)
    for _ in range(args.update_epochs):
        perm = torch.randperm(n)
        for start in range(0, n, minibatch_size):
            mb = perm[start : start + minibatch_size]
            dist = torch.distributions.Normal(agent.actor_mean(obs[mb]).unsqueeze(1), agent.actor_logstd.exp())
            density = dist.log_prob(uniform[mb]).sum(-1).exp()
            pg_loss = -volume * (F.relu(advantages[mb]) * density).mean()
            loss = pg_loss - args.ent_coef * dist.entropy().sum(-1).mean()
            actor_optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(actor_params, args.max_grad_norm)
            actor_optimizer.step()
    return pg_loss.item()


def test_rmpg_update_equals_plain_update():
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
    plain_agent, initial = copy.deepcopy(agent), copy.deepcopy(agent.state_dict())

    torch.manual_seed(11)
    optimizer = script.make_optimizer(agent, args)
    stats = script.update(agent, optimizer, batch, args, 1, script.compile_loss(args, torch.device("cpu")))
    torch.manual_seed(11)
    low, high = (torch.as_tensor(b, dtype=torch.float32) for b in script.action_box("Hopper-v4"))
    pg_loss = plain_rmpg_update(plain_agent, batch, args, low, high)

    assert stats["policy_loss"].item() == pytest.approx(pg_loss, rel=1e-4, abs=1e-7)
    fast, plain = agent.state_dict(), plain_agent.state_dict()
    for key in fast:
        assert torch.allclose(fast[key], plain[key], rtol=1e-4, atol=1e-6), key
    assert all(not torch.allclose(initial[n], fast[n]) for n in fast if n.endswith("weight"))  # both networks learned
