"""Unit tests pinning each algorithmic piece of vsop_continuous.py on hand-made inputs."""

import copy
import dataclasses
import math
import signal

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch.nn.utils.parametrizations import spectral_norm

import tests.envs  # noqa: F401  (registers the test envs)
from tests.harness import load_script, preset, run_dirs, run_in_process, run_script, scalars

vsop = load_script("vsop_continuous")


def make_args(**overrides):
    return dataclasses.replace(vsop.Args(progress=False, cuda=False), **overrides)


# ---------------------------------------------------------------- defaults and configuration


def test_defaults_are_table_3_vsop_column():
    a = vsop.Args()
    assert (a.total_timesteps, a.num_envs, a.num_steps, a.learning_rate, a.adam_eps) == (3_000_000, 1, 2048, 2e-4, 1e-8)
    assert (a.gamma, a.gae_lambda, a.num_minibatches, a.update_epochs) == (0.99, 0.61, 32, 9)
    assert (a.max_grad_norm, a.width, a.activation, a.dropout_rate, a.num_weight_decay) == (
        7.1,
        256,
        "relu",
        0.025,
        2048,
    )
    # docs/differences.md, vsop_continuous.py, value-loss coefficient: Table 3's 0.5
    assert (a.vf_coef, a.ent_coef, a.anneal_lr, a.norm_obs, a.norm_reward) == (0.5, 0.0, True, True, True)
    assert a.spectral_norm and a.thompson and a.relu_advantage and not a.bootstrap_truncated
    assert a.env_id == "HalfCheetah-v4"


def test_config_file_then_command_line(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("learning_rate = 5.5e-4\nnum_minibatches = 2\nspectral_norm = false\nnum_weight_decay = 1024\n")
    args = vsop.parse_args(["--config", str(cfg), "--num-minibatches", "4"])
    assert args.learning_rate == 5.5e-4 and args.num_minibatches == 4 and not args.spectral_norm
    assert args.num_weight_decay == 1024.0 and isinstance(args.num_weight_decay, float)
    assert args.exp_name == "c"  # the config file's name, so that reports label the run by it
    assert vsop.parse_args(["--config", str(cfg), "--exp-name", "mine"]).exp_name == "mine"
    assert vsop.parse_args([]).exp_name == "vsop_continuous"


def test_eval_only_defaults_to_ten_episodes(tmp_path):
    torch.save({"version": 1, "algorithm": "vsop_continuous", "args": {"seed": 4}}, tmp_path / "model.pt")
    resume = ["--eval-only", "--resume", str(tmp_path / "model.pt")]
    assert vsop.parse_args(resume).eval_episodes == 10 and vsop.parse_args(resume).seed == 4
    assert vsop.parse_args([*resume, "--eval-episodes", "3"]).eval_episodes == 3
    assert vsop.parse_args([]).eval_episodes == 0
    # no episodes to evaluate: refused with the other arguments, before the checkpoint's network is built
    with pytest.raises(vsop.UsageError, match=r"^--eval-only needs --eval-episodes N with N > 0$"):
        vsop.validate_args(vsop.parse_args([*resume, "--eval-episodes", "0", "--env-id", "Hopper-v4"]))


def test_track_without_wandb_is_a_usage_error(monkeypatch):
    find_spec = vsop.importlib.util.find_spec
    monkeypatch.setattr(vsop.importlib.util, "find_spec", lambda name: None if name == "wandb" else find_spec(name))
    with pytest.raises(vsop.UsageError, match=r"--track needs wandb: pip install wandb"):
        vsop.validate_args(make_args(env_id="Hopper-v4", track=True))
    vsop.validate_args(make_args(env_id="Hopper-v4"))


def test_the_learning_rate_is_linear_and_an_extended_run_continues_it(tmp_path, monkeypatch):
    """run.lr_at, the schedule Run.start sets: a new run's, and that of a run resumed from its checkpoint."""
    monkeypatch.chdir(tmp_path)
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    args = make_args(env_id="Hopper-v4", learning_rate=4e-4, num_envs=1, num_steps=64, total_timesteps=256)

    def lr_at(args, saved_at=None, saved_lr=None):
        """run.lr_at of a new run, or of one resumed from a checkpoint of iteration saved_at, learning rate saved_lr."""
        agent = vsop.Agent(11, 3, args)
        optimizer = vsop.make_optimizer(agent, args)
        envs = vsop.make_envs(args, 1)
        try:
            if saved_at is not None:
                optimizer.param_groups[0]["lr"] = saved_lr
                path = tmp_path / f"saved-{saved_at}-{args.total_timesteps}" / "checkpoint.pt"
                path.parent.mkdir()
                vsop.save_checkpoint(path, agent, optimizer, envs, args, saved_at * 64, saved_at)
                args = dataclasses.replace(args, resume=str(path))
            run = vsop.Run(args)
            run.start(agent, optimizer, envs, compiled=False)
            run.writer.close()
            run.bar.close()
        finally:
            envs.close()
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
        return run.lr_at

    fresh = lr_at(args)
    assert [fresh(i) for i in range(1, 5)] == pytest.approx([4e-4, 3e-4, 2e-4, 1e-4])
    # stopped after iteration 2 of 4, resumed with the same budget: the same schedule
    same = lr_at(args, 2, fresh(2))
    assert [same(i) for i in (3, 4)] == pytest.approx([2e-4, 1e-4])
    # finished at iteration 4 (lr 1e-4), extended to 8 iterations: it goes on from 1e-4 down to 0, no jump
    extended = lr_at(dataclasses.replace(args, total_timesteps=512), 4, fresh(4))
    assert [extended(i) for i in range(5, 9)] == pytest.approx([0.8e-4, 0.6e-4, 0.4e-4, 0.2e-4])
    # a checkpoint of iteration 0 (a run that diverged in its first iteration) starts the schedule afresh
    assert lr_at(args, 0, fresh(4))(1) == pytest.approx(4e-4)


@pytest.mark.parametrize(
    "text, message",
    [
        ("learnin_rate = 1e-3\n", "Perhaps you meant:"),
        ("num_steps = 2.5\n", "Error parsing --num-steps"),
        ('activation = "gelu"\n', "invalid choice 'gelu' for argument '--activation'"),
        ("thompson = 1\n", "Unrecognized options: 1"),
    ],
)
def test_config_keys_and_values_are_checked_by_tyro(tmp_path, capsys, text, message):
    """A preset's keys are flags before the user's own: tyro's message, exit 2, and where the flags came from."""
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    with pytest.raises(SystemExit) as exit_:
        vsop.parse_args(["--config", str(cfg)])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err, err
    assert f"(the flags before yours are those of {cfg}: --exp-name bad --" in err


def test_a_malformed_or_missing_config_file_is_a_usage_error(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("num_steps = \n")
    with pytest.raises(vsop.UsageError, match="malformed config file"):
        preset(vsop, cfg)
    with pytest.raises(vsop.UsageError, match="cannot read config file .*nope.toml: No such file or directory"):
        preset(vsop, tmp_path / "nope.toml")


@pytest.mark.parametrize("name", ["vsop", "vsop_no_spectral", "vsop_no_thompson", "vsop_no_relu"])
def test_shipped_configs_load(name):
    values = preset(vsop, vsop.Path(vsop.__file__).parent / "configs" / "mujoco" / f"{name}.toml")
    args = dataclasses.replace(vsop.Args(), **values)
    vsop.validate_args(args)
    assert args.total_timesteps == 3_000_000 and args.num_steps == 2048


def test_negative_returns_preset_is_the_defaults_with_the_remedy():
    path = vsop.Path(vsop.__file__).parent / "configs" / "mujoco" / "vsop_negative_returns.toml"
    assert preset(vsop, path) == {"value_bias_from_returns": True, "gae_lambda": 0.95}
    assert not vsop.Args().value_bias_from_returns  # off by default: the paper's VSOP
    # benchmark/negative_returns.sh's ablation: the preset's lambda alone
    ablation = vsop.Path(vsop.__file__).parent / "benchmark" / "configs" / "vsop_gae_lambda_095.toml"
    assert preset(vsop, ablation) == {"gae_lambda": 0.95}


def test_ablation_configs_are_table_2_columns():
    def cfg(name):
        return preset(vsop, vsop.Path(vsop.__file__).parent / "configs" / "mujoco" / f"{name}.toml")

    s = cfg("vsop_no_spectral")
    assert not s["spectral_norm"] and (
        s["learning_rate"],
        s["gae_lambda"],
        s["num_minibatches"],
        s["update_epochs"],
        s["max_grad_norm"],
        s["dropout_rate"],
    ) == (5.5e-4, 0.93, 2, 6, 8.5, 0.005)
    t = cfg("vsop_no_thompson")
    assert not t["thompson"] and (
        t["learning_rate"],
        t["gae_lambda"],
        t["num_minibatches"],
        t["update_epochs"],
        t["max_grad_norm"],
        t["dropout_rate"],
    ) == (2.5e-4, 0.76, 32, 8, 7.2, 0.05)
    r = cfg("vsop_no_relu")
    assert not r["relu_advantage"] and (
        r["learning_rate"],
        r["gae_lambda"],
        r["num_minibatches"],
        r["update_epochs"],
        r["max_grad_norm"],
        r["dropout_rate"],
    ) == (7.5e-4, 0.99, 1, 5, 8.5, 0.025)


# ---------------------------------------------------------------- loss


def test_loss_equals_formula_on_hand_made_batch():
    logprob = torch.tensor([-1.0, -2.0, -0.5, -3.0])
    entropy = torch.tensor([1.0, 1.0, 2.0, 2.0])
    value = torch.tensor([0.0, 1.0, 2.0, 3.0])
    adv = torch.tensor([2.0, -1.0, 0.5, -4.0])
    ret = torch.tensor([1.0, 1.0, 1.0, 1.0])
    args = make_args(vf_coef=0.5, ent_coef=0.1)
    loss, pg, v, ent = vsop.vsop_loss(logprob, entropy, value, adv, ret, args)
    expected_pg = -(2.0 * -1.0 + 0.0 + 0.5 * -0.5 + 0.0) / 4  # = 0.5625
    expected_v = 0.5 * (1 + 0 + 1 + 4) / 4  # = 0.75
    assert pg.item() == pytest.approx(expected_pg) and v.item() == pytest.approx(expected_v)
    assert ent.item() == pytest.approx(1.5)
    assert loss.item() == pytest.approx(expected_pg - 0.1 * 1.5 + 0.5 * expected_v)
    _, pg_no_relu, _, _ = vsop.vsop_loss(logprob, entropy, value, adv, ret, make_args(relu_advantage=False))
    assert pg_no_relu.item() == pytest.approx(-(-2.0 + 2.0 - 0.25 + 12.0) / 4)


def test_negative_advantages_contribute_no_policy_gradient():
    logprob = torch.tensor([-1.0, -2.0, -0.5], requires_grad=True)
    adv = torch.tensor([1.5, -1.0, -0.1])
    _, pg, _, _ = vsop.vsop_loss(logprob, torch.zeros(3), torch.zeros(3), adv, torch.zeros(3), make_args())
    pg.backward()
    assert logprob.grad.tolist() == pytest.approx([-1.5 / 3, 0.0, 0.0])


# ---------------------------------------------------------------- network


def test_consistent_dropout_one_mask_per_call_shared_by_rows():
    torch.manual_seed(0)
    drop = vsop.ConsistentDropout(1000, 0.5)
    x = torch.ones(8, 1000)
    y = drop(x)
    assert torch.equal(y, y[:1].expand_as(y))  # every row got the same mask
    assert set(y.unique().tolist()) == {0.0, 2.0}  # kept units scaled by 1 / (1 - p)
    assert 400 < (y[0] == 0).sum() < 600
    assert not torch.equal(drop(x), y)  # a fresh mask per call
    drop.eval()
    assert torch.equal(drop(x), x)


def test_presampled_masks_are_used_one_per_call_then_fresh_ones():
    drop = vsop.ConsistentDropout(300, 0.5)
    net = torch.nn.Sequential(torch.nn.Identity(), drop)
    x = torch.ones(4, 300)
    torch.manual_seed(0)
    expected = drop.sample(3, torch.device("cpu"))  # what presampling draws from this seed
    torch.manual_seed(0)
    with vsop.presampled_masks(net, 3, torch.device("cpu")):
        outputs = [net(x) for _ in range(3)]
        with pytest.raises(StopIteration):  # more calls than masks drawn is a bug, not a silent fresh draw
            net(x)
    for y, mask in zip(outputs, expected):
        assert torch.equal(y, mask.expand_as(y))
    assert drop.presampled is None
    assert not any(torch.equal(net(x)[0], mask) for mask in expected)  # after the block: fresh masks
    drop.eval()
    with vsop.presampled_masks(net, 3, torch.device("cpu")):  # eval mode: nothing drawn, identity
        assert drop.presampled is None and torch.equal(net(x), x)


def test_hidden_layers_spectrally_normalised_outputs_not():
    agent = vsop.Agent(5, 2, make_args())
    for net in (agent.actor_mean, agent.critic):
        layers = [m for m in net if isinstance(m, (torch.nn.Linear, vsop.SpectralNorm))]
        assert [type(m) for m in layers] == [vsop.SpectralNorm, vsop.SpectralNorm, torch.nn.Linear]
    plain = vsop.Agent(5, 2, make_args(spectral_norm=False))
    assert not any(isinstance(m, vsop.SpectralNorm) for m in plain.modules())


def effective_weight(layer):
    """The matrix W / sigma a normalised layer applies, read off its output on the unit vectors."""
    eye = torch.eye(layer.layer.in_features)
    return (layer(eye) - layer.layer.bias).T


def test_spectral_norm_matches_torch_parametrization():
    for shape in [(11, 256), (256, 256)]:
        torch.manual_seed(0)
        ours = vsop.SpectralNorm(vsop.layer_init(torch.nn.Linear(*shape), math.sqrt(2)))
        torch.manual_seed(0)
        ref = spectral_norm(vsop.layer_init(torch.nn.Linear(*shape), math.sqrt(2)))
        with torch.no_grad():  # weights far from the initial estimate, so that u, v move at every step
            noise = torch.randn(shape[::-1])
            ours.layer.weight.add_(noise)
            ref.parametrizations.weight.original.add_(noise)
        x = torch.randn(7, shape[0], requires_grad=True)
        for train in (True, True, False, True):
            ours.train(train), ref.train(train)
            y_ours, y_ref = ours(x), ref(x)
            assert torch.allclose(y_ours, y_ref, atol=1e-5)
            estimate = ref.parametrizations.weight[0]
            assert torch.allclose(ours.u, estimate._u, atol=1e-6) and torch.allclose(ours.v, estimate._v, atol=1e-6)
            g_ours = torch.autograd.grad(y_ours.square().sum(), ours.layer.weight)[0]
            g_ref = torch.autograd.grad(y_ref.square().sum(), ref.parametrizations.weight.original)[0]
            assert torch.allclose(g_ours, g_ref, atol=1e-5)  # the gradient flows through sigma as torch's does


def test_spectral_norm_of_normalised_weight_converges_to_one():
    torch.manual_seed(0)
    agent = vsop.Agent(11, 3, make_args())
    with torch.no_grad():  # an "update" that moves the weights far from their power-iteration estimate
        for p in agent.parameters():
            p.add_(torch.randn_like(p))
    agent.train()
    x = torch.randn(4, 11)
    for _ in range(500):  # forward passes without updates: one power iteration each
        agent.actor_mean(x), agent.critic(x)
    agent.eval()
    for layer in [m for m in agent.modules() if isinstance(m, vsop.SpectralNorm)]:
        with torch.no_grad():
            assert torch.linalg.matrix_norm(effective_weight(layer), ord=2).item() == pytest.approx(1.0, abs=1e-3)
        assert torch.linalg.matrix_norm(layer.layer.weight.detach(), ord=2).item() > 2  # the division makes it 1


def test_fixed_spectral_norm_runs_one_power_iteration_on_entry():
    # docs/differences.md, spectral normalisation in a rollout: one power iteration
    torch.manual_seed(0)
    layer = vsop.SpectralNorm(torch.nn.Linear(6, 4))
    with torch.no_grad():
        layer.layer.weight.mul_(3.0).add_(torch.randn(4, 6))
    x = torch.randn(3, 6)
    reference = copy.deepcopy(layer)
    reference.train()
    reference.power_iteration()
    reference.eval()  # u, v after exactly one more power iteration, and no more
    layer.train()
    with torch.no_grad(), vsop.fixed_spectral_norm(layer):
        outputs = [layer(x) for _ in range(3)]
    assert torch.equal(layer.u, reference.u) and torch.equal(layer.v, reference.v)
    for y in outputs:
        assert torch.allclose(y, reference(x), atol=1e-6)
    assert layer.fixed_weight is None  # on exit the layer iterates again
    layer(x)
    assert not torch.equal(layer.u, reference.u)
    layer.eval()
    u = layer.u.clone()
    with torch.no_grad(), vsop.fixed_spectral_norm(layer):  # in eval mode: no iteration at all
        layer(x)
    assert torch.equal(layer.u, u)


def test_orthogonal_init_and_log_std():
    torch.manual_seed(0)
    agent = vsop.Agent(6, 2, make_args(spectral_norm=False))
    linears = [m for m in agent.actor_mean if isinstance(m, torch.nn.Linear)]
    critic_out = [m for m in agent.critic if isinstance(m, torch.nn.Linear)][-1]
    w = linears[1].weight.detach()
    assert torch.allclose(w @ w.T, 2.0 * torch.eye(256), atol=1e-4)  # orthogonal with gain sqrt(2)
    out = linears[2].weight.detach()
    assert torch.allclose(out @ out.T, 1e-4 * torch.eye(2), atol=1e-8)  # gain 0.01
    c = critic_out.weight.detach()
    assert (c @ c.T).item() == pytest.approx(1.0, abs=1e-5)  # gain 1
    assert all(torch.count_nonzero(m.bias) == 0 for m in agent.modules() if isinstance(m, torch.nn.Linear))
    assert torch.equal(agent.actor_logstd, torch.zeros(1, 2))


def test_weight_decay_is_the_dropout_prior():
    agent = vsop.Agent(3, 1, make_args())
    opt = vsop.make_optimizer(agent, make_args())
    assert isinstance(opt, torch.optim.AdamW)
    assert opt.param_groups[0]["weight_decay"] == pytest.approx((1 - 0.025) / (2 * 2048))
    assert opt.param_groups[0]["weight_decay"] == pytest.approx(2.38e-4, abs=1e-6)
    assert opt.param_groups[0]["eps"] == 1e-8
    no_prior = vsop.make_optimizer(agent, make_args(num_weight_decay=math.inf))
    assert no_prior.param_groups[0]["weight_decay"] == 0.0


def test_log_prob_and_entropy_match_torch_normal():
    torch.manual_seed(0)
    agent = vsop.Agent(4, 3, make_args(dropout_rate=0.0))
    with torch.no_grad():
        agent.actor_logstd.copy_(torch.tensor([[0.3, -0.2, 0.1]]))
    obs, action = torch.randn(5, 4), torch.randn(5, 3)
    logprob, entropy = agent.log_prob_entropy(obs, action)
    dist = torch.distributions.Normal(agent.actor_mean(obs), agent.actor_logstd.exp())
    assert torch.allclose(logprob, dist.log_prob(action).sum(-1), atol=1e-5)
    assert torch.allclose(entropy, dist.entropy().sum(-1), atol=1e-5)
    torch.manual_seed(1)
    sampled, mean = agent.act(obs)
    assert torch.allclose(mean, dist.mean)
    assert torch.allclose(
        vsop.gaussian_log_prob(sampled, mean, agent.actor_logstd), dist.log_prob(sampled).sum(-1), atol=1e-5
    )


def test_thompson_sampling_uses_a_fresh_mask_per_action():
    torch.manual_seed(0)
    agent = vsop.Agent(4, 2, make_args(dropout_rate=0.2))
    obs = torch.randn(1, 4)
    agent.train()  # Thompson sampling: each call is a new posterior sample of the policy
    means = [agent.actor_mean(obs) for _ in range(5)]
    assert len({tuple(m.flatten().tolist()) for m in means}) == 5
    agent.eval()  # --no-thompson: the same policy every time
    assert torch.equal(agent.actor_mean(obs), agent.actor_mean(obs))


# ---------------------------------------------------------------- advantages


def test_gae_hand_computed_with_a_done_in_the_middle():
    gamma, lam = 0.9, 0.5
    rewards = np.array([[1.0], [2.0], [3.0], [4.0]])
    values = np.array([[0.5], [1.0], [1.5], [2.0]])
    dones = np.array([[0.0], [1.0], [0.0], [0.0]])  # the episode ends at step 1 (terminal)
    next_values = np.array([[1.0], [0.0], [2.0], [2.5]])  # V(s1), terminal, V(s3), bootstrap V(s4)
    adv = vsop.gae(rewards, values, next_values, dones, gamma, lam)
    d0, d1, d2, d3 = 1 + 0.9 * 1.0 - 0.5, 2 - 1.0, 3 + 0.9 * 2.0 - 1.5, 4 + 0.9 * 2.5 - 2.0
    a3 = d3
    a2 = d2 + 0.45 * a3
    a1 = d1  # the lambda-return is cut at the done
    a0 = d0 + 0.45 * a1
    assert adv[:, 0].tolist() == pytest.approx([a0, a1, a2, a3])


def rollout(env_id, **overrides):
    args = make_args(env_id=env_id, num_steps=8, **overrides)
    envs = vsop.make_envs(args, args.num_envs)
    agent = vsop.Agent(1, 1, args)
    next_obs, _ = envs.reset(seed=0)
    episodes = []
    with torch.inference_mode():
        batch, _ = vsop.collect_rollout(
            agent, envs, next_obs, args, torch.device("cpu"), lambda step, r, length: episodes.append((step, r, length))
        )
        values, next_values = vsop.values_for_gae(batch, lambda obs: vsop.posterior_value(agent, obs, args))
    envs.close()
    return args, agent, batch, values, next_values, episodes


def test_no_transition_from_a_reset_step_enters_the_batch():
    # Counting-v0: raw observation = time in episode, episodes of 3 steps, reward 1 every step
    _, _, batch, _, _, episodes = rollout("tests.envs:Counting-v0", norm_obs=False, norm_reward=False, num_envs=2)
    times = batch.obs[..., 0].numpy()
    assert set(np.unique(times)) == {0.0, 1.0, 2.0}  # never the final observation (3) of an ended episode
    assert times[:, 0].tolist() == [0, 1, 2, 0, 1, 2, 0, 1]
    assert batch.rewards.tolist() == np.ones((8, 2)).tolist()
    assert batch.dones[:, 0].tolist() == [0, 0, 1, 0, 0, 1, 0, 0]
    assert episodes == [(2, 3.0, 3), (2, 3.0, 3), (5, 3.0, 3), (5, 3.0, 3)]  # every env's episodes, raw returns


def test_truncation_is_done_by_default_and_bootstrapped_on_request():
    _, _, batch, values, next_values, _ = rollout(
        "tests.envs:CountingTruncated-v0", norm_obs=False, norm_reward=False, dropout_rate=0.0
    )
    assert batch.dones[:, 0].tolist() == [0, 0, 1, 0, 0, 1, 0, 0] and batch.terminated.sum() == 0
    assert next_values[2, 0] == 0.0 and next_values[0, 0] == values[1, 0]
    _, agent, batch, values, next_values, _ = rollout(
        "tests.envs:CountingTruncated-v0", norm_obs=False, norm_reward=False, dropout_rate=0.0, bootstrap_truncated=True
    )
    with torch.inference_mode():
        final_value = agent.get_value(torch.tensor([[3.0]])).item()  # V of the final observation, time 3
        last_value = agent.get_value(batch.next_obs).item()
    assert next_values[2, 0] == pytest.approx(final_value) and next_values[5, 0] == pytest.approx(final_value)
    assert next_values[2, 0] != 0.0
    assert next_values[-1, 0] == pytest.approx(last_value)


def test_advantage_samples_average_posterior_value_samples():
    args, agent, batch, _, _, _ = rollout("tests.envs:Counting-v0", dropout_rate=0.3)
    agent.train()
    torch.manual_seed(7)
    with torch.inference_mode():
        rows = torch.cat([batch.obs.reshape(8, 1), batch.next_obs])
        samples = [agent.get_value(rows) for _ in range(3)]  # each one dropout mask for all states
        torch.manual_seed(7)
        three = dataclasses.replace(args, num_advantage_samples=3)
        values, _ = vsop.values_for_gae(batch, lambda obs: vsop.posterior_value(agent, obs, three))
    assert not torch.equal(samples[0], samples[1])
    assert values[:, 0] == pytest.approx(torch.stack(samples).mean(0)[:8].numpy())


def test_value_bias_from_returns_moves_the_values_to_the_discounted_returns_and_recomputes_gae():
    """Rewards -1, -2 | -3, the episode ending after step 1; gamma 0.5: discounted returns -2, -2 and -3 (the last
    cut at the rollout's end), mean -7/3. Every state is the same, so every value becomes -7/3."""
    args = make_args(dropout_rate=0.0, spectral_norm=False, gamma=0.5, gae_lambda=0.5)
    agent = vsop.Agent(1, 1, args)
    dones = np.array([[0.0], [1.0], [0.0]])
    batch = vsop.Batch(
        torch.zeros(3, 1, 1), torch.zeros(3, 1, 1), torch.zeros(3, 1), np.array([[-1.0], [-2.0], [-3.0]]),
        dones, dones, torch.zeros(1, 1), [],
    )  # fmt: skip
    with torch.inference_mode():
        old = agent.get_value(torch.zeros(1, 1)).item()
    batch.values, bias = np.full((3, 1), old), agent.critic[-1].bias.item()
    vsop.shift_value_bias(agent, batch, args)
    v = -7 / 3
    assert agent.critic[-1].bias.item() == pytest.approx(bias + v - old)
    assert batch.values[:, 0] == pytest.approx([v, v, v])
    d0, d1, d2 = -1 + 0.5 * v - v, -2 - v, -3 + 0.5 * v - v  # step 1 ends its episode: no next value
    assert batch.advantages[:, 0] == pytest.approx([d0 + 0.25 * d1, d1, d2])


@pytest.mark.slow
@pytest.mark.parametrize(
    "flags, window",
    [
        (["--env-id", "tests.envs:NegativeReward-v0"], 10),
        (["--env-id", "tests.envs:NegativeReward-v0", "--num-steps", "64", "--total-timesteps", "12800"], 20),
        (["--env-id", "tests.envs:NegativeReward-v0", "--value-bias-from-returns", "--gae-lambda", "0.95"], None),
        (["--env-id", "InvertedPendulum-v4"], None),
    ],
    ids=["every return negative", "a tenth of a longer run", "the remedy", "InvertedPendulum-v4"],
)
def test_few_positive_advantages_for_a_tenth_of_the_run_print_one_note(tmp_path, flags, window):
    """Reward -1 at every step: the critic starts above every return and nearly no advantage is positive; once
    that has held in 9 of 10 of the last tenth of the run's iterations (at least 10), one note says so. The
    remedy, and a task whose returns are positive, stay silent."""
    short = ["--num-steps", "256", "--num-minibatches", "4", "--update-epochs", "1", "--total-timesteps", "3072"]
    result = run_script("vsop_continuous", *short, *flags, "--no-compile", "--no-cuda", "--no-progress", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    (run_dir,) = run_dirs(tmp_path)
    logged = scalars(run_dir)
    fractions = [f for _, f in logged["charts/positive_advantage_fraction"]]
    mean_advantages = [a for _, a in logged["charts/mean_advantage"]]
    assert len(fractions) == len(mean_advantages) == len(logged["charts/learning_rate"])
    assert all(0 <= f <= 1 for f in fractions)
    notes = [line for line in result.stdout.splitlines() if line.startswith("note: ")]
    if window is None:
        assert notes == [] and max(fractions) >= vsop.FEW_POSITIVE
        return
    # the first window of iterations: nearly no advantage positive, their mean below 0
    assert max(fractions[:window]) < vsop.FEW_POSITIVE and max(mean_advantages[:window]) < 0
    assert notes == [vsop.FEW_POSITIVE_NOTE.format(share=vsop.FEW_POSITIVE, count=window, window=window)]
    assert f"fewer than 15% of the advantages were positive in {window} of the last {window} iterations" in notes[0]


@pytest.mark.parametrize(
    "pattern, note",
    [
        ([True] * 9 + [False] + [True] * 10, (9, 10)),  # the first full window: 9 of its 10 iterations
        ([True, False] * 10, None),  # half of every window
        ([True] * 8 + [False] * 2 + [True] * 10, (9, 19)),  # 9 of 10 again at the 19th
    ],
    ids=["9 in 10", "every other", "later"],
)
def test_the_note_needs_9_in_10_of_a_full_window_of_iterations(tmp_path, monkeypatch, capsys, pattern, note):
    """20 iterations, a window of 10: iterations whose advantages are all negative (True) or all positive."""
    few = iter(pattern)
    rollout = vsop.rollout_and_advantages

    def hand_made(*args):
        batch, next_obs = rollout(*args)
        batch.advantages = np.full_like(batch.advantages, -1.0 if next(few) else 1.0)
        return batch, next_obs

    monkeypatch.setattr(vsop, "rollout_and_advantages", hand_made)
    flags = [
        "--env-id",
        "tests.envs:Counting-v0",
        "--num-steps",
        "16",
        "--num-minibatches",
        "2",
        "--update-epochs",
        "1",
    ]
    flags += ["--total-timesteps", "320", "--log-every", "16", "--no-compile", "--no-cuda", "--no-progress"]
    assert run_in_process(vsop, flags, tmp_path) == 0
    lines = capsys.readouterr().out.splitlines()
    notes = [i for i, line in enumerate(lines) if line.startswith("note: ")]
    if note is None:
        assert notes == []
        return
    count, at = note
    (i,) = notes
    assert lines[i] == vsop.FEW_POSITIVE_NOTE.format(share=vsop.FEW_POSITIVE, count=count, window=10)
    assert lines[i + 1].startswith(f"iteration {at}/20,")  # printed before that iteration's progress line


def test_evaluate_freezes_observation_statistics_and_keeps_raw_rewards(tmp_path):
    args = make_args(env_id="Hopper-v4", eval_episodes=2)
    train_envs = vsop.make_envs(args, 1)
    train_envs.reset(seed=0)
    for _ in range(20):
        train_envs.step(np.zeros((1, 3), np.float32))
    stats = vsop.env_statistics(train_envs, args)
    train_envs.close()
    count, mean = stats["obs_rms"][0].count, stats["obs_rms"][0].mean.copy()
    agent = vsop.Agent(11, 3, args)
    returns = vsop.evaluate(vsop.Policy(agent, args, stats, torch.device("cpu")), args, tmp_path, 7)
    assert len(returns) == 2
    # every episode is logged at the step of the evaluated policy, in the run folder it is given
    assert scalars(tmp_path)["eval/episodic_return"] == [(7, pytest.approx(r)) for r in returns]
    # the statistics evaluate() was given are the ones it used, unchanged by its episodes
    assert stats["obs_rms"][0].count == count and np.array_equal(stats["obs_rms"][0].mean, mean)
    envs = vsop.make_envs(args, 1, None, evaluation=True)
    with pytest.raises(AttributeError):
        envs.get_attr("return_rms")  # no reward scaling in evaluation
    envs.close()


def test_repeated_library_notices_are_silenced_others_are_not(capfd):
    vsop.quiet_library_notices()
    for env_id in ("HalfCheetah-v4", "HalfCheetah-v5"):  # v4: Gymnasium's "out of date"; both: settotalmass
        gym.make(env_id).close()
    err = capfd.readouterr().err
    assert "out of date" not in err and "settotalmass" not in err
    with pytest.warns(DeprecationWarning, match="something else"):
        vsop.warnings.warn("something else is out of date", DeprecationWarning)


def test_dict_observations_are_flattened_flat_boxes_are_left_alone():
    envs = vsop.make_envs(make_args(env_id="tests.envs:DictObservations-v0", norm_obs=False), 1)
    assert envs.single_observation_space.shape == (2,)
    envs.reset(seed=0)
    obs, *_ = envs.step(np.zeros((1, 1), np.float32))
    assert obs.tolist() == [[1.0, 2.0]]
    envs.close()
    envs = vsop.make_envs(make_args(env_id="Hopper-v4"), 1)
    wrappers, env = [], envs.envs[0]
    while isinstance(env, gym.Wrapper):
        wrappers.append(type(env).__name__)
        env = env.env
    assert "FlattenObservation" not in wrappers and "NormalizeObservation" in wrappers
    envs.close()
