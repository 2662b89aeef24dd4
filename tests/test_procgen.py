"""Tests of vsop_procgen.py and ppo_procgen.py: the network, the rollout on EnvPool's reset steps, the test
envs, and short runs of both scripts on real EnvPool games."""

import dataclasses

import numpy as np
import pytest
import torch

from tests.harness import ROOT, histogram_tags, load_script, preset, run_dirs, run_script, scalars
from tests.procgen_fakes import ENV, MARKER, STEP, FakeProcgen

vsop = load_script("vsop_procgen")
ppo = load_script("ppo_procgen")
SCRIPTS = {"vsop_procgen": vsop, "ppo_procgen": ppo}
torch.set_num_threads(1)  # as the scripts: on a busy CPU, more threads only wait on each other


def make_args(script, **overrides):
    return dataclasses.replace(script.Args(progress=False, cuda=False), **overrides)


# ---------------------------------------------------------------- defaults and configuration


def test_defaults_are_table_8_and_the_protocol():
    v, p = vsop.Args(), ppo.Args()
    for a in (v, p):
        assert (a.env_id, a.distribution_mode, a.num_levels, a.start_level, a.test_envs) == (
            "starpilot",
            "easy",
            200,
            0,
            True,
        )
        assert (a.total_timesteps, a.num_envs, a.num_steps, a.gamma) == (25_000_000, 64, 256, 0.999)
        assert (a.max_grad_norm, a.vf_coef, a.adam_eps, a.num_minibatches, a.update_epochs) == (0.5, 0.5, 1e-5, 8, 3)
        assert a.norm_reward
    assert (v.learning_rate, v.gae_lambda, v.dropout_rate, v.ent_coef, v.num_weight_decay) == (
        4.5e-4,
        0.88,
        0.075,
        1e-5,
        float("inf"),
    )
    assert not v.anneal_lr and v.spectral_norm and v.thompson and v.relu_advantage
    assert (p.learning_rate, p.gae_lambda, p.ent_coef, p.clip_coef) == (5e-4, 0.95, 0.01, 0.2)
    assert p.norm_adv and p.clip_vloss
    # Table 8 is silent on annealing: off, as the authors' ppo_procgen.py and CleanRL's
    assert not p.anneal_lr
    # the authors' loop computes the GAE values in eval mode: deterministic values by default
    assert not v.posterior_values


@pytest.mark.parametrize("name", SCRIPTS)
def test_each_script_s_config_holds_its_defaults(name):
    script = SCRIPTS[name]
    values = preset(script, ROOT / "configs" / "procgen" / f"{name.removesuffix('_procgen')}.toml")
    defaults = script.Args()
    assert {key: getattr(defaults, key) for key in values} == values
    script.validate_args(dataclasses.replace(defaults, **values))


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"env_id": "StarPilot-v0"}, "unknown game 'StarPilot-v0'; --env-id is one of bigfish, bossfight,"),
        ({"num_envs": 0}, "--num-envs must be positive"),
        ({"num_levels": -1}, "--num-levels must not be negative"),
        ({"learning_rate": -1.0}, "--learning-rate must be positive"),
        ({"gae_lambda": 1.5}, "--gae-lambda must be in [0, 1]"),
        ({"value_chunk_size": 0}, "--value-chunk-size must be positive"),
        ({"num_steps": 30, "num_envs": 1}, "is not divisible by --num-minibatches"),
    ],
)
def test_bad_numbers_are_usage_errors(overrides, message):
    for script in SCRIPTS.values():
        with pytest.raises(script.UsageError, match=message.replace("[", r"\[").replace("]", r"\]")):
            script.validate_args(make_args(script, **overrides))


# ---------------------------------------------------------------- network


@pytest.mark.parametrize("name", SCRIPTS)
def test_impala_cnn_shapes_and_parameter_count(name):
    script = SCRIPTS[name]
    agent = script.Agent(15, make_args(script))
    obs = torch.randint(0, 256, (5, 3, 64, 64), dtype=torch.uint8)
    assert agent.features(obs).shape == (5, 256)
    action, logits = agent.act(obs)
    assert action.shape == (5,) and logits.shape == (5, 15)
    logprob, entropy, value = agent.log_prob_entropy_value(obs, action)
    assert logprob.shape == entropy.shape == value.shape == agent.get_value(obs).shape == (5,)

    def conv(c_in, c_out):
        return 9 * c_in * c_out + c_out

    def sequence(c_in, c_out):  # a conv, then two residual blocks of two convs
        return conv(c_in, c_out) + 4 * conv(c_out, c_out)

    expected = sequence(3, 16) + sequence(16, 32) + sequence(32, 32) + (2048 * 256 + 256) + (256 * 15 + 15) + 257
    assert sum(p.numel() for p in agent.parameters()) == expected == 626_256
    # the heads: orthogonal with gains 0.01 and 1, zero biases
    for head, gain in ((agent.actor, 0.01), (agent.critic, 1.0)):
        w = head.weight.detach()
        assert torch.allclose(w @ w.T, gain**2 * torch.eye(w.shape[0]), atol=1e-6) and not head.bias.any()


def test_inputs_are_scaled_by_1_over_255():
    agent = ppo.Agent(15, make_args(ppo))
    obs = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    assert torch.equal(agent.features(obs), agent.torso(obs.float() / 255.0))


def test_dropout_after_flatten_relu_and_dense_relu_and_spectral_norm_of_the_dense_layer():
    torso = vsop.Agent(15, make_args(vsop)).torso
    kinds = [type(m).__name__ for m in torso]
    assert kinds == [
        "ConvSequence",
        "ConvSequence",
        "ConvSequence",
        "Flatten",
        "ReLU",
        "ConsistentDropout",
        "SpectralNorm",
        "ReLU",
        "ConsistentDropout",
    ]
    assert (torso[5].num_features, torso[5].p, torso[8].num_features, torso[8].p) == (2048, 0.075, 256, 0.075)
    assert not any(isinstance(m, vsop.ConsistentDropout) for m in torso[:3].modules())
    assert [type(m).__name__ for m in ppo.Agent(15, make_args(ppo)).torso][3:] == ["Flatten", "ReLU", "Linear", "ReLU"]
    # the dense layer's map is x (W / sigma)^T + b, sigma converging to W's largest singular value
    dense = torso[6]
    x = torch.randn(3, 2048)
    dense(x)  # a forward in training mode runs one power iteration
    for _ in range(1000):
        dense.power_iteration()
    w = dense.layer.weight.detach()
    assert torch.isclose(dense.sigma(), torch.linalg.matrix_norm(w, 2), rtol=1e-3)
    dense.eval()
    expected = torch.nn.functional.linear(x, w / dense.sigma(), dense.layer.bias)
    assert torch.allclose(dense(x), expected, atol=1e-5)
    assert torch.isclose(torch.linalg.matrix_norm(w / dense.sigma(), 2), torch.tensor(1.0), rtol=1e-3)


def test_one_dropout_mask_per_forward_call_shared_by_the_batch():
    torso = vsop.Agent(15, make_args(vsop, dropout_rate=0.5)).torso
    torso.train()
    hidden = torch.ones(6, 256)
    out = torso[8](hidden)
    assert (out == out[0]).all() and (out[0] == 0).any()  # one mask for every row
    assert not torch.equal(torso[8](hidden), out)  # a new call, a new mask


def test_one_mask_per_posterior_sample_across_value_chunks():
    args = make_args(vsop, dropout_rate=0.5)
    agent = vsop.Agent(15, args).train()
    obs = torch.randint(0, 256, (10, 3, 64, 64), dtype=torch.uint8)
    with torch.inference_mode(), vsop.fixed_spectral_norm(agent):  # as in the rollout: the network fixed
        torch.manual_seed(3)
        whole = vsop.posterior_value(agent, obs, dataclasses.replace(args, value_chunk_size=10))
        torch.manual_seed(3)
        chunks = vsop.posterior_value(agent, obs, dataclasses.replace(args, value_chunk_size=3))
        assert torch.allclose(whole, chunks, atol=1e-6)
        # the check has teeth: chunks without held masks each draw their own
        torch.manual_seed(3)
        assert not torch.allclose(whole, vsop.chunked(agent.get_value, obs, 3), atol=1e-3)
        # K samples: K masks, averaged
        torch.manual_seed(3)
        two = vsop.posterior_value(agent, obs, dataclasses.replace(args, value_chunk_size=3, num_advantage_samples=2))
        torch.manual_seed(3)
        first = vsop.posterior_value(agent, obs, args)
        second = vsop.posterior_value(agent, obs, args)
        assert torch.allclose(two, (first + second) / 2, atol=1e-6)


# ---------------------------------------------------------------- rollouts on EnvPool's reset steps


def fake_envs(script, lengths, marker=0, scale_rewards=False, gamma=0.99):
    envs = script.EnvPoolVector(FakeProcgen(lengths, marker), len(lengths), gamma, scale_rewards)
    envs.reset()
    return envs


@pytest.mark.parametrize("name", SCRIPTS)
def test_no_reset_step_enters_the_batch(name):
    script = SCRIPTS[name]
    lengths = [3, 5, 7, 40]
    args = make_args(script, num_envs=4, num_steps=8)
    agent = script.Agent(15, args)
    envs = fake_envs(script, lengths)
    episodes = []
    for _ in range(2):  # the second rollout starts where the first stopped, maybe on a reset step
        batch = script.rollout_and_advantages(
            agent, envs, None, args, torch.device("cpu"), lambda kind, *e: episodes.append((kind, e[1], e[2]))
        )
        obs = batch.obs.numpy()
        t, env = obs[(slice(None), slice(None), *STEP)], obs[(slice(None), slice(None), *ENV)]
        assert (env == np.arange(4)).all()
        assert (batch.rewards == 1).all()  # a reset step would have reward 0
        for e, length in enumerate(lengths):
            # every transition starts in a live state: the terminal observation is never acted on
            assert (t[:, e] < length).all()
            assert np.array_equal(batch.dones[:, e], t[:, e] == length - 1)
            # the state after t is t + 1, or, after the end of an episode, the first state of the next
            for i in range(args.num_steps - 1):
                assert t[i + 1, e] == (0 if batch.dones[i, e] else t[i, e] + 1)
    assert envs.env.reset_steps > 0
    # episodes report their raw returns and lengths, once each: docs/differences.md,
    # episodes logged (every one) and environments (EnvPool's reset steps left out)
    assert episodes and all(kind == "charts" and ret == length for kind, ret, length in episodes)
    assert sorted({length for _, _, length in episodes}) == [3, 5, 7]
    assert sum(1 for *_, length in episodes if length == 3) == 16 // 3  # env 0: 16 transitions, 5 episodes


def test_the_test_envs_never_feed_the_batch_and_act_in_eval_mode():
    args = make_args(vsop, num_envs=3, num_steps=6, dropout_rate=0.5)
    agent = vsop.Agent(15, args)
    envs, test_envs = fake_envs(vsop, [2, 4, 50]), fake_envs(vsop, [1, 2, 3], marker=200)
    modes = []
    act = agent.act

    def recording_act(obs):
        modes.append((int(obs[(0, *MARKER)]), agent.training))
        return act(obs)

    agent.act = recording_act
    reports = []
    batch = vsop.rollout_and_advantages(
        agent, envs, test_envs, args, torch.device("cpu"), lambda kind, *e: reports.append((kind, e[2]))
    )
    assert (batch.obs.numpy()[(slice(None), slice(None), *MARKER)] == 0).all()
    assert (batch.next_obs.numpy()[(slice(None), *MARKER)] == 0).all()
    assert {mode for marker, mode in modes if marker == 200} == {False}  # eval mode: no dropout
    assert {mode for marker, mode in modes if marker == 0} == {True}  # Thompson sampling
    test_lengths = [length for kind, length in reports if kind == "test"]
    assert test_lengths and set(test_lengths) <= {1, 2, 3}
    assert {length for kind, length in reports if kind == "charts"} == {2, 4}


@pytest.mark.parametrize("name", SCRIPTS)
def test_same_seed_same_rollout_and_update_on_the_cpu(name):
    script = SCRIPTS[name]
    args = make_args(script, num_envs=2, num_steps=8, num_minibatches=2, update_epochs=1)
    params = []
    for _ in range(2):
        torch.manual_seed(5)
        agent = script.Agent(15, args)
        optimizer = script.make_optimizer(agent, args)
        batch = script.rollout_and_advantages(
            agent, fake_envs(script, [3, 4]), None, args, torch.device("cpu"), lambda *e: None
        )
        script.update(agent, optimizer, batch, args, 1)
        params.append(torch.cat([p.detach().flatten() for p in agent.parameters()]))
    assert torch.equal(params[0], params[1])


def test_reward_scaling_by_the_running_std_of_the_discounted_return():
    envs = fake_envs(vsop, [2, 3], scale_rewards=True, gamma=0.9)
    returns, rms = np.zeros(2), vsop.RunningMeanStd()
    for _ in range(12):
        resetting = envs.resetting.copy()
        _, reward, done, _ = envs.step(np.zeros(2, dtype=np.int64))
        live = ~resetting
        returns[live] = returns[live] * 0.9 + 1.0
        if live.any():  # at step 12 both envs reset at once
            rms.update(returns[live])
        expected = np.where(live, np.clip(1.0 / np.sqrt(rms.var + 1e-8), -10, 10), 0.0)
        assert np.allclose(reward, expected)
        returns[done] = 0.0
    batch = np.random.default_rng(0).normal(3, 2, 1000)
    r = vsop.RunningMeanStd()
    for part in np.split(batch, 10):
        r.update(part)
    assert np.isclose(r.mean, batch.mean(), rtol=1e-3) and np.isclose(r.var, batch.var(), rtol=1e-3)


# what EnvPool 1.2.5 raises when its ProcGen extension cannot load the Qt 5 libraries
ENVPOOL_QT_ERROR = (
    "EnvPool Procgen requires the system Qt 5 runtime on Linux. Install the Qt5 Core/Gui shared libraries, "
    "for example via `apt install qtbase5-dev` or `dnf install qt5-qtbase`."
)


def test_missing_qt_runtime_is_a_one_line_error_naming_the_package(monkeypatch):
    """EnvPool's own failure path: its ProcGen module keeps the loader's ImportError and raises its message when
    the env classes are asked for, as on a machine without libqt5gui5."""
    import envpool.procgen

    loader_error = ImportError("libQt5Gui.so.5: cannot open shared object file: No such file or directory")
    monkeypatch.setattr(envpool.procgen, "_PROCGEN_IMPORT_ERROR", loader_error)
    for name in ("ProcgenEnvSpec", "ProcgenDMEnvPool", "ProcgenGymnasiumEnvPool"):
        if name in vars(envpool.procgen):  # absent already where the machine has no Qt
            monkeypatch.delattr(envpool.procgen, name)
    with pytest.raises(ImportError) as raised:
        envpool.make_gymnasium("CoinrunEasy-v0", num_envs=1)
    assert str(raised.value) == ENVPOOL_QT_ERROR  # the text the script has to recognise
    with pytest.raises(vsop.UsageError) as error:
        vsop.make_envs(make_args(vsop), 200, 0)
    assert str(error.value) == (
        "EnvPool's ProcGen needs the Qt 5 runtime (libQt5Gui.so.5: cannot open shared object file: No such file "
        "or directory); on Debian or Ubuntu: apt-get install libqt5gui5 (Fedora: dnf install qt5-qtbase)"
    )


SMALL = {"num_envs": 2, "num_steps": 8, "num_minibatches": 2, "update_epochs": 1, "compile": False}


def use_fake_envs(script, monkeypatch):
    """Runs of script on two FakeProcgen envs (episodes of 3 and 30 steps), for the training and the test levels."""

    def fake_make_envs(args, num_levels, seed, scale_rewards=False):
        return script.EnvPoolVector(FakeProcgen([3, 30], marker=int(num_levels == 0)), 2, args.gamma, scale_rewards)

    monkeypatch.setattr(script, "make_envs", fake_make_envs)


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_no_cuda_run_never_initialises_cuda_and_resumes(name, monkeypatch, tmp_path, two_visible_gpus):
    # a run on fake envs (the real ones cannot see CUDA): two iterations, a checkpoint, and one more on resume
    script = SCRIPTS[name]
    monkeypatch.chdir(tmp_path)
    use_fake_envs(script, monkeypatch)
    script.main(make_args(script, total_timesteps=32, **SMALL))
    (run_dir,) = run_dirs(tmp_path)
    script.main(make_args(script, resume=str(run_dir), total_timesteps=48, **SMALL))
    assert [step for step, _ in scalars(run_dir)["losses/value_loss"]] == [16, 32, 48]
    assert two_visible_gpus == []


@pytest.mark.parametrize("name", SCRIPTS)
def test_checkpoints_are_paced_in_steps(name, monkeypatch, tmp_path):
    # iterations of 16 steps: a new run saves at its start, --checkpoint-every 32 after the 2nd and the 4th, and
    # the run's end saves the 5th
    script = SCRIPTS[name]
    monkeypatch.chdir(tmp_path)
    use_fake_envs(script, monkeypatch)
    saved, save = [], script.save_checkpoint
    monkeypatch.setattr(script, "save_checkpoint", lambda *a, **kw: (saved.append(a[5]), save(*a, **kw)))
    assert script.main(make_args(script, total_timesteps=80, checkpoint_every=32, **SMALL)) == 0
    assert saved == [0, 32, 64, 80]


def test_value_bias_from_returns_shifts_once_after_the_first_rollout_and_the_note_comes_once(
    monkeypatch, tmp_path, capsys
):
    """vsop_procgen.py on the fakes, 10 iterations: without --value-bias-from-returns shift_value_bias is never
    called, with it once, right after the first rollout. With a threshold above 1 (every iteration has few
    positive advantages), the note comes once, at the 10th iteration (a tenth of the run, at least 10); the
    fraction and the mean of the advantages are logged every iteration."""
    use_fake_envs(vsop, monkeypatch)
    monkeypatch.setattr(vsop, "FEW_POSITIVE", 1.01)
    rollouts, shifted = [], []  # the rollouts so far of the run; at each shift, how many
    rollout, shift = vsop.rollout_and_advantages, vsop.shift_value_bias
    monkeypatch.setattr(vsop, "rollout_and_advantages", lambda *a: rollouts.append(1) or rollout(*a))
    monkeypatch.setattr(vsop, "shift_value_bias", lambda *a: shifted.append(len(rollouts)) or shift(*a))
    for flag, expected in ((False, []), (True, [1])):
        rollouts.clear()
        folder = tmp_path / f"value_bias_from_returns_{flag}"
        folder.mkdir()
        monkeypatch.chdir(folder)
        assert vsop.main(make_args(vsop, total_timesteps=160, value_bias_from_returns=flag, **SMALL)) == 0
        assert shifted == expected and len(rollouts) == 10
        note = vsop.FEW_POSITIVE_NOTE.format(share=1.01, count=10, window=10)
        assert [line for line in capsys.readouterr().out.splitlines() if line.startswith("note:")] == [note]
        (run_dir,) = run_dirs(folder)
        logged = scalars(run_dir)
        assert [step for step, _ in logged["charts/mean_advantage"]] == list(range(16, 161, 16))
        fractions = logged["charts/positive_advantage_fraction"]
        assert [step for step, _ in fractions] == list(range(16, 161, 16)) and all(0 <= f <= 1 for _, f in fractions)


# ---------------------------------------------------------------- runs on EnvPool


SMOKE = ["--num-envs", "4", "--num-steps", "32", "--total-timesteps", "256", "--num-minibatches", "2"]
SMOKE += ["--update-epochs", "1", "--env-id", "bossfight", "--seed", "3", "--value-chunk-size", "48"]


@pytest.mark.parametrize("name", SCRIPTS)
@pytest.mark.slow
def test_two_iterations_write_every_tag(tmp_path, name):
    result = run_script(name, *SMOKE, "--no-compile", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "| run folder runs/bossfight__" in result.stdout
    (run_dir,) = run_dirs(tmp_path)
    tags = scalars(run_dir)
    expected = {"charts/episodic_return", "charts/episodic_length", "test/episodic_return", "test/episodic_length"}
    expected |= {"charts/SPS", "charts/learning_rate", "losses/value_loss", "losses/policy_loss", "losses/entropy"}
    expected |= {"losses/approx_kl", "losses/explained_variance"}
    if name == "vsop_procgen":  # relu(A)'s diagnostic
        expected |= {"charts/positive_advantage_fraction", "charts/mean_advantage"}
    assert expected <= set(tags), sorted(tags)
    if name == "vsop_procgen":
        assert [step for step, _ in tags["charts/positive_advantage_fraction"]] == [128, 256]
        assert all(0 <= fraction <= 1 for _, fraction in tags["charts/positive_advantage_fraction"])
    assert [step for step, _ in tags["charts/SPS"]] == [256]  # from the second iteration
    assert "histograms/advantages" in histogram_tags(run_dir)
    assert all(length > 0 for _, length in tags["test/episodic_length"])
    assert (run_dir / "checkpoint.pt").exists()
    if name == "ppo_procgen":  # --resume continues the run: a longer budget, one iteration more
        result = run_script(name, "--resume", str(run_dir), "--total-timesteps", "384", cwd=tmp_path)
        assert result.returncode == 0, result.stderr
        assert f"resuming {run_dir} at global_step=256" in result.stdout
        assert [step for step, _ in scalars(run_dir)["losses/value_loss"]] == [128, 256, 384]
        other = run_script("vsop_procgen", "--resume", str(run_dir), cwd=tmp_path)
        assert other.returncode == 2 and "a checkpoint of ppo_procgen, not of vsop_procgen" in other.stderr


@pytest.mark.parametrize("name", SCRIPTS)
def test_unknown_game_is_one_line_and_exit_code_2(tmp_path, name):
    result = run_script(name, "--env-id", "pong", cwd=tmp_path)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"{name}.py: error: unknown game 'pong'; --env-id is one of " + ", ".join(vsop.GAMES)
    ]


def test_procgen_preset_grid(tmp_path):
    """benchmark/procgen.sh: 16 games x VSOP and PPO x 3 seeds at 25M steps, flags after `--` appended."""
    import os
    import subprocess
    import sys

    cmd = ["bash", str(ROOT / "benchmark" / "procgen.sh"), "--dry-run", "--cwd", str(tmp_path), "--", "--no-cuda"]
    result = subprocess.run(
        cmd, capture_output=True, text=True, env={**os.environ, "PYTHON": sys.executable}, timeout=60
    )
    assert result.returncode == 0, result.stderr
    commands = [line for line in result.stdout.splitlines() if line.startswith("(cd ")]
    assert "96 runs in the grid" in result.stdout and len(commands) == 96
    assert {c.split("--env-id ")[1].split()[0] for c in commands} == set(vsop.GAMES)
    assert {c.split("--exp-name ")[1].split()[0] for c in commands} == {"vsop_procgen", "ppo_procgen"}
    assert all(c.endswith("--total-timesteps 25000000 --no-cuda)") for c in commands)
