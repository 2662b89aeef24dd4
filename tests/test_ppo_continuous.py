"""Unit tests of the PPO pieces of ppo_continuous.py and vsppo_continuous.py on hand-made inputs.

The pieces both scripts share with vsop_continuous.py (env factory, GAE, rollout, plumbing) are the same
code (tests/test_script_family.py) and are tested in tests/test_vsop_continuous.py.
"""

import dataclasses

import numpy as np
import pytest
import torch

import tests.envs  # noqa: F401  (registers the test envs)
from tests.harness import load_script

ppo = load_script("ppo_continuous")
vsppo = load_script("vsppo_continuous")
vsop = load_script("vsop_continuous")


def make_args(script, **overrides):
    return dataclasses.replace(script.Args(progress=False, cuda=False), **overrides)


# the paper's Table 3 columns, and what the scripts add to them (CleanRL's PPO flags)
TABLE_3 = {
    "ppo": {
        **dict(total_timesteps=3_000_000, num_envs=1, num_steps=2048, learning_rate=3e-4, anneal_lr=True),
        **dict(adam_eps=1e-5, gamma=0.99, gae_lambda=0.95, num_minibatches=32, update_epochs=10, norm_adv=True),
        **dict(clip_coef=0.2, clip_vloss=True, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5, norm_obs=True),
        **dict(norm_reward=True, width=64, activation="tanh", target_kl=None),
    },
    "vsppo": {
        **dict(total_timesteps=3_000_000, num_envs=1, num_steps=2048, learning_rate=2.5e-4, anneal_lr=True),
        # docs/differences.md, vsppo_continuous.py: Table 3's False for both
        **dict(adam_eps=1e-8, gamma=0.99, gae_lambda=0.89, num_minibatches=64, update_epochs=9, norm_adv=False),
        **dict(clip_coef=0.2, clip_vloss=False, ent_coef=0.0, vf_coef=0.5, max_grad_norm=2.1, norm_obs=True),
        **dict(norm_reward=True, width=256, activation="relu", target_kl=None, dropout_rate=0.035),
        **dict(num_weight_decay=2048, spectral_norm=True, thompson=True),
    },
}


@pytest.mark.parametrize("name", TABLE_3)
def test_defaults_are_the_table_3_column(name):
    args = {"ppo": ppo, "vsppo": vsppo}[name].Args()
    assert {key: getattr(args, key) for key in TABLE_3[name]} == TABLE_3[name]
    assert hasattr(args, "dropout_rate") == (name == "vsppo")  # PPO has none of VSOP's Bayesian parts


# ---------------------------------------------------------------- the loss


def hand_made_batch():
    """Four samples with ratios 1.1 (inside the clip range), 1.5, 0.5 and 1.5 (outside)."""
    old_logprob = torch.tensor([-1.0, -2.0, -0.5, -3.0])
    logprob = old_logprob + torch.log(torch.tensor([1.1, 1.5, 0.5, 1.5]))
    advantages = torch.tensor([2.0, 1.0, -1.0, -0.5])
    value, old_value = torch.tensor([0.1, 0.5, -0.5, 1.0]), torch.zeros(4)
    returns, entropy = torch.ones(4), torch.tensor([1.0, 1.0, 2.0, 2.0])
    return logprob, old_logprob, entropy, value, old_value, advantages, returns


@pytest.mark.parametrize("script", [ppo, vsppo], ids=["ppo", "vsppo"])
def test_clipped_surrogate_and_value_loss_on_a_hand_made_batch(script):
    args = make_args(script, norm_adv=False, clip_vloss=True, clip_coef=0.2, vf_coef=0.5, ent_coef=0.1)
    loss, pg, v, ent, old_kl, kl, clipfrac = script.ppo_loss(*hand_made_batch(), args)
    # per sample max(-A r, -A clip(r)): -2.2 (inside), -1.2 (clipped), 0.8 (clipped), 0.75 (the unclipped is larger)
    assert pg.item() == pytest.approx((-2.2 - 1.2 + 0.8 + 0.75) / 4)
    # values clipped to old +- 0.2: 0.1, 0.2, -0.2, 0.2; per sample the larger squared error:
    # max(0.81, 0.81), max(0.25, 0.64), max(2.25, 1.44), max(0, 0.64)
    assert v.item() == pytest.approx(0.5 * (0.81 + 0.64 + 2.25 + 0.64) / 4)
    assert ent.item() == pytest.approx(1.5)
    assert loss.item() == pytest.approx(pg.item() - 0.1 * 1.5 + 0.5 * v.item())
    ratio = torch.tensor([1.1, 1.5, 0.5, 1.5])
    assert clipfrac.item() == pytest.approx(0.75)
    assert kl.item() == pytest.approx(((ratio - 1) - ratio.log()).mean().item())
    assert old_kl.item() == pytest.approx((-ratio.log()).mean().item())
    _, _, v_plain, *_ = script.ppo_loss(*hand_made_batch(), dataclasses.replace(args, clip_vloss=False))
    assert v_plain.item() == pytest.approx(0.5 * (0.81 + 0.25 + 2.25 + 0.0) / 4)


def test_clipped_samples_contribute_no_policy_gradient():
    logprob, old_logprob, *rest = hand_made_batch()
    logprob = logprob.clone().requires_grad_()
    _, pg, *_ = ppo.ppo_loss(logprob, old_logprob, *rest, make_args(ppo, norm_adv=False))
    pg.backward()
    ratio = torch.tensor([1.1, 1.5, 0.5, 1.5])
    # d/d logprob of -A r / 4 is -A r / 4 where the ratio term is active, 0 where the clipped term is
    expected = [-2.0 * 1.1 / 4, 0.0, 0.0, 0.5 * 1.5 / 4]
    assert logprob.grad.tolist() == pytest.approx(expected)
    assert ratio[1] > 1.2 and ratio[2] < 0.8  # the two clipped samples


def test_advantages_are_normalised_per_minibatch():
    batch = hand_made_batch()
    advantages = batch[5]
    normalised = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    _, pg, *_ = ppo.ppo_loss(*batch, make_args(ppo, norm_adv=True))
    _, expected, *_ = ppo.ppo_loss(*batch[:5], normalised, batch[6], make_args(ppo, norm_adv=False))
    assert pg.item() == pytest.approx(expected.item())
    assert normalised.std().item() == pytest.approx(1.0) and abs(normalised.mean().item()) < 1e-6


def test_vsppo_loss_is_ppo_loss():
    batch = hand_made_batch()
    for flags in ({"norm_adv": True, "clip_vloss": True}, {"norm_adv": False, "clip_vloss": False}):
        ours = vsppo.ppo_loss(*batch, make_args(vsppo, **flags))
        theirs = ppo.ppo_loss(*batch, make_args(ppo, **flags))
        assert [t.item() for t in ours] == pytest.approx([t.item() for t in theirs])


# ---------------------------------------------------------------- the update


def small_batch(script, args):
    """A real rollout of 16 steps on the counting env, with its advantages."""
    envs = script.make_envs(args, args.num_envs)
    agent = script.Agent(1, 1, args)
    next_obs, _ = envs.reset(seed=0)
    batch, _ = script.rollout_and_advantages(agent, envs, next_obs, args, torch.device("cpu"), lambda *e: None)
    envs.close()
    return agent, batch


@pytest.mark.parametrize("script", [ppo, vsppo], ids=["ppo", "vsppo"])
def test_target_kl_stops_the_epochs(script):
    calls = []

    def counting_loss(*a, **kw):
        calls.append(1)
        return script.loss_and_gradient(*a, **kw)

    args = make_args(script, env_id="tests.envs:Counting-v0", num_steps=16, num_minibatches=2, update_epochs=5)
    for target_kl, expected_calls in ((None, 10), (1e-12, 2)):
        torch.manual_seed(0)
        agent, batch = small_batch(script, args)
        optimizer = script.make_optimizer(agent, args)
        calls.clear()
        stats = script.update(agent, optimizer, batch, dataclasses.replace(args, target_kl=target_kl), 1, counting_loss)
        # any update moves the policy, so the first epoch's last minibatch already exceeds a tiny target
        assert len(calls) == expected_calls
        assert set(stats) == {"value_loss", "policy_loss", "entropy", "old_approx_kl", "approx_kl", "clipfrac"}
        assert 0.0 <= stats["clipfrac"].item() <= 1.0


def test_target_kl_must_be_positive():
    with pytest.raises(ppo.UsageError, match="--target-kl must be positive, got 0.0"):
        ppo.validate_algorithm_args(make_args(ppo, target_kl=0.0))
    with pytest.raises(ppo.UsageError, match="--clip-coef must be positive, got -0.1"):
        ppo.validate_algorithm_args(make_args(ppo, clip_coef=-0.1))


# ---------------------------------------------------------------- networks and optimisers


def test_ppo_network_is_cleanrl_s():
    torch.manual_seed(0)
    agent = ppo.Agent(11, 3, make_args(ppo))
    for net, out_dim, gain in ((agent.actor_mean, 3, 0.01), (agent.critic, 1, 1.0)):
        assert [type(m) for m in net] == [torch.nn.Linear, torch.nn.Tanh] * 2 + [torch.nn.Linear]
        assert [m.out_features for m in net if isinstance(m, torch.nn.Linear)] == [64, 64, out_dim]
        w = net[2].weight.detach()
        assert torch.allclose(w @ w.T, 2.0 * torch.eye(64), atol=1e-4)  # orthogonal, gain sqrt(2)
        out = net[4].weight.detach()
        assert torch.allclose(out @ out.T, gain**2 * torch.eye(out_dim), atol=1e-5)
    assert torch.equal(agent.actor_logstd, torch.zeros(1, 3))
    opt = ppo.make_optimizer(agent, make_args(ppo))
    assert type(opt) is torch.optim.Adam
    assert opt.param_groups[0]["eps"] == 1e-5 and opt.param_groups[0]["weight_decay"] == 0


def test_vsppo_network_has_vsop_s_bayesian_parts():
    args = make_args(vsppo)
    agent = vsppo.Agent(11, 3, args)
    for net in (agent.actor_mean, agent.critic):
        kinds = [type(m).__name__ for m in net]
        assert kinds == ["SpectralNorm", "ReLU", "ConsistentDropout"] * 2 + ["Linear"]
        assert [m.p for m in net if isinstance(m, vsppo.ConsistentDropout)] == [0.035, 0.035]
    # one dropout mask per forward call, shared by the rows of the batch; a fresh one per call
    agent.train()
    torch.manual_seed(0)
    with torch.no_grad():
        x = torch.ones(4, 11)
        first, second = agent.actor_mean(x), agent.actor_mean(x)
    assert torch.equal(first, first[:1].expand_as(first)) and not torch.equal(first, second)
    opt = vsppo.make_optimizer(agent, args)
    assert type(opt) is torch.optim.AdamW and opt.param_groups[0]["eps"] == 1e-8
    assert opt.param_groups[0]["weight_decay"] == pytest.approx((1 - 0.035) / (2 * 2048))


@pytest.mark.parametrize("thompson", [True, False])
def test_vsppo_old_log_probs_are_those_of_the_sampling_policy(thompson):
    args = make_args(vsppo, env_id="tests.envs:Counting-v0", num_steps=16, dropout_rate=0.3, thompson=thompson)
    torch.manual_seed(0)
    agent, batch = small_batch(vsppo, args)
    agent.eval()  # the mean network: dropout off
    with torch.no_grad():
        mean_network = vsppo.gaussian_log_prob(batch.actions, agent.actor_mean(batch.obs), agent.actor_logstd)
    # with Thompson sampling each action came from a network under its own mask, not from the mean network
    assert torch.allclose(batch.logprobs, mean_network, atol=1e-6) != thompson


def test_each_algorithm_logs_its_advantage_histograms():
    batch = vsop.Batch(*[None] * 8, values=np.array([1.0, 1.0]), advantages=np.array([-1.0, 2.0]))
    assert list(ppo.advantage_histograms(batch)) == list(vsppo.advantage_histograms(batch)) == ["advantages"]
    assert vsop.advantage_histograms(batch)["relu_advantages"].tolist() == [0.0, 2.0]
    assert ppo.explained_variance(batch) == 0.0  # V is constant: it explains none of the returns' variance
