"""Where the time of one env step of a training script goes: env, policy, GAE, the update and its parts, the loop.

Usage:
    python benchmark/phases.py --script a3c_continuous.py --env-id Hopper-v4 --total-timesteps 40000
    python benchmark/phases.py --script vsop_continuous.py -- --num-envs 4
    python benchmark/phases.py --script ppo_discrete.py --env-id CartPole-v1 -- --config configs/classic/ppo.toml

The script (one of the `*_continuous.py` or `*_discrete.py` scripts at the
repository root, or a path to one) is imported and its `main` runs in a
temporary folder on the CPU with one torch thread and no progress bar, like

    SCRIPT --env-id ENV --total-timesteps N --no-cuda --torch-threads 1 --no-progress [FLAGS AFTER --]

with timers around the functions every script of the family has: the vector
env's `step`, `Agent.act` (the policy forward of the rollout), `collect_rollout`,
`values_for_gae`, `gae` and `update`, and inside the update around each
minibatch's loss and gradient (the function `compile_gradient` returns:
forward, backward and clipping, compiled as one with `--compile`) and the
optimiser's `step`; the rest of the update is shuffling, indexing, the
finiteness check and the statistics. Counting starts after the first
iteration, so start-up and compilation are left out; the loop's own work
(learning rate, logs, progress, checkpoints) is the wall time of the
iterations less the phases. Synchronous training only: asynchronous A3C
workers run in processes of their own.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import (
    ArgumentParser,
    UsageError,
    exit_on_usage_error,
    import_script,
    resolve_script,
    safe_filename,
    split_extra_args,
)

TIMED = ("collect_rollout", "values_for_gae", "gae", "update")
UPDATE_PARTS = ("loss and gradient (forward, backward, clipping)", "optimizer step")


class Timers:
    """Seconds spent in each wrapped function, counted from the end of the first update on."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)
        self.steps = 0
        self.start: float | None = None
        self.end: float | None = None

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            t = time.perf_counter()
            result = fn(*args, **kwargs)
            if self.start is not None:
                self.seconds[name] += time.perf_counter() - t
            return result

        return timed

    def wrap_update(self, fn, steps_per_iteration):
        timed = self.wrap("update", fn)

        def update(agent, optimizer, batch, *args, **kwargs):
            result = timed(agent, optimizer, batch, *args, **kwargs)
            if self.start is None:  # the first update (it compiles): count from here on
                self.start = time.perf_counter()
            else:
                self.steps += steps_per_iteration(batch)
            self.end = time.perf_counter()
            return result

        return update


def measure(script: Path, argv: list[str]) -> Timers:
    """Run the script's main with timers (what it prints is dropped); returns the timers."""
    module = import_script(script, f"_phases_{safe_filename(script.stem)}")
    needed = (*TIMED, "make_envs", "Agent", "main", "parse_args", "compile_gradient", "make_optimizer")
    missing = [name for name in needed if not hasattr(module, name)]
    if missing:
        raise UsageError(f"{script.name} has no {', '.join(missing)}: not a Gymnasium script of this repository")
    timers = Timers()
    make_envs = module.make_envs

    def timed_make_envs(*args, **kwargs):
        envs = make_envs(*args, **kwargs)
        envs.step = timers.wrap("env step", envs.step)
        return envs

    module.make_envs = timed_make_envs
    module.Agent.act = timers.wrap("policy forward", module.Agent.act)
    for name in ("collect_rollout", "values_for_gae", "gae"):
        setattr(module, name, timers.wrap(name, getattr(module, name)))
    module.update = timers.wrap_update(module.update, lambda batch: batch.rewards.size)
    compile_gradient, make_optimizer = module.compile_gradient, module.make_optimizer
    module.compile_gradient = lambda *a, **kw: timers.wrap(UPDATE_PARTS[0], compile_gradient(*a, **kw))

    def timed_make_optimizer(*args, **kwargs):
        optimizer = make_optimizer(*args, **kwargs)
        optimizer.step = timers.wrap(UPDATE_PARTS[1], optimizer.step)
        return optimizer

    module.make_optimizer = timed_make_optimizer
    try:
        args = module.parse_args(argv)
    except SystemExit as e:  # tyro has printed its message
        raise UsageError(f"{script.name} refused the flags {' '.join(argv)}") from e
    if getattr(args, "num_workers", 1) > 1:
        raise UsageError("asynchronous A3C (--num-workers > 1) trains in other processes; time it with sps.py")
    cwd = os.getcwd()
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}  # main installs its own
    with tempfile.TemporaryDirectory(prefix="phases-") as tmp:
        os.chdir(tmp)
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                module.main(args)
        except module.UsageError as e:
            raise UsageError(str(e)) from None
        finally:
            os.chdir(cwd)
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
    if timers.steps == 0:
        raise UsageError("the run had one iteration; give it at least two (raise --total-timesteps)")
    return timers


def table(timers: Timers) -> str:
    """Microseconds per env step in each phase, and in each part of the update, as a markdown table."""
    s = timers.seconds
    rows = [
        ("env step (with its wrappers)", s["env step"]),
        ("policy forward in the rollout", s["policy forward"]),
        ("rest of the rollout", s["collect_rollout"] - s["env step"] - s["policy forward"]),
        ("values for GAE", s["values_for_gae"]),
        ("GAE", s["gae"]),
        ("update", s["update"]),
    ]
    parts = [(f"- {name}", s[name]) for name in UPDATE_PARTS]
    parts.append(
        ("- rest of the update (shuffling, indexing, checks, statistics)", s["update"] - sum(v for _, v in parts))
    )
    wall = timers.end - timers.start
    loop = ("the loop's own work (learning rate, logs, progress, checkpoints)", wall - sum(v for _, v in rows))
    lines = ["| phase | us per env step |", "|---|---:|"]
    lines += [f"| {name} | {1e6 * seconds / timers.steps:.0f} |" for name, seconds in [*rows, *parts, loop]]
    lines.append(f"| total | {1e6 * wall / timers.steps:.0f} |")
    return "\n".join(lines) + "\n"


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    own, script_flags = split_extra_args(sys.argv[1:] if argv is None else argv)
    p = ArgumentParser(prog="phases.py", description=__doc__)
    p.add_argument("--script", default="vsop_continuous.py", help="at the repository root or a path")
    p.add_argument("--env-id", default="Hopper-v4")
    p.add_argument("--total-timesteps", type=int, default=20480)
    args = p.parse_args(own)
    if args.total_timesteps < 1:
        raise UsageError("--total-timesteps must be positive")
    script = resolve_script(args.script)
    run_flags = ["--env-id", args.env_id, "--total-timesteps", str(args.total_timesteps)]
    timers = measure(script, [*run_flags, "--no-cuda", "--torch-threads", "1", "--no-progress", *script_flags])
    wall = timers.end - timers.start
    sps = timers.steps / wall
    print(f"{script.name} on {args.env_id}: {timers.steps:,} env steps after the first iteration, {sps:.0f} SPS")
    print(table(timers), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
