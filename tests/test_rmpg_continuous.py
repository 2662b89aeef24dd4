"""Unit tests of rmpg_continuous.py's all-actions estimator, its critic Q(s, a) and its two-phase update.

The pieces it shares with vsop_continuous.py are the same code (tests/test_script_family.py); its update is
compared with a plain version in tests/test_equivalence.py.
"""

import dataclasses
import math

import numpy as np
import pytest
import torch

from tests.harness import load_script

rmpg = load_script("rmpg_continuous")


def make_args(**overrides):
    return dataclasses.replace(rmpg.Args(progress=False, cuda=False, env_id="Pendulum-v1"), **overrides)


def test_defaults_are_the_table_3_rmpg_column():
    table_3 = {
        **dict(total_timesteps=3_000_000, num_envs=1, num_steps=2048, learning_rate=2e-4, anneal_lr=True),
        **dict(adam_eps=1e-8, gamma=0.99, gae_lambda=0.60, num_minibatches=4, update_epochs=10, ent_coef=0.0),
        **dict(vf_coef=0.5, max_grad_norm=6.4, norm_obs=True, norm_reward=True, width=256, activation="relu"),
        **dict(dropout_rate=0.0, num_weight_decay=2048.0),
    }
    args = rmpg.Args()
    assert {key: getattr(args, key) for key in table_3} == table_3
    assert (args.mc_samples, args.value_samples) == (100, 200)  # as the authors' code
    # Table 3 has no spectral-norm row; the authors' rmpg_mujoco.py normalises all four hidden layers
    assert args.spectral_norm
    # nor a Thompson-sampling row: on, as theirs (without dropout, the rollout's one power iteration is all it does)
    assert args.thompson
    agent = rmpg.Agent(3, 1, make_args())
    assert sum(isinstance(m, rmpg.SpectralNorm) for m in agent.modules()) == 4
    assert not any(isinstance(net[-1], rmpg.SpectralNorm) for net in (agent.critic, agent.actor_mean))
    # docs/differences.md, rmpg_continuous.py, value coefficient: it multiplies the
    # critic's loss (Table 3's 0.5); theirs is parsed and unused
    assert args.vf_coef == 0.5
    # docs/differences.md, rmpg_continuous.py, gradient clipping: Table 3's 6.4,
    # applied to each network (the equivalence test's plain update clips each network at it)
    assert args.max_grad_norm == 6.4
    optimizer = rmpg.make_optimizer(rmpg.Agent(3, 1, make_args()), args)
    assert [group["weight_decay"] for group in optimizer.param_groups] == pytest.approx([1 / 4096] * 2)  # 2.4e-4


def test_critic_is_q_of_observation_and_action():
    agent = rmpg.Agent(3, 2, make_args(width=8)).eval()  # no power iteration between the two passes
    assert agent.critic[0].layer.in_features == 5 and agent.actor_mean[0].layer.in_features == 3
    obs, action = torch.randn(4, 3), torch.randn(4, 2)
    assert torch.equal(agent.q_value(obs, action), agent.critic(torch.cat([obs, action], 1)).squeeze(-1))
    # one AdamW, a parameter group per network: the critic's, then the actor's
    optimizer = rmpg.make_optimizer(agent, make_args())
    critic, actor = (set(map(id, group["params"])) for group in optimizer.param_groups)
    assert critic == set(map(id, agent.critic.parameters()))
    assert actor == set(map(id, [*agent.actor_mean.parameters(), agent.actor_logstd]))


def test_value_is_the_mean_of_q_over_actions_of_the_policy():
    args = make_args(width=8, value_samples=50)
    torch.manual_seed(0)
    agent = rmpg.Agent(3, 2, args)
    with torch.no_grad():
        agent.actor_logstd.fill_(-0.5)
        obs = torch.randn(6, 3)
        torch.manual_seed(1)
        value = agent.get_value(obs)
        torch.manual_seed(1)  # the same draws, by hand: a ~ N(mean(s), std^2), V(s) = mean over them of Q(s, a)
        mean, std = agent.actor_mean(obs), agent.actor_logstd.exp()
        by_hand = sum(agent.q_value(obs, mean + std * torch.randn_like(mean)) for _ in range(50)) / 50
    assert value.shape == (6,) and torch.allclose(value, by_hand, atol=1e-6)
    # not Q at the mean action: the critic is not linear in the action
    with torch.no_grad():
        assert not torch.allclose(value, agent.q_value(obs, agent.actor_mean(obs)), atol=1e-4)


def test_monte_carlo_all_actions_objective_converges_to_the_quadrature():
    """1-D box [-1, 2], pi = N(0.3, 0.5^2), Q(a) = sin(3a) + a, V = 0.4: the loss estimates
    -int relu(Q(a) - V) pi(a) da, which quadrature computes."""
    low, high, mu, sigma, v = -1.0, 2.0, 0.3, 0.5, 0.4

    def q(a):
        return np.sin(3 * a) + a

    grid = np.linspace(low, high, 200_001)
    density = np.exp(-0.5 * ((grid - mu) / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi))
    integral = np.trapezoid(np.maximum(q(grid) - v, 0) * density, grid)

    agent = rmpg.Agent(1, 1, make_args(width=8))
    with torch.no_grad():  # the same policy in every state
        agent.actor_mean[-1].weight.zero_()
        agent.actor_mean[-1].bias.fill_(mu)
        agent.actor_logstd.fill_(math.log(sigma))
    agent.q_value = lambda obs, action: torch.sin(3 * action[..., 0]) + action[..., 0]
    agent.expected_q = lambda obs, num_samples: torch.full((obs.shape[0],), v)
    bounds = torch.tensor([low]), torch.tensor([high])
    errors = []
    for samples in (1_000, 100_000):
        args = make_args(mc_samples=samples)
        torch.manual_seed(0)
        obs = torch.zeros(4, 1)
        uniform, weights = rmpg.all_actions_weights(agent, obs, *bounds, args)
        assert uniform.shape == (4, samples, 1) and (uniform >= low).all() and (uniform <= high).all()
        loss, pg_loss, _ = rmpg.minibatch_loss(agent, "actor", obs, uniform, weights, args)
        assert loss.item() == pg_loss.item()  # no entropy bonus by default
        terms = weights * rmpg.gaussian_log_prob(uniform, torch.tensor(mu), torch.tensor(math.log(sigma))).exp()
        # one set of actions for every state (the states are alike here): the samples of one state are all there is
        standard_error = terms[0].std().item() / math.sqrt(samples)
        errors.append(abs(-pg_loss.item() - integral))
        assert errors[-1] < 4 * standard_error
    assert errors[1] < errors[0] and errors[1] < 5e-3


def test_one_set_of_uniform_actions_serves_every_state():
    # the authors' scheme, which made Table 2's all-actions column: the Monte-Carlo actions of an update are drawn
    # once, on the box, and every state's integral uses them; the weights still differ by state
    args = make_args(width=8, mc_samples=5, value_samples=3)
    torch.manual_seed(0)
    agent = rmpg.Agent(3, 2, args)
    low, high = torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 3.0])
    uniform, weights = rmpg.all_actions_weights(agent, torch.randn(6, 3), low, high, args)
    assert uniform.shape == (6, 5, 2) and (uniform == uniform[0]).all()
    assert (uniform[0, :, 0] != uniform[0, 0, 0]).any() and (uniform >= low).all() and (uniform <= high).all()
    assert weights.shape == (6, 5) and not torch.allclose(weights, weights[0])


def test_critic_is_fitted_before_the_actor_within_an_iteration(monkeypatch):
    args = make_args(width=8, num_minibatches=2, update_epochs=3, mc_samples=4, value_samples=4)
    torch.manual_seed(0)
    agent = rmpg.Agent(3, 1, args)
    optimizer = rmpg.make_optimizer(agent, args)
    steps = []
    step = optimizer.step

    def recording_step(*a, **k):
        steps.append(tuple(any(p.grad is not None for p in group["params"]) for group in optimizer.param_groups))
        return step(*a, **k)

    monkeypatch.setattr(optimizer, "step", recording_step)
    seen = {}
    weights_of = rmpg.all_actions_weights

    def recording_weights(agent, *a):
        seen["critic"] = {k: v.clone() for k, v in agent.critic.state_dict().items()}
        return weights_of(agent, *a)

    monkeypatch.setattr(rmpg, "all_actions_weights", recording_weights)
    initial = {k: v.clone() for k, v in agent.critic.state_dict().items()}
    batch = rmpg.Batch(
        obs=torch.randn(8, 1, 3),
        actions=torch.randn(8, 1, 1),
        logprobs=torch.zeros(8, 1),
        rewards=None,
        dones=None,
        terminated=None,
        next_obs=None,
        final_obs=[],
        values=np.zeros((8, 1)),
        advantages=np.ones((8, 1)),
    )
    rmpg.update(agent, optimizer, batch, args, 1)
    # six critic steps (3 epochs x 2 minibatches), each with gradients for the critic only, then six for the actor
    assert steps == [(True, False)] * 6 + [(False, True)] * 6
    # the actor's weights came from the fitted critic, which the actor's epochs left as it was
    # (its parameters: the weights' computation runs a power iteration of the spectral norm's u and v)
    final = dict(agent.critic.named_parameters())
    assert all(torch.equal(seen["critic"][k], final[k]) for k in final)
    assert not all(torch.equal(initial[k], final[k]) for k in final)


def test_action_box_is_the_env_s_before_clipping():
    low, high = rmpg.action_box("Pendulum-v1")
    assert low.tolist() == [-2.0] and high.tolist() == [2.0]
    envs = rmpg.make_envs(make_args(), 1)
    assert np.isinf(envs.single_action_space.high).all()  # ClipAction widened the training envs' space
    envs.close()
