"""The optimised training iteration of vsop_continuous.py against a plain version of the same computation.

The plain version below is written the obvious way: per-step tensor writes, torch.distributions.Normal,
a CleanRL-style GAE loop, per-minibatch index gathers, the default (unfused) AdamW and gradient clipping.
It consumes the random number generator in the same order (at the start of the rollout: the actor's dropout
masks of every step, first layer then second; per rollout step: the action noise; then the critic's masks
for the value samples; per epoch: the permutation, then per minibatch the actor's and the critic's masks),
so that both compute one and the same iteration.
The method's own choices are spelled out: the normalised weights of a rollout come from one power
iteration at its start; every forward pass of the update does one power iteration.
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

vsop = load_script("vsop_continuous")


class PlainAgent(torch.nn.Module):
    """The same networks written with torch's own spectral_norm parametrization, weights copied from `agent`."""

    def __init__(self, agent):
        super().__init__()
        self.actor, self.critic = (torch.nn.ModuleList(plain_layers(net)) for net in (agent.actor_mean, agent.critic))
        self.actor_logstd = torch.nn.Parameter(agent.actor_logstd.detach().clone())


def plain_layers(net):
    layers = []
    for m in net:
        if isinstance(m, vsop.SpectralNorm):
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
    for name, layers in (("actor_mean", plain.actor), ("critic", plain.critic)):
        for i, layer in enumerate(layers):
            prefix = f"{name}.{3 * i}"
            if i < len(layers) - 1:
                estimate = layer.parametrizations.weight[0]
                state.update(
                    {
                        f"{prefix}.layer.weight": layer.parametrizations.weight.original,
                        f"{prefix}.layer.bias": layer.bias,
                        f"{prefix}.u": estimate._u,
                        f"{prefix}.v": estimate._v,
                    }
                )
            else:
                state.update({f"{prefix}.weight": layer.weight, f"{prefix}.bias": layer.bias})
    return state


def plain_mlp_forward(x, layers, dropout_rate, train, masks=None):
    """Two hidden layers (activation, then one dropout mask for the whole batch) and a linear output;
    layers are (weight, bias) pairs; masks, if given, are the two 0/1 masks to use."""
    for i, (weight, bias) in enumerate(layers):
        x = F.linear(x, weight, bias)
        if i < len(layers) - 1:
            x = torch.relu(x)
            if train and dropout_rate > 0:
                mask = torch.empty(1, x.shape[-1]).bernoulli_(1 - dropout_rate) if masks is None else masks[i]
                x = x * (mask / (1 - dropout_rate))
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


def plain_iteration(agent, args, seed):
    """One iteration of a PlainAgent."""
    envs = gym.vector.SyncVectorEnv(
        [vsop.make_env(args.env_id, i, args) for i in range(args.num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    next_obs, _ = envs.reset(seed=seed)
    T, E = args.num_steps, args.num_envs
    obs = torch.zeros((T, E, envs.single_observation_space.shape[0]))
    actions = torch.zeros((T, E, envs.single_action_space.shape[0]))
    logprobs = torch.zeros((T, E))
    rewards, dones = np.zeros((T, E)), np.zeros((T, E))
    agent.train()
    std = agent.actor_logstd.detach().exp()
    with torch.no_grad():
        actor_layers = weights(agent.actor)  # one power iteration per layer for the whole rollout
        # the actor's masks of every step, layer by layer, drawn at the start of the rollout
        masks = [torch.empty(T, args.width).bernoulli_(1 - args.dropout_rate) for _ in range(2)]
        for t in range(T):
            obs[t] = torch.tensor(next_obs, dtype=torch.float32)
            mean = plain_mlp_forward(obs[t], actor_layers, args.dropout_rate, train=True, masks=[m[t] for m in masks])
            dist = torch.distributions.Normal(mean, std)
            action = mean + std * torch.randn_like(mean)
            actions[t], logprobs[t] = action, dist.log_prob(action).sum(-1)
            next_obs, reward, term, trunc, _ = envs.step(action.numpy())
            rewards[t], dones[t] = reward, np.logical_or(term, trunc)
        critic_layers = weights(agent.critic)
        all_obs = torch.cat([obs.reshape(T * E, -1), torch.tensor(next_obs, dtype=torch.float32)])
        v = plain_mlp_forward(all_obs, critic_layers, args.dropout_rate, train=True).squeeze(-1).numpy()
    envs.close()
    values = v[: T * E].reshape(T, E)
    next_values = np.concatenate([values[1:], v[None, T * E :]]) * (1.0 - dones)
    advantages = plain_gae(rewards, values, next_values, dones, args.gamma, args.gae_lambda)
    returns = advantages + values

    optimizer = torch.optim.AdamW(
        agent.parameters(),
        lr=args.learning_rate,
        eps=args.adam_eps,
        weight_decay=(1 - args.dropout_rate) / (2 * args.num_weight_decay),
    )
    b_obs, b_actions = obs.reshape(T * E, -1), actions.reshape(T * E, -1)
    b_logprobs = logprobs.reshape(-1)
    b_adv = torch.tensor(advantages, dtype=torch.float32).reshape(-1)
    b_ret = torch.tensor(returns, dtype=torch.float32).reshape(-1)
    minibatch_size = T * E // args.num_minibatches
    losses = []
    for _ in range(args.update_epochs):
        perm = torch.randperm(T * E)
        for start in range(0, T * E, minibatch_size):
            mb = perm[start : start + minibatch_size]
            mean = plain_mlp_forward(b_obs[mb], weights(agent.actor), args.dropout_rate, train=True)
            dist = torch.distributions.Normal(mean, agent.actor_logstd.exp())
            newlogprob = dist.log_prob(b_actions[mb]).sum(-1)
            entropy = dist.entropy().sum(-1)
            newvalue = plain_mlp_forward(b_obs[mb], weights(agent.critic), args.dropout_rate, train=True).squeeze(-1)
            pg_loss = -(F.relu(b_adv[mb]) * newlogprob).mean()
            v_loss = 0.5 * ((newvalue - b_ret[mb]) ** 2).mean()
            loss = pg_loss - args.ent_coef * entropy.mean() + args.vf_coef * v_loss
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


def optimised_iteration(agent, args, seed):
    envs = vsop.make_envs(args, args.num_envs)
    next_obs, _ = envs.reset(seed=seed)
    optimizer = vsop.make_optimizer(agent, args)
    cpu = torch.device("cpu")
    batch, _ = vsop.rollout_and_advantages(agent, envs, next_obs, args, cpu, lambda *episode: None)
    stats = vsop.update(agent, optimizer, batch, args, 1, vsop.compile_loss(args, cpu))
    envs.close()
    return {
        "obs": batch.obs.reshape(-1, batch.obs.shape[-1]),
        "logprobs": batch.logprobs.reshape(-1),
        "advantages": batch.advantages,
        "losses": (stats["policy_loss"].item(), stats["value_loss"].item()),
        "approx_kl": stats["approx_kl"].item(),
    }


@pytest.mark.parametrize("num_envs, compile", [(1, True), (1, False), (2, False)])
def test_optimised_iteration_equals_plain_iteration(num_envs, compile):
    if compile and shutil.which(os.environ.get("CXX", "g++")) is None:
        pytest.skip("torch.compile on the CPU needs a C++ compiler")
    args = dataclasses.replace(
        vsop.Args(progress=False, cuda=False),
        env_id="Hopper-v4",
        num_envs=num_envs,
        num_steps=128,
        num_minibatches=4,
        update_epochs=2,
        compile=compile,
    )
    torch.manual_seed(3)
    agent = vsop.Agent(11, 3, args)
    plain_agent = PlainAgent(agent)
    initial = copy.deepcopy(agent.state_dict())

    torch.manual_seed(11)
    fast = optimised_iteration(agent, args, seed=5)
    torch.manual_seed(11)
    plain = plain_iteration(plain_agent, args, seed=5)

    assert torch.allclose(fast["obs"], plain["obs"], atol=1e-5)  # the same actions were taken, step by step
    assert torch.allclose(fast["logprobs"], plain["logprobs"], atol=1e-5)
    assert np.allclose(fast["advantages"], plain["advantages"], atol=1e-5)
    assert fast["losses"] == pytest.approx(plain["losses"], rel=1e-4, abs=1e-6)
    assert fast["approx_kl"] == pytest.approx(plain["approx_kl"], rel=1e-3, abs=1e-7)
    fast_state, plain_tensors = agent.state_dict(), plain_state(plain_agent)
    assert fast_state.keys() == plain_tensors.keys()
    for name in fast_state:  # weights, biases, log-std and the power-iteration vectors u, v
        assert torch.allclose(fast_state[name], plain_tensors[name].detach(), rtol=1e-4, atol=1e-6), name
    assert all(not torch.allclose(initial[n], fast_state[n]) for n in fast_state if n.endswith("weight"))  # it learned
