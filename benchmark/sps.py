"""Steps per second of several training commands on one env, measured interleaved.

Usage:
    python benchmark/sps.py --env-id Hopper-v4 --repeats 3 --total-timesteps 20480 \\
        --commands vsop_continuous.py \\
                   "vsop_continuous.py --config configs/mujoco/vsop_no_relu.toml" \\
                   "vsop_continuous.py --num-envs 8 --async-envs --total-timesteps 81920" \\
        -- --no-cuda

Each command is a training script followed by its own flags (one shell-quoted
string); everything after `--` goes to every command.  A command runs as

    PYTHON SCRIPT --env-id ENV --seed SEED --exp-name sps [--total-timesteps N] [ITS FLAGS] [EXTRA]

(`--total-timesteps` is left out where the command sets it itself).  The
commands run one at a time, interleaved (A B C A B C ...), `--repeats` times,
so that a change in the machine's load hits all of them alike; the table shows
the median over repeats, its ratio to the first command's median, and the
median over repeats of the ratio to the first command's run in the same repeat.

How SPS is measured: each child runs in its own temporary working directory,
so its run folder is the only one there.  The scripts log `charts/SPS` once
per iteration, and tensorboard stores the wall-clock time of every point.
The SPS of a run is

    (step of the last charts/SPS point - step of the first) / (wall time between them)

i.e. env steps (with the updates that go with them) per second from the end
of the first iteration (or of the first one the script logs SPS for) to the
end of the last.  Interpreter and torch start-up, env creation and the first
iteration (warm-up, lazy initialisation) are left out without relying on how
the script computes its own SPS value.  A run therefore needs at least two
logged iterations; give it a larger
`--total-timesteps` if it has fewer.  Children get `--threads` BLAS/OpenMP
threads (default 1).

The table also gives each command's start-up, its wall time less its steps at
its SPS (interpreter, imports, envs, compilation), and from the two the budget
at which a command takes less wall time than the first one, where each takes
start-up + steps / SPS: `--compile` against `--no-compile`, say.
"""

from __future__ import annotations

import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import (
    SPS_TAG,
    ArgumentParser,
    UsageError,
    absolutize_path_args,
    check_extra_args,
    child_env,
    exit_on_usage_error,
    has_event_files,
    load_scalars,
    require_file,
    shell_join,
    split_extra_args,
)


class MeasureError(Exception):
    """A child failed or logged too little to measure."""


@dataclass(frozen=True)
class Variant:
    label: str
    script: Path
    args: tuple[str, ...] = ()

    @classmethod
    def parse(cls, spec: str, label: str | None = None) -> Variant:
        """`"script.py --flag value"` -> Variant; relative file arguments are made absolute."""
        try:
            tokens = shlex.split(spec)
        except ValueError as e:
            raise UsageError(f"cannot parse command {spec!r}: {e}") from None
        if not tokens:
            raise UsageError("empty command")
        script = require_file(tokens[0], "script")
        args = tuple(absolutize_path_args(tokens[1:]))
        for arg in args:
            if arg.split("=", 1)[0] == "--config":
                continue  # a config per command is the point of comparing commands
            check_extra_args([arg])
        return cls(label or " ".join([Path(tokens[0]).name, *tokens[1:]]), script, args)


def has_flag(args: list[str] | tuple[str, ...], flag: str) -> bool:
    return any(a == flag or a.startswith(flag + "=") for a in args)


def sps_from_run(run_dir: Path) -> tuple[float, int]:
    """(steps per second between the first and last charts/SPS points, the last point's step)."""
    points = load_scalars(run_dir, (SPS_TAG,))[SPS_TAG]
    if len(points) < 2:
        raise MeasureError(
            f"{run_dir.name} logged {SPS_TAG} {len(points)} time(s); measuring needs at least 2 iterations"
            " (raise --total-timesteps)"
        )
    (step0, wall0, _), (step1, wall1, _) = points[0], points[-1]
    if wall1 <= wall0 or step1 <= step0:
        raise MeasureError(f"{run_dir.name}: {SPS_TAG} points do not advance in steps and time")
    return (step1 - step0) / (wall1 - wall0), step1


def measure_once(
    variant: Variant,
    env_id: str,
    total_timesteps: int,
    extra: list[str],
    seed: int = 1,
    threads: int = 1,
    python: str | None = None,
    timeout: float | None = None,
) -> tuple[float, float]:
    """(SPS, start-up seconds): the start-up is the child's wall time less its steps at that SPS, the cost of
    interpreter, imports, env creation and compilation that a longer run does not pay again."""
    cmd = [python or sys.executable, str(variant.script), "--env-id", env_id, "--seed", str(seed), "--exp-name", "sps"]
    if not has_flag(variant.args, "--total-timesteps") and not has_flag(extra, "--total-timesteps"):
        cmd += ["--total-timesteps", str(total_timesteps)]
    cmd += list(variant.args) + list(extra)
    with tempfile.TemporaryDirectory(prefix="sps-") as tmp:
        log, started = Path(tmp) / "child.log", time.monotonic()
        with log.open("w") as out:
            try:
                rc = subprocess.call(
                    cmd,
                    cwd=tmp,
                    env=child_env(threads),
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    timeout=timeout,
                )
            except subprocess.TimeoutExpired:
                raise MeasureError(f"{variant.label}: timed out after {timeout:.0f}s: {shell_join(cmd)}") from None
        wall = time.monotonic() - started
        if rc != 0:
            tail = "\n".join(log.read_text(errors="replace").splitlines()[-15:])
            raise MeasureError(f"{variant.label}: exit {rc}: {shell_join(cmd)}\n{tail}")
        runs = [p for p in (Path(tmp) / "runs").glob("*") if p.is_dir() and has_event_files(p)]
        if len(runs) != 1:
            raise MeasureError(
                f"{variant.label}: expected one run folder with event files, found {len(runs)}: {shell_join(cmd)}"
            )
        sps, steps = sps_from_run(runs[0])
        return sps, wall - steps / sps


def measure(
    variants: list[Variant],
    env_id: str,
    total_timesteps: int,
    extra: list[str],
    repeats: int,
    seed: int = 1,
    threads: int = 1,
    python: str | None = None,
    timeout: float | None = None,
) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """SPS and start-up seconds of each variant, `repeats` times, interleaved: {label: [value per repeat]} each."""
    results: dict[str, list[float]] = {v.label: [] for v in variants}
    startups: dict[str, list[float]] = {v.label: [] for v in variants}
    for r in range(repeats):
        for v in variants:
            t0 = time.time()
            sps, startup = measure_once(v, env_id, total_timesteps, extra, seed, threads, python, timeout)
            results[v.label].append(sps)
            startups[v.label].append(startup)
            print(
                f"repeat {r + 1}/{repeats}: {v.label}: {sps:.0f} SPS, start-up {startup:.1f}s "
                f"({time.time() - t0:.0f}s)",
                file=sys.stderr,
                flush=True,
            )
    return results, startups


def format_table(
    results: dict[str, list[float]],
    env_id: str,
    base: str | None = None,
    startups: dict[str, list[float]] | None = None,
) -> str:
    """Markdown table of the median SPS of each command and its ratio to `base` (default: the first command);
    with startups, also the median start-up and the budget from which a command's wall time beats base's."""
    labels = list(results)
    base = base or labels[0]
    medians = {k: statistics.median(v) for k, v in results.items()}
    header = f"| command ({env_id}) | median SPS | ratio to `{base}` | median ratio within a repeat | SPS per repeat |"
    rule = "|---|---:|---:|---:|---|"
    if startups is not None:
        header, rule = header + f" start-up s | wall time against `{base}`'s |", rule + "---:|---|"
    lines = [header, rule]
    for k in labels:
        runs = ", ".join(f"{x:.0f}" for x in results[k])
        # the two runs of one repeat ran minutes apart at most, so their ratio is steadier on a noisy machine
        paired = statistics.median(x / y for x, y in zip(results[k], results[base]))
        line = f"| `{k}` | {medians[k]:.0f} | {medians[k] / medians[base]:.2f} | {paired:.2f} | {runs} |"
        if startups is not None:
            startup, base_startup = statistics.median(startups[k]), statistics.median(startups[base])
            line += f" {startup:.1f} | {break_even(startup, medians[k], base_startup, medians[base])} |"
        lines.append(line)
    return "\n".join(lines) + "\n"


def break_even(startup: float, sps: float, base_startup: float, base_sps: float) -> str:
    """Which command of two takes less wall time, by budget, where each takes start-up + steps / SPS."""
    if startup == base_startup and sps == base_sps:
        return "the same"
    faster, sooner = sps >= base_sps, startup <= base_startup
    if faster == sooner or sps == base_sps:
        return "less at every budget" if sooner else "more at every budget"
    steps = (startup - base_startup) / (1 / base_sps - 1 / sps)
    return f"less beyond {steps:,.0f} steps" if sps > base_sps else f"less below {steps:,.0f} steps"


def add_common_args(p: ArgumentParser, total_default: int) -> None:
    p.add_argument("--repeats", type=int, default=3, help="runs of each command (median reported)")
    p.add_argument("--total-timesteps", type=int, default=total_default, help="env steps per run")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP threads per child; 0: library default")
    p.add_argument("--timeout", type=float, default=None, help="seconds before a child is stopped")


def check_common_args(args) -> None:
    if args.repeats < 1:
        raise UsageError("--repeats must be at least 1")
    if args.total_timesteps < 1:
        raise UsageError("--total-timesteps must be at least 1")
    if args.threads < 0:
        raise UsageError("--threads must be 0 or more")


def run_and_print(variants: list[Variant], args, extra: list[str], base: str | None = None) -> int:
    try:
        results, startups = measure(
            variants,
            args.env_id,
            args.total_timesteps,
            extra,
            args.repeats,
            args.seed,
            args.threads,
            timeout=args.timeout,
        )
    except MeasureError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(format_table(results, args.env_id, base, startups), end="")
    threads = f"{args.threads} BLAS/OpenMP thread(s)" if args.threads else "default threads"
    print(
        f"\nSPS: env steps per second from the end of the first iteration to the end of the last"
        f" (wall times of the {SPS_TAG} points); median of {args.repeats} interleaved repeats;"
        f" {args.total_timesteps} steps per run unless a command sets its own; {threads} per child."
        " Start-up: a run's wall time less its steps at its SPS (imports, envs, compilation); the last column"
        " compares start-up + steps / SPS."
    )
    return 0


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    own, extra = split_extra_args(sys.argv[1:] if argv is None else argv)
    p = ArgumentParser(prog="sps.py", description=__doc__)
    p.add_argument("--env-id", required=True)
    p.add_argument("--commands", nargs="+", required=True, help="each: 'SCRIPT [FLAGS...]' as one string")
    p.add_argument("--labels", nargs="+", help="names for the commands in the table")
    add_common_args(p, total_default=20480)
    args = p.parse_args(own)
    check_common_args(args)
    check_extra_args(extra)
    if has_flag(extra, "--total-timesteps"):
        raise UsageError("set --total-timesteps as sps.py's option or in a command, not after --")
    if args.labels and len(args.labels) != len(args.commands):
        raise UsageError(f"{len(args.labels)} labels for {len(args.commands)} commands")
    labels = args.labels or [None] * len(args.commands)
    variants = [Variant.parse(c, label) for c, label in zip(args.commands, labels)]
    if len({v.label for v in variants}) != len(variants):
        raise UsageError("two commands have the same label; give --labels")
    return run_and_print(variants, args, absolutize_path_args(extra))


if __name__ == "__main__":
    sys.exit(main())
