"""Run a grid of training runs: scripts x configs x env ids x seeds, one process per run.

Usage:
    python benchmark/run.py --scripts vsop_continuous.py \\
        --configs configs/mujoco/vsop.toml configs/mujoco/vsop_no_relu.toml \\
        --env-ids Hopper-v4 InvertedPendulum-v4 --seeds 1 2 3 --workers 2 \\
        -- --total-timesteps 100000 --no-cuda

Everything after `--` is passed to every run. Each run is started as

    PYTHON SCRIPT --env-id ENV --seed SEED --exp-name NAME [--config CONFIG] [EXTRA...]

where NAME is the config's file stem (`vsop_no_relu`), or the script's stem
when the run has no config (`--configs` left out, or the word `none` among the
configs).  Runs are started with `--cwd` (default: the current directory) as
their working directory, so their tensorboard folders land in `CWD/runs/`;
each run's stdout and stderr go to `CWD/runs/benchmark_logs/`.

Re-running the same grid skips the runs that already finished: a ledger,
`CWD/runs/benchmark_ledger.jsonl`, gets one JSON line per finished attempt
(command, exit code, log file, run folder).  A run is done when its last
attempt exited 0 and its run folder still exists; failed runs are tried again.
A failing run does not stop the others; they are listed with their command
and log at the end and run.py then exits with 1.

Parallelism: a local pool of `--workers` processes (default: the number of
cores), each child limited to `--threads` BLAS/OpenMP threads (default 1, 0
leaves the libraries' defaults) through OMP_NUM_THREADS and MKL_NUM_THREADS; a
script with a thread flag of its own (vsop_continuous.py's `--torch-threads`)
takes that flag among the extra arguments.  With `--ray-address ADDRESS` the same runs
become Ray tasks on an existing cluster (`--ray-address local` starts a local
Ray instance with `--workers` CPUs); on a multi-node cluster the scripts and
`--cwd` must be on a file system that every node sees.  `--dry-run` prints
the commands and what would be skipped, and starts nothing.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import (
    LEDGER_NAME,
    LOG_DIR_NAME,
    ArgumentParser,
    UsageError,
    check_extra_args,
    child_env,
    exit_on_usage_error,
    find_run_folder,
    read_ledger,
    require_file,
    shell_join,
    split_extra_args,
)


@dataclass(frozen=True)
class Run:
    script: Path
    config: Path | None
    env_id: str
    seed: int
    extra: tuple[str, ...]

    @property
    def exp_name(self) -> str:
        return (self.config or self.script).stem

    @property
    def key(self) -> str:
        """What makes two runs the same run, for the ledger; the interpreter is left out on purpose."""
        return json.dumps(
            [str(self.script), str(self.config) if self.config else None, self.env_id, self.seed, list(self.extra)]
        )

    @property
    def label(self) -> str:
        return f"{self.env_id} {self.exp_name} seed={self.seed}"

    def command(self, python: str) -> list[str]:
        cmd = [python, str(self.script), "--env-id", self.env_id, "--seed", str(self.seed)]
        cmd += ["--exp-name", self.exp_name]
        if self.config:
            cmd += ["--config", str(self.config)]
        return cmd + list(self.extra)


@dataclass
class Outcome:
    run: Run
    returncode: int
    log: Path
    started: float
    duration: float
    run_dir: Path | None = None
    error: str | None = None


# ----------------------------------------------------------------------------- grid and ledger


def build_grid(
    scripts: list[Path], configs: list[Path | None], env_ids: list[str], seeds: list[int], extra: list[str]
) -> list[Run]:
    # Seeds outermost, so that a grid cut short still has every config on every env.
    runs = []
    for seed, env_id, script, config in itertools.product(seeds, env_ids, scripts, configs):
        run = Run(script, config, env_id, seed, tuple(extra))
        if run not in runs:
            runs.append(run)
    owners: dict[tuple[str, str, int], Run] = {}
    for run in runs:
        other = owners.setdefault((run.exp_name, run.env_id, run.seed), run)
        if other is not run:
            raise UsageError(
                f"exp name {run.exp_name!r} would be used by both {other.script.name}"
                f" {other.config or ''} and {run.script.name} {run.config or ''}; give the configs distinct file names"
            )
    return runs


def is_finished(record: dict | None) -> bool:
    if not record or record.get("returncode") != 0:
        return False
    run_dir = record.get("run_dir")
    return run_dir is None or Path(run_dir).is_dir()


class Ledger:
    def __init__(self, path: Path):
        self.path = path
        self._lock = threading.Lock()

    def append(self, outcome: Outcome, command: list[str], cwd: Path) -> None:
        record = {
            "key": outcome.run.key,
            "env_id": outcome.run.env_id,
            "exp_name": outcome.run.exp_name,
            "seed": outcome.run.seed,
            "command": shell_join(command),
            "cwd": str(cwd),
            "returncode": outcome.returncode,
            "log": str(outcome.log),
            "run_dir": str(outcome.run_dir) if outcome.run_dir else None,
            "started": datetime.fromtimestamp(outcome.started).isoformat(timespec="seconds"),
            "duration_s": round(outcome.duration, 2),
        }
        if outcome.error:
            record["error"] = outcome.error
        with self._lock, self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")


# ----------------------------------------------------------------------------- progress


def format_duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}"


class Progress:
    def __init__(self, total: int):
        self.total = total
        self.finished = self.failed = self.running = 0
        self.start = time.time()
        self._lock = threading.Lock()

    def started(self) -> None:
        with self._lock:
            self.running += 1

    def done(self, outcome: Outcome) -> None:
        with self._lock:
            self.running -= 1
            if outcome.returncode == 0:
                self.finished += 1
            else:
                self.failed += 1
            done = self.finished + self.failed
            # Throughput so far predicts the rest; it folds in the parallelism.
            elapsed = time.time() - self.start
            eta = format_duration(elapsed / done * (self.total - done)) if done < self.total else "0:00:00"
            status = "ok" if outcome.returncode == 0 else f"FAILED (exit {outcome.returncode})"
            print(
                f"[{done}/{self.total}] {status} {outcome.run.label} in {format_duration(outcome.duration)}"
                f" | finished {self.finished}, running {self.running}, failed {self.failed},"
                f" total {self.total}, ETA {eta}",
                flush=True,
            )


# ----------------------------------------------------------------------------- executors


def log_path_for(log_dir: Path, run: Run) -> Path:
    # The start time in the name keeps the logs of earlier attempts.
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    return log_dir / f"{run.env_id.replace('/', '_')}__{run.exp_name}__{run.seed}__{stamp}.log"


class LocalPool:
    """Runs commands as child processes, at most `workers` at a time."""

    def __init__(self, workers: int):
        self.workers = workers
        self._procs: set[subprocess.Popen] = set()
        self._lock = threading.Lock()
        self._stopping = False

    def _run(self, cmd: list[str], cwd: Path, env: dict[str, str], log: Path, progress: Progress) -> tuple[int, float]:
        progress.started()
        t0 = time.time()
        with log.open("w") as out:
            out.write(f"# {shell_join(cmd)}\n# cwd: {cwd}\n")
            out.flush()
            with self._lock:
                if self._stopping:
                    return -2, 0.0
                proc = subprocess.Popen(
                    cmd, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
                )
                self._procs.add(proc)
            try:
                rc = proc.wait()
            finally:
                with self._lock:
                    self._procs.discard(proc)
        return rc, time.time() - t0

    def execute(self, jobs, progress: Progress, on_done) -> None:
        """jobs: list of (run, cmd, cwd, env, log); on_done(run, rc, log, started, duration, error)."""
        with ThreadPoolExecutor(max_workers=self.workers) as ex:
            futures: dict[Future, tuple] = {}
            try:
                for job in jobs:
                    run, cmd, cwd, env, log = job
                    futures[ex.submit(self._run, cmd, cwd, env, log, progress)] = (job, time.time())
                pending = set(futures)
                while pending:
                    done, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
                    for fut in done:
                        (run, _, _, _, log), submitted = futures[fut]
                        try:
                            rc, duration = fut.result()
                            on_done(run, rc, log, time.time() - duration, duration, None)
                        except OSError as e:  # e.g. the interpreter could not be started
                            on_done(run, -1, log, submitted, 0.0, str(e))
            except KeyboardInterrupt:
                ex.shutdown(wait=False, cancel_futures=True)
                self.stop()
                raise

    def stop(self) -> None:
        with self._lock:
            self._stopping = True
            for proc in self._procs:
                proc.terminate()


def _ray_task(
    cmd: list[str], cwd: str, env_overrides: dict[str, str], log: str, use_worker_python: bool
) -> tuple[int, float]:
    # Runs on a Ray worker: the worker's own environment plus the thread caps.
    import os
    import shlex
    import subprocess
    import sys
    import time

    if use_worker_python:
        cmd = [sys.executable] + cmd[1:]
    env = {**os.environ, **env_overrides}
    t0 = time.time()
    with open(log, "w") as out:
        out.write(f"# {shlex.join(cmd)}\n# cwd: {cwd}\n")
        out.flush()
        rc = subprocess.call(cmd, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    return rc, time.time() - t0


class RayPool:
    """Runs commands as Ray tasks; Ray's resources decide how many run at a time."""

    def __init__(self, address: str, workers: int | None, threads: int, gpus: float, use_worker_python: bool):
        try:
            import ray
        except ImportError:
            raise UsageError("--ray-address needs ray: install the 'ray' extra (uv sync --extra ray)") from None
        import logging

        self.ray = ray
        kwargs = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
        if address == "local":
            ray.init(num_cpus=(workers or os.cpu_count() or 1) * max(threads, 1), **kwargs)
        else:
            ray.init(address=address, **kwargs)
        self.max_in_flight = workers  # None: as many as the cluster takes
        self.use_worker_python = use_worker_python
        self.remote = ray.remote(num_cpus=max(threads, 1), num_gpus=gpus, max_retries=0)(_ray_task)

    def execute(self, jobs, progress: Progress, on_done) -> None:
        ray = self.ray
        queue = list(jobs)
        in_flight: dict = {}
        try:
            while queue or in_flight:
                while queue and (self.max_in_flight is None or len(in_flight) < self.max_in_flight):
                    run, cmd, cwd, env, log = queue.pop(0)
                    ref = self.remote.remote(cmd, str(cwd), env, str(log), self.use_worker_python)
                    in_flight[ref] = (run, log, time.time())
                    progress.started()
                ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=1.0)
                for ref in ready:
                    run, log, submitted = in_flight.pop(ref)
                    try:
                        rc, duration = ray.get(ref)
                        on_done(run, rc, log, time.time() - duration, duration, None)
                    except Exception as e:  # a task or its worker died; the run counts as failed
                        on_done(run, -1, log, submitted, time.time() - submitted, f"{type(e).__name__}: {e}")
        except KeyboardInterrupt:
            for ref in in_flight:
                ray.cancel(ref, force=True)
            raise
        finally:
            ray.shutdown()


# ----------------------------------------------------------------------------- main


def parse_args(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    own, extra = split_extra_args(argv)
    p = ArgumentParser(prog="run.py", description=__doc__)
    p.add_argument("--scripts", nargs="+", required=True, help="training scripts")
    p.add_argument("--configs", nargs="+", default=["none"], help="TOML configs; 'none' for a run without one")
    p.add_argument("--env-ids", nargs="+", required=True)
    p.add_argument("--seeds", nargs="+", type=int, default=[1])
    p.add_argument("--workers", type=int, default=None, help="runs at a time (default: the number of cores)")
    p.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP threads per run; 0: library default")
    p.add_argument("--cwd", default=".", help="working directory of the runs; their output lands in CWD/runs")
    p.add_argument("--python", default=None, help="interpreter for the runs (default: this one)")
    p.add_argument("--ray-address", default=None, help="Ray cluster address, or 'local' to start one here")
    p.add_argument("--ray-gpus", type=float, default=0.0, help="GPUs Ray reserves per run")
    p.add_argument("--dry-run", action="store_true", help="print the commands and start nothing")
    args = p.parse_args(own)
    if args.workers is not None and args.workers < 1:
        raise UsageError("--workers must be at least 1")
    if args.threads < 0:
        raise UsageError("--threads must be 0 or more")
    check_extra_args(extra)
    return args, extra


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    args, extra = parse_args(sys.argv[1:] if argv is None else argv)
    scripts = list(dict.fromkeys(require_file(s, "script") for s in args.scripts))
    configs: list[Path | None] = list(
        dict.fromkeys(None if c.lower() == "none" else require_file(c, "config") for c in args.configs)
    )
    cwd = Path(args.cwd).resolve()
    if not cwd.is_dir():
        raise UsageError(f"--cwd is not a directory: {args.cwd}")
    runs_dir = cwd / "runs"
    ledger_path, log_dir = runs_dir / LEDGER_NAME, runs_dir / LOG_DIR_NAME
    python = args.python or sys.executable

    grid = build_grid(scripts, configs, args.env_ids, args.seeds, extra)
    records = read_ledger(ledger_path)
    todo = [run for run in grid if not is_finished(records.get(run.key))]
    skipped = len(grid) - len(todo)
    env = child_env(args.threads)

    if args.dry_run:
        caps = f"OMP_NUM_THREADS={args.threads} MKL_NUM_THREADS={args.threads} " if args.threads else ""
        for run in grid:
            mark = "# finished, would skip: " if run not in todo else ""
            print(f"{mark}(cd {shell_join([str(cwd)])} && {caps}{shell_join(run.command(python))})")
        print(f"{len(grid)} runs in the grid, {skipped} already finished, {len(todo)} to run")
        return 0

    if skipped:
        print(f"skipping {skipped} of {len(grid)} runs that already finished (ledger: {ledger_path})")
    if not todo:
        print(f"nothing to run: all {len(grid)} runs already finished")
        return 0

    log_dir.mkdir(parents=True, exist_ok=True)
    ledger = Ledger(ledger_path)
    progress = Progress(len(todo))
    failures: list[tuple[Outcome, list[str]]] = []
    commands = {run: run.command(python) for run in todo}

    def on_done(run: Run, rc: int, log: Path, started: float, duration: float, error: str | None) -> None:
        outcome = Outcome(run, rc, log, started, duration, error=error)
        outcome.run_dir = find_run_folder(runs_dir, run.env_id, run.exp_name, run.seed, started)
        ledger.append(outcome, commands[run], cwd)
        progress.done(outcome)
        if rc != 0:
            failures.append((outcome, commands[run]))

    if args.ray_address:
        pool = RayPool(
            args.ray_address, args.workers, args.threads, args.ray_gpus, use_worker_python=args.python is None
        )
        env_for_jobs = child_env(args.threads, base={})  # only the overrides travel to the workers
        where = f"Ray ({args.ray_address})"
    else:
        pool = LocalPool(args.workers or os.cpu_count() or 1)
        env_for_jobs = env
        where = f"{pool.workers} local workers"
    print(f"running {len(todo)} runs on {where}; logs in {log_dir}", flush=True)
    jobs = [(run, commands[run], cwd, env_for_jobs, log_path_for(log_dir, run)) for run in todo]
    try:
        pool.execute(jobs, progress, on_done)
    except KeyboardInterrupt:
        print("interrupted: stopped the running runs; finished ones are in the ledger", file=sys.stderr)
        return 130

    elapsed = format_duration(time.time() - progress.start)
    if failures:
        print(f"{len(failures)} of {len(todo)} runs failed ({elapsed}):", file=sys.stderr)
        for outcome, cmd in failures:
            print(f"  FAILED (exit {outcome.returncode}): {shell_join(cmd)}", file=sys.stderr)
            print(f"    log: {outcome.log}", file=sys.stderr)
            if outcome.error:
                print(f"    error: {outcome.error}", file=sys.stderr)
        return 1
    print(f"all {len(todo)} runs finished ({elapsed}); run folders in {runs_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
