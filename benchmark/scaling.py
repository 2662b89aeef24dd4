"""Steps per second of the EnvPool scripts against the number of envs, beside one env of vsop_continuous.py.

Usage:
    python benchmark/scaling.py                       # Hopper-v4 and Ant-v4; 1, 8, 64, 256, 2048 envs
    python benchmark/scaling.py --env-ids Hopper-v4 --num-envs 1 64 2048 --repeats 2 --out-dir scaling
    python benchmark/scaling.py -- --no-cuda          # flags after `--` go to every command

For each env id and each number of envs N, in this order: the baseline (`vsop_continuous.py` with its
defaults, one env), then each script (`vsop_envpool.py`, `ppo_envpool.py`) with `--num-envs N`; all of it
`--repeats` times. The baseline runs again before every N, so that each point has a baseline measured
minutes apart at most, under the same load: its ratio is to that run (the table gives the median of the
ratios over repeats). Every run is a short run of fixed length, in a temporary folder of its own:
`--steps` env steps, at least `--min-iterations` logged iterations (a script logs its SPS and phases every
`--log-every` steps, its default), rounded up to whole iterations.

The minibatch size stays the script's default one (batch / num_minibatches at the default envs: 320 steps
for VSOP, 640 for PPO) as N shrinks, so every point does the same number of gradient steps per env step;
a batch smaller than that is one minibatch. The rest are the script's defaults (Table 6).

SPS is measured as in `sps.py`: env steps from the end of the first iteration to the end of the last,
over the wall time between their `charts/SPS` points (start-up, compilation and the first iteration left
out). Where the time goes: the EnvPool scripts log, per iteration, the seconds of EnvPool's step (`env`),
of acting (the forward pass and the rollout's bookkeeping, `act`), of the values and GAE (`values`) and of
the update (`update`) under `time/`; the table and the plot give each as seconds per 1,000 env steps (the
median over the logged iterations after the first), and as `other` the rest of 1,000 / SPS: the loop's
logging and checks, and the scripts' own start of each iteration.

Writes OUT_DIR/scaling.csv (one row per run), OUT_DIR/scaling.md (the table) and OUT_DIR/scaling.png (SPS
against N, and the breakdown; `benchmark` extra, matplotlib), refusing to overwrite them without
--overwrite. Children get `--threads` BLAS/OpenMP threads (default 1, as the scripts' --torch-threads).
"""

from __future__ import annotations

import csv
import statistics
import subprocess
import sys
import tempfile
import time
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
    import_script,
    load_scalars,
    refuse_overwrite,
    resolve_script,
    shell_join,
    split_extra_args,
)
from benchmark.sps import MeasureError, sps_from_run

PHASES = ("env", "act", "values", "update")  # logged by the scripts as time/{phase}
SHOWN = PHASES + ("other",)  # other: the rest of 1,000 / SPS (logging, checks, start of the loop)
COLUMNS = ["env_id", "script", "num_envs", "repeat", "total_timesteps", "sps", "baseline_sps", "ratio"] + [
    f"{phase}_s_per_1k" for phase in SHOWN
]


def point_flags(defaults, num_envs: int, steps: int, min_iterations: int) -> list[str]:
    """The flags of one run of a script with `num_envs` envs: its default minibatch size (one minibatch if the
    batch is smaller) and --total-timesteps of at least `steps` steps and `min_iterations` logged iterations (a
    script logs the first iteration that reaches each multiple of --log-every steps), in whole iterations."""
    batch = num_envs * defaults.num_steps
    minibatch = defaults.num_envs * defaults.num_steps // defaults.num_minibatches
    minibatches = max(1, batch // minibatch) if batch % minibatch == 0 or batch < minibatch else None
    if minibatches is None:
        raise UsageError(f"{num_envs} envs x {defaults.num_steps} steps is no multiple of the minibatch {minibatch}")
    logged_every = -(-defaults.log_every // batch)  # iterations
    iterations = max(min_iterations * logged_every, -(-steps // batch))
    return [
        "--num-envs",
        str(num_envs),
        "--num-minibatches",
        str(minibatches),
        "--total-timesteps",
        str(iterations * batch),
    ]


def run_point(
    script: Path, flags: list[str], batch: int, env_id: str, extra: list[str], threads: int, timeout: float | None
):
    """One run of iterations of `batch` steps: (SPS, {phase: the median over its logged iterations, the first
    aside, of the phase's seconds per 1,000 steps}); no phases where the script logs none."""
    cmd = [sys.executable, str(script), "--env-id", env_id, "--exp-name", "scaling", "--checkpoint-every", "0"]
    cmd += flags + extra
    with tempfile.TemporaryDirectory(prefix="scaling-") as tmp:
        log = Path(tmp) / "child.log"
        with log.open("w") as out:
            try:
                rc = subprocess.call(
                    cmd, cwd=tmp, env=child_env(threads), stdout=out, stderr=subprocess.STDOUT, timeout=timeout
                )
            except subprocess.TimeoutExpired:
                raise MeasureError(f"timed out after {timeout:.0f}s: {shell_join(cmd)}") from None
        if rc != 0:
            tail = "\n".join(log.read_text(errors="replace").splitlines()[-15:])
            raise MeasureError(f"exit {rc}: {shell_join(cmd)}\n{tail}")
        (run_dir,) = [p for p in (Path(tmp) / "runs").glob("*") if p.is_dir() and has_event_files(p)]
        sps, _ = sps_from_run(run_dir)
        tags = tuple(f"time/{phase}" for phase in PHASES)
        logged = load_scalars(run_dir, tags + (SPS_TAG,))
        phases = {}
        for phase, tag in zip(PHASES, tags):
            values = [v for _, _, v in logged.get(tag, [])][1:]  # the first iteration includes compilation
            if values:
                phases[phase] = 1000 * statistics.median(values) / batch
        if phases:
            phases["other"] = max(0.0, 1000 / sps - sum(phases.values()))
        return sps, phases


def measure(args, extra: list[str]) -> list[dict]:
    baseline = resolve_script(args.baseline)
    scripts = [resolve_script(s) for s in args.scripts]
    defaults = {s: import_script(s, f"scaling_{s.stem}").Args() for s in scripts}
    base_defaults = import_script(baseline, f"scaling_{baseline.stem}").Args()
    base_flags = point_flags(base_defaults, 1, args.steps, args.min_iterations)
    base_batch = base_defaults.num_steps
    rows = []
    for repeat in range(1, args.repeats + 1):
        for env_id in args.env_ids:
            for n in args.num_envs:
                t0 = time.time()
                base_sps, _ = run_point(baseline, base_flags, base_batch, env_id, extra, args.threads, args.timeout)
                print(f"repeat {repeat}, {env_id}: {baseline.name} (1 env) {base_sps:.0f} SPS", file=sys.stderr)
                for script in scripts:
                    flags = point_flags(defaults[script], n, args.steps, args.min_iterations)
                    batch = n * defaults[script].num_steps
                    sps, phases = run_point(script, flags, batch, env_id, extra, args.threads, args.timeout)
                    rows.append(
                        {
                            "env_id": env_id,
                            "script": script.name,
                            "num_envs": n,
                            "repeat": repeat,
                            "total_timesteps": int(flags[-1]),
                            "sps": round(sps, 1),
                            "baseline_sps": round(base_sps, 1),
                            "ratio": round(sps / base_sps, 3),
                        }
                        | {f"{p}_s_per_1k": round(phases[p], 4) if p in phases else "" for p in SHOWN}
                    )
                    print(f"  {script.name} x {n} envs: {sps:.0f} SPS ({sps / base_sps:.2f}x)", file=sys.stderr)
                print(f"  ({time.time() - t0:.0f}s)", file=sys.stderr, flush=True)
    return rows


def groups(rows: list[dict]) -> dict[tuple, list[dict]]:
    """The rows of each (env id, script, num envs), in the order they first ran."""
    out: dict[tuple, list[dict]] = {}
    for row in rows:
        out.setdefault((row["env_id"], row["script"], int(row["num_envs"])), []).append(row)
    return out


def median_of(rows: list[dict], key: str) -> float | None:
    values = [float(r[key]) for r in rows if r[key] != ""]
    return statistics.median(values) if values else None


def format_table(rows: list[dict], baseline: str) -> str:
    phases = " | ".join(f"{p} s/1k" for p in SHOWN)
    lines = [
        f"| env | script | envs | median SPS | median ratio to `{baseline}` (1 env) | {phases} |",
        "|---|---|---:|---:|---:|" + "---:|" * len(SHOWN),
    ]
    for (env_id, script, n), group in groups(rows).items():
        shares = [median_of(group, f"{p}_s_per_1k") for p in SHOWN]
        cells = " | ".join("" if s is None else f"{s:.3f}" for s in shares)
        sps, ratio = median_of(group, "sps"), median_of(group, "ratio")
        lines.append(f"| {env_id} | `{script}` | {n} | {sps:.0f} | {ratio:.2f} | {cells} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], baseline: str, path: Path) -> None:
    """Per env id: SPS against the number of envs (the baseline's median as a line), and the seconds per 1,000
    steps of each phase as stacked bars, one bar per script and number of envs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env_ids = list(dict.fromkeys(r["env_id"] for r in rows))
    scripts = list(dict.fromkeys(r["script"] for r in rows))
    fig, axes = plt.subplots(len(env_ids), 2, figsize=(12, 4 * len(env_ids)), squeeze=False)
    by_key = groups(rows)
    for row_axes, env_id in zip(axes, env_ids):
        sps_ax, time_ax = row_axes
        counts = sorted({n for (e, _, n) in by_key if e == env_id})
        for script in scripts:
            sps_ax.plot(counts, [median_of(by_key[(env_id, script, n)], "sps") for n in counts], "o-", label=script)
        base = statistics.median(float(r["baseline_sps"]) for r in rows if r["env_id"] == env_id)
        sps_ax.axhline(base, color="grey", linestyle="--", label=f"{baseline} (1 env)")
        sps_ax.set(xscale="log", yscale="log", xlabel="envs", ylabel="SPS", title=f"{env_id}: steps per second")
        sps_ax.legend()
        width = 0.8 / len(scripts)
        for i, script in enumerate(scripts):
            bottom = [0.0] * len(counts)
            for j, phase in enumerate(SHOWN):
                seconds = [median_of(by_key[(env_id, script, n)], f"{phase}_s_per_1k") or 0.0 for n in counts]
                xs = [k + (i - (len(scripts) - 1) / 2) * width for k in range(len(counts))]
                time_ax.bar(
                    xs,
                    seconds,
                    width,
                    bottom=bottom,
                    color=f"C{j}",
                    hatch="//" if i else None,
                    edgecolor="white",
                    label=phase if i == 0 else None,
                )
                bottom = [b + s for b, s in zip(bottom, seconds)]
        time_ax.set_xticks(range(len(counts)), [str(n) for n in counts])
        hatched = f" (hatched: {scripts[1]})" if len(scripts) > 1 else ""
        time_ax.set(xlabel="envs", ylabel="seconds per 1,000 steps", title=f"{env_id}: {scripts[0]}{hatched}")
        time_ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    own, extra = split_extra_args(sys.argv[1:] if argv is None else argv)
    p = ArgumentParser(prog="scaling.py", description=__doc__)
    p.add_argument("--env-ids", nargs="+", default=["Hopper-v4", "Ant-v4"])
    p.add_argument("--num-envs", nargs="+", type=int, default=[1, 8, 64, 256, 2048])
    p.add_argument("--scripts", nargs="+", default=["vsop_envpool.py", "ppo_envpool.py"])
    p.add_argument("--baseline", default="vsop_continuous.py", help="run with its defaults and one env")
    p.add_argument("--steps", type=int, default=40960, help="env steps per run, at least (whole iterations)")
    p.add_argument("--min-iterations", type=int, default=3, help="logged iterations per run, at least (3 or more)")
    p.add_argument("--repeats", type=int, default=1, help="runs of every point (medians reported)")
    p.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP threads per child; 0: library default")
    p.add_argument("--timeout", type=float, default=None, help="seconds before a child is stopped")
    p.add_argument("--out-dir", default="scaling", help="where scaling.csv, scaling.md and scaling.png go")
    p.add_argument("--overwrite", action="store_true", help="replace the files of an earlier measurement")
    p.add_argument("--no-plot", action="store_true", help="write no scaling.png (no matplotlib needed)")
    args = p.parse_args(own)
    check_extra_args(extra)
    if min(args.num_envs) < 1 or args.steps < 1 or args.repeats < 1 or args.threads < 0:
        raise UsageError("--num-envs, --steps and --repeats must be positive, --threads 0 or more")
    if args.min_iterations < 3:
        raise UsageError("--min-iterations must be at least 3: the scripts log SPS from the second iteration on")
    out = Path(args.out_dir)
    files = [out / "scaling.csv", out / "scaling.md"] + ([] if args.no_plot else [out / "scaling.png"])
    if not args.overwrite:
        refuse_overwrite(files)
    try:
        rows = measure(args, absolutize_path_args(extra))
    except MeasureError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    out.mkdir(parents=True, exist_ok=True)
    with files[0].open("w", newline="") as f:
        writer = csv.DictWriter(f, COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    table = format_table(rows, Path(args.baseline).name)
    files[1].write_text(table)
    if not args.no_plot:
        plot(rows, Path(args.baseline).name, files[2])
    print(table, end="")
    print(f"\nwritten: {', '.join(str(f) for f in files)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
