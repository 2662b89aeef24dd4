"""Shared helpers for the tests of every training script: import a script, run it, read its logs."""

import importlib.util
import os
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = Path(__file__).resolve().parents[1]


def load_script(name: str):
    """Import a top-level training script (e.g. "vsop_continuous") as a module."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def preset(module, path) -> dict:
    """The Args fields a TOML preset sets, as the script reads them: its keys become flags that tyro checks."""
    args = module.parse_args(["--config", str(path)])
    with open(path, "rb") as f:
        return {key: getattr(args, key) for key in tomllib.load(f)}


def script_env() -> dict:
    """The environment for a script run in a subprocess: the test envs importable, one torch thread."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


def run_script(name: str, *args: str, cwd: Path, timeout: float = 300, **kwargs) -> subprocess.CompletedProcess:
    """Run `python {name}.py ARGS` in cwd (its runs/ folder lands there) and capture its output."""
    return subprocess.run(
        [sys.executable, str(ROOT / f"{name}.py"), *args],
        cwd=cwd,
        env=script_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
        **kwargs,
    )


def run_in_process(module, argv: list[str], folder) -> int:
    """module.main(module.parse_args(argv)) in this process, its runs/ in folder: no start-up of a process of its
    own. The signal handlers that main installs are put back afterwards."""
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        return module.main(module.parse_args(argv))
    finally:
        os.chdir(cwd)
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def run_dirs(cwd: Path) -> list[Path]:
    return sorted(p for p in (cwd / "runs").iterdir() if p.is_dir())


def scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar a run logged to tensorboard, as {tag: [(step, value), ...]}."""
    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def histogram_tags(run_dir: Path) -> list[str]:
    events = EventAccumulator(str(run_dir), size_guidance={"histograms": 0})
    events.Reload()
    return events.Tags()["histograms"]


def saved_run(module, folder: Path, **overrides):
    """A run folder with model.pt and checkpoint.pt of an untrained Hopper-v4 agent whose env has seen some
    steps (observation statistics that are not the identity) and whose first mean overshoots the action box."""
    folder.mkdir(parents=True, exist_ok=True)
    args = module.Args(env_id="Hopper-v4", save_model=True, cuda=False, progress=False, **overrides)
    envs = module.make_envs(args, 1)
    envs.reset(seed=0)
    for _ in range(50):
        envs.step(envs.action_space.sample())
    torch.manual_seed(0)
    agent = module.Agent(11, 3, args)
    with torch.no_grad():
        agent.actor_mean[-1].bias[0] = 5.0  # the first action's mean outside [-1, 1]
    module.save_checkpoint(folder / "model.pt", agent, None, envs, args, 100)
    optimizer = module.make_optimizer(agent, args)
    module.save_checkpoint(folder / "checkpoint.pt", agent, optimizer, envs, args, 100, 1)
    stats = module.env_statistics(envs, args)
    envs.close()
    return args, agent, stats
