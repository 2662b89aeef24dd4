"""Check every training script on a GPU against the CPU, in a few minutes; write one JSON and one markdown summary.

Usage:
    python benchmark/gpu_check.py                      # on CUDA, every script
    python benchmark/gpu_check.py --scripts vsop_discrete.py ppo_envpool.py --out gpu_check
    python benchmark/gpu_check.py --device cpu --quick # the CPU against itself: tests the check

Every script of the four families: *_continuous.py and *_discrete.py (Gymnasium vector envs: Hopper-v4,
CartPole-v1), *_procgen.py (starpilot) and *_envpool.py (Hopper-v4 on EnvPool, whose envs are made for a
device: they normalise on it and return its tensors, so the whole batch is on the device). For each (its own
functions, imported):
  update    one update on the CPU and on the device from the same state and the same batch (a rollout on
            the CPU), with the random draws of the update (permutations, dropout masks, RMPG's sampled
            actions) taken from the CPU generator on both sides: the losses, the gradients of the last
            minibatch and the parameters after it are compared, once with TF32 off and once with it on;
            every parameter, gradient and optimiser state must be on the device
  rollout   a rollout on the device (EnvPool's on envs of the device): every tensor of its batch on the
            device, values and advantages (arrays, or EnvPool's tensors) finite, and the critic's values of
            the same observations (dropout off) as on the CPU; the actions the rollouts sample (Gaussian,
            categorical) are drawn on each side's own generator, as the scripts draw them
  compile   the compiled update against the eager one on the device, under the same seed
  cli       a short run of the script with the device (--cuda, or --no-cuda for the CPU) that writes a
            checkpoint, resumes it with a larger budget, and then evaluates it on the CPU (--eval-only
            --no-cuda; the ProcGen scripts have no --eval-only: the checkpoint is loaded on the CPU and its
            policy run on a batch of observations); EnvPool's runs take one torch and one EnvPool thread
  sps       steps per second of rollouts and updates in this process on the device and on the CPU, one
            after the other, uncompiled (compilation would take most of the time budget), at the scripts'
            defaults (ProcGen: 16 envs x 64 steps; EnvPool: 2048 envs and a torch and an EnvPool thread per
            core; the others: one torch thread), cuDNN deterministic as the scripts set it; for the ProcGen
            CNN also with cuDNN not deterministic, which is what deterministic cuDNN costs

Comparisons are relative differences: |a - b| / |b| for a loss, ||a - b|| / ||b|| over all gradients, and for
the parameters ||a - b|| over the size of the update, ||b - initial||. The tolerances (TOLERANCES) are for
float32 with TF32 off and on, for the MLPs and the IMPALA CNN; every measured difference goes into the
summary, so that they can be tightened from real runs. The CLI runs go on in subprocesses while the
in-process checks run; the speeds are measured after them. Exit code 0 when every check passed, 1 otherwise,
2 on bad input.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import importlib.util
import io
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import TRAINING_SCRIPTS, ArgumentParser, UsageError, exit_on_usage_error, refuse_overwrite

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = TRAINING_SCRIPTS
CHECKS = ("update", "rollout", "compile", "cli", "sps")
# relative differences allowed, by network and TF32 setting: (loss, gradients, parameters)
TOLERANCES = {
    ("mlp", False): (1e-4, 1e-3, 1e-2),
    ("mlp", True): (1e-2, 3e-2, 5e-2),
    ("cnn", False): (1e-3, 1e-2, 2e-2),
    ("cnn", True): (2e-2, 5e-2, 1e-1),
}
LOSSES = ("value_loss", "policy_loss", "entropy")  # of the returned statistics, those that are continuous
PROCGEN_ACTIONS = 15
# held by whatever draws from torch's global generator: the in-process checks, seeded, and the CLI checks'
# threads, which build networks alongside them
GLOBAL_RNG = threading.Lock()


def to_device(x, device):
    """What the device under test gets: x moved to it (one place, which tests replace to plant a fault)."""
    return x.to(device)


def to_reference(x, device):
    """What the CPU, the reference, gets."""
    return x.to(device)


def import_script(name: str):
    stem = Path(name).stem
    if stem in sys.modules:
        return sys.modules[stem]
    spec = importlib.util.spec_from_file_location(stem, ROOT / name)
    module = importlib.util.module_from_spec(spec)
    sys.modules[stem] = module
    spec.loader.exec_module(module)
    return module


# ---------------------------------------------------------------- the four families, behind one interface

# the task of each family's checks
ENV_IDS = {"continuous": "Hopper-v4", "discrete": "CartPole-v1", "procgen": "starpilot", "envpool": "Hopper-v4"}


@dataclasses.dataclass
class Script:
    name: str
    module: object

    @property
    def family(self) -> str:
        """continuous, discrete (both on Gymnasium vector envs), procgen or envpool (the rollout as tensors)."""
        return Path(self.name).stem.rsplit("_", 1)[1]

    @property
    def procgen(self) -> bool:
        return self.family == "procgen"

    @property
    def envpool(self) -> bool:
        return self.family == "envpool"

    @property
    def network(self) -> str:
        return "cnn" if self.procgen else "mlp"

    def args(self, **sizes):
        """The script's defaults with small sizes (num_envs, num_steps, ...), one torch thread (and one EnvPool
        thread) unless sizes say otherwise, and no compilation."""
        base = dict(progress=False, cuda=False, compile=False, torch_threads=1, env_id=ENV_IDS[self.family])
        if self.procgen:
            base.update(test_envs=False)
        if self.envpool:
            base.update(env_threads=1)
        return dataclasses.replace(self.module.Args(), **{**base, **sizes})

    def torch_threads(self, args) -> int:
        return args.torch_threads or self.module.cores()  # EnvPool's 0: one per core

    def envs(self, args, device: torch.device):
        """The envs, reset, and their first observation (None where the envs keep it); EnvPool's are made for
        the device, on which they normalise and return their tensors."""
        if self.procgen:
            envs = self.module.make_envs(args, args.num_levels, args.seed, scale_rewards=args.norm_reward)
            envs.reset()
            return envs, None
        if self.envpool:
            envs = self.module.make_envs(args, device, args.seed)
            envs.reset()
            return envs, None
        envs = self.module.make_envs(args, args.num_envs)
        return envs, envs.reset(seed=args.seed)[0]

    def agent(self, args, envs):
        if self.procgen:
            return self.module.Agent(envs.num_actions, args)
        if self.envpool:
            return self.module.Agent(envs.obs_dim, envs.act_dim, args)
        obs_dim = int(math.prod(envs.single_observation_space.shape))
        space = envs.single_action_space
        actions = int(space.n) if self.family == "discrete" else int(math.prod(space.shape))
        return self.module.Agent(obs_dim, actions, args)

    def rollout(self, agent, envs, next_obs, args, device):
        """A batch and the next observation (None where the envs keep it)."""
        module, ignored = self.module, lambda *episode: None
        if self.procgen:
            return module.rollout_and_advantages(agent, envs, None, args, device, ignored), None
        if self.envpool:
            timings = dict.fromkeys(("env", "act", "values"), 0.0)
            return module.rollout_and_advantages(agent, envs, args, device, ignored, timings), None
        return module.rollout_and_advantages(agent, envs, next_obs, args, device, ignored)

    def compare_sizes(self) -> dict:
        """The sizes of the update, rollout and compile checks."""
        if self.procgen or self.envpool:
            return dict(num_envs=4, num_steps=16, num_minibatches=2, update_epochs=2)
        return dict(num_envs=1, num_steps=64, num_minibatches=2, update_epochs=2)

    def cli_sizes(self) -> dict:
        """The flags of the CLI check's runs that size them, as {flag: value}; one iteration is
        num_envs x num_steps steps and writes a checkpoint."""
        a3c = self.name.startswith("a3c")
        if self.procgen or self.envpool:
            sizes = {"--num-envs": 4, "--num-steps": 16}
        else:
            sizes = {"--num-envs": 1, "--num-steps": 5 if a3c else 64}
        sizes.update({"--num-minibatches": 1 if a3c else 2, "--update-epochs": 1})
        sizes["--checkpoint-every"] = sizes["--num-envs"] * sizes["--num-steps"]
        if self.envpool:
            sizes.update({"--env-threads": 1, "--torch-threads": 1})
        return sizes

    def sps_sizes(self, quick: bool) -> dict:
        """Tiny with quick; else the script's defaults (EnvPool's 2048 envs and a thread per core included), but
        for ProcGen 16 envs x 64 steps."""
        if self.procgen:
            return dict(num_envs=2, num_steps=8, num_minibatches=2) if quick else dict(num_envs=16, num_steps=64)
        if self.envpool:
            return dict(num_envs=4, num_steps=8, num_minibatches=2) if quick else dict(torch_threads=0, env_threads=0)
        return dict(num_steps=64, num_minibatches=2) if quick else {}


# ---------------------------------------------------------------- helpers


@contextlib.contextmanager
def draws_on_the_cpu(module):
    """Within, the random draws of an update come from the CPU generator, moved to where they are used, so
    that an update on another device draws the same numbers as one on the CPU. Every family's update draws
    a permutation per epoch and, with dropout, ConsistentDropout's masks; RMPG's also draws actions (rand,
    randn_like). The rollouts' action samples (randn_like; the discrete scripts' multinomial) need no
    routing: no check compares two rollouts draw by draw."""
    saved = [(torch, "randperm", torch.randperm), (torch, "rand", torch.rand), (torch, "randn_like", torch.randn_like)]

    def randperm(n, *, device=None, **kwargs):
        return saved[0][2](n, **kwargs).to(device)

    def rand(*size, device=None, **kwargs):
        return saved[1][2](*size, **kwargs).to(device)

    def randn_like(x, **kwargs):
        return saved[2][2](x, device="cpu", **kwargs).to(x.device)

    patches = [(torch, "randperm", randperm), (torch, "rand", rand), (torch, "randn_like", randn_like)]
    if hasattr(module, "ConsistentDropout"):
        sample = module.ConsistentDropout.sample
        saved.append((module.ConsistentDropout, "sample", sample))

        def sample_on_the_cpu(self, n, device, dtype=torch.float32):
            return sample(self, n, torch.device("cpu"), dtype).to(device)

        patches.append((module.ConsistentDropout, "sample", sample_on_the_cpu))
    for owner, name, value in patches:
        setattr(owner, name, value)
    try:
        yield
    finally:
        for owner, name, value in saved:
            setattr(owner, name, value)


@contextlib.contextmanager
def backend_flags(tf32: bool | None = None, deterministic: bool | None = None):
    """Within, TF32 for matmuls and convolutions on or off, cuDNN deterministic or not (None: as it is); then
    torch's settings as they were (by default: no TF32 for matmuls, TF32 for cuDNN's convolutions)."""
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32, torch.backends.cudnn.deterministic
    if tf32 is not None:
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = tf32
    if deterministic is not None:
        torch.backends.cudnn.deterministic = deterministic
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32, torch.backends.cudnn.deterministic = (
            saved
        )


def batch_to(batch, device, move):
    """A copy of the batch with its tensors moved to device by move (to_device or to_reference)."""
    fields = {}
    for f in dataclasses.fields(batch):
        value = getattr(batch, f.name)
        fields[f.name] = move(value.clone(), device) if isinstance(value, torch.Tensor) else copy.deepcopy(value)
    return type(batch)(**fields)


def off_device(named: dict, device: torch.device) -> list[str]:
    """The names of the tensors in named that are not on device."""
    return [name for name, t in named.items() if isinstance(t, torch.Tensor) and not same_device(t.device, device)]


def same_device(a: torch.device, b: torch.device) -> bool:
    return a.type == b.type and (a.index is None or b.index is None or a.index == b.index)


def relative(a: torch.Tensor, b: torch.Tensor, scale: torch.Tensor | None = None) -> float:
    """||a - b|| / ||scale|| (scale defaults to b); 0 where both are 0."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    norm = (b if scale is None else scale.detach().double().cpu()).norm()
    diff = (a - b).norm()
    return 0.0 if diff == 0 else float(diff / norm) if norm > 0 else math.inf


def all_finite(x) -> bool:
    """Whether every value of x, a tensor (on any device) or an array, is finite."""
    return bool(torch.isfinite(torch.as_tensor(x)).all())


def flat(tensors) -> torch.Tensor:
    return torch.cat([t.detach().reshape(-1).double().cpu() for t in tensors])


def one_update(script: Script, agent, batch, args, device, gradient_fn=None, routed=True, reference=False) -> dict:
    """Run module.update on copies of agent and batch on device (the CPU reference if reference); returns its
    losses, last gradients, parameters and the names of tensors found off the device."""
    module, move = script.module, to_reference if reference else to_device
    agent = move(copy.deepcopy(agent), device)
    optimizer = module.make_optimizer(agent, args)
    batch = batch_to(batch, device, move)
    torch.manual_seed(7)
    with draws_on_the_cpu(module) if routed else contextlib.nullcontext():
        stats = module.update(agent, optimizer, batch, args, 1, gradient_fn or module.loss_and_gradient)
    # a step count may live on the CPU (torch keeps it there for optimisers that are not fused)
    state = {f"optimizer.{i}.{k}": v for i, s in optimizer.state.items() for k, v in s.items() if k != "step"}
    named = {**dict(agent.named_parameters()), **dict(agent.named_buffers()), **state}
    named.update({f"{name}.grad": p.grad for name, p in agent.named_parameters() if p.grad is not None})
    named.update({f"stats.{k}": v for k, v in stats.items()})
    return {
        "losses": {k: float(stats[k].detach()) for k in LOSSES if k in stats},
        "grads": {name: p.grad.detach().cpu() for name, p in agent.named_parameters() if p.grad is not None},
        "params": {name: p.detach().cpu() for name, p in agent.named_parameters()},
        "off_device": off_device(named, device),
    }


def differences(result: dict, reference: dict, initial: dict) -> dict:
    loss = max((abs(v - reference["losses"][k]) / max(abs(reference["losses"][k]), 1e-8)
                for k, v in result["losses"].items()), default=0.0)  # fmt: skip
    names = sorted(reference["grads"])
    grads = relative(flat(result["grads"][n] for n in names), flat(reference["grads"][n] for n in names))
    params = sorted(reference["params"])
    change = flat(reference["params"][n] - initial[n] for n in params)
    param = relative(flat(result["params"][n] for n in params), flat(reference["params"][n] for n in params), change)
    return {"loss": loss, "gradients": grads, "parameters": param}


def within(measured: dict, tolerance: tuple[float, float, float]) -> list[str]:
    names = ("loss", "gradients", "parameters")
    return [f"{n} {measured[n]:.2e} > {t:.0e}" for n, t in zip(names, tolerance) if not measured[n] <= t]


# ---------------------------------------------------------------- the checks


def reference_state(script: Script, args):
    """An agent, seeded, and a batch from its rollout on the CPU."""
    torch.manual_seed(args.seed)
    envs, next_obs = script.envs(args, torch.device("cpu"))
    agent = script.agent(args, envs)
    batch, _ = script.rollout(agent, envs, next_obs, args, torch.device("cpu"))
    envs.close()
    return agent, batch


def check_update(script: Script, device: torch.device) -> dict:
    args = script.args(**script.compare_sizes())
    agent, batch = reference_state(script, args)
    initial = {name: p.detach().clone() for name, p in agent.named_parameters()}
    reference = one_update(script, agent, batch, args, torch.device("cpu"), reference=True)
    measured, problems = {}, []
    for tf32 in (False, True):
        with backend_flags(tf32=tf32):
            result = one_update(script, agent, batch, args, device)
        key = "tf32 on" if tf32 else "tf32 off"
        measured[key] = differences(result, reference, initial)
        problems += [f"{key}: {p}" for p in within(measured[key], TOLERANCES[(script.network, tf32)])]
        problems += [f"{key}: {name} not on {device}" for name in result["off_device"][:3]]
    return {"ok": not problems, "detail": "; ".join(problems), "measured": measured}


def check_rollout(script: Script, device: torch.device) -> dict:
    args = script.args(**script.compare_sizes())
    agent, cpu_batch = reference_state(script, args)
    device_agent = to_device(copy.deepcopy(agent), device)
    # the critic's values of the same observations, dropout off, before the rollout moves the normalised weights
    agent.eval(), device_agent.eval()
    obs = cpu_batch.obs.reshape(-1, *cpu_batch.obs.shape[2:])
    with torch.no_grad(), draws_on_the_cpu(script.module):  # RMPG's V(s) averages Q over sampled actions
        torch.manual_seed(3)
        on_device = device_agent.get_value(to_device(obs.clone(), device))
        torch.manual_seed(3)
        values = relative(on_device, agent.get_value(obs))
    torch.manual_seed(args.seed)
    envs, next_obs = script.envs(args, device)
    batch, _ = script.rollout(device_agent, envs, next_obs, args, device)
    envs.close()
    problems = [f"Batch.{name} not on {device}" for name in off_device(vars(batch), device)]
    if not (all_finite(batch.values) and all_finite(batch.advantages)):
        problems.append("non-finite values or advantages")
    if batch.obs.shape != cpu_batch.obs.shape:
        problems.append(f"obs of shape {tuple(batch.obs.shape)}, on the CPU {tuple(cpu_batch.obs.shape)}")
    tolerance = TOLERANCES[(script.network, False)][0]
    if not values <= tolerance:
        problems.append(f"values of the same observations differ by {values:.2e} > {tolerance:.0e}")
    return {"ok": not problems, "detail": "; ".join(problems), "measured": {"values": values}}


def check_compile(script: Script, device: torch.device) -> dict:
    args = script.args(**script.compare_sizes())
    agent, batch = reference_state(script, args)
    initial = {name: p.detach().clone() for name, p in agent.named_parameters()}
    compiled_args = dataclasses.replace(args, compile=True)
    gradient_fn = script.module.compile_gradient(compiled_args)
    stderr = io.StringIO()
    with backend_flags(tf32=False):
        eager = one_update(script, agent, batch, args, device, routed=False)
        with contextlib.redirect_stderr(stderr):
            compiled = one_update(script, agent, batch, compiled_args, device, gradient_fn, routed=False)
    if "torch.compile failed" in stderr.getvalue():
        return {"ok": False, "detail": stderr.getvalue().strip().splitlines()[-1], "measured": {}}
    measured = differences(compiled, eager, initial)
    problems = within(measured, TOLERANCES[(script.network, False)])
    return {"ok": not problems, "detail": "; ".join(problems), "measured": measured}


def cli_flags(script: Script, device: torch.device) -> list[str]:
    sizes = [str(x) for flag, value in script.cli_sizes().items() for x in (flag, value)]
    device_flag = "--cuda" if device.type == "cuda" else "--no-cuda"
    return ["--env-id", ENV_IDS[script.family], *sizes, "--no-compile", "--no-progress", device_flag]


def check_cli(script: Script, device: torch.device) -> dict:
    """Train two iterations with the device, resume to three, evaluate the checkpoint on the CPU."""
    sizes = script.cli_sizes()
    per_iteration = sizes["--num-envs"] * sizes["--num-steps"]
    with tempfile.TemporaryDirectory() as cwd:

        def run(*argv: str) -> subprocess.CompletedProcess:
            cmd = [sys.executable, str(ROOT / script.name), *argv]
            env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
            result = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
            if result.returncode != 0 or "Traceback" in result.stderr:
                tail = (result.stderr.strip() or result.stdout.strip()).splitlines()[-1:]
                raise RuntimeError(f"{' '.join(argv[:2])} ... exited {result.returncode}: {' '.join(tail)}")
            return result

        flags = cli_flags(script, device)
        first = run(*flags, "--total-timesteps", str(2 * per_iteration))
        run_dir = Path(cwd, re.search(r"run folder (\S+)", first.stdout).group(1))
        resumed = run("--resume", str(run_dir), "--total-timesteps", str(3 * per_iteration), "--no-progress")
        if "resuming" not in resumed.stdout:
            raise RuntimeError("the second run did not resume the first")
        state = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
        problems = []
        if state["global_step"] != 3 * per_iteration:
            problems.append(f"the resumed run ended at global_step={state['global_step']}")
        saved_cuda = state["rng"]["cuda"]
        if (saved_cuda is not None) != (device.type == "cuda"):
            problems.append(f"the checkpoint's CUDA RNG state is {type(saved_cuda).__name__} on {device}")
        if script.procgen:
            args = script.module.Args(**{**state["args"], "progress": False})
            with GLOBAL_RNG, torch.no_grad():
                agent = script.module.Agent(PROCGEN_ACTIONS, args)
                agent.load_state_dict(state["agent"])
                agent.eval()
                logits = agent.act(torch.zeros(4, 3, 64, 64, dtype=torch.uint8))[1]
            evaluation = "policy run on the CPU"
            if not torch.isfinite(logits).all():
                problems.append("non-finite logits on the CPU")
        else:
            result = run("--eval-only", "--resume", str(run_dir), "--eval-episodes", "1", "--no-cuda")
            evaluation = next((line for line in result.stdout.splitlines() if line.startswith("eval:")), "")
            if not evaluation:
                problems.append("the evaluation on the CPU printed no result")
    return {"ok": not problems, "detail": "; ".join(problems) or evaluation, "measured": {}}


def sps(script: Script, device: torch.device, quick: bool, deterministic: bool = True) -> float:
    """Env steps per second of rollouts and updates on device, from the end of a first iteration to the end
    of the first after 2048 steps (quick: one iteration); cuDNN deterministic, as --torch-deterministic makes
    it, or not."""
    with backend_flags(deterministic=deterministic):
        return steps_per_second(script, device, quick)


def steps_per_second(script: Script, device: torch.device, quick: bool) -> float:
    args = script.args(**script.sps_sizes(quick))
    threads = torch.get_num_threads()
    torch.set_num_threads(script.torch_threads(args))
    try:
        return timed_iterations(script, args, device, quick)
    finally:
        torch.set_num_threads(threads)


def timed_iterations(script: Script, args, device: torch.device, quick: bool) -> float:
    target = args.num_envs * args.num_steps if quick else max(2 * args.num_envs * args.num_steps, 2048)
    torch.manual_seed(args.seed)
    envs, next_obs = script.envs(args, device)
    agent = to_device(script.agent(args, envs), device)
    optimizer = script.module.make_optimizer(agent, args)
    steps, start = -1, None
    while steps < target:
        batch, next_obs = script.rollout(agent, envs, next_obs, args, device)
        script.module.update(agent, optimizer, batch, args, 1)
        if device.type == "cuda":
            torch.cuda.synchronize()
        if start is None:
            steps, start = 0, time.perf_counter()
        else:
            steps += args.num_envs * args.num_steps
    envs.close()
    return steps / (time.perf_counter() - start)


def check_sps(script: Script, device: torch.device, quick: bool) -> dict:
    on_device, on_cpu = sps(script, device, quick), sps(script, torch.device("cpu"), quick)
    measured = {"device": round(on_device, 1), "cpu": round(on_cpu, 1), "ratio": round(on_device / on_cpu, 2)}
    detail = f"{measured['device']:.0f} SPS on {device}, {measured['cpu']:.0f} on the CPU"
    if script.procgen:  # what deterministic cuDNN costs the CNN
        free = sps(script, device, quick, deterministic=False)
        measured.update(
            {"device, cuDNN not deterministic": round(free, 1), "deterministic / not": round(on_device / free, 2)}
        )
        detail += f"; {free:.0f} SPS with cuDNN not deterministic"
    return {"ok": True, "detail": detail, "measured": measured}


def guarded(check, *args) -> dict:
    """A check's result; an exception is its failure, reported by its last line."""
    start = time.perf_counter()
    try:
        result = check(*args)
    except Exception as e:  # a device mix raises here: "Expected all tensors to be on the same device"
        last = traceback.format_exception_only(type(e), e)[-1].strip().splitlines()[0]
        result = {"ok": False, "detail": last[:300], "measured": {}}
    result["seconds"] = round(time.perf_counter() - start, 1)
    return result


# ---------------------------------------------------------------- summary


def markdown(results: list[dict], device: str, seconds: float) -> str:
    passed = sum(r["ok"] for r in results)
    lines = [f"# GPU check: {device} against the CPU", ""]
    lines += [f"{passed} of {len(results)} checks passed in {seconds:.0f} s. Device: {describe(device)}.", ""]
    lines += ["| script | check | result | measured | seconds |", "|---|---|---|---|---:|"]
    for r in results:
        measured = ", ".join(f"{k}: {fmt(v)}" for k, v in r["measured"].items())
        result = "ok" if r["ok"] else f"FAILED: {r['detail']}"
        if r["ok"] and r["detail"]:
            result += f" ({r['detail']})"
        lines.append(f"| `{r['script']}` | {r['check']} | {result} | {measured} | {r['seconds']} |")
    return "\n".join(lines) + "\n"


def fmt(value) -> str:
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} {fmt(v)}" for k, v in value.items()) + "}"
    return f"{value:.2e}" if isinstance(value, float) and abs(value) < 0.01 else str(value)


def describe(device: str) -> str:
    if device.startswith("cuda") and torch.cuda.is_available():
        return f"{torch.cuda.get_device_name(torch.device(device))}, torch {torch.__version__}"
    return f"CPU, torch {torch.__version__}"


def parse(argv):
    p = ArgumentParser(description=__doc__, prog="gpu_check.py")
    p.add_argument("--device", default="cuda", help="the device to check against the CPU (cpu: test the check)")
    p.add_argument("--scripts", nargs="+", default=SCRIPTS, help="training scripts at the repository root")
    p.add_argument("--checks", nargs="+", default=list(CHECKS), choices=CHECKS, help="which checks to run")
    p.add_argument("--quick", action="store_true", help="tiny sizes for the speeds (for tests)")
    p.add_argument("--out", default="gpu_check", help="folder of gpu_check.json and gpu_check.md")
    p.add_argument("--overwrite", action="store_true", help="replace the summaries of an earlier check in --out")
    return p.parse_args(argv)


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    unknown = [s for s in args.scripts if s not in SCRIPTS]
    if unknown:
        raise UsageError(f"unknown script {unknown[0]}; the scripts are {', '.join(SCRIPTS)}")
    try:
        device = torch.device(args.device)
    except RuntimeError:
        raise UsageError(f"--device {args.device}: not a torch device") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: CUDA is not available here (--device cpu checks the CPU against itself)")
    if device.type not in ("cuda", "cpu"):
        raise UsageError(f"--device {args.device}: the scripts run on cuda or cpu")
    out = Path(args.out)
    if not args.overwrite:
        refuse_overwrite([out / "gpu_check.json", out / "gpu_check.md"])
    torch.set_num_threads(1)
    start = time.perf_counter()
    scripts = [Script(name, import_script(name)) for name in args.scripts]
    results = []

    def record(script: Script, check: str, result: dict) -> None:
        results.append({"script": script.name, "check": check, **result})
        status = "ok" if result["ok"] else f"FAILED: {result['detail']}"
        print(f"{script.name:22} {check:8} {status} ({result['seconds']} s)", flush=True)

    with ThreadPoolExecutor(max_workers=4) as pool:  # the CLI runs are processes of their own: they go on alongside
        cli = {s.name: pool.submit(guarded, check_cli, s, device) for s in scripts if "cli" in args.checks}
        for script in scripts:
            for check, fn in (("update", check_update), ("rollout", check_rollout), ("compile", check_compile)):
                if check in args.checks:
                    with GLOBAL_RNG:
                        result = guarded(fn, script, device)
                    record(script, check, result)
        for script in scripts:
            if script.name in cli:
                record(script, "cli", cli[script.name].result())
    for script in scripts:
        if "sps" in args.checks:
            record(script, "sps", guarded(check_sps, script, device, args.quick))
    seconds = time.perf_counter() - start
    out.mkdir(parents=True, exist_ok=True)
    tolerances = {f"{network}, tf32 {'on' if tf32 else 'off'}": t for (network, tf32), t in TOLERANCES.items()}
    summary = {"device": args.device, "description": describe(args.device), "seconds": round(seconds, 1)}
    summary.update(passed=all(r["ok"] for r in results), tolerances=tolerances, results=results)
    (out / "gpu_check.json").write_text(json.dumps(summary, indent=1) + "\n")
    (out / "gpu_check.md").write_text(markdown(results, args.device, seconds))
    passed = sum(r["ok"] for r in results)
    print(f"{passed} of {len(results)} checks passed in {seconds:.0f} s; wrote {out / 'gpu_check.json'} and .md")
    return 0 if summary["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
