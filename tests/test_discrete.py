"""The discrete scripts: the categorical policy head, the losses through it, and short real runs on CartPole-v1.

Everything else of vsop_discrete.py and ppo_discrete.py is the code of their continuous twins
(tests/test_script_family.py), tested with those.
"""

import dataclasses
import math

import numpy as np
import pytest
import torch
from torch.distributions import Categorical

from tests.harness import ROOT, histogram_tags, load_script, preset, run_dirs, run_script, scalars
from tests.test_continuous_runs import LOGGED, OWN_TAGS, run_in_process

SCRIPTS = ["vsop_discrete", "ppo_discrete"]
# imported once, at collection
MODULES = {script: load_script(script) for script in SCRIPTS}
vsop, ppo = MODULES["vsop_discrete"], MODULES["ppo_discrete"]


def make_args(module, **overrides):
    return dataclasses.replace(module.Args(progress=False, cuda=False), **overrides)


def fixed_agent(module, logits: list[float], value: float, obs_dim: int = 3):
    """An agent (in eval mode: no dropout) whose policy has these logits and whose critic this value, whatever the
    observation."""
    agent = module.Agent(obs_dim, len(logits), make_args(module)).eval()
    actor_out, critic_out = agent.actor[-1], agent.critic[-1]
    with torch.no_grad():
        for layer, bias in ((actor_out, logits), (critic_out, [value])):
            layer.weight.zero_()
            layer.bias.copy_(torch.tensor(bias))
    return agent


def test_defaults_are_the_classic_preset_and_otherwise_the_continuous_twins():
    """The defaults train CartPole-v1 as Table 7 does: the values of configs/classic/ (which also hold the
    authors' settings Table 7 leaves out); every other field is the continuous twin's."""
    for path in sorted(ROOT.glob("*_discrete.py")):
        module, algorithm = load_script(path.stem), path.stem.removesuffix("_discrete")
        values = preset(module, ROOT / "configs" / "classic" / f"{algorithm}.toml")
        args, twin = module.Args(), load_script(f"{algorithm}_continuous").Args()
        assert args.env_id == "CartPole-v1" and args.total_timesteps == 500_000
        assert {key: getattr(args, key) for key in values} == values
        # --clip-action only where there is an action box
        assert not hasattr(args, "clip_action") and twin.clip_action
        rest = set(dataclasses.asdict(args)) - set(values) - {"env_id", "exp_name"}
        assert {k: getattr(args, k) for k in rest} == {k: getattr(twin, k) for k in rest}


@pytest.mark.parametrize("module", MODULES.values(), ids=SCRIPTS)
def test_log_prob_and_entropy_are_those_of_torch_s_categorical(module):
    torch.manual_seed(0)
    agent = module.Agent(3, 5, make_args(module)).eval()
    obs, actions = torch.randn(64, 3), torch.randint(5, (64,))
    logprob, entropy = agent.log_prob_entropy(obs, actions)
    reference = Categorical(logits=agent.actor(obs))
    assert torch.allclose(logprob, reference.log_prob(actions), atol=1e-6)
    assert torch.allclose(entropy, reference.entropy(), atol=1e-6)
    logits = torch.randn(7, 4, 6) * 5
    chosen = torch.randint(6, (7, 4))
    logprob, entropy = module.categorical_log_prob_entropy(logits, chosen)
    assert torch.allclose(logprob, Categorical(logits=logits).log_prob(chosen), atol=1e-5)
    assert torch.allclose(entropy, Categorical(logits=logits).entropy(), atol=1e-5)


def test_actions_are_sampled_from_the_softmax_of_the_logits():
    torch.manual_seed(0)
    agent = fixed_agent(vsop, [math.log(0.2), math.log(0.8), -math.inf], 0.0)
    actions, logits = agent.act(torch.zeros(20_000, 3))
    assert actions.shape == (20_000,) and actions.dtype == torch.int64
    assert set(actions.unique().tolist()) == {0, 1}  # the action of probability 0 never
    assert (actions == 1).float().mean().item() == pytest.approx(0.8, abs=0.01)
    assert torch.equal(logits, agent.actor(torch.zeros(20_000, 3)))


def test_vsop_loss_through_the_categorical_head_on_a_hand_made_batch():
    # pi = (0.25, 0.75), V = 0.5 everywhere; four samples of action, advantage and return
    agent = fixed_agent(vsop, [math.log(0.25), math.log(0.75)], 0.5)
    actions, adv, ret = torch.tensor([0, 1, 1, 0]), torch.tensor([2.0, 1.0, -1.0, -3.0]), torch.tensor([1.5, 0.5, 0, 0])
    args = make_args(vsop, ent_coef=0.1, vf_coef=0.5)
    loss, pg, v, ent, logprob = vsop.minibatch_loss(agent, torch.randn(4, 3), actions, adv, ret, args)
    assert logprob.tolist() == pytest.approx([math.log(0.25), math.log(0.75), math.log(0.75), math.log(0.25)])
    expected_pg = -(2.0 * math.log(0.25) + 1.0 * math.log(0.75)) / 4  # relu: the negative advantages drop out
    expected_v = 0.5 * (1.0 + 0.0 + 0.25 + 0.25) / 4
    expected_ent = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    assert (pg.item(), v.item(), ent.item()) == pytest.approx((expected_pg, expected_v, expected_ent))
    assert loss.item() == pytest.approx(expected_pg - 0.1 * expected_ent + 0.5 * expected_v)


def test_ppo_loss_through_the_categorical_head_on_a_hand_made_batch():
    # pi = (0.5, 0.5) now; the actions were sampled with probabilities 0.4 (ratio 1.25, clipped) and 0.45 (1.11)
    agent = fixed_agent(ppo, [0.0, 0.0], 0.5)
    actions, old_logprobs = torch.tensor([0, 1]), torch.log(torch.tensor([0.4, 0.45]))
    adv, ret, old_values = torch.tensor([1.0, 2.0]), torch.tensor([1.0, 0.0]), torch.tensor([0.0, 0.4])
    args = make_args(ppo, norm_adv=False, clip_vloss=True, clip_coef=0.2, ent_coef=0.1, vf_coef=0.5)
    loss, pg, v, ent, *_ = ppo.minibatch_loss(
        agent, torch.randn(2, 3), actions, old_logprobs, adv, ret, old_values, args
    )
    expected_pg = -(1.0 * 1.2 + 2.0 * (0.5 / 0.45)) / 2
    # sample 1: V 0.5, clipped 0.2: max(0.25, 0.64); sample 2: V 0.5, clipped 0.5: 0.25
    expected_v = 0.5 * (0.64 + 0.25) / 2
    assert (pg.item(), v.item(), ent.item()) == pytest.approx((expected_pg, expected_v, math.log(2)))
    assert loss.item() == pytest.approx(expected_pg - 0.1 * math.log(2) + 0.5 * expected_v)


def test_the_policy_is_the_most_probable_action_for_one_observation_or_a_batch():
    torch.manual_seed(0)
    agent = vsop.Agent(4, 3, make_args(vsop, width=8, activation="tanh")).eval()
    with torch.no_grad():  # not the initial 0.01 gain, so that the most probable action varies with the observation
        agent.actor[-1].weight.normal_()
    policy = vsop.Policy(agent, make_args(vsop, norm_obs=False), {}, torch.device("cpu"))
    obs = np.random.default_rng(0).normal(size=(200, 4)).astype(np.float32)
    with torch.no_grad():
        expected = agent.actor(torch.from_numpy(obs)).argmax(-1).numpy()
    assert len(set(expected.tolist())) > 1
    actions = policy(obs)
    assert actions.dtype == np.int64 and actions.tolist() == expected.tolist()
    assert policy(obs[0]).shape == () and int(policy(obs[0])) == expected[0]
    sampler = vsop.Policy(fixed_agent(vsop, [0.0, 1.0], 0.0, obs_dim=4), make_args(vsop, norm_obs=False), {}, "cpu")
    sampled = sampler(np.repeat(obs[:1], 4000, axis=0), deterministic=False)
    assert int(sampler(obs[0])) == 1 and (sampled == 0).mean() == pytest.approx(1 / (1 + math.e), abs=0.025)


def test_a_box_action_env_is_a_one_line_error_naming_the_continuous_script(tmp_path):
    result = run_script("vsop_discrete", "--env-id", "Pendulum-v1", cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip() == (
        "vsop_discrete.py: error: Pendulum-v1 has a Box action space; vsop_discrete needs a Discrete one "
        "(for Box actions: vsop_continuous.py)"
    )
    assert not (tmp_path / "runs").exists()
    with pytest.raises(
        ppo.UsageError, match=r"MountainCarContinuous-v0 has a Box .*for Box actions: ppo_continuous\.py"
    ):
        ppo.make_envs(make_args(ppo, env_id="MountainCarContinuous-v0"), 1)


@pytest.mark.parametrize("script", SCRIPTS)
def test_classic_preset_on_cartpole_logs_resumes_and_loads(tmp_path, capsys, script, two_visible_gpus):
    """configs/classic/ on CartPole-v1: two batches' worth of steps, the usual tags, then a resume to twice as many
    steps, an evaluation, and the saved policy loaded back; --no-cuda on a machine with two GPUs never initialises
    CUDA."""
    module = MODULES[script]
    config = ROOT / "configs" / "classic" / f"{script.removesuffix('_discrete')}.toml"
    values = preset(module, config)
    batch = values["num_envs"] * values["num_steps"]
    steps = max(2, 1024 // batch) * batch
    flags = ["--config", str(config), "--no-compile", "--no-cuda", "--no-progress", "--log-every", str(steps // 2)]
    assert run_in_process(module, [*flags, "--total-timesteps", str(steps)], tmp_path) == 0
    (run_dir,) = run_dirs(tmp_path)
    assert run_dir.name.startswith(f"CartPole-v1__{config.stem}__1__")
    logged = scalars(run_dir)
    assert LOGGED | OWN_TAGS.get(script.replace("_discrete", "_continuous"), set()) <= set(logged)
    assert [step for step, _ in logged["charts/learning_rate"]] == [steps // 2, steps]
    assert {"histograms/advantages"} <= set(histogram_tags(run_dir))
    returns = [r for _, r in logged["charts/episodic_return"]]
    assert returns and all(1 <= r <= 500 for r in returns)
    capsys.readouterr()

    resumed = ["--resume", str(run_dir), "--total-timesteps", str(2 * steps), "--save-model", "--eval-episodes", "2"]
    assert run_in_process(module, [*resumed, "--no-progress"], tmp_path) == 0
    out = capsys.readouterr().out
    assert f"resuming {run_dir} at global_step={steps}" in out and "eval: mean episodic_return=" in out
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert state["global_step"] == 2 * steps and state["args"]["env_id"] == "CartPole-v1"
    assert [step for step, _ in scalars(run_dir)["eval/episodic_return"]] == [2 * steps] * 2

    policy = module.load_policy(str(run_dir / "model.pt"))
    obs = np.random.default_rng(0).normal(size=(5, 4)).astype(np.float32) * 0.05
    with torch.no_grad():
        expected = policy.agent.actor(torch.from_numpy(obs)).argmax(-1).numpy()  # norm_obs is off in the preset
    assert policy(obs).tolist() == expected.tolist() and policy(obs[0]).shape == ()
    assert int(policy(obs[0])) == expected[0] and set(policy(obs).tolist()) <= {0, 1}
    assert two_visible_gpus == []


@pytest.mark.parametrize("name", ["ppo_continuous", "ppo_discrete", "vsppo_continuous", "ppo_procgen"])
def test_ppo_s_advantage_normalisation_divides_by_the_unbiased_std(name):
    """docs/differences.md, "advantage normalisation": torch's unbiased std (n - 1),
    as the authors' torch scripts; their JAX scripts divide by the population std (n)."""
    module = load_script(name)
    ratios, adv = torch.tensor([1.1, 0.9, 1.0, 1.0], dtype=torch.float64), torch.tensor([1.0, 2.0, 3.0, 6.0])
    zeros = torch.zeros(4, dtype=torch.float64)
    args = make_args(module, norm_adv=True, clip_coef=0.2, ent_coef=0.0)
    _, pg, *_ = module.ppo_loss(ratios.log(), zeros, zeros, zeros, zeros, adv.double(), zeros, args)
    centred = adv.double() - 3.0
    unbiased, population = (centred.square().sum() / 3).sqrt(), (centred.square().sum() / 4).sqrt()
    assert pg.item() == pytest.approx(-(ratios * centred / unbiased).mean().item(), rel=1e-6)
    assert pg.item() != pytest.approx(-(ratios * centred / population).mean().item(), rel=1e-3)
