"""End-to-end runs of the continuous scripts on real environments: logs, bad input, divergence, resume, eval.

What every script does its own way (its tags, its flags, its loss under NaNs, its checkpoints) runs for every
script of the family; the plumbing they share byte for byte (tests/test_script_family.py) runs once, on
vsop_continuous.py.
"""

import math

import numpy as np
import pytest
import torch

from tests.harness import ROOT, histogram_tags, load_script, preset, run_dirs, run_in_process, run_script, scalars

vsop = load_script("vsop_continuous")
SCRIPTS = sorted(p.stem for p in ROOT.glob("*_continuous.py"))
# imported once, at collection
MODULES = {script: load_script(script) for script in SCRIPTS}
# tags a script logs beyond every script's LOGGED
OWN_TAGS = {
    "vsop_continuous": {"charts/positive_advantage_fraction", "charts/mean_advantage"},
    "ppo_continuous": {"losses/old_approx_kl", "losses/clipfrac"},
    "vsppo_continuous": {"losses/old_approx_kl", "losses/clipfrac"},
}
SHORT = [
    "--no-compile",
    "--num-steps",
    "256",
    "--num-minibatches",
    "4",
    "--update-epochs",
    "1",
    "--no-cuda",
    "--no-progress",
]
LOGGED = {
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/SPS",
    "charts/learning_rate",
    "losses/value_loss",
    "losses/policy_loss",
    "losses/entropy",
    "losses/approx_kl",
    "losses/explained_variance",
}


def assert_clean_exit(result, code):
    assert result.returncode == code, result.stdout[-2000:] + result.stderr[-2000:]
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize(
    "script, env_id, num_envs, extra",
    [(script, "Hopper-v4", 1, ["--compile"]) for script in SCRIPTS]
    + [("vsop_continuous", "Hopper-v5", 2, ["--num-envs", "2", "--async-envs", "--print-episodes"])],
)
@pytest.mark.slow
def test_two_iterations_write_every_tag(tmp_path, script, env_id, num_envs, extra):
    steps = 512 * num_envs
    result = run_script(script, "--env-id", env_id, "--total-timesteps", str(steps), *SHORT, *extra, cwd=tmp_path)
    assert_clean_exit(result, 0)
    (run_dir,) = run_dirs(tmp_path)
    assert run_dir.name.startswith(f"{env_id}__{script}__1__")
    logged = scalars(run_dir)
    assert LOGGED | OWN_TAGS.get(script, set()) <= set(logged)
    assert [step for step, _ in logged["charts/learning_rate"]] == [steps // 2, steps]
    # SPS is measured from the end of the first iteration, which includes compilation
    assert [step for step, _ in logged["charts/SPS"]] == [steps]
    # a quiet start: one summary line, none of Gymnasium's v4 or MuJoCo's settotalmass notices
    compiled = "on" if "--compile" in extra else "off"
    assert result.stdout.splitlines()[0] == (
        f"{script}.py: {env_id} for {steps:,} steps | exp_name {script} | config none | "
        f"run folder runs/{run_dir.name} | device cpu | compile {compiled}"
    )
    assert "out of date" not in result.stderr and "settotalmass" not in result.stderr + result.stdout
    returns = logged["charts/episodic_return"]
    # a line per episode with --print-episodes only, as many as were logged (docs/differences.md,
    # every script, printing finished episodes)
    printed = len(returns) if "--print-episodes" in extra else 0
    assert len(returns) > 0 and result.stdout.count("episodic_return=") == printed
    assert all(0 < step <= steps for step, _ in returns)
    histograms = {f"histograms/{name}" for name in load_script(script).advantage_histograms(FAKE_BATCH)}
    assert histograms == set(histogram_tags(run_dir)) and "histograms/advantages" in histograms


FAKE_BATCH = vsop.Batch(*[None] * 8, values=np.zeros(2), advantages=np.zeros(2))


BAD_INPUTS = [
    # Gymnasium's own message
    (
        ["--env-id", "Hopperr-v4"],
        "cannot make environment 'Hopperr-v4': NameNotFound: Environment `Hopperr` doesn't exist. "
        "Did you mean: `Hopper`?",
    ),
    # the env id before the budget, which depends on it less than the user's eye does
    (["--env-id", "Hopperr-v4", "--total-timesteps", "64"], "cannot make environment 'Hopperr-v4'"),
    (["--env-id", "CartPole-v1"], "CartPole-v1 has a Discrete action space"),
    (["--env-id", "tests.envs:DiscreteObservations-v0"], "has a Discrete observation space"),
    (["--num-minibatches", "3"], "num_envs * num_steps = 2048 is not divisible by --num-minibatches 3"),
    (["--total-timesteps", "1000"], "--total-timesteps 1000 is smaller than one batch"),
    (["--learning-rate", "0"], "--learning-rate must be positive, got 0.0"),
    (["--num-steps", "0"], "--num-steps must be positive, got 0"),
    (["--num-envs", "-1"], "--num-envs must be positive, got -1"),
    (["--update-epochs", "0"], "--update-epochs must be positive, got 0"),
    (["--num-minibatches", "0"], "--num-minibatches must be positive, got 0"),
    (["--dropout-rate", "1.0"], "--dropout-rate must be in [0, 1), got 1.0"),
    (["--gamma", "1.5"], "--gamma must be in [0, 1], got 1.5"),
    (["--gae-lambda", "-0.1"], "--gae-lambda must be in [0, 1], got -0.1"),
    (["--log-every", "0"], "--log-every must be positive, got 0"),
    (["--config", "missing.toml"], "cannot read config file missing.toml: No such file or directory"),
    (["--config", "."], "cannot read config file ."),
    (["--config", "bad.toml"], "malformed config file bad.toml"),
    # a preset's keys are flags before the user's own: tyro's messages (exit 2)
    (["--config", "typo.toml"], "Unrecognized options: --learnig-rate"),
    (["--config", "wrongtype.toml"], "Error parsing --num-steps"),
    (["--resume", "nowhere"], "--resume nowhere: no checkpoint found"),
    (["--resume", "other.pt"], "--resume other.pt: a checkpoint of ppo_continuous, not of vsop_continuous"),
    (["--eval-only"], "--eval-only needs --resume PATH"),
]


TYRO = ("Unrecognized options", "Error parsing")
# the cases that depend on the script: its name in messages, its checkpoints, its own flags
OWN_BAD_INPUTS = {
    "ppo_continuous": [
        (["--resume", "other.pt"], "--resume other.pt: a checkpoint of vsop_continuous, not of ppo_continuous"),
        (["--target-kl", "0"], "--target-kl must be positive, got 0.0"),
        (["--dropout-rate", "0.1"], "Unrecognized options: --dropout-rate"),
    ],
    "vsppo_continuous": [
        (["--resume", "other.pt"], "--resume other.pt: a checkpoint of vsop_continuous, not of vsppo_continuous"),
        (["--clip-coef", "0"], "--clip-coef must be positive, got 0.0"),
        (["--dropout-rate", "1.0"], "--dropout-rate must be in [0, 1), got 1.0"),
    ],
    "a3c_continuous": [
        (["--resume", "other.pt"], "--resume other.pt: a checkpoint of vsop_continuous, not of a3c_continuous"),
        (["--num-workers", "0"], "--num-workers must be positive, got 0"),
        (["--num-workers", "2", "--async-envs"], "--async-envs needs --num-workers 1"),
        (["--dropout-rate", "0.1"], "Unrecognized options: --dropout-rate"),
    ],
    "rmpg_continuous": [
        (["--resume", "other.pt"], "--resume other.pt: a checkpoint of vsop_continuous, not of rmpg_continuous"),
        (["--mc-samples", "0"], "--mc-samples must be positive, got 0"),
        (["--value-samples", "-1"], "--value-samples must be positive, got -1"),
    ],
}
# each kind of failure once as a real process (exit code, one line on stderr), and each other script's foreign
# checkpoint (its name in the message); every case in-process below
IN_A_PROCESS = {("--env-id", "Hopperr-v4"), ("--env-id", "CartPole-v1"), ("--num-minibatches", "3"),
                ("--config", "typo.toml"), ("--resume", "other.pt"), ("--eval-only",)}  # fmt: skip
CASES = [("vsop_continuous", flags, message) for flags, message in BAD_INPUTS if tuple(flags) in IN_A_PROCESS] + [
    (script, flags, message) for script, cases in OWN_BAD_INPUTS.items() for flags, message in cases[:1]
]
OWN_CASES = [(script, flags, message) for script, cases in OWN_BAD_INPUTS.items() for flags, message in cases]


def write_bad_inputs(folder, script):
    (folder / "bad.toml").write_text("num_steps = = 3\n")
    (folder / "typo.toml").write_text("learnig_rate = 1e-3\n")
    (folder / "wrongtype.toml").write_text("num_steps = 2.5\n")
    other = "ppo_continuous" if script == "vsop_continuous" else "vsop_continuous"
    torch.save({"version": 1, "algorithm": other}, folder / "other.pt")


@pytest.mark.parametrize("script, flags, message", CASES, ids=[f"{s} {' '.join(f)}" for s, f, _ in CASES])
def test_bad_input_is_one_line_and_exit_code_2(tmp_path, script, flags, message):
    write_bad_inputs(tmp_path, script)
    result = run_script(script, "--env-id", "Hopper-v4", *flags, "--no-cuda", cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.splitlines()
    if message.startswith(TYRO):  # tyro's own report of a flag the script does not have, or of a bad value
        assert any(message in line for line in lines) and "Traceback" not in result.stderr
        return
    (line,) = lines  # one line, and nothing else on stderr
    assert line.startswith(f"{script}.py: error: ") and message in line
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


@pytest.mark.parametrize("flags, message", BAD_INPUTS, ids=[" ".join(f) for f, _ in BAD_INPUTS])
def test_bad_input_is_rejected_before_anything_is_written(tmp_path, monkeypatch, capsys, flags, message):
    """Every case through the script's own parse_args and main, which the process above turns into one line."""
    write_bad_inputs(tmp_path, "vsop_continuous")
    monkeypatch.chdir(tmp_path)
    if message.startswith(TYRO):
        with pytest.raises(SystemExit) as exit_:
            vsop.parse_args(["--env-id", "Hopper-v4", *flags])
        assert exit_.value.code == 2 and message in capsys.readouterr().err
        return
    with pytest.raises(vsop.UsageError) as error:
        vsop.main(vsop.parse_args(["--env-id", "Hopper-v4", *flags, "--no-cuda"]))
    assert message in str(error.value) and "\n" not in str(error.value)
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("script, flags, message", OWN_CASES, ids=[f"{s} {' '.join(f)}" for s, f, _ in OWN_CASES])
def test_own_bad_input_is_rejected_before_anything_is_written(tmp_path, monkeypatch, capsys, script, flags, message):
    """Each script's own cases in-process, as above; a flag it does not have is tyro's exit 2."""
    module = load_script(script)
    write_bad_inputs(tmp_path, script)
    monkeypatch.chdir(tmp_path)
    if message.startswith(TYRO):
        with pytest.raises(SystemExit) as exit_:
            module.parse_args(["--env-id", "Hopper-v4", *flags])
        assert exit_.value.code == 2 and message in capsys.readouterr().err
        return
    with pytest.raises(module.UsageError) as error:
        module.main(module.parse_args(["--env-id", "Hopper-v4", *flags, "--no-cuda"]))
    assert message in str(error.value) and "\n" not in str(error.value)
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("script", SCRIPTS)
def test_an_env_of_discrete_actions_is_refused_naming_the_discrete_script_where_there_is_one(script):
    module = MODULES[script]
    with pytest.raises(module.UsageError) as error:
        module.make_envs(module.Args(env_id="CartPole-v1"), 1)
    discrete = {"a3c_continuous", "dpo_continuous", "ppo_continuous", "vsop_continuous"}  # rmpg, vsppo: none
    hint = f" (for Discrete actions: {script.replace('continuous', 'discrete')}.py)" if script in discrete else ""
    assert str(error.value) == f"CartPole-v1 has a Discrete action space; {script} needs a Box{hint}"


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
@pytest.mark.slow
def test_cuda_flag_without_cuda_falls_back_with_a_warning(tmp_path):
    result = run_script(
        "vsop_continuous",
        "--env-id",
        "Hopper-v4",
        "--total-timesteps",
        "256",
        *SHORT[:-2],
        "--cuda",
        "--no-progress",
        cwd=tmp_path,
    )
    assert_clean_exit(result, 0)
    assert "warning: CUDA is not available; running on the CPU" in result.stderr


@pytest.mark.parametrize(
    "script, extra", [(script, []) for script in SCRIPTS] + [("a3c_continuous", ["--num-workers", "2"])]
)
@pytest.mark.slow
def test_non_finite_loss_stops_with_exit_code_3_after_a_checkpoint(tmp_path, script, extra):
    flags = ["--env-id", "tests.envs:NanReward-v0", "--total-timesteps", "1024", *SHORT, *extra]
    result = run_script(script, *flags, cwd=tmp_path)
    assert_clean_exit(result, 3)
    (run_dir,) = run_dirs(tmp_path)
    saved = f"; the last checkpoint, runs/{run_dir.name}/checkpoint.pt, holds finite parameters"
    # asynchronous workers: the first report of either worker's first iteration (1 or 2) stops the run
    iterations = (1, 2) if extra else (1,)
    lines = result.stderr.splitlines()
    assert any(f"{script}.py: error: non-finite loss at iteration {i}{saved}" in lines for i in iterations)
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert state["iteration"] == 0 and state["global_step"] == 0
    assert all(torch.isfinite(v).all() for v in state["agent"].values())


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.slow
def test_same_seed_same_returns_and_parameters(tmp_path, script):
    flags = ["--env-id", "Hopper-v4", "--total-timesteps", "768", "--save-model", *SHORT]
    for name in ("a", "b", "c"):
        (tmp_path / name).mkdir()
    # one run in a process of its own, the other two in this one (which has run other tests before)
    assert_clean_exit(run_script(script, *flags, cwd=tmp_path / "a"), 0)
    assert run_in_process(MODULES[script], flags, tmp_path / "b") == 0
    (a,), (b,) = run_dirs(tmp_path / "a"), run_dirs(tmp_path / "b")
    returns_a, returns_b = scalars(a)["charts/episodic_return"], scalars(b)["charts/episodic_return"]
    assert len(returns_a) > 5 and returns_a == returns_b
    model_a, model_b = torch.load(a / "model.pt", weights_only=False), torch.load(b / "model.pt", weights_only=False)
    assert all(torch.equal(model_a["agent"][k], model_b["agent"][k]) for k in model_a["agent"])
    assert run_in_process(MODULES[script], [*flags, "--seed", "2"], tmp_path / "c") == 0
    assert scalars(run_dirs(tmp_path / "c")[0])["charts/episodic_return"] != returns_a


@pytest.mark.slow
def test_save_model_evaluate_and_extend(tmp_path, capsys):
    flags = ["--env-id", "InvertedPendulum-v4", "--learning-rate", "6e-4", "--save-model", "--eval-episodes", "2"]
    result = run_script("vsop_continuous", *flags, "--total-timesteps", "512", *SHORT, cwd=tmp_path)
    assert_clean_exit(result, 0)
    (run_dir,) = run_dirs(tmp_path)
    assert (run_dir / "model.pt").is_file()
    evals = scalars(run_dir)["eval/episodic_return"]
    assert len(evals) == 2 and "eval: mean episodic_return=" in result.stdout
    # the last line says where the run's files went, after the evaluation
    last_line = result.stdout.splitlines()[-1]
    assert last_line.startswith("finished at global_step=512, mean_return(last 20)=")
    assert last_line.endswith(f"; TensorBoard logs, checkpoint.pt, model.pt in runs/{run_dir.name}/")
    # deterministic policy, frozen statistics: evaluating the saved model again (in this process) gives the
    # same returns
    module = MODULES["vsop_continuous"]
    model = str(run_dir / "model.pt")
    evaluate = ["--eval-only", "--resume", model, "--eval-episodes", "2", "--no-cuda"]
    assert run_in_process(module, evaluate, tmp_path) == 0
    assert [v for _, v in scalars(run_dir)["eval/episodic_return"]][-2:] == [v for _, v in evals]
    with pytest.raises(module.UsageError, match="a saved model, not a checkpoint; evaluate it with --eval-only"):
        run_in_process(module, ["--resume", model, "--no-cuda"], tmp_path)

    # the finished run extended to twice its budget
    extend = ["--resume", str(run_dir), "--total-timesteps", "1024", "--eval-episodes", "2", "--no-progress"]
    capsys.readouterr()
    assert run_in_process(module, extend, tmp_path) == 0
    assert "for 1,024 steps" in capsys.readouterr().out
    logged = scalars(run_dir)
    # 6e-4 and 3e-4 over 2 iterations; extended to 4, the line goes on from 3e-4 to 0: no jump back up
    assert [step for step, _ in logged["charts/learning_rate"]] == [256, 512, 768, 1024]
    assert [lr for _, lr in logged["charts/learning_rate"]] == pytest.approx([6e-4, 3e-4, 2e-4, 1e-4])
    # every evaluation is kept, each at the step of the policy it evaluated (the first two and --eval-only)
    assert [step for step, _ in logged["eval/episodic_return"]] == [512] * 4 + [1024] * 2


@pytest.mark.slow
def test_capture_video_records_training_and_evaluation_episodes(tmp_path):
    result = run_script(
        "vsop_continuous",
        "--env-id",
        "InvertedPendulum-v4",
        "--total-timesteps",
        "256",
        "--capture-video",
        "--eval-episodes",
        "2",
        *SHORT,
        cwd=tmp_path,
    )
    assert_clean_exit(result, 0)
    (run_dir,) = run_dirs(tmp_path)
    videos = tmp_path / "videos" / run_dir.name
    assert sorted(p.name for p in (videos / "eval-256").iterdir()) == [
        "rl-video-episode-0.mp4",
        "rl-video-episode-1.mp4",
    ]
    assert (videos / "train-0" / "rl-video-episode-0.mp4").stat().st_size > 1000
    # and the run says where they went
    assert f"recording episodes of training env 0 to videos/{run_dir.name}/train-0/" in result.stdout
    assert f"videos of the evaluation episodes saved to videos/{run_dir.name}/eval-256/" in result.stdout


@pytest.mark.slow
def test_progress_bar_or_plain_lines(tmp_path):
    flags = ["--env-id", "InvertedPendulum-v4", "--total-timesteps", "512", *SHORT[:-1]]
    plain = run_script("vsop_continuous", *flags, "--no-progress", cwd=tmp_path)
    assert "iteration 1/2, global_step=256, SPS=n/a" in plain.stdout  # the first iteration includes start-up
    assert "iteration 2/2, global_step=512, SPS=" in plain.stdout and "ETA=" in plain.stdout
    bar = run_script("vsop_continuous", *flags, "--progress", cwd=tmp_path)
    assert_clean_exit(bar, 0)
    assert "iteration 2/2" not in bar.stdout  # tqdm's bar, on stderr, with its own rate and ETA
    assert "512/512" in bar.stderr and "step/s" in bar.stderr and "mean_return=" in bar.stderr


# the paper's Table 7 (classic control) columns
TABLE_7 = {
    "vsop": dict(num_envs=16, num_steps=64, learning_rate=8.5e-4, gae_lambda=0.58, num_minibatches=16),
    "ppo": dict(num_envs=8, num_steps=8, learning_rate=1e-3, gae_lambda=0.54, num_minibatches=8, clip_coef=0.2),
    "a3c": dict(num_envs=8, num_steps=4, learning_rate=5.5e-4, gae_lambda=0.13, num_minibatches=8),
}
TABLE_7["vsop"].update(update_epochs=8, max_grad_norm=1.9)
TABLE_7["ppo"].update(update_epochs=3, max_grad_norm=3.4)
TABLE_7["a3c"].update(update_epochs=1, max_grad_norm=3.8)
# what Table 7 leaves out, from the authors' {vsop,ppo,a3c}_classic.py and their tune_*_classic.py
CLASSIC_AUTHORS = dict(total_timesteps=500_000, anneal_lr=True, adam_eps=1e-5, norm_obs=False, norm_reward=False)
CLASSIC_AUTHORS = {
    # their VSOP's and A3C's VF_COEF 0.5 weighs mean((V - R)^2): 1.0 on the script's 0.5 * mean((V - R)^2)
    "vsop": dict(CLASSIC_AUTHORS, vf_coef=1.0, dropout_rate=0.0, spectral_norm=False, num_weight_decay=math.inf),
    "ppo": dict(CLASSIC_AUTHORS, vf_coef=0.5, norm_adv=True, clip_vloss=True),
    "a3c": dict(CLASSIC_AUTHORS, vf_coef=1.0, optimizer="adam"),  # Adam there, as for the other methods
}


@pytest.mark.parametrize("config", TABLE_7)
def test_classic_control_presets_run_on_pendulum(tmp_path, capsys, config):
    module = load_script(f"{config}_continuous")
    path = ROOT / "configs" / "classic" / f"{config}.toml"
    values = preset(module, path)
    common = dict(gamma=0.99, width=64, activation="tanh", ent_coef=0.01)
    assert values == {**common, **TABLE_7[config], **CLASSIC_AUTHORS[config]}
    steps = 2 * values["num_envs"] * values["num_steps"]
    flags = ["--config", str(path), "--env-id", "Pendulum-v1", "--total-timesteps", str(steps), *SHORT[-2:]]
    assert run_in_process(module, [*flags, "--no-compile"], tmp_path) == 0
    assert f"iteration 2/2, global_step={steps}" in capsys.readouterr().out
    (run_dir,) = run_dirs(tmp_path)
    assert run_dir.name.startswith(f"Pendulum-v1__{config}__1__")  # the config's name is the exp name


@pytest.mark.parametrize("script", SCRIPTS)
def test_no_clip_action_hands_the_env_the_raw_action(script):
    """docs/differences.md, "action clipping" on Classic Control: with --no-clip-action
    MountainCarContinuous charges its action cost -0.1 a^2 on the raw sample (as the authors' gymnax env does),
    with ClipAction on the clipped one; the force the car feels is clipped either way. Pendulum clips its torque
    before its cost, so there the flag changes nothing."""
    module = MODULES[script]

    def step(env_id, clip_action, action):
        env = module.make_env(env_id, 1, module.Args(clip_action=clip_action, norm_obs=False, norm_reward=False))()
        env.reset(seed=0)
        obs, reward, *_ = env.step(np.array([action], dtype=np.float32))
        env.close()
        return obs, reward

    raw_obs, raw_reward = step("MountainCarContinuous-v0", False, 3.0)
    clipped_obs, clipped_reward = step("MountainCarContinuous-v0", True, 3.0)
    assert raw_reward == pytest.approx(-0.9) and clipped_reward == pytest.approx(-0.1)
    assert (raw_obs == clipped_obs).all()
    for clip_action in (False, True):
        obs, reward = step("Pendulum-v1", clip_action, 5.0)
        at_bound_obs, at_bound_reward = step("Pendulum-v1", True, 2.0)
        assert reward == at_bound_reward and (obs == at_bound_obs).all()
    assert module.Args().clip_action  # MuJoCo's default: the authors' torch scripts clip


def test_classic_control_envs_have_gymnax_s_time_limits():
    """docs/differences.md, "environments" of Classic Control: Gymnasium's four envs end
    their episodes where gymnax's do (its max_steps_in_episode)."""
    limits = {"CartPole-v1": 500, "Acrobot-v1": 500, "Pendulum-v1": 200, "MountainCarContinuous-v0": 999}
    assert {env_id: vsop.gym.spec(env_id).max_episode_steps for env_id in limits} == limits
