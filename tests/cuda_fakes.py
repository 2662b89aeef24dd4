"""A GPU (or two) simulated where the code asks about one, and a tiny update, for the CUDA-path tests of every
family (tests/test_cuda_path.py, the discrete runs of tests/test_discrete.py, the ProcGen runs on fake envs of
tests/test_procgen.py; the EnvPool family's in tests/envpool_cases.py, a process of its own).

torch's own functions are replaced by ones that answer as a machine with a GPU would and record what is done to
its generator, or that count the reads of a tensor's value on the host.
"""

import dataclasses
import math
import os

import numpy as np
import pytest
import torch


def cuda_state(fill: int) -> torch.Tensor:
    """A stand-in for a CUDA generator's state (a ByteTensor of its seed and offset)."""
    return torch.full((16,), fill, dtype=torch.uint8)


@pytest.fixture
def running_on_one_gpu(monkeypatch):
    """A process training on the only GPU of its machine; returns the calls made to that GPU's generator."""
    calls = []

    def set_rng_state(state, device="cuda"):
        if torch.device(device).index not in (None, 0):
            raise RuntimeError("CUDA error: invalid device ordinal")
        calls.append(("set_rng_state", state))

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: True)
    for module in (torch.cuda, torch.cuda.random):
        monkeypatch.setattr(module, "device_count", lambda: 1)
        monkeypatch.setattr(module, "set_rng_state", set_rng_state)
    monkeypatch.setattr(torch.cuda, "get_rng_state", lambda device="cuda": cuda_state(7))
    monkeypatch.setattr(torch.cuda, "manual_seed", lambda seed: calls.append(("manual_seed", seed)))
    return calls


def simulate_two_visible_gpus(monkeypatch) -> list:
    """A machine with two GPUs, visible unless CUDA_VISIBLE_DEVICES is empty; returns the list of CUDA
    initialisations, each of which fails."""
    inits = []

    def cuda_init():
        inits.append(True)
        raise RuntimeError("CUDA was initialised")

    def device_count() -> int:
        return 0 if os.environ.get("CUDA_VISIBLE_DEVICES") == "" else 2

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")
    monkeypatch.setattr(torch._C, "_cuda_init", cuda_init)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: device_count() > 0)
    for module in (torch.cuda, torch.cuda.random):
        monkeypatch.setattr(module, "device_count", device_count)
    return inits


@pytest.fixture
def two_visible_gpus(monkeypatch):
    return simulate_two_visible_gpus(monkeypatch)


@pytest.fixture
def host_reads(monkeypatch):
    """The calls that read a tensor's value on the host (each one a synchronisation where the tensor is on a
    GPU), as (name, tensor)."""
    reads = []

    def counting(name):
        original = getattr(torch.Tensor, name)

        def read(self, *a):
            reads.append((name, self))
            return original(self, *a)

        return read

    for name in ("__bool__", "item", "__int__", "__float__", "tolist"):
        monkeypatch.setattr(torch.Tensor, name, counting(name))
    return reads


def tiny_setup(module, num_minibatches: int):
    """An agent, its optimiser, arguments of 2 epochs over num_minibatches, and a made-up batch of 16 steps of
    one env, shaped as the script's family makes them."""
    steps, family = 16, module.SCRIPT.rsplit("_", 1)[1]
    env_id = {"continuous": "Pendulum-v1", "discrete": "CartPole-v1", "envpool": "Hopper-v4"}.get(family)
    args = module.Args(progress=False, cuda=False, num_steps=steps, num_envs=1, update_epochs=2, compile=False)
    args = dataclasses.replace(args, num_minibatches=num_minibatches, **({"env_id": env_id} if env_id else {}))
    torch.manual_seed(0)
    logprobs, advantages = torch.full((steps, 1), -1.0), np.linspace(-1, 1, steps).reshape(steps, 1)
    common = dict(logprobs=logprobs, rewards=None, dones=None, next_obs=None, values=np.zeros((steps, 1)))
    if family == "procgen":
        agent = module.Agent(15, args)
        obs = torch.randint(0, 256, (steps, 1, 3, 64, 64), dtype=torch.uint8)
        batch = module.Batch(obs=obs, actions=torch.randint(0, 15, (steps, 1)), advantages=advantages, **common)
    elif family == "envpool":  # every field a tensor, as on the device
        agent = module.Agent(3, 1, args)
        common.update(values=torch.zeros(steps, 1), advantages=torch.as_tensor(advantages, dtype=torch.float32))
        batch = module.Batch(obs=torch.randn(steps, 1, 3), actions=torch.randn(steps, 1, 1), **common)
    else:
        discrete = family == "discrete"
        agent = module.Agent(4, 2, args) if discrete else module.Agent(3, 1, args)
        obs = torch.randn(steps, 1, 4 if discrete else 3)
        actions = torch.randint(0, 2, (steps, 1)) if discrete else torch.randn(steps, 1, 1)
        batch = module.Batch(obs=obs, actions=actions, terminated=None, final_obs=[], advantages=advantages, **common)
    return agent, module.make_optimizer(agent, args), args, batch


# ---------------------------------------------------------------- the checks of each family's CUDA path


def check_one_host_read_per_update(module, reads: list) -> None:
    """An update reads one value on the host (under host_reads, whose reads are `reads`), however many
    minibatches. The step counts of an optimiser that is not fused (RMSprop, with foreach) are read too, but torch
    keeps them on the CPU on a GPU as well: no synchronisation, so they do not count."""
    for num_minibatches in (2, 8):
        agent, optimizer, args, batch = tiny_setup(module, num_minibatches)
        reads.clear()
        module.update(agent, optimizer, batch, args, 1)
        steps = [s["step"] for s in optimizer.state.values() if "step" in s and not optimizer.defaults.get("fused")]
        synchronising = [name for name, t in reads if not any(t is step for step in steps)]
        assert synchronising == ["__bool__"], num_minibatches  # the one check of check_finite


def check_a_non_finite_loss_raises_diverged(module) -> None:
    """A NaN loss in the third of 8 minibatches raises Diverged, after every minibatch ran (one check, at the
    end)."""
    agent, optimizer, args, batch = tiny_setup(module, 4)
    calls = []

    def loss_nan_at_the_third_call(*inputs, **kwargs):
        outputs = module.loss_and_gradient(*inputs, **kwargs)
        calls.append(True)
        return (outputs[0] * (math.nan if len(calls) == 3 else 1.0), *outputs[1:])

    with pytest.raises(module.Diverged, match=r"^non-finite loss at iteration 7$"):
        module.update(agent, optimizer, batch, args, 7, loss_nan_at_the_third_call)
    assert len(calls) == (16 if module.SCRIPT == "rmpg_continuous" else 8)


def check_check_finite_names_the_first_non_finite(module) -> None:
    """check_finite passes large finite values and names the first minibatch's non-finite loss or gradient norm."""

    def check(losses, grad_norms):
        module.check_finite([torch.tensor(x) for x in losses], [torch.tensor(x) for x in grad_norms], 4)

    check([1.0, -2.0, 3e38], [0.5, 1e30, 0.0])  # large but finite
    for losses, grad_norms, name in [
        ([1.0, math.nan, math.nan], [1.0, 2.0, math.nan], "loss"),
        ([1.0, 2.0, math.nan], [1.0, math.inf, math.nan], "gradient norm"),  # the loss of minibatch 2 came later
        ([-math.inf], [math.nan], "loss"),
    ]:
        with pytest.raises(module.Diverged, match=rf"^non-finite {name} at iteration 4$"):
            check(losses, grad_norms)
