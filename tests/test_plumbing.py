"""The plumbing every script of both families has, in-process and on every script: the summary line, what a
second signal says it keeps, and the Python API for a trained policy."""

import dataclasses
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tests.harness import ROOT, load_script, script_env

SCRIPTS = sorted(p.stem for p in [*ROOT.glob("*_continuous.py"), *ROOT.glob("*_procgen.py")])
CONTINUOUS = [s for s in SCRIPTS if s.endswith("_continuous")]
MODULES = {script: load_script(script) for script in SCRIPTS}


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_summary_says_how_many_steps_run_when_the_budget_is_no_whole_number_of_iterations(capsys, script):
    module = MODULES[script]
    base = module.Args(num_envs=1, num_steps=2048, exp_name="x")
    for total, steps in [(20_000, "18,432 steps (9 whole iterations of 2,048; --total-timesteps 20,000)"),
                         (20_480, "20,480 steps")]:  # fmt: skip
        args = dataclasses.replace(base, total_timesteps=total)
        module.print_summary(args, Path("runs/r"), torch.device("cpu"), False, None)
        line = capsys.readouterr().out.splitlines()[0]
        assert line.startswith(f"{script}.py: {args.env_id} for {steps} | exp_name x | ")


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_second_signal_says_whether_a_checkpoint_is_kept(tmp_path, script):
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        path = tmp_path / "checkpoint.pt"
        stop = MODULES[script].StopRequest(path)
        stop._handle(signal.SIGINT, None)
        assert stop.requested
        stop._handle(signal.SIGINT, None)  # at once: the same signal delivered twice, no stop yet
        stop.requested_at -= 2.0
        with pytest.raises(KeyboardInterrupt, match="^no checkpoint had been written yet: there is nothing to resume$"):
            stop._handle(signal.SIGINT, None)
        path.write_bytes(b"")
        with pytest.raises(KeyboardInterrupt, match=f"^the last checkpoint written, {path}, is kept$"):
            stop._handle(signal.SIGINT, None)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def test_ctrl_c_twice_in_the_first_iteration_says_nothing_was_kept(tmp_path):
    """As a user does it: Ctrl-C, then Ctrl-C again a second later, before the first checkpoint."""
    flags = ["--env-id", "Hopper-v4", "--num-steps", "200000", "--total-timesteps", "400000", "--num-minibatches", "4"]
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
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.splitlines()[-1] == (
        "vsop_continuous.py: interrupted; no checkpoint had been written yet: there is nothing to resume"
    )
