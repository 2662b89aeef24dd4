"""Stopping and resuming: a signal's checkpoint and --resume continuing the run from it exactly, and the
one-line errors of a resume whose arguments the checkpoint's network does not fit."""

import dataclasses
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from tests.harness import ROOT, load_script, run_dirs, run_in_process, saved_run, scalars, script_env
from tests.procgen_fakes import FakeProcgen

SCRIPTS = sorted(p.stem for p in ROOT.glob("*_continuous.py"))
vsop = load_script("vsop_continuous")
SHORT = ["--no-compile", "--num-steps", "256", "--num-minibatches", "4", "--update-epochs", "1", "--no-cuda"]
SHORT += ["--no-progress"]


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.slow
def test_sigterm_checkpoints_and_resume_continues_the_run(tmp_path, capsys, script):
    module = load_script(script)
    flags = ["--env-id", "Hopper-v4", "--total-timesteps", str(256 * 12), "--checkpoint-every", "1", *SHORT]
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / f"{script}.py"), *flags],
        cwd=tmp_path,
        env=script_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while not list(tmp_path.glob("runs/*/checkpoint.pt")) and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == module.EXIT_STOPPED == 75, err  # stopped early, resumable: not "finished"
    (run_dir,) = run_dirs(tmp_path)
    assert "SIGTERM: stopping after this iteration" in err and f"continue with --resume runs/{run_dir.name}" in out
    stopped = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert 1 <= stopped["iteration"] < 12

    # the state right after loading equals the checkpoint's
    args = module.dataclasses.replace(module.Args(**{**stopped["args"], "progress": False}))
    envs = module.make_envs(args, args.num_envs)
    agent = module.Agent(11, 3, args)
    optimizer = module.make_optimizer(agent, args)
    random.seed(123), np.random.seed(123), torch.manual_seed(123)  # states that differ from the checkpoint's
    module.restore_checkpoint(stopped, agent, optimizer, str(run_dir))
    module.set_env_statistics(envs, stopped["env_statistics"])  # as Run.start does after restore_checkpoint
    assert random.getstate() == stopped["rng"]["python"]
    numpy_state = np.random.get_state()
    assert numpy_state[0] == stopped["rng"]["numpy"][0] and np.array_equal(numpy_state[1], stopped["rng"]["numpy"][1])
    assert numpy_state[2:] == stopped["rng"]["numpy"][2:]
    assert torch.equal(torch.get_rng_state(), stopped["rng"]["torch"])
    assert all(torch.equal(agent.state_dict()[k], v) for k, v in stopped["agent"].items())
    restored_rms = envs.get_attr("obs_rms")[0]
    assert np.array_equal(restored_rms.mean, stopped["env_statistics"]["obs_rms"][0].mean)
    assert restored_rms.count == stopped["env_statistics"]["obs_rms"][0].count
    assert envs.get_attr("return_rms")[0].var == stopped["env_statistics"]["return_rms"][0].var
    assert optimizer.state_dict()["state"][0]["step"] == stopped["optimizer"]["state"][0]["step"]
    envs.close()

    # resumed in this process: the stop and the checkpoint came from a process of its own
    capsys.readouterr()
    assert run_in_process(module, ["--resume", f"runs/{run_dir.name}", "--no-progress"], tmp_path) == 0
    assert f"resuming runs/{run_dir.name} at global_step={stopped['global_step']}" in capsys.readouterr().out
    assert run_dirs(tmp_path) == [run_dir]
    steps = [step for step, _ in scalars(run_dir)["charts/learning_rate"]]
    assert steps == list(range(256, 256 * 13, 256))  # monotonic, each iteration once, ending at total_timesteps

    assert run_in_process(module, ["--resume", str(run_dir / "checkpoint.pt")], tmp_path) == 0
    assert "already finished at global_step=3072; nothing to do" in capsys.readouterr().out


def test_resuming_with_another_env_or_network_names_the_parameters_that_differ(tmp_path):
    run = tmp_path / "run"
    saved_run(vsop, run, eval_episodes=3)
    with pytest.raises(vsop.UsageError) as error:
        vsop.main(vsop.parse_args(["--resume", str(run), "--env-id", "InvertedPendulum-v4"]))
    message = str(error.value)  # torch's lines, one for each parameter that differs
    assert message.startswith(f"--resume {run}: the saved network does not fit this script's (size mismatch for ")
    assert (
        "; size mismatch for critic.0.layer.weight: copying a param with shape torch.Size([256, 11]) from "
        "checkpoint, the shape in current model is torch.Size([256, 4]).;"
    ) in message and "\n" not in message
    with pytest.raises(vsop.UsageError) as error:
        vsop.main(vsop.parse_args(["--resume", str(run), "--width", "64"]))
    assert (
        "size mismatch for critic.0.layer.weight: copying a param with shape torch.Size([256, 11]) from "
        "checkpoint, the shape in current model is torch.Size([64, 11])."
    ) in str(error.value)
    # a setting of each invocation is not taken over from the run (its --eval-episodes 3)
    assert vsop.parse_args(["--resume", str(run)]).eval_episodes == 0


def test_procgen_resuming_with_another_network_names_the_parameters_that_differ(tmp_path):
    module = load_script("vsop_procgen")
    args = module.Args(progress=False, cuda=False, compile=False, num_envs=2, num_steps=8, num_minibatches=2)
    args = dataclasses.replace(args, test_envs=False)
    agent = module.Agent(15, args)
    envs = module.EnvPoolVector(FakeProcgen([5, 7]), 2, args.gamma, scale_rewards=True)
    envs.reset()
    module.save_checkpoint(tmp_path / "checkpoint.pt", agent, module.make_optimizer(agent, args), envs, args, 16, 1)
    with pytest.raises(module.UsageError) as error:
        module.main(module.parse_args(["--resume", str(tmp_path), "--no-spectral-norm"]))
    assert str(error.value) == (
        f"--resume {tmp_path}: the saved network does not fit this script's "
        '(Missing key(s) in state_dict: "torso.6.weight", "torso.6.bias".; Unexpected key(s) in state_dict: '
        '"torso.6.u", "torso.6.v", "torso.6.layer.weight", "torso.6.layer.bias".)'
    )


def test_a_checkpoint_of_another_format_version_or_algorithm_is_refused_in_one_line(tmp_path):
    run = tmp_path / "run"
    saved_run(vsop, run)
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    torch.save({**state, "version": 0}, run / "checkpoint.pt")
    with pytest.raises(vsop.UsageError, match=r"^--resume .*: a checkpoint of format version 0, not 1$"):
        vsop.parse_args(["--resume", str(run / "checkpoint.pt")])
    torch.save({**state, "algorithm": "ppo_continuous"}, run / "checkpoint.pt")
    with pytest.raises(vsop.UsageError, match=r"^--resume .*: a checkpoint of ppo_continuous, not of vsop_continuous$"):
        vsop.parse_args(["--resume", str(run / "checkpoint.pt")])
