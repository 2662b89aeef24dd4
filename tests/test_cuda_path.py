"""The CUDA path, tested on the CPU: CUDA's RNG in checkpoints, CUDA's initialisation in a --no-cuda run,
torch.compile without its toolchain, the update's finiteness check, and benchmark/gpu_check.py with the CPU as
its device (where it must pass) and with a fault planted (where it must fail).

A machine with GPUs is simulated where the code asks about them: torch's own functions are replaced by ones
that answer as such a machine would and record what is done to its generator, and CUDA's initialisation is
recorded and fails.
"""

import dataclasses
import json
import os

import numpy as np
import pytest
import torch

from benchmark import gpu_check
from tests import cuda_fakes
from tests.cuda_fakes import cuda_state  # and fixtures running_on_one_gpu, host_reads, two_visible_gpus: conftest
from tests.harness import ROOT, load_script, run_dirs, run_in_process

# the EnvPool family's CUDA path is tested in tests/envpool_cases.py, in a process of its own
SCRIPTS = sorted(p.stem for family in ("continuous", "discrete", "procgen") for p in ROOT.glob(f"*_{family}.py"))
# imported once, at collection
MODULES = {name: load_script(name) for name in SCRIPTS}
vsop = MODULES["vsop_continuous"]
ONE_PER_FAMILY = [vsop, MODULES["vsop_discrete"], MODULES["vsop_procgen"]]
torch.set_num_threads(1)


SMOKE = ["--env-id", "Hopper-v4", "--num-steps", "256", "--num-minibatches", "2", "--update-epochs", "1"]
SMOKE += ["--checkpoint-every", "256", "--no-compile", "--no-cuda", "--no-progress"]


def test_a_no_cuda_run_never_initialises_cuda_and_resumes_without_it(tmp_path, two_visible_gpus):
    assert run_in_process(vsop, [*SMOKE, "--total-timesteps", "512"], tmp_path) == 0
    assert two_visible_gpus == []  # two iterations, two checkpoints, and CUDA was never initialised
    assert os.environ["CUDA_VISIBLE_DEVICES"] == ""  # hidden from the env workers too
    (run_dir,) = run_dirs(tmp_path)
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert state["rng"]["cuda"] is None

    assert run_in_process(vsop, ["--resume", str(run_dir), "--total-timesteps", "768", "--no-progress"], tmp_path) == 0
    assert two_visible_gpus == []
    assert torch.load(run_dir / "checkpoint.pt", weights_only=False)["global_step"] == 768


def restore_into_a_new_agent(state: dict) -> None:
    args = vsop.Args(progress=False, cuda=False, env_id="Hopper-v4")
    agent = vsop.Agent(11, 3, args)
    vsop.restore_checkpoint(state, agent, vsop.make_optimizer(agent, args), "checkpoint.pt")


def checkpoint_with_cuda_state(cuda) -> dict:
    """A checkpoint of vsop_continuous.py written by save_checkpoint, with the CUDA state replaced by `cuda`."""
    args = vsop.Args(progress=False, cuda=False, env_id="Hopper-v4")
    agent = vsop.Agent(11, 3, args)
    state = {
        "agent": agent.state_dict(),
        "optimizer": vsop.make_optimizer(agent, args).state_dict(),
        "env_statistics": {},
        "rng": {"python": vsop.random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()},
    }
    state["rng"]["cuda"] = cuda
    return state


def test_a_run_on_cuda_saves_and_restores_the_state_of_its_gpu(tmp_path, running_on_one_gpu):
    args = vsop.Args(progress=False, cuda=False, env_id="Hopper-v4")
    agent = vsop.Agent(11, 3, args)
    envs = vsop.make_envs(args, 1)
    path = tmp_path / "checkpoint.pt"
    vsop.save_checkpoint(path, agent, vsop.make_optimizer(agent, args), envs, args, 0, 0)
    envs.close()
    state = torch.load(path, weights_only=False)
    assert torch.equal(state["rng"]["cuda"], cuda_state(7))
    restore_into_a_new_agent(state)
    ((call, saved),) = running_on_one_gpu
    assert call == "set_rng_state" and torch.equal(saved, cuda_state(7))


def test_a_cpu_checkpoint_resumed_on_cuda_seeds_cuda_from_its_cpu_state(running_on_one_gpu):
    generator = torch.Generator().manual_seed(5)  # torch.manual_seed would seed the simulated GPU too
    torch.rand(3, generator=generator)
    torch.set_rng_state(generator.get_state())
    state = checkpoint_with_cuda_state(None)
    restore_into_a_new_agent(state)
    seed = int(torch.randint(2**63 - 1, (), generator=torch.Generator().set_state(state["rng"]["torch"])))
    assert running_on_one_gpu == [("manual_seed", seed)]
    assert torch.equal(torch.get_rng_state(), state["rng"]["torch"])  # the CPU stream goes on as saved


# ---------------------------------------------------------------- torch.compile without its toolchain


def vsop_minibatch(args):
    torch.manual_seed(0)
    agent = vsop.Agent(11, 3, args)
    obs, actions, advantages, returns = torch.randn(16, 11), torch.randn(16, 3), torch.randn(16), torch.randn(16)
    return agent, obs, actions, advantages, returns


@pytest.mark.slow
def test_compile_without_its_toolchain_warns_at_the_first_call_and_runs_uncompiled(monkeypatch, capsys):
    """As on a machine without the compiler inductor needs (a C++ compiler on the CPU; Triton's C compiler or
    Python.h on CUDA): inductor fails to build the first compiled call (here: the C++ compiler it is given does
    not work)."""
    import torch._inductor.config

    monkeypatch.setattr(torch._inductor.config.cpp, "cxx", (None, "false"))
    monkeypatch.setattr(torch._inductor.config, "fx_graph_cache", False)
    torch._dynamo.reset()  # nothing compiled before in this process is reused
    args = vsop.Args(progress=False, cuda=False, env_id="Hopper-v4", compile=True)
    assert vsop.compile_gradient(dataclasses.replace(args, compile=False)) is vsop.loss_and_gradient
    gradient_fn = vsop.compile_gradient(args)
    assert gradient_fn is not vsop.loss_and_gradient and compile_warnings(capsys) == []

    agent, *minibatch = vsop_minibatch(args)
    first = gradient_fn(agent, *minibatch, args=args)
    (warning,) = compile_warnings(capsys)
    assert warning.startswith("warning: torch.compile failed (") and "InvalidCxxCompiler" in warning
    assert warning.endswith("; running uncompiled (or pass --no-compile)")
    eager_agent, *eager_minibatch = vsop_minibatch(args)
    eager = vsop.loss_and_gradient(eager_agent, *eager_minibatch, args=args)
    assert all(torch.equal(a, b) for a, b in zip(first, eager))  # the same call, uncompiled
    assert all(torch.equal(p.grad, q.grad) for p, q in zip(agent.parameters(), eager_agent.parameters()))
    gradient_fn(agent, *minibatch, args=args)
    assert compile_warnings(capsys) == []  # warned once; no second attempt
    torch._dynamo.reset()


def compile_warnings(capsys) -> list[str]:
    """The script's compile warnings on stderr since the last call; whatever else torch or an earlier test in
    this worker writes there (a deprecation notice, a logger's line) is not this test's business."""
    return [line for line in capsys.readouterr().err.splitlines() if "torch.compile" in line]


# ---------------------------------------------------------------- the update's finiteness check


@pytest.mark.parametrize("name", SCRIPTS)
def test_an_update_reads_one_value_on_the_host_however_many_minibatches(name, host_reads):
    cuda_fakes.check_one_host_read_per_update(MODULES[name], host_reads)


@pytest.mark.parametrize("name", SCRIPTS)
def test_an_update_with_a_non_finite_loss_raises_diverged(name):
    cuda_fakes.check_a_non_finite_loss_raises_diverged(MODULES[name])


@pytest.mark.parametrize("module", ONE_PER_FAMILY, ids=lambda m: m.SCRIPT)
def test_check_finite_names_the_first_non_finite_minibatch(module):
    cuda_fakes.check_check_finite_names_the_first_non_finite(module)


# ---------------------------------------------------------------- benchmark/gpu_check.py, the CPU as the device

# the compile check is left out here: compiling on the CPU takes a minute of the suite's budget
FAST_CHECKS = ["--checks", "update", "rollout", "sps"]


def run_gpu_check(tmp_path, *flags: str) -> tuple[int, dict, str]:
    code = gpu_check.main(["--device", "cpu", "--quick", "--out", str(tmp_path), *flags])
    return code, json.loads((tmp_path / "gpu_check.json").read_text()), (tmp_path / "gpu_check.md").read_text()


def test_gpu_check_passes_the_cpu_against_itself(tmp_path):
    code, summary, table = run_gpu_check(tmp_path / "a", "--scripts", "ppo_procgen.py", *FAST_CHECKS)
    assert code == 0 and summary["passed"], summary
    code, summary, table = run_gpu_check(tmp_path / "b", "--scripts", "vsop_continuous.py", *FAST_CHECKS, "cli")
    assert code == 0 and summary["passed"], summary
    results = {r["check"]: r for r in summary["results"]}
    assert set(results) == {"update", "rollout", "sps", "cli"}
    # the CPU against itself is one computation: no difference at all
    assert results["update"]["measured"] == {
        key: {"loss": 0.0, "gradients": 0.0, "parameters": 0.0} for key in ("tf32 off", "tf32 on")
    }
    assert results["rollout"]["measured"] == {"values": 0.0}
    assert results["cli"]["detail"].startswith("eval: mean episodic_return=")
    assert results["sps"]["measured"]["device"] > 0 and results["sps"]["measured"]["cpu"] > 0
    assert "| `vsop_continuous.py` | update | ok |" in table and "4 of 4 checks passed" in table


def test_gpu_check_passes_the_cpu_against_itself_on_a_discrete_script(tmp_path):
    """A categorical policy on CartPole-v1; its update draws only permutations and dropout masks, both routed
    through the CPU generator, so the CPU against itself is one computation again."""
    code, summary, table = run_gpu_check(tmp_path, "--scripts", "vsop_discrete.py", *FAST_CHECKS)
    assert code == 0 and summary["passed"], summary
    results = {r["check"]: r for r in summary["results"]}
    assert set(results) == {"update", "rollout", "sps"}
    assert results["update"]["measured"] == {
        key: {"loss": 0.0, "gradients": 0.0, "parameters": 0.0} for key in ("tf32 off", "tf32 on")
    }
    assert results["rollout"]["measured"] == {"values": 0.0}
    assert results["sps"]["measured"]["device"] > 0 and results["sps"]["measured"]["cpu"] > 0
    assert "| `vsop_discrete.py` | update | ok |" in table and "3 of 3 checks passed" in table


def test_gpu_check_fails_on_a_tensor_left_on_another_device(tmp_path, monkeypatch, capsys):
    rollout = vsop.rollout_and_advantages

    def leaving_logprobs_elsewhere(*args):
        batch, next_obs = rollout(*args)
        batch.logprobs = batch.logprobs.to("meta")
        return batch, next_obs

    monkeypatch.setattr(vsop, "rollout_and_advantages", leaving_logprobs_elsewhere)
    code, summary, table = run_gpu_check(tmp_path, "--scripts", "vsop_continuous.py", "--checks", "rollout")
    assert code == 1 and not summary["passed"]
    assert summary["results"][0]["detail"] == "Batch.logprobs not on cpu"
    assert "FAILED: Batch.logprobs not on cpu" in table
    # a second check into the same folder keeps the first one's summaries
    assert gpu_check.main(["--device", "cpu", "--out", str(tmp_path), "--checks", "rollout"]) == 2
    assert capsys.readouterr().err.startswith(f"error: would overwrite {tmp_path / 'gpu_check.json'}")


def test_gpu_check_fails_on_a_device_that_computes_differently(tmp_path, monkeypatch):
    def moved_and_perturbed(x, device):
        x = x.to(device)
        if isinstance(x, torch.nn.Module):
            with torch.no_grad():
                for p in x.parameters():
                    p.mul_(1.001)
        return x

    monkeypatch.setattr(gpu_check, "to_device", moved_and_perturbed)
    code, summary, _ = run_gpu_check(tmp_path, "--scripts", "vsop_continuous.py", "--checks", "update", "rollout")
    assert code == 1
    update, rollout = summary["results"]
    assert not update["ok"] and "tf32 off: parameters" in update["detail"]
    assert not rollout["ok"] and rollout["detail"].startswith("values of the same observations differ by")


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_gpu_check_without_cuda_is_a_one_line_error(tmp_path, capsys):
    assert gpu_check.main(["--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err == (
        "error: --device cuda: CUDA is not available here (--device cpu checks the CPU against itself)\n"
    )
    assert not tmp_path.joinpath("gpu_check.json").exists()
