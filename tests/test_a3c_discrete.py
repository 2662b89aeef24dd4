"""Tests of a3c_discrete.py: the A3C loss through the categorical head, the classic preset on CartPole-v1 (Adam),
and the policy it saves.

Everything else is the code of a3c_continuous.py (tests/test_script_family.py), tested with it; the categorical
head is the other discrete scripts' (tests/test_discrete.py).
"""

import dataclasses
import math

import numpy as np
import pytest
import torch

from tests.harness import ROOT, histogram_tags, load_script, preset, run_dirs, scalars
from tests.test_continuous_runs import LOGGED, run_in_process
from tests.test_discrete import fixed_agent

# imported once, at collection
a3c = load_script("a3c_discrete")
PRESET = ROOT / "configs" / "classic" / "a3c.toml"


def make_args(**overrides):
    return dataclasses.replace(a3c.Args(progress=False, cuda=False), **overrides)


def test_defaults_are_table_7_s_with_adam():
    """CartPole-v1 with the classic preset: the authors' classic A3C takes Adam, where Table 3's takes RMSprop."""
    args = a3c.Args()
    assert (args.env_id, args.optimizer, args.num_envs, args.num_steps) == ("CartPole-v1", "adam", 8, 4)


def test_loss_through_the_categorical_head_on_a_hand_made_batch():
    # pi = (0.25, 0.75), V = 0.5 everywhere; four samples of action, advantage and return
    agent = fixed_agent(a3c, [math.log(0.25), math.log(0.75)], 0.5)
    actions, adv, ret = torch.tensor([0, 1, 1, 0]), torch.tensor([2.0, 1.0, -1.0, -3.0]), torch.tensor([1.5, 0.5, 0, 0])
    args = make_args(ent_coef=0.1, vf_coef=1.0)
    loss, pg, v, ent, logprob = a3c.minibatch_loss(agent, torch.randn(4, 3), actions, adv, ret, args)
    log_pi = [math.log(0.25), math.log(0.75), math.log(0.75), math.log(0.25)]
    assert logprob.tolist() == pytest.approx(log_pi)
    # the plain advantage: the negative ones count too (VSOP's relu would drop them)
    expected_pg = -sum(a * lp for a, lp in zip([2.0, 1.0, -1.0, -3.0], log_pi)) / 4
    expected_v = 0.5 * (1.0 + 0.0 + 0.25 + 0.25) / 4
    expected_ent = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    assert (pg.item(), v.item(), ent.item()) == pytest.approx((expected_pg, expected_v, expected_ent))
    assert loss.item() == pytest.approx(expected_pg - 0.1 * expected_ent + 1.0 * expected_v)


def test_a_box_action_env_is_refused_naming_the_continuous_script():
    with pytest.raises(a3c.UsageError, match=r"Pendulum-v1 has a Box .*for Box actions: a3c_continuous\.py"):
        a3c.make_envs(make_args(env_id="Pendulum-v1"), 1)


@pytest.mark.slow
def test_classic_preset_on_cartpole_trains_with_adam_and_saves_a_policy(tmp_path, capsys):
    """configs/classic/a3c.toml on CartPole-v1, synchronously: the usual tags, Adam's state in the checkpoint, and
    the saved policy on one observation and on a batch."""
    values = preset(a3c, PRESET)
    assert (values["optimizer"], values["adam_eps"], values["vf_coef"]) == ("adam", 1e-5, 1.0)
    steps = 64 * values["num_envs"] * values["num_steps"]  # 2048
    flags = ["--config", str(PRESET), "--no-compile", "--no-cuda", "--no-progress", "--log-every", str(steps // 2)]
    assert run_in_process(a3c, [*flags, "--total-timesteps", str(steps), "--save-model"], tmp_path) == 0
    assert f"iteration 64/64, global_step={steps}" in capsys.readouterr().out
    (run_dir,) = run_dirs(tmp_path)
    assert run_dir.name.startswith("CartPole-v1__a3c__1__")
    logged = scalars(run_dir)
    assert LOGGED <= set(logged)
    assert [step for step, _ in logged["charts/learning_rate"]] == [steps // 2, steps]
    assert logged["charts/learning_rate"][0][1] == pytest.approx(5.5e-4 / 2, rel=0.05)  # annealed
    assert {"histograms/advantages"} <= set(histogram_tags(run_dir))
    returns = [r for _, r in logged["charts/episodic_return"]]
    assert returns and all(1 <= r <= 500 for r in returns)
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert state["args"]["optimizer"] == "adam" and state["global_step"] == steps
    assert set(state["optimizer"]["state"][0]) == {"step", "exp_avg", "exp_avg_sq"}
    assert state["optimizer"]["param_groups"][0]["eps"] == 1e-5

    policy = a3c.load_policy(str(run_dir / "model.pt"))
    obs = np.random.default_rng(0).normal(size=(5, 4)).astype(np.float32) * 0.05
    with torch.no_grad():
        expected = policy.agent.actor(torch.from_numpy(obs)).argmax(-1).numpy()  # norm_obs is off in the preset
    actions = policy(obs)
    assert actions.shape == (5,) and actions.dtype == np.int64 and actions.tolist() == expected.tolist()
    assert policy(obs[0]).shape == () and int(policy(obs[0])) == expected[0]
