"""The EnvPool family (vsop_envpool.py, ppo_envpool.py, a3c_envpool.py, dpo_envpool.py): Table 6's defaults, the
VSOP loss, the rollout over EnvPool's reset steps, the normalisation over all envs, real runs on Hopper-v4, and the
CUDA path (as tests/test_cuda_path.py for the other families) with benchmark/gpu_check.py on the CPU."""

import dataclasses
import inspect
import json
import math
import os
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmark import gpu_check
from tests import cuda_fakes
from tests.envpool_fakes import FakeMujoco
from tests.harness import ROOT, load_script, preset, run_in_process, run_script, scalars

ALGORITHMS = ("vsop", "ppo", "a3c", "dpo")
scripts = {algo: load_script(f"{algo}_envpool") for algo in ALGORITHMS}
vsop = scripts["vsop"]


def make_args(script=vsop, **overrides):
    return dataclasses.replace(script.Args(progress=False, cuda=False), **overrides)


# ---------------------------------------------------------------- defaults and configuration

# the paper's Table 6 (Brax-MuJoCo): learning rate, envs, steps, gamma, lambda, minibatches, epochs, max grad
# norm, width, activation, entropy coefficient (and the clip epsilon of PPO and DPO)
TABLE_6 = {
    "ppo": (4.5e-4, 2048, 10, 0.99, 0.714, 32, 3, 3.3, 512, "relu", 0.0),
    "vsop": (1e-4, 2048, 10, 0.99, 1.0, 64, 2, 3.7, 512, "relu", 0.0),
    "a3c": (7e-4, 2048, 5, 0.99, 0.97, 2, 1, 1.0, 128, "relu", 0.0),
    "dpo": (2e-4, 2048, 10, 0.99, 0.942, 32, 6, 0.4, 512, "relu", 0.0),
}
TABLE_6_FIELDS = (
    "learning_rate",
    "num_envs",
    "num_steps",
    "gamma",
    "gae_lambda",
    "num_minibatches",
    "update_epochs",
    "max_grad_norm",
    "width",
    "activation",
    "ent_coef",
)


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_defaults_are_table_6_and_the_authors_brax_scripts(algo):
    a = scripts[algo].Args()
    assert tuple(getattr(a, name) for name in TABLE_6_FIELDS) == TABLE_6[algo]
    # what Table 6 leaves out, as the authors' *_mujoco_jax.py: 5e7 steps, Adam with eps 1e-5, LR annealing,
    # observation and reward normalisation
    assert (a.total_timesteps, a.adam_eps, a.anneal_lr) == (50_000_000, 1e-5, True)
    assert a.norm_obs and a.norm_reward
    if algo in ("ppo", "dpo"):
        assert a.clip_coef == 0.2 and a.norm_adv
        # docs/differences.md, dpo_envpool.py's "value clipping": tune_dpo_mujoco.py's
        # CLIP_VLOSS False, where dpo_mujoco_jax.py defaults to True
        assert a.clip_vloss == (algo == "ppo")
    # their VSOP and A3C weigh mean((V - R)^2) by 0.5: 1.0 on these scripts' 0.5 * mean((V - R)^2)
    assert a.vf_coef == {"vsop": 1.0, "a3c": 1.0, "ppo": 0.5, "dpo": 0.5}[algo]
    if algo == "vsop":  # their Brax VSOP: no dropout, no spectral normalisation, plain Adam
        assert (a.dropout_rate, a.spectral_norm, a.num_weight_decay) == (0.0, False, float("inf"))
    if algo == "a3c":  # their Brax A3C is synchronous, with Adam
        assert a.optimizer == "adam"


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_each_script_s_config_holds_its_defaults(algo):
    script = scripts[algo]
    values = preset(script, ROOT / "configs" / "envpool" / f"{algo}.toml")
    defaults = script.Args()
    assert {key: getattr(defaults, key) for key in values} == values
    assert set(TABLE_6_FIELDS) <= set(values)
    script.validate_args(dataclasses.replace(defaults, **values))


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_torch_and_envpool_each_get_every_core_by_default(algo, monkeypatch):
    """docs/envpool.md, "Threads": the rollout alternates between the two, so each takes every core (measured faster on
    2 cores than one each); a negative count is refused."""
    script = scripts[algo]
    a = script.Args()
    assert (a.torch_threads, a.env_threads) == (0, 0)
    threads = []  # the threads make_envs asks EnvPool for

    def make_pool(env_id, num_envs, seed, num_threads):
        threads.append(num_threads)
        return FakeMujoco([2] * num_envs)

    monkeypatch.setattr(script, "make_pool", make_pool)
    for env_threads in (0, 3):
        script.make_envs(dataclasses.replace(a, num_envs=2, env_threads=env_threads), torch.device("cpu"), 1)
    assert threads == [script.cores(), 3] and script.cores() == len(os.sched_getaffinity(0))
    with pytest.raises(script.UsageError, match="--torch-threads must not be negative, got -1"):
        script.validate_args(make_args(script, torch_threads=-1))


def test_ppo_s_advantage_normalisation_divides_by_the_unbiased_std():
    """docs/differences.md, "advantage normalisation" (tests/test_discrete.py for the other
    families; dpo_envpool.py's loss is dpo_continuous.py's, below)."""
    ppo = scripts["ppo"]
    ratios, adv = torch.tensor([1.1, 0.9, 1.0, 1.0], dtype=torch.float64), torch.tensor([1.0, 2.0, 3.0, 6.0]).double()
    zeros = torch.zeros(4, dtype=torch.float64)
    args = make_args(ppo, norm_adv=True, clip_coef=0.2, ent_coef=0.0)
    _, pg, *_ = ppo.ppo_loss(ratios.log(), zeros, zeros, zeros, zeros, adv, zeros, args)
    assert pg.item() == pytest.approx(-(ratios * (adv - 3.0) / (adv - 3.0).std()).mean().item(), rel=1e-6)


def test_dpo_loss_is_dpo_continuous_s():
    assert inspect.getsource(scripts["dpo"].dpo_loss) == inspect.getsource(load_script("dpo_continuous").dpo_loss)


@pytest.mark.parametrize("algo", ALGORITHMS)
@pytest.mark.parametrize(
    "env_id, message",
    [
        ("Hopper-v3", "'Hopper-v3' is not one of EnvPool's MuJoCo tasks: Ant-v4, HalfCheetah-v4, Hopper-v4"),
        ("CartPole-v1", "'CartPole-v1' is not one of EnvPool's MuJoCo tasks: Ant-v4, HalfCheetah-v4"),
        ("Pong-v5", "'Pong-v5' is not one of EnvPool's MuJoCo tasks: Ant-v4"),
    ],
)
def test_an_id_that_is_no_mujoco_task_is_refused(algo, env_id, message):
    """docs/differences.md, `*_envpool.py`, physics: EnvPool's Gymnasium MuJoCo tasks."""
    with pytest.raises(scripts[algo].UsageError, match=message):
        scripts[algo].validate_args(make_args(scripts[algo], env_id=env_id))


def test_bad_input_is_one_line_and_exit_code_2(tmp_path):
    result = run_script("vsop_envpool", "--env-id", "Hoper-v4", "--env-threads", "1", cwd=tmp_path, timeout=120)
    assert result.returncode == 2
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("vsop_envpool.py: error: 'Hoper-v4' is not one of EnvPool's MuJoCo tasks: Ant-v4, ")
    assert not (tmp_path / "runs").exists()


def test_a_config_s_fields_are_flags_that_tyro_checks_and_its_name_is_the_exp_name(tmp_path):
    """--config: the file's fields are flags before the command line's (which override them), its stem the default
    exp name; a misspelt key gets tyro's own message and exit code 2, before anything is written."""
    config = tmp_path / "small.toml"
    config.write_text('learning_rate = 3e-4\nnorm_obs = false\nactivation = "tanh"\n')
    args = vsop.parse_args(["--config", str(config), "--activation", "relu"])
    assert (args.exp_name, args.learning_rate, args.norm_obs, args.activation) == ("small", 3e-4, False, "relu")
    config.write_text("lerning_rate = 3e-4\n")
    result = run_script("vsop_envpool", "--config", str(config), cwd=tmp_path, timeout=120)
    assert result.returncode == 2 and "Perhaps you meant" in result.stderr and "--learning-rate" in result.stderr
    assert not (tmp_path / "runs").exists()


# ---------------------------------------------------------------- loss


def test_vsop_loss_weighs_log_pi_by_relu_of_the_advantage_without_a_ratio():
    logprob = torch.tensor([-1.0, -2.0, -0.5, -3.0], requires_grad=True)
    entropy = torch.tensor([1.0, 1.0, 2.0, 2.0])
    value = torch.tensor([0.0, 1.0, 2.0, 3.0])
    adv = torch.tensor([2.0, -1.0, 0.5, -4.0])
    ret = torch.tensor([1.0, 1.0, 1.0, 1.0])
    loss, pg, v, ent = vsop.vsop_loss(logprob, entropy, value, adv, ret, make_args(vf_coef=1.0, ent_coef=0.1))
    assert pg.item() == pytest.approx(-(2.0 * -1.0 + 0.5 * -0.5) / 4)  # = 0.5625: relu(A) log pi
    assert v.item() == pytest.approx(0.5 * (1 + 0 + 1 + 4) / 4)
    assert loss.item() == pytest.approx(0.5625 - 0.1 * 1.5 + 1.0 * 0.75)
    pg.backward()
    # the gradient in log pi is -relu(A) / n whatever log pi is: no probability ratio
    assert logprob.grad.tolist() == pytest.approx([-2.0 / 4, 0.0, -0.5 / 4, 0.0])


def test_gae_in_torch_hand_computed_with_a_done_in_the_middle():
    rewards, values = torch.tensor([[1.0], [2.0], [3.0]]), torch.tensor([[0.5], [1.0], [1.5]])
    dones, next_values = torch.tensor([[0.0], [1.0], [0.0]]), torch.tensor([[1.0], [0.0], [2.0]])
    adv = vsop.gae(rewards, values, next_values, dones, gamma=0.9, lam=0.5)
    d2 = 3.0 + 0.9 * 2.0 - 1.5
    d1 = 2.0 - 1.0  # terminal: no bootstrap, and the lambda-return is cut
    d0 = 1.0 + 0.9 * 1.0 - 0.5
    assert adv[:, 0].tolist() == pytest.approx([d0 + 0.45 * d1, d1, d2])


# ---------------------------------------------------------------- EnvPool's reset steps and normalisation


def rollout_on(fake: FakeMujoco, script=vsop, num_steps: int = 4, rollouts: int = 1, **overrides):
    """rollouts rollouts of a small agent on the fake, and the episodes they logged."""
    args = make_args(script, num_envs=fake.num_envs, num_steps=num_steps, width=8, **overrides)
    envs = script.EnvPoolVector(fake, fake.num_envs, args, torch.device("cpu"))
    envs.reset()
    agent = script.Agent(3, 2, args)
    episodes, timings = [], dict.fromkeys(("env", "act"), 0.0)
    with torch.inference_mode():
        batches = [
            script.collect_rollout(
                agent, envs, args, torch.device("cpu"), lambda *episode: episodes.append(episode), timings
            )
            for _ in range(rollouts)
        ]
    return batches, episodes, timings


def test_no_reset_step_enters_the_batch_and_episodes_are_raw():
    """docs/differences.md, `*_envpool.py`: the rows "reset steps", "episodes logged" and
    "action clipping"."""
    fake = FakeMujoco([2, 3, 5])
    (batch,), episodes, timings = rollout_on(fake, norm_obs=False, norm_reward=True)
    assert fake.reset_steps > 0
    t, env = batch.obs[..., 0].T, batch.obs[..., 1].T
    assert env.tolist() == [[0] * 4, [1] * 4, [2] * 4]
    # each env's transitions in order, the step within the episode restarting at 0: no final observation (the
    # one a reset step acts on) is among them
    assert t.tolist() == [[0, 1, 0, 1], [0, 1, 2, 0], [0, 1, 2, 3]]
    assert batch.dones.T.tolist() == [[0, 1, 0, 1], [0, 0, 1, 0], [0, 0, 0, 0]]
    assert batch.next_obs[:, 0].tolist() == [2, 1, 4]  # each env's observation after its 4th transition
    # env 2 had its 4 transitions after 4 steps and waited for the 5th, which the others' resets needed
    assert [ids.tolist() for ids in fake.stepped] == [[0, 1, 2]] * 4 + [[0, 1]]
    # every finished episode, with its raw return L * (1 + e) and length L, and the rewards of the batch scaled
    assert sorted((round(r, 6), n) for _, r, n in episodes) == [(2.0, 2), (2.0, 2), (6.0, 3)]
    assert not torch.allclose(batch.rewards, torch.tensor([1.0, 2.0, 3.0]).expand(4, 3))
    assert all(np.abs(a).max() <= 1.0 for a in fake.actions)  # clipped to the action box
    assert timings["env"] > 0 and timings["act"] > 0


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_every_env_step_but_the_reset_steps_is_in_a_batch(algo):
    """docs/differences.md, `*_envpool.py`, "reset steps": no env steps past its
    num_steps, so the steps counted (num_envs x num_steps a rollout) are every env step that is a transition, and
    each env's transitions run on from one rollout to the next with no step left out."""
    lengths, T, rollouts = [2, 3, 7, 20], 5, 4
    fake = FakeMujoco(lengths)
    batches, episodes, _ = rollout_on(fake, scripts[algo], num_steps=T, rollouts=rollouts, norm_obs=False)
    stepped = sum(len(ids) for ids in fake.stepped)
    assert stepped - fake.reset_steps == rollouts * T * len(lengths)
    for e, length in enumerate(lengths):
        t = torch.cat([b.obs[:, e, 0] for b in batches]).tolist()
        assert t == [i % length for i in range(rollouts * T)]  # episode after episode, no transition skipped
    # every episode that ended in a transition, and no other: none ended in a step that no batch holds
    expected = [(length * (1 + e), length) for e, length in enumerate(lengths) for _ in range(rollouts * T // length)]
    assert sorted((round(r), n) for _, r, n in episodes) == sorted(expected)


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_values_for_gae_bootstrap_from_the_next_state_and_not_past_an_end(algo):
    """Hand-made: V(obs) = obs[0] + 10 obs[1]; the state after step t is row t + 1, after the last row next_obs,
    and its value is 0 where the episode ended at step t."""
    script = scripts[algo]
    obs = torch.tensor([[[1.0, 0.0], [2.0, 1.0]], [[3.0, 0.0], [4.0, 1.0]], [[5.0, 0.0], [6.0, 1.0]]])
    dones = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    next_obs = torch.tensor([[7.0, 0.0], [8.0, 1.0]])
    batch = script.Batch(obs, torch.zeros(3, 2, 1), torch.zeros(3, 2), torch.zeros(3, 2), dones, next_obs)
    seen = []

    def value_fn(x):
        seen.append(len(x))
        return x[:, 0] + 10 * x[:, 1]

    values, next_values = script.values_for_gae(batch, value_fn)
    assert seen == [8]  # every state in one call
    assert values.tolist() == [[1.0, 12.0], [3.0, 14.0], [5.0, 16.0]]
    assert next_values.tolist() == [[3.0, 0.0], [0.0, 16.0], [7.0, 18.0]]


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_a_rollout_s_advantages_are_gae_cut_at_each_end(algo):
    """A rollout on the fake with a critic fixed at V = 1.5: the advantages are GAE over the batch's rewards, with
    no bootstrap from the state after a terminal step and the lambda-return cut there, worked out by hand."""
    script, T, c = scripts[algo], 4, 1.5
    fake = FakeMujoco([2, 3, 5])
    args = make_args(script, num_envs=3, num_steps=T, width=8, norm_obs=False, norm_reward=False)
    envs = script.EnvPoolVector(fake, 3, args, torch.device("cpu"))
    envs.reset()
    agent = script.Agent(3, 2, args)
    last = [m for m in agent.critic.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_(), last.bias.fill_(c)
    timings = dict.fromkeys(("env", "act", "values"), 0.0)
    batch = script.rollout_and_advantages(agent, envs, args, torch.device("cpu"), lambda *_: None, timings)
    gamma, lam = args.gamma, args.gae_lambda
    # raw rewards 1 + e at every transition; episodes of env 0 end at its steps 1 and 3, of env 1 at step 2
    assert batch.rewards.T.tolist() == [[1.0] * 4, [2.0] * 4, [3.0] * 4]
    ends = {(0, 1), (0, 3), (1, 2)}
    for e in range(3):
        advantage = 0.0
        for t in reversed(range(T)):
            end = (e, t) in ends
            delta = 1.0 + e + (0.0 if end else gamma * c) - c
            advantage = delta + (0.0 if end else gamma * lam * advantage)
            assert batch.advantages[t, e].item() == pytest.approx(advantage, rel=1e-5), (e, t)
    torch.testing.assert_close(batch.values, torch.full((T, 3), c))
    torch.testing.assert_close(batch.returns, batch.advantages + c)


def test_shift_value_bias_makes_the_mean_value_the_mean_discounted_return():
    """--value-bias-from-returns on a hand-made batch: rewards -1, -2 | -3, the episode ending at step 1, gamma 0.5:
    the discounted returns (to the end of the episode or of the rollout) are -2, -2, -3, and the critic's output
    bias moves by their mean -7/3 less the mean value; the values and advantages are computed again as
    rollout_and_advantages computes them."""
    args = make_args(num_envs=1, num_steps=3, width=8, gamma=0.5, gae_lambda=0.9, dropout_rate=0.0)
    torch.manual_seed(0)
    agent = vsop.Agent(2, 1, args)
    rewards, dones = torch.tensor([[-1.0], [-2.0], [-3.0]]), torch.tensor([[0.0], [1.0], [0.0]])
    batch = vsop.Batch(torch.randn(3, 1, 2), torch.zeros(3, 1, 1), torch.zeros(3, 1), rewards, dones, torch.randn(1, 2))

    def values():
        with torch.inference_mode(), vsop.fixed_spectral_norm(agent):
            return vsop.values_for_gae(batch, lambda x: vsop.posterior_value(agent, x, args))

    batch.values, _ = values()
    mean_value, bias = batch.values.mean().item(), agent.critic[-1].bias.item()
    vsop.shift_value_bias(agent, batch, args)
    assert batch.values.mean().item() == pytest.approx(-7 / 3, abs=1e-5)
    assert agent.critic[-1].bias.item() - bias == pytest.approx(-7 / 3 - mean_value, abs=1e-5)
    expected_values, next_values = values()
    torch.testing.assert_close(batch.values, expected_values)
    torch.testing.assert_close(batch.advantages, vsop.gae(rewards, expected_values, next_values, dones, 0.5, 0.9))


def test_value_bias_from_returns_shifts_once_after_the_first_rollout_and_the_note_comes_once(
    tmp_path, monkeypatch, capsys
):
    """vsop_envpool.py on the fake, 10 iterations: without --value-bias-from-returns shift_value_bias is never
    called, with it once, right after the first rollout. With a threshold above 1 (every iteration has few
    positive advantages), the note comes once, at the 10th iteration (a tenth of the run, at least 10); the
    fraction and the mean of the advantages are logged every log_every steps."""
    monkeypatch.setattr(
        vsop, "make_envs", lambda args, device, seed: vsop.EnvPoolVector(FakeMujoco([2, 3, 5]), 3, args, device)
    )
    monkeypatch.setattr(vsop, "FEW_POSITIVE", 1.01)
    rollouts, shifted = [], []  # the rollouts so far of the run; at each shift, how many
    rollout, shift = vsop.rollout_and_advantages, vsop.shift_value_bias
    monkeypatch.setattr(vsop, "rollout_and_advantages", lambda *a: rollouts.append(1) or rollout(*a))
    monkeypatch.setattr(vsop, "shift_value_bias", lambda *a: shifted.append(len(rollouts)) or shift(*a))
    flags = [
        "--num-envs",
        "3",
        "--num-steps",
        "4",
        "--num-minibatches",
        "2",
        "--total-timesteps",
        "120",
        "--width",
        "8",
    ]
    flags += ["--no-compile", "--no-cuda", "--torch-threads", "1", "--checkpoint-every", "0", "--log-every", "1"]
    for flag, expected in (([], []), (["--value-bias-from-returns"], [1])):
        rollouts.clear()
        folder = tmp_path / ("shifted" if flag else "default")
        folder.mkdir()
        assert run_in_process(vsop, [*flags, *flag, "--no-progress"], folder) == 0
        assert shifted == expected and len(rollouts) == 10
        note = vsop.FEW_POSITIVE_NOTE.format(share=1.01, count=10, window=10)
        assert [line for line in capsys.readouterr().out.splitlines() if line.startswith("note:")] == [note]
        (run_dir,) = (folder / "runs").iterdir()
        logged = scalars(run_dir)
        assert [step for step, _ in logged["charts/mean_advantage"]] == list(range(12, 121, 12))
        fractions = logged["charts/positive_advantage_fraction"]
        assert [step for step, _ in fractions] == list(range(12, 121, 12)) and all(0 <= f <= 1 for _, f in fractions)


def pooled(batches: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The mean and variance of the rows of batches together with the prior (mean 0, variance 1, count 1e-4)."""
    x = np.concatenate(batches)
    total = 1e-4 + len(x)
    mean = x.sum(0) / total
    var = (1e-4 * (1.0 + mean**2) + ((x - mean) ** 2).sum(0)) / total
    return mean, var


def test_running_mean_std_matches_numpy_on_known_batches():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, (5, 3)), rng.normal(-1.0, 0.5, (7, 3)), np.zeros((0, 3)), rng.normal(0, 9, (2, 3))]
    rms = vsop.RunningMeanStd((3,), torch.device("cpu"))
    for b in batches:
        rms.update(torch.as_tensor(b))
    mean, var = pooled(batches)
    assert rms.count == pytest.approx(1e-4 + 14)
    np.testing.assert_allclose(rms.mean.numpy(), mean, rtol=1e-10)
    np.testing.assert_allclose(rms.var.numpy(), var, rtol=1e-10)


def test_observations_and_rewards_are_normalised_over_all_envs_as_purejaxrl():
    fake, gamma = FakeMujoco([2, 3, 4]), 0.9
    args = make_args(num_envs=3, gamma=gamma, norm_obs=True, norm_reward=True)
    envs = vsop.EnvPoolVector(fake, 3, args, torch.device("cpu"))
    envs.reset()
    returns, discounted, resetting = [], np.zeros(3), np.zeros(3, dtype=bool)
    for _ in range(7):
        reward, done, _ = envs.step(np.zeros((3, 2)), np.arange(3))
        raw, valid, ended = np.where(resetting, 0.0, 1.0 + np.arange(3)), ~resetting, done.numpy()
        # NormalizeVecReward's G <- G * gamma * (1 - done) + r, over the envs that made a transition
        discounted = np.where(valid, discounted * gamma * (1 - ended) + raw, discounted)
        returns.append(discounted[valid])
        resetting = ended
    # every batch of observations EnvPool returned, the first one included, updates the statistics
    mean, var = pooled(fake.observations)
    np.testing.assert_allclose(envs.obs_rms.mean.numpy(), mean, rtol=1e-10)
    np.testing.assert_allclose(envs.obs_rms.var.numpy(), var, rtol=1e-10)
    np.testing.assert_allclose(envs.obs.numpy(), (fake.observations[-1] - mean) / np.sqrt(var + 1e-8), rtol=1e-5)
    ret_mean, ret_var = pooled([r[:, None] for r in returns])
    assert envs.return_rms.mean.item() == pytest.approx(ret_mean[0]) and envs.return_rms.var.item() == pytest.approx(
        ret_var[0]
    )
    # the last step's raw rewards (0 on a reset step), divided by that std, not clipped
    np.testing.assert_allclose(reward.numpy(), raw / np.sqrt(ret_var[0] + 1e-8), rtol=1e-5)


# ---------------------------------------------------------------- real runs on Hopper-v4

RUN = [
    "--env-id",
    "Hopper-v4",
    "--num-envs",
    "4",
    "--num-steps",
    "8",
    "--num-minibatches",
    "4",
    "--total-timesteps",
    "64",
    "--no-compile",
    "--no-cuda",
    "--torch-threads",
    "1",
    "--env-threads",
    "1",
    "--log-every",
    "32",
    "--save-model",
    "--eval-episodes",
    "2",
    "--no-progress",
]


@pytest.fixture(scope="module", params=ALGORITHMS)
def hopper_run(request, tmp_path_factory):
    """One short run of each script on Hopper-v4 (4 envs x 8 steps x 2 iterations), in this process (which runs
    only this module: tests/test_envpool.py), with --no-cuda on a machine with two GPUs."""
    folder = tmp_path_factory.mktemp(request.param)
    script = scripts[request.param]
    with pytest.MonkeyPatch.context() as monkeypatch:
        cuda_inits = cuda_fakes.simulate_two_visible_gpus(monkeypatch)
        code = run_in_process(script, RUN, folder)
    (run_dir,) = (folder / "runs").iterdir()
    return request.param, script, code, run_dir, folder, cuda_inits


def test_a_run_finishes_writes_its_files_and_logs_its_phases(hopper_run):
    algo, _, code, run_dir, _, cuda_inits = hopper_run
    assert code == 0
    assert cuda_inits == []  # --no-cuda: CUDA was never initialised
    assert (run_dir / "checkpoint.pt").is_file() and (run_dir / "model.pt").is_file()
    logged = scalars(run_dir)
    assert [step for step, _ in logged["losses/value_loss"]] == [32, 64]
    assert {"time/env", "time/act", "time/values", "time/update"} <= set(logged)
    assert len(logged["eval/episodic_return"]) == 2
    if algo == "vsop":  # relu(A)'s diagnostic, logged with the losses
        assert [step for step, _ in logged["charts/mean_advantage"]] == [32, 64]
        fractions = logged["charts/positive_advantage_fraction"]
        assert [step for step, _ in fractions] == [32, 64] and all(0 <= f <= 1 for _, f in fractions)


def test_load_policy_acts_in_the_action_box(hopper_run):
    _, script, _, run_dir, _, _ = hopper_run
    policy = script.load_policy(str(run_dir))
    obs = np.random.default_rng(0).normal(size=(5, 11))
    assert policy(obs[0]).shape == (3,) and policy(obs).shape == (5, 3)
    assert np.abs(policy(obs, deterministic=False)).max() <= 1.0


@pytest.mark.parametrize("hopper_run", ["vsop"], indirect=True)  # the same plumbing in every script
def test_a_run_extended_by_resume_continues_its_steps(hopper_run):
    _, script, _, run_dir, folder, _ = hopper_run
    resumed = run_script(
        Path(script.__file__).stem, "--resume", str(run_dir), "--total-timesteps", "96", "--no-progress", cwd=folder
    )
    assert resumed.returncode == 0, resumed.stderr
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert (state["global_step"], state["iteration"]) == (96, 3)
    assert state["env_statistics"]["obs_rms"]["count"] > 96  # the statistics went on from the saved ones


@pytest.mark.parametrize("hopper_run", ["ppo"], indirect=True)
def test_another_script_s_run_is_refused_and_another_task_is_named(hopper_run):
    _, _, _, run_dir, folder, _ = hopper_run
    with pytest.raises(vsop.UsageError, match="a checkpoint of ppo_envpool, not of vsop_envpool"):
        vsop.load_policy(str(run_dir))
    ppo = scripts["ppo"]
    obs_dim = ppo.task_spaces("Ant-v4")[0].shape[0]
    # torch's own lines: each parameter, with its shape in the checkpoint and in this script's network
    mismatch = (
        r"size mismatch for critic.0.weight: copying a param with shape torch.Size\(\[512, 11\]\) from checkpoint, "
    )
    mismatch += rf"the shape in current model is torch.Size\(\[512, {obs_dim}\]\); "
    with pytest.raises(ppo.UsageError, match=rf"the saved network does not fit this script's \(.*{mismatch}"):
        run_in_process(ppo, ["--resume", str(run_dir), "--env-id", "Ant-v4", "--total-timesteps", "96"], folder)


@pytest.mark.parametrize("hopper_run", ["vsop"], indirect=True)
def test_a_checkpoint_of_another_format_version_is_refused_and_a_renamed_copy_reads_its_own(hopper_run, tmp_path):
    _, _, _, run_dir, _, _ = hopper_run
    state = torch.load(run_dir / "model.pt", weights_only=False)
    assert (state["version"], state["algorithm"]) == (1, "vsop_envpool")
    old = tmp_path / "old.pt"
    torch.save({k: v for k, v in state.items() if k != "version"}, old)
    with pytest.raises(vsop.UsageError, match="a checkpoint of format version None, not 1"):
        vsop.load_policy(str(old))
    renamed = tmp_path / "my_vsop.py"
    renamed.write_text(Path(vsop.__file__).read_text())
    code = "import sys, my_vsop; my_vsop.load_policy(sys.argv[1]); print(my_vsop.SCRIPT)"
    result = subprocess.run([sys.executable, "-c", code, str(run_dir)], cwd=tmp_path, capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.split() == ["my_vsop"], result.stderr


# ---------------------------------------------------------------- the CUDA path (fixtures: tests/cuda_fakes.py)


def test_restore_checkpoint_restores_the_gpu_s_generator(running_on_one_gpu):
    """A CUDA state is restored; a CPU checkpoint's None seeds the GPU from the CPU state."""
    args = make_args()
    agent = vsop.Agent(3, 2, args)
    optimizer = vsop.make_optimizer(agent, args)
    state = {"agent": agent.state_dict(), "optimizer": optimizer.state_dict()}
    rng = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    for cuda in (cuda_fakes.cuda_state(5), None):
        vsop.restore_checkpoint({**state, "rng": {**rng, "cuda": cuda}}, agent, optimizer, "checkpoint.pt")
    seed = int(torch.randint(2**63 - 1, (), generator=torch.Generator().set_state(rng["torch"])))
    assert [(call, value if call == "manual_seed" else int(value[0])) for call, value in running_on_one_gpu] == [
        ("set_rng_state", 5),
        ("manual_seed", seed),
    ]


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_an_update_reads_one_value_on_the_host_however_many_minibatches(algo, host_reads):
    """Of a batch whose every field is a tensor, as EnvPool's rollout gives it."""
    cuda_fakes.check_one_host_read_per_update(scripts[algo], host_reads)


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_an_update_with_a_non_finite_loss_raises_diverged(algo):
    cuda_fakes.check_a_non_finite_loss_raises_diverged(scripts[algo])


def test_a_diverged_run_exits_3_naming_its_last_checkpoint_which_is_finite(tmp_path, monkeypatch):
    """The checkpoint of iteration 0 is written before training; a NaN loss in iteration 2 ends the run with exit
    code 3 and names it."""
    update = vsop.update

    def nan_loss(*inputs, **kwargs):
        loss, *rest = vsop.loss_and_gradient(*inputs, **kwargs)
        return loss * math.nan, *rest

    def nan_in_the_second_iteration(agent, optimizer, batch, args, iteration, gradient_fn):
        return update(agent, optimizer, batch, args, iteration, nan_loss if iteration == 2 else gradient_fn)

    monkeypatch.setattr(vsop, "update", nan_in_the_second_iteration)
    flags = [*RUN[: RUN.index("--log-every")], "--checkpoint-every", "1000", "--total-timesteps", "96", "--no-progress"]
    with pytest.raises(
        vsop.Diverged, match=r"^non-finite loss at iteration 2; the last checkpoint, runs/.*checkpoint.pt,"
    ):
        run_in_process(vsop, flags, tmp_path)
    (run_dir,) = (tmp_path / "runs").iterdir()
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert (state["iteration"], state["global_step"]) == (0, 0)
    assert all(torch.isfinite(p).all() for p in state["agent"].values())


def test_check_finite_names_the_first_non_finite_minibatch():
    cuda_fakes.check_check_finite_names_the_first_non_finite(vsop)


# ---------------------------------------------------------------- benchmark/gpu_check.py, the CPU as the device


def run_gpu_check(folder, *flags: str) -> tuple[int, dict, str]:
    code = gpu_check.main(["--device", "cpu", "--quick", "--out", str(folder), *flags])
    return code, json.loads((folder / "gpu_check.json").read_text()), (folder / "gpu_check.md").read_text()


def test_gpu_check_passes_the_cpu_against_itself(tmp_path):
    """EnvPool's envs made for the CPU on both sides, the batch all tensors: one computation, no difference; the
    CLI run trains, resumes and evaluates with --eval-only."""
    flags = ["--scripts", "ppo_envpool.py", "--checks", "update", "rollout", "sps", "cli"]
    code, summary, table = run_gpu_check(tmp_path, *flags)
    assert code == 0 and summary["passed"], summary
    results = {r["check"]: r for r in summary["results"]}
    assert set(results) == {"update", "rollout", "sps", "cli"}
    assert results["update"]["measured"] == {
        key: {"loss": 0.0, "gradients": 0.0, "parameters": 0.0} for key in ("tf32 off", "tf32 on")
    }
    assert results["rollout"]["measured"] == {"values": 0.0}
    assert results["cli"]["detail"].startswith("eval: mean episodic_return=")
    assert results["sps"]["measured"]["device"] > 0 and results["sps"]["measured"]["cpu"] > 0
    assert "| `ppo_envpool.py` | cli | ok (eval: mean episodic_return=" in table and "4 of 4 checks passed" in table


def test_gpu_check_fails_on_a_tensor_left_on_another_device_and_on_non_finite_advantages(tmp_path, monkeypatch):
    rollout = vsop.rollout_and_advantages

    def faulty(*args):
        batch = rollout(*args)
        batch.dones = batch.dones.to("meta")
        batch.advantages[0, 0] = math.nan  # a tensor, as every field of the batch
        return batch

    monkeypatch.setattr(vsop, "rollout_and_advantages", faulty)
    code, summary, table = run_gpu_check(tmp_path, "--scripts", "vsop_envpool.py", "--checks", "rollout")
    assert code == 1 and not summary["passed"]
    assert summary["results"][0]["detail"] == "Batch.dones not on cpu; non-finite values or advantages"
    assert "FAILED: Batch.dones not on cpu; non-finite values or advantages" in table
