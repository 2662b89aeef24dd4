"""The plumbing every script of both families has, in-process and on every script: the summary line, what a
second signal says it keeps, and the Python API for a trained policy."""

import dataclasses
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

from tests.harness import ROOT, load_script, saved_run, script_env
from tests.procgen_fakes import FakeProcgen

SCRIPTS = sorted(p.stem for p in [*ROOT.glob("*_continuous.py"), *ROOT.glob("*_procgen.py")])
CONTINUOUS = [s for s in SCRIPTS if s.endswith("_continuous")]
MODULES = {script: load_script(script) for script in SCRIPTS}
vsop = MODULES["vsop_continuous"]


def print_summary(module, args) -> None:
    """The summary line of a new run: what Run.start prints first (in the current folder, no checkpoint: nothing is
    trained, agent, optimiser and envs are not looked at)."""
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    threads = torch.get_num_threads()
    run = module.Run(dataclasses.replace(args, cuda=False, progress=False, checkpoint_every=0))
    try:
        assert run.start(None, None, None, compiled=False) is run.writer
        run.writer.close()
        run.bar.close()
    finally:
        torch.set_num_threads(threads)
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_summary_says_how_many_steps_run_when_the_budget_is_no_whole_number_of_iterations(
    capsys, script, tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")  # what Run sets without --cuda, put back afterwards
    module = MODULES[script]
    base = module.Args(num_envs=1, num_steps=2048, exp_name="x")
    for total, steps in [(20_000, "18,432 steps (9 whole iterations of 2,048; --total-timesteps 20,000)"),
                         (20_480, "20,480 steps")]:  # fmt: skip
        args = dataclasses.replace(base, total_timesteps=total)
        print_summary(module, args)
        line = capsys.readouterr().out.splitlines()[0]
        assert line.startswith(f"{script}.py: {args.env_id} for {steps} | exp_name x | ")


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_second_signal_says_whether_a_checkpoint_is_kept(tmp_path, script):
    # Run.on_signal, the handler Run.start installs, of a run whose checkpoint is path
    run, path = MODULES[script].Run.__new__(MODULES[script].Run), tmp_path / "checkpoint.pt"
    run.checkpoint_path, run.stop_requested_at = path, None
    run.on_signal(signal.SIGINT, None)
    assert run.stop_requested_at is not None
    run.on_signal(signal.SIGINT, None)  # at once: the same signal delivered twice, no stop yet
    run.stop_requested_at -= 2.0
    with pytest.raises(KeyboardInterrupt, match="^no checkpoint had been written yet: there is nothing to resume$"):
        run.on_signal(signal.SIGINT, None)
    path.write_bytes(b"")
    with pytest.raises(KeyboardInterrupt, match=f"^the last checkpoint written, {path}, is kept$"):
        run.on_signal(signal.SIGINT, None)


@pytest.mark.slow
def test_ctrl_c_twice_in_the_first_iteration_says_nothing_was_kept(tmp_path):
    """As a user does it: Ctrl-C, then Ctrl-C again a second later, in a run that writes no checkpoint (with
    checkpoints, the first is written before the first iteration)."""
    flags = ["--env-id", "Hopper-v4", "--num-steps", "200000", "--total-timesteps", "400000", "--num-minibatches", "4"]
    flags += ["--checkpoint-every", "0"]
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "vsop_continuous.py"), *flags, "--no-compile", "--no-cuda", "--no-progress"],
        cwd=tmp_path,
        env=script_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert "| run folder runs/" in proc.stdout.readline()
    time.sleep(3)  # the rollout of 200,000 steps has started
    proc.send_signal(signal.SIGINT)
    seen = []
    while not seen or "stopping after this iteration" not in seen[-1]:  # the first signal has been handled
        seen.append(proc.stderr.readline())
        assert seen[-1], "".join(seen)
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.splitlines()[-1] == (
        "vsop_continuous.py: interrupted; no checkpoint had been written yet: there is nothing to resume"
    )


# ---------------------------------------------------------------- the policy API, continuous scripts


def evaluation_actions(module, args, agent, stats, seeds) -> tuple[np.ndarray, np.ndarray]:
    """(raw first observations, actions) as the evaluation computed them before the policy API: envs that
    normalise observations with the frozen statistics, the Gaussian mean in eval mode, the env's box."""
    envs = module.make_envs(dataclasses.replace(args, async_envs=False), 1, evaluation=True)
    module.set_env_statistics(envs, {"obs_rms": stats["obs_rms"]})
    envs.set_attr("update_running_mean", [False])
    agent.eval()
    raw, actions = [], []
    for seed in seeds:
        obs, _ = envs.reset(seed=seed)
        with torch.inference_mode():
            actions.append(agent.actor_mean(torch.as_tensor(obs, dtype=torch.float32))[0].numpy().clip(-1, 1))
        raw.append(gym.make("Hopper-v4").reset(seed=seed)[0])
    envs.close()
    return np.stack(raw), np.stack(actions)


@pytest.mark.parametrize("script", CONTINUOUS)
def test_load_policy_acts_as_the_evaluation_does(tmp_path, script):
    module = MODULES[script]
    args, agent, stats = saved_run(module, tmp_path / "run")
    raw, expected = evaluation_actions(module, args, agent, stats, seeds=[1, 2, 3])
    assert (np.abs(expected[:, 0]) == 1).all() and (np.abs(expected[:, 1:]) < 1).all()  # clipped, and not
    for path in (tmp_path / "run", tmp_path / "run" / "model.pt", tmp_path / "run" / "checkpoint.pt"):
        policy = module.load_policy(str(path))
        for obs, action in zip(raw, expected):  # one observation, as the evaluation's one env gives them
            single = policy(obs)
            assert single.shape == (3,) and single.dtype == np.float32 and np.array_equal(single, action)
        assert policy(raw).shape == (3, 3) and np.allclose(policy(raw), expected, rtol=1e-5, atol=1e-6)
    sampled = policy(raw, deterministic=False)
    assert sampled.shape == (3, 3) and not np.array_equal(sampled, expected) and (np.abs(sampled) <= 1).all()


@pytest.mark.parametrize("script", CONTINUOUS)
def test_load_policy_refuses_another_script_s_run_with_the_command_line_s_error(tmp_path, script):
    other = "ppo_continuous" if script == "vsop_continuous" else "vsop_continuous"
    saved_run(MODULES[other], tmp_path)
    path = str(tmp_path / "model.pt")
    with pytest.raises(MODULES[script].UsageError) as error:
        MODULES[script].load_policy(path)
    assert str(error.value) == f"--resume {path}: a checkpoint of {other}, not of {script}"


def test_the_readme_s_policy_example_runs_one_episode(tmp_path, monkeypatch):
    """The lines of docs/checkpoints.md that load a policy and run an episode in plain Gymnasium, as written there."""
    saved_run(vsop, tmp_path / "runs" / "Hopper-v4__vsop_continuous__1__1700000000")
    readme = (ROOT / "docs" / "checkpoints.md").read_text()
    example = readme[readme.index("```python\nimport gymnasium") + len("```python\n") :]
    example = example[: example.index("```")]
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(ROOT))
    namespace = {}
    exec(example, namespace)
    assert isinstance(namespace["episode_return"], float) and (namespace["terminated"] or namespace["truncated"])


def test_an_unknown_env_id_is_gymnasium_s_message_in_one_line():
    with pytest.raises(vsop.UsageError) as error:
        vsop.validate_args(vsop.Args(env_id="Hopperr-v4"))
    assert str(error.value) == (
        "cannot make environment 'Hopperr-v4': NameNotFound: Environment `Hopperr` doesn't exist. "
        "Did you mean: `Hopper`?"
    )


# ---------------------------------------------------------------- the policy API, ProcGen scripts


@pytest.mark.parametrize("script", [s for s in SCRIPTS if s.endswith("_procgen")])
def test_procgen_load_policy_acts_as_the_test_envs_do(tmp_path, script):
    module = MODULES[script]
    args = module.Args(progress=False, cuda=False)
    torch.manual_seed(0)
    agent = module.Agent(15, args)
    envs = module.EnvPoolVector(FakeProcgen([5, 7]), 2, args.gamma, scale_rewards=True)
    envs.reset()
    module.save_checkpoint(tmp_path / "checkpoint.pt", agent, module.make_optimizer(agent, args), envs, args, 0, 0)
    policy = module.load_policy(str(tmp_path))
    obs = np.random.default_rng(0).integers(0, 256, (4, 3, 64, 64), dtype=np.uint8)
    agent.eval()
    with torch.inference_mode():
        logits = agent.actor(agent.features(torch.from_numpy(obs)))
        first = agent.actor(agent.features(torch.from_numpy(obs[:1])))[0]
        assert np.array_equal(policy(obs), logits.argmax(-1).numpy())
        single = policy(obs[0])
        assert single.shape == () and single == first.argmax().item()
        # sampled: what the test envs are given, the network in eval mode
        torch.manual_seed(1)
        sampled = policy(obs, deterministic=False)
        torch.manual_seed(1)
        assert sampled.shape == (4,) and np.array_equal(sampled, agent.act(torch.from_numpy(obs))[0].numpy())
    other = "ppo_procgen" if script == "vsop_procgen" else "vsop_procgen"
    with pytest.raises(MODULES[other].UsageError) as error:
        MODULES[other].load_policy(str(tmp_path))
    assert str(error.value) == f"--resume {tmp_path}: a checkpoint of {script}, not of {other}"
