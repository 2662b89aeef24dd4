"""dpo_continuous.py and dpo_discrete.py: DPO's loss on hand-made batches, its defaults, its Classic Control
preset, and short real runs of both scripts.

Everything else of the two scripts is ppo_continuous.py's and ppo_discrete.py's code
(tests/test_script_family.py), tested with those.
"""

import dataclasses
import itertools
import math

import pytest
import torch

from tests.harness import ROOT, histogram_tags, load_script, preset, run_dirs, run_in_process, scalars
from tests.test_continuous_runs import LOGGED, OWN_TAGS
from tests.test_discrete import fixed_agent

SCRIPTS = ["dpo_continuous", "dpo_discrete"]
# imported once, at collection
MODULES = {script: load_script(script) for script in SCRIPTS}
dpo, dpo_discrete = MODULES["dpo_continuous"], MODULES["dpo_discrete"]
CLASSIC = ROOT / "configs" / "classic" / "dpo.toml"


def make_args(module=dpo, **overrides):
    return dataclasses.replace(module.Args(progress=False, cuda=False), **overrides)


def drift(r: float, a: float, alpha: float = 2.0, beta: float = 0.6) -> float:
    """DPO's drift for one sample, written out."""
    if a >= 0:
        x, scale = (r - 1) * a, alpha
    else:
        x, scale = math.log(r) * a, beta
    return max(0.0, x - scale * math.tanh(x / scale))


def loss_of(ratios, advantages, **overrides):
    """dpo_loss with these ratios and advantages, V = R everywhere (no value loss) and no entropy bonus."""
    n = len(ratios)
    args = make_args(**{"norm_adv": False, "ent_coef": 0.0, **overrides})
    logprob = torch.log(torch.tensor(ratios, dtype=torch.float64))
    zeros = torch.zeros(n, dtype=torch.float64)
    return dpo.dpo_loss(logprob, zeros, zeros, zeros, zeros, torch.tensor(advantages, dtype=torch.float64), zeros, args)


def test_the_actor_loss_on_a_hand_made_batch_covers_both_branches_of_the_drift():
    # A >= 0 with r above 1 (alpha's branch, drift > 0), A < 0 with r below 1 (beta's branch, drift > 0),
    # r = 1 (no drift), and A < 0 with r above 1 (log(r) A < 0: the relu leaves no drift)
    ratios, advantages = [1.5, 0.5, 1.0, 1.2], [1.0, -1.0, 2.0, -0.5]
    drifts = [0.5 - 2 * math.tanh(0.25), math.log(2) - 0.6 * math.tanh(math.log(2) / 0.6), 0.0, 0.0]
    assert drifts[0] == pytest.approx(0.01016, abs=1e-5) and drifts[1] == pytest.approx(0.20146, abs=1e-5)
    assert [drift(r, a) for r, a in zip(ratios, advantages)] == pytest.approx(drifts)
    _, pg_loss, *_ = loss_of(ratios, advantages)
    expected = -sum(r * a - d for r, a, d in zip(ratios, advantages, drifts)) / 4
    assert pg_loss.item() == pytest.approx(expected, rel=1e-9)
    # alpha acts only where A >= 0, beta only where A < 0
    _, wider_alpha, *_ = loss_of(ratios[:1], advantages[:1], alpha=4.0, beta=5.0)
    assert wider_alpha.item() == pytest.approx(-(1.5 - drift(1.5, 1.0, alpha=4.0)))
    _, wider_beta, *_ = loss_of(ratios[1:2], advantages[1:2], alpha=5.0, beta=1.2)
    assert wider_beta.item() == pytest.approx(-(-0.5 - drift(0.5, -1.0, beta=1.2)))


def test_the_drift_is_zero_at_r_1_and_never_negative():
    ratios = [0.1, 0.5, 0.9, 0.99, 1.0, 1.01, 1.1, 2.0, 10.0]
    advantages = [-5.0, -1.0, -0.3, 0.0, 0.3, 1.0, 5.0]
    for r, a in itertools.product(ratios, advantages):
        _, pg_loss, *_ = loss_of([r], [a])
        measured = pg_loss.item() + r * a  # drift = pg_loss + r A for one sample
        assert measured >= -1e-12 and measured == pytest.approx(drift(r, a), abs=1e-12), (r, a)
        if r == 1.0:
            assert measured == 0.0
    # at r = 1 the drift's gradient is 0 too: the policy gradient is the plain one, -A / n per sample
    logprob = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    zeros = torch.zeros(3, dtype=torch.float64)
    adv = torch.tensor([2.0, -1.0, 0.5], dtype=torch.float64)
    _, pg_loss, *_ = dpo.dpo_loss(logprob, zeros, zeros, zeros, zeros, adv, zeros, make_args(norm_adv=False))
    pg_loss.backward()
    assert logprob.grad.tolist() == pytest.approx((-adv / 3).tolist())


def test_the_branch_is_chosen_by_the_normalised_advantage():
    # advantages (3, 1) normalise to (0.707, -0.707) by torch's unbiased std (docs/differences.md,
    # "advantage normalisation"; the population std would give (1, -1)): the second sample takes
    # beta's branch
    ratios, advantages = [1.0, 0.5], [3.0, 1.0]
    normalised = [1 / math.sqrt(2), -1 / math.sqrt(2)]
    _, pg_loss, *_ = loss_of(ratios, advantages, norm_adv=True)
    expected = -sum(r * a - drift(r, a) for r, a in zip(ratios, normalised)) / 2
    assert drift(0.5, normalised[1]) > 0
    assert pg_loss.item() == pytest.approx(expected, rel=1e-6)


def test_value_loss_entropy_and_total():
    value, old_value, returns = torch.tensor([0.5, 0.5]), torch.tensor([0.0, 0.4]), torch.tensor([1.0, 0.0])
    logprob, entropy, adv = torch.zeros(2), torch.tensor([1.0, 2.0]), torch.tensor([1.0, -1.0])
    args = make_args(norm_adv=False, ent_coef=0.1, vf_coef=0.5)
    loss, pg, v, ent, *_ = dpo.dpo_loss(logprob, logprob, entropy, value, old_value, adv, returns, args)
    assert v.item() == pytest.approx((0.25 + 0.25) / 2)  # mean((V - R)^2), no clipping by default
    assert (pg.item(), ent.item()) == pytest.approx((0.0, 1.5))
    assert loss.item() == pytest.approx(0.0 - 0.1 * 1.5 + 0.5 * 0.25)
    clipped = dataclasses.replace(args, clip_vloss=True)
    _, _, v, *_ = dpo.dpo_loss(logprob, logprob, entropy, value, old_value, adv, returns, clipped)
    # sample 1: V 0.5, clipped to 0.2: max(0.25, 0.64); sample 2: V 0.5, within the clip: 0.25
    assert v.item() == pytest.approx(0.5 * (0.64 + 0.25) / 2)


def test_the_loss_through_the_categorical_head():
    # pi = (0.5, 0.5); the actions were sampled with probabilities 0.4 (r = 1.25) and 0.6 (r = 5/6)
    agent = fixed_agent(dpo_discrete, [0.0, 0.0], 0.5)
    actions, old_logprobs = torch.tensor([0, 1]), torch.log(torch.tensor([0.4, 0.6]))
    adv, ret, old_values = torch.tensor([1.0, -2.0]), torch.tensor([1.0, 0.0]), torch.tensor([0.0, 0.4])
    args = make_args(dpo_discrete, norm_adv=False, clip_vloss=False, ent_coef=0.1, vf_coef=0.5)
    loss, pg, v, ent, *_ = dpo_discrete.minibatch_loss(
        agent, torch.randn(2, 3), actions, old_logprobs, adv, ret, old_values, args
    )
    ratios = [1.25, 0.5 / 0.6]
    expected_pg = -sum(r * a - drift(r, a) for r, a in zip(ratios, [1.0, -2.0])) / 2
    assert drift(ratios[0], 1.0) > 0 and drift(ratios[1], -2.0) > 0
    assert (pg.item(), v.item(), ent.item()) == pytest.approx((expected_pg, 0.25, math.log(2)), rel=1e-6)
    assert loss.item() == pytest.approx(expected_pg - 0.1 * math.log(2) + 0.5 * 0.25, rel=1e-6)


def test_defaults_are_ppo_s_but_the_value_clipping_and_the_drift():
    ppo = load_script("ppo_continuous").Args()
    ours = dpo.Args()
    assert (ours.clip_vloss, ours.alpha, ours.beta) == (False, 2.0, 0.6)
    same = dataclasses.replace(ours, clip_vloss=True, exp_name=ppo.exp_name)
    assert {k: v for k, v in dataclasses.asdict(same).items() if k not in ("alpha", "beta")} == dataclasses.asdict(ppo)


@pytest.mark.parametrize("flags", [{"alpha": 0.0}, {"beta": -0.6}])
def test_a_drift_scale_that_is_not_positive_is_refused(flags):
    with pytest.raises(dpo.UsageError, match=r"^--alpha and --beta must be positive, got "):
        dpo.validate_args(make_args(**flags))


@pytest.mark.parametrize("module", MODULES.values(), ids=SCRIPTS)
def test_the_classic_preset_is_table_7_and_the_authors_code(module):
    values = preset(module, CLASSIC)
    table_7 = dict(learning_rate=1e-3, num_envs=4, num_steps=4, gamma=0.99, gae_lambda=1.0, num_minibatches=1)
    table_7 |= dict(update_epochs=10, max_grad_norm=5.0, width=64, activation="tanh", clip_coef=0.2, ent_coef=0.01)
    # dpo_classic.py and tune_dpo_classic.py: its value loss is clipped whatever CLIP_VLOSS says
    authors = dict(total_timesteps=500_000, anneal_lr=True, adam_eps=1e-5, vf_coef=0.5, norm_adv=True)
    authors |= dict(clip_vloss=True, norm_obs=False, norm_reward=False, alpha=2.0, beta=0.6)
    assert values == table_7 | authors
    module.validate_args(dataclasses.replace(make_args(module), **values))


@pytest.mark.parametrize("script, env_id", [("dpo_discrete", "CartPole-v1"), ("dpo_continuous", "Pendulum-v1")])
def test_a_short_run_of_the_classic_preset_logs_the_usual_tags(tmp_path, capsys, script, env_id):
    module = MODULES[script]
    steps = 832  # 52 iterations of the preset's 4 x 4 steps: 208 per env, past the end of a Pendulum episode
    flags = ["--config", str(CLASSIC), "--env-id", env_id, "--total-timesteps", str(steps), "--no-compile"]
    flags += ["--no-cuda", "--no-progress", "--log-every", str(steps // 2), "--eval-episodes", "1"]
    assert run_in_process(module, flags, tmp_path) == 0
    out = capsys.readouterr().out
    assert f"iteration 52/52, global_step={steps}" in out and "eval: mean episodic_return=" in out
    (run_dir,) = run_dirs(tmp_path)
    assert run_dir.name.startswith(f"{env_id}__dpo__1__")
    logged = scalars(run_dir)
    assert LOGGED | OWN_TAGS["ppo_continuous"] <= set(logged)
    assert [step for step, _ in logged["charts/learning_rate"]] == [steps // 2, steps]
    assert all(math.isfinite(v) for _, v in logged["losses/policy_loss"] + logged["losses/value_loss"])
    assert "histograms/advantages" in histogram_tags(run_dir)
    assert logged["charts/episodic_return"]
