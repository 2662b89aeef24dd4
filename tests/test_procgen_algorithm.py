"""The algorithms of vsop_procgen.py and ppo_procgen.py: their losses on hand-made batches, the mode of VSOP's
GAE values, and one full iteration (rollout, values, GAE, update) against a reference written the obvious way
with torch alone: its own functional IMPALA CNN on the script's initial weights (copied by the names of the
checkpoint), torch's spectral_norm parametrisation, torch.distributions.Categorical, a CleanRL-style GAE loop,
index gathers and torch.optim.Adam."""

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from tests.harness import load_script
from tests.procgen_fakes import FakeProcgen

vsop = load_script("vsop_procgen")
ppo = load_script("ppo_procgen")
SCRIPTS = {"vsop_procgen": vsop, "ppo_procgen": ppo}
torch.set_num_threads(1)


def ignore(*episode):
    pass


def make_args(script, **overrides):
    return dataclasses.replace(script.Args(progress=False, cuda=False), **overrides)


# ---------------------------------------------------------------- losses on hand-made batches


def vsop_batch():
    logprob = torch.tensor([-1.0, -2.0, -0.5, -1.5], requires_grad=True)
    entropy = torch.tensor([1.0, 2.0, 1.5, 0.5])
    value = torch.tensor([0.5, -1.0, 2.0, 0.0], requires_grad=True)
    advantages = torch.tensor([2.0, -1.0, 0.5, -3.0])
    returns = torch.tensor([1.0, 0.0, 1.0, 2.0])
    return logprob, entropy, value, advantages, returns


def test_vsop_loss_is_relu_weighted_log_likelihood_plus_value_and_entropy_terms():
    args = make_args(vsop, vf_coef=0.5, ent_coef=0.1)
    logprob, entropy, value, advantages, returns = vsop_batch()
    loss, pg, v, ent = vsop.vsop_loss(logprob, entropy, value, advantages, returns, args)
    # by hand: relu(A) = [2, 0, 0.5, 0]; (V - R)^2 = [0.25, 1, 1, 4]
    assert pg.item() == pytest.approx(-(2 * -1.0 + 0.5 * -0.5) / 4)
    assert v.item() == pytest.approx(0.5 * (0.25 + 1 + 1 + 4) / 4)
    assert ent.item() == pytest.approx(5.0 / 4)
    assert loss.item() == pytest.approx(pg.item() + 0.5 * v.item() - 0.1 * ent.item())
    loss.backward()
    # actions with negative advantage get no policy gradient, the others -relu(A) / n
    assert logprob.grad.tolist() == pytest.approx([-0.5, 0.0, -0.125, 0.0])
    assert value.grad.tolist() == pytest.approx([0.5 * (v_ - r) / 4 for v_, r in ((0.5, 1), (-1, 0), (2, 1), (0, 2))])


def test_vsop_loss_without_relu_is_the_plain_advantage():
    logprob, entropy, value, advantages, returns = vsop_batch()
    _, pg, *_ = vsop.vsop_loss(logprob, entropy, value, advantages, returns, make_args(vsop, relu_advantage=False))
    assert pg.item() == pytest.approx(-(2 * -1.0 + -1 * -2.0 + 0.5 * -0.5 + -3 * -1.5) / 4)


def ppo_batch():
    # ratios exp(logprob - old) = [1.5, 0.5, 1.1, 1.0]
    old = torch.tensor([-1.0, -1.0, -2.0, -0.5])
    logprob = (old + torch.log(torch.tensor([1.5, 0.5, 1.1, 1.0]))).requires_grad_()
    entropy = torch.tensor([1.0, 2.0, 1.5, 0.5], requires_grad=True)
    value = torch.tensor([1.0, 0.0, 0.3, -0.4], requires_grad=True)
    old_value = torch.tensor([0.0, 0.0, 0.2, 0.0])
    advantages = torch.tensor([1.0, 2.0, -1.0, 0.5])
    returns = torch.tensor([2.0, 1.0, 0.0, 0.0])
    return logprob, old, entropy, value, old_value, advantages, returns


def test_ppo_loss_clamps_the_ratio_and_clips_the_value_on_a_hand_made_batch():
    args = make_args(ppo, norm_adv=False, clip_vloss=True, clip_coef=0.2, vf_coef=0.5, ent_coef=0.1)
    batch = ppo_batch()
    logprob, _, entropy, value, *_ = batch
    loss, pg, v, ent, _, approx_kl, clipfrac = ppo.ppo_loss(*batch, args)
    # per sample max(-A r, -A clip(r, 0.8, 1.2)): [-1.2, -1.0, 1.1, -0.5]
    assert pg.item() == pytest.approx((-1.2 - 1.0 + 1.1 - 0.5) / 4)
    # unclipped (V - R)^2 = [1, 1, 0.09, 0.16]; clipped V = [0.2, 0, 0.3, -0.2]: [3.24, 1, 0.09, 0.04]
    assert v.item() == pytest.approx(0.5 * (3.24 + 1 + 0.09 + 0.16) / 4)
    assert ent.item() == pytest.approx(5.0 / 4)
    assert loss.item() == pytest.approx(pg.item() + 0.5 * v.item() - 0.1 * ent.item())
    assert clipfrac.item() == pytest.approx(0.5)  # ratios 1.5 and 0.5
    r = torch.tensor([1.5, 0.5, 1.1, 1.0])
    assert approx_kl.item() == pytest.approx(((r - 1) - r.log()).mean().item(), rel=1e-5)
    loss.backward()
    # the clamped ratio of sample 0 (A > 0, r > 1 + eps) stops its gradient; sample 1 (A > 0, r < 1 - eps) keeps it
    assert logprob.grad[0].item() == 0.0 and logprob.grad[1].item() == pytest.approx(-2.0 * 0.5 / 4)
    # the entropy bonus lowers the loss: d loss / d entropy = -ent_coef / n
    assert entropy.grad.tolist() == pytest.approx([-0.1 / 4] * 4)
    # sample 0's value is clipped (its clipped loss is larger): no gradient; the others 0.5 * 0.5 * 2 (V - R) / 4
    assert value.grad.tolist() == pytest.approx([0.0, -0.25 * 2 / 4, 0.25 * 2 * 0.3 / 4, 0.25 * 2 * -0.4 / 4])


def test_ppo_loss_without_value_clipping_is_the_squared_error():
    _, _, v, *_ = ppo.ppo_loss(*ppo_batch(), make_args(ppo, norm_adv=False, clip_vloss=False))
    assert v.item() == pytest.approx(0.5 * (1 + 1 + 0.09 + 0.16) / 4)


def test_ppo_loss_normalises_the_advantages_per_minibatch_by_default():
    args = make_args(ppo)
    assert args.norm_adv
    batch = ppo_batch()
    advantages = batch[5]
    normalised = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    _, pg, *_ = ppo.ppo_loss(*batch, args)
    ratio = torch.tensor([1.5, 0.5, 1.1, 1.0])
    expected = torch.max(-normalised * ratio, -normalised * ratio.clamp(0.8, 1.2)).mean()
    assert pg.item() == pytest.approx(expected.item(), rel=1e-5)


# ---------------------------------------------------------------- the mode of VSOP's GAE values


def fake_envs(script, lengths):
    envs = script.EnvPoolVector(FakeProcgen(lengths), len(lengths), 0.999, False)
    envs.reset()
    return envs


def test_vsop_gae_values_are_deterministic_by_default_and_posterior_samples_with_the_flag():
    # docs/differences.md (note under the table): the authors' loop leaves the network
    # in eval mode after each step's test-env action, so the values behind the published curves had no dropout
    args = make_args(vsop, num_envs=2, num_steps=6, dropout_rate=0.5)
    torch.manual_seed(0)
    agent = vsop.Agent(15, args)
    batch = vsop.rollout_and_advantages(agent, fake_envs(vsop, [3, 40]), None, args, torch.device("cpu"), ignore)
    obs = torch.cat([batch.obs.reshape((12, 3, 64, 64)), batch.next_obs])
    with torch.no_grad(), vsop.fixed_spectral_norm(agent.eval()):
        deterministic = agent.get_value(obs).numpy()
    assert np.allclose(batch.values.reshape(-1), deterministic[:12], atol=1e-6)

    posterior = dataclasses.replace(args, posterior_values=True)
    torch.manual_seed(0)
    agent = vsop.Agent(15, posterior)
    batch = vsop.rollout_and_advantages(agent, fake_envs(vsop, [3, 40]), None, posterior, torch.device("cpu"), ignore)
    assert not np.allclose(batch.values.reshape(-1), deterministic[:12], atol=1e-3)
    with pytest.raises(vsop.UsageError, match="needs --posterior-values"):
        vsop.validate_algorithm_args(dataclasses.replace(args, num_advantage_samples=2))


def test_shift_value_bias_makes_the_mean_value_the_mean_discounted_return():
    """--value-bias-from-returns on a hand-made batch: rewards -1, -2 | -3, the episode ending at step 1, gamma 0.5:
    the discounted returns (to the end of the episode or of the rollout) are -2, -2, -3, and the critic's output
    bias moves by their mean -7/3 less the mean value; the values and advantages are computed again as
    rollout_and_advantages computes them, dropout off (the default), whatever mode the network was left in."""
    args = make_args(vsop, num_envs=1, num_steps=3, gamma=0.5, gae_lambda=0.9)
    torch.manual_seed(0)
    agent = vsop.Agent(15, args)
    obs = torch.randint(0, 256, (4, 1, 3, 64, 64), dtype=torch.uint8)
    rewards, dones = np.array([[-1.0], [-2.0], [-3.0]]), np.array([[0.0], [1.0], [0.0]])
    batch = vsop.Batch(obs[:3], torch.zeros(3, 1, dtype=torch.long), torch.zeros(3, 1), rewards, dones, obs[3])

    def values():
        with torch.inference_mode(), vsop.fixed_spectral_norm(agent.eval()):
            return vsop.values_for_gae(batch, lambda x: vsop.posterior_value(agent, x, args))

    batch.values, _ = values()
    mean_value, bias = batch.values.mean(), agent.critic.bias.item()
    vsop.shift_value_bias(agent.train(), batch, args)  # in training mode, as the update leaves the network
    assert batch.values.mean() == pytest.approx(-7 / 3, abs=1e-5)
    assert agent.critic.bias.item() - bias == pytest.approx(-7 / 3 - mean_value, abs=1e-5)
    expected_values, next_values = values()
    np.testing.assert_allclose(batch.values, expected_values, rtol=1e-6)
    np.testing.assert_allclose(batch.advantages, vsop.gae(rewards, expected_values, next_values, dones, 0.5, 0.9))


def test_vsop_update_takes_one_torso_pass_per_minibatch():
    # docs/differences.md, vsop_procgen.py, torso passes: one pass gives log pi, the
    # entropy and V, so the actor's and the critic's losses share one dropout mask (the authors' code: two passes)
    args = make_args(vsop, num_envs=2, num_steps=4, num_minibatches=2, update_epochs=1)
    agent = vsop.Agent(15, args)
    batch = vsop.rollout_and_advantages(agent, fake_envs(vsop, [3, 40]), None, args, torch.device("cpu"), ignore)
    calls = []
    features = agent.features
    agent.features = lambda obs: calls.append(len(obs)) or features(obs)
    vsop.update(agent, vsop.make_optimizer(agent, args), batch, args, 1)
    assert calls == [4, 4]


def test_vsop_no_thompson_acts_with_dropout_off():
    # docs/differences.md, vsop_procgen.py, --no-thompson: training actions with dropout off
    args = make_args(vsop, num_envs=2, num_steps=3, thompson=False)
    agent = vsop.Agent(15, args)
    modes = []
    act = agent.act
    agent.act = lambda obs: modes.append(agent.training) or act(obs)
    vsop.rollout_and_advantages(agent, fake_envs(vsop, [40, 40]), None, args, torch.device("cpu"), ignore)
    assert modes == [False] * 3


def test_procgen_optimiser_eps_is_adam_eps_also_with_weight_decay():
    # docs/differences.md, vsop_procgen.py, Adam's eps: --adam-eps (1e-5) also for AdamW
    optimizer = vsop.make_optimizer(vsop.Agent(15, make_args(vsop)), make_args(vsop, num_weight_decay=1000.0))
    assert optimizer.param_groups[0]["eps"] == 1e-5 and optimizer.param_groups[0]["weight_decay"] > 0


# ---------------------------------------------------------------- one iteration against a reference


class ReferenceNetwork(torch.nn.Module):
    """The IMPALA CNN, functional, on tensors copied from the script's checkpoint names; the dense layer a
    torch.nn.Linear (spectrally normalised by torch's parametrisation for VSOP), actor and critic heads."""

    def __init__(self, name, args, state):
        super().__init__()
        self.vsop, self.p = name == "vsop_procgen", getattr(args, "dropout_rate", 0.0)
        self.dense_name = "torso.6" if self.vsop else "torso.5"  # after the dropout layer in VSOP
        self.convs = torch.nn.ParameterDict(
            {k.replace(".", "_"): torch.nn.Parameter(v.clone()) for k, v in state.items() if ".conv" in k or ".0." in k}
        )
        self.dense = torch.nn.Linear(32 * 8 * 8, 256)
        if self.vsop and args.spectral_norm:
            self.dense = torch.nn.utils.parametrizations.spectral_norm(self.dense)
        self.actor, self.critic = torch.nn.Linear(256, state["actor.weight"].shape[0]), torch.nn.Linear(256, 1)
        tensors = self.tensors()
        assert tensors.keys() == state.keys()  # the same layers, normalised where the reference's are
        with torch.no_grad():
            for k, t in tensors.items():
                t.copy_(state[k])

    def tensors(self):
        out = {k.replace("_", "."): v for k, v in self.convs.items()}
        if hasattr(self.dense, "parametrizations"):
            estimate = self.dense.parametrizations.weight[0]
            out[f"{self.dense_name}.layer.weight"] = self.dense.parametrizations.weight.original
            out[f"{self.dense_name}.layer.bias"] = self.dense.bias
            out[f"{self.dense_name}.u"], out[f"{self.dense_name}.v"] = estimate._u, estimate._v
        else:
            out[f"{self.dense_name}.weight"], out[f"{self.dense_name}.bias"] = self.dense.weight, self.dense.bias
        for head in ("actor", "critic"):
            out[f"{head}.weight"], out[f"{head}.bias"] = getattr(self, head).weight, getattr(self, head).bias
        return out

    def features(self, obs, dense_weight, masks):
        """masks: the two dropout masks (scaled), or None for no dropout."""
        x = obs.float() / 255.0
        c = self.convs
        for i in range(3):
            x = F.conv2d(x, c[f"torso_{i}_0_weight"], c[f"torso_{i}_0_bias"], padding=1)
            x = F.max_pool2d(x, 3, 2, 1)
            for block in (2, 3):
                name = f"torso_{i}_{block}"
                y = F.conv2d(F.relu(x), c[f"{name}_conv0_weight"], c[f"{name}_conv0_bias"], padding=1)
                x = x + F.conv2d(F.relu(y), c[f"{name}_conv1_weight"], c[f"{name}_conv1_bias"], padding=1)
        x = F.relu(x.flatten(1))
        if masks is not None:
            x = x * masks[0]
        x = F.relu(F.linear(x, dense_weight, self.dense.bias))
        return x * masks[1] if masks is not None else x

    def draw_masks(self):
        if not (self.vsop and self.p > 0):
            return None
        return [torch.empty(1, n).bernoulli_(1 - self.p)[0] / (1 - self.p) for n in (32 * 8 * 8, 256)]


def reference_iteration(name, net, args, lengths):
    """One iteration written the obvious way, on the fake EnvPool env itself (its reset steps left out by hand)."""
    env = FakeProcgen(lengths)
    current, _ = env.reset()
    T, E = args.num_steps, args.num_envs
    obs = torch.zeros((T, E, 3, 64, 64), dtype=torch.uint8)
    actions, logprobs = torch.zeros((T, E), dtype=torch.long), torch.zeros((T, E))
    rewards, dones = np.zeros((T, E)), np.zeros((T, E))
    next_obs = torch.zeros((E, 3, 64, 64), dtype=torch.uint8)
    count, resetting = np.zeros(E, dtype=int), np.zeros(E, dtype=bool)
    net.train()
    with torch.no_grad():
        dense_weight = net.dense.weight  # one power iteration for the whole rollout
        # the masks of the first T steps, each layer's drawn at the start of the rollout; later steps draw their own
        pre = None
        if name == "vsop_procgen" and net.p > 0:
            pre = [torch.empty(T, n).bernoulli_(1 - net.p) / (1 - net.p) for n in (32 * 8 * 8, 256)]
        step = 0
        while (count < T).any():
            x = torch.tensor(current)
            masks = [m[step] for m in pre] if pre is not None and step < T else net.draw_masks()
            dist = torch.distributions.Categorical(logits=net.actor(net.features(x, dense_weight, masks)))
            action = torch.multinomial(dist.probs, 1).squeeze(-1)
            for e in range(E):
                if not resetting[e] and count[e] < T:
                    obs[count[e], e], actions[count[e], e] = x[e], action[e]
                    logprobs[count[e], e] = dist.log_prob(action)[e]
            current, reward, term, trunc, _ = env.step(action.numpy())
            done = (term | trunc) & ~resetting
            for e in range(E):
                if not resetting[e] and count[e] < T:
                    rewards[count[e], e], dones[count[e], e] = reward[e], done[e]
                    count[e] += 1
                    if count[e] == T:
                        next_obs[e] = torch.tensor(current[e])
            resetting = done
            step += 1
        # values in eval mode (no dropout), with the rollout's normalised weight
        v = net.critic(net.features(torch.cat([obs.reshape(T * E, 3, 64, 64), next_obs]), dense_weight, None))
        v = v.squeeze(-1).numpy()
    values = v[: T * E].reshape(T, E)
    next_values = np.concatenate([values[1:], v[None, T * E :]]) * (1.0 - dones)
    advantages, last = np.zeros_like(rewards), 0.0
    for t in reversed(range(T)):
        delta = rewards[t] + args.gamma * next_values[t] - values[t]
        last = delta + args.gamma * args.gae_lambda * (1.0 - dones[t]) * last
        advantages[t] = last
    returns = advantages + values

    optimizer = torch.optim.Adam(net.parameters(), lr=args.learning_rate, eps=args.adam_eps)
    b_obs, b_actions, b_logprobs = obs.reshape(T * E, 3, 64, 64), actions.reshape(-1), logprobs.reshape(-1)
    b_adv = torch.tensor(advantages, dtype=torch.float32).reshape(-1)
    b_ret = torch.tensor(returns, dtype=torch.float32).reshape(-1)
    b_values = torch.tensor(values, dtype=torch.float32).reshape(-1)
    size = T * E // args.num_minibatches
    for _ in range(args.update_epochs):
        perm = torch.randperm(T * E)
        for start in range(0, T * E, size):
            mb = perm[start : start + size]
            hidden = net.features(b_obs[mb], net.dense.weight, net.draw_masks())
            dist = torch.distributions.Categorical(logits=net.actor(hidden))
            newlogprob, entropy = dist.log_prob(b_actions[mb]), dist.entropy()
            newvalue = net.critic(hidden).squeeze(-1)
            adv = b_adv[mb]
            if name == "vsop_procgen":
                pg_loss = -(F.relu(adv) * newlogprob).mean()
                v_loss = 0.5 * ((newvalue - b_ret[mb]) ** 2).mean()
            else:
                ratio = (newlogprob - b_logprobs[mb]).exp()
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                pg_loss = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 0.8, 1.2)).mean()
                v_clipped = b_values[mb] + torch.clamp(newvalue - b_values[mb], -0.2, 0.2)
                v_loss = 0.5 * torch.max((newvalue - b_ret[mb]) ** 2, (v_clipped - b_ret[mb]) ** 2).mean()
            loss = pg_loss - args.ent_coef * entropy.mean() + args.vf_coef * v_loss
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), args.max_grad_norm)
            optimizer.step()
    return obs, logprobs, values, advantages, (pg_loss.item(), v_loss.item())


@pytest.mark.parametrize("name", SCRIPTS)
def test_one_iteration_equals_the_reference(name):
    script = SCRIPTS[name]
    # the defaults of the algorithm, on a small batch; dropout high enough to matter
    overrides = {"dropout_rate": 0.3} if name == "vsop_procgen" else {}
    args = make_args(
        script, num_envs=2, num_steps=8, num_minibatches=2, update_epochs=2, learning_rate=1e-3, **overrides
    )
    lengths = [3, 30]  # env 0 ends episodes and has reset steps within the rollout
    torch.manual_seed(4)
    agent = script.Agent(15, args)
    initial = copy.deepcopy(agent.state_dict())
    net = ReferenceNetwork(name, args, agent.state_dict())

    torch.manual_seed(9)
    batch = script.rollout_and_advantages(agent, fake_envs(script, lengths), None, args, torch.device("cpu"), ignore)
    stats = script.update(agent, script.make_optimizer(agent, args), batch, args, 1)
    torch.manual_seed(9)
    obs, logprobs, values, advantages, losses = reference_iteration(name, net, args, lengths)

    assert torch.equal(batch.obs, obs) and batch.dones.any()  # the same actions, step by step
    assert torch.allclose(batch.logprobs, logprobs, atol=1e-5)
    assert np.allclose(batch.values, values, atol=1e-5) and np.allclose(batch.advantages, advantages, atol=1e-5)
    assert (stats["policy_loss"].item(), stats["value_loss"].item()) == pytest.approx(losses, rel=1e-4, abs=1e-6)
    state, reference = agent.state_dict(), net.tensors()
    for key in state:
        assert torch.allclose(state[key], reference[key].detach(), rtol=1e-4, atol=1e-5), key
    assert not torch.allclose(initial["actor.weight"], state["actor.weight"])
    assert math.isfinite(losses[0])


@pytest.mark.parametrize("name", SCRIPTS)
def test_training_and_test_envs_are_seeded_from_the_seed(name, monkeypatch, tmp_path):
    # docs/differences.md, both ProcGen scripts, env seeds: from --seed (the authors'
    # ProcgenEnv draws a fresh seed per run); levels as theirs: 200 from level 0 for training, all for testing
    script = SCRIPTS[name]
    monkeypatch.chdir(tmp_path)
    calls = []

    class Made(Exception):
        pass

    def recording_make_envs(args, num_levels, seed, scale_rewards=False):
        calls.append((num_levels, args.start_level if num_levels else 0, seed, scale_rewards))
        if len(calls) == 2:
            raise Made

    monkeypatch.setattr(script, "make_envs", recording_make_envs)
    with pytest.raises(Made):
        script.main(make_args(script, seed=7))
    assert calls == [(200, 0, 7, True), (0, 0, 10_007, False)]
