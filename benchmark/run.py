"""Run a grid of training runs: scripts x configs x env ids x seeds, one process per run.

Usage:
    python benchmark/run.py --cwd grids/short --scripts vsop_continuous.py \\
        --configs configs/mujoco/vsop.toml configs/mujoco/vsop_no_relu.toml \\
        --env-ids Hopper-v4 InvertedPendulum-v4 --seeds 1 2 3 --workers 2 \\
        -- --total-timesteps 100000 --no-cuda

Everything after `--` is passed to every run. Each run is started as

    PYTHON SCRIPT --env-id ENV --seed SEED --exp-name NAME [--config CONFIG] [EXTRA...]

where NAME is the config's file stem (`vsop_no_relu`), or the script's stem
when the run has no config (`--configs` left out, or the word `none` among the
configs).  With `--pair`, the i-th script runs with the i-th config only
(`--scripts vsop_discrete.py ppo_discrete.py --configs configs/classic/vsop.toml
configs/classic/ppo.toml --pair`: each script with its own preset).  Runs are
started with `--cwd` (default: the current directory; created if missing) as
their working directory, so their tensorboard folders
land in `CWD/runs/`; each run's stdout and stderr go to
`CWD/runs/benchmark_logs/`.  Give each grid a folder of its own, so that
report.py reads that grid and nothing else.

The ledger, `CWD/runs/benchmark_ledger.jsonl`, gets a JSON line when a run's
folder is known and one when its attempt ends (status, exit code, log, run
folder).  Starting the same grid again:
  finished runs (exit 0, run folder still there) are skipped;
  runs stopped early (the script's exit code 75 after SIGINT/SIGTERM, or
    stopped by run.py) whose run folder holds a checkpoint are continued
    from it, as the same command plus `--resume RUN_FOLDER`;
  runs that failed, or were stopped before their first checkpoint, start
    afresh.
With `--skip-exported DIR`, the runs that benchmark/export.py exported to
DIR (say, results committed from another machine) are skipped as well.
A run is known by what defines it: the script's file name, the exp name, the
content of its config, the env id, the seed and the extra arguments (`--x=1`
and `--x 1` are the same), so a moved checkout or grid folder is still the
same grid; the interpreter and thread settings are not part of it.

Stopping: Ctrl-C (SIGINT) or SIGTERM asks every running run to stop (SIGTERM:
the scripts save a checkpoint at the end of the iteration and exit 75), waits
up to `--stop-timeout` seconds for them (then kills them), records them in the
ledger and exits 130; runs not started yet stay to do.  A second signal asks
the runs to stop at once (the scripts keep their last periodic checkpoint).
If run.py itself is killed, make sure its runs are gone before starting it
again: runs whose folder has a checkpoint are continued from it.

Progress: a line when a run ends (with the ETA of the grid at the pace of the
runs finished so far; a failed run adds its own error line from its log),
and every `--status-every` seconds a line per running run with its step,
SPS and latest return, read from its log.

Exit codes: 0 every run of the grid finished; 1 some failed (listed with
their command and log at the end; the others still ran); 2 bad input; 75
some runs were stopped early from outside (start run.py again to continue
them); 130 run.py was stopped.

Parallelism: a local pool of `--workers` runs at a time (default: the number
of cores divided by the CPUs a run needs), each child limited to `--threads`
BLAS/OpenMP threads (default 1, 0 leaves the libraries' defaults) through
OMP_NUM_THREADS and MKL_NUM_THREADS; a script with a thread flag of its own
(vsop_continuous.py's `--torch-threads`) takes that flag among the extra
arguments.  A run needs `--threads` CPUs, plus one per env subprocess when it
runs with `--async-envs` (`--num-envs` of them, from the extra arguments or its
config); `--cpus-per-run` overrides that.  With `--ray-address ADDRESS` the
same runs become Ray tasks on an existing cluster (`--ray-address local`
starts a local Ray instance with `--workers` runs' worth of CPUs), each
reserving the CPUs it needs; the thread caps, PYTHONUNBUFFERED and, where set
here, MUJOCO_GL, PYOPENGL_PLATFORM and MUJOCO_EGL_DEVICE_ID reach the runs
through Ray's runtime environment.  On a multi-node cluster the scripts and
`--cwd` must be on a file system that every node sees.  `--dry-run` prints the
commands and what would be skipped or continued, and starts nothing.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import queue
import re
import signal
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import (
    CHECKPOINT_NAME,
    LEDGER_NAME,
    LOG_DIR_NAME,
    RESUMABLE_EXIT,
    ArgumentParser,
    UsageError,
    check_extra_args,
    child_env,
    config_identity,
    exit_on_usage_error,
    format_duration,
    format_status,
    is_export,
    last_line,
    log_status,
    read_export,
    read_ledger,
    record_run_dir,
    require_file,
    run_key,
    shell_join,
    split_extra_args,
    warn,
)

# Variables of this process that Ray's runtime environment passes on to the runs, where set.
RAY_PASSED_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "MUJOCO_EGL_DEVICE_ID")


@dataclass(frozen=True)
class Run:
    script: Path
    config: Path | None
    env_id: str
    seed: int
    extra: tuple[str, ...]
    config_id: str | None = field(default=None, compare=False)
    config_values: tuple = field(default=(), compare=False)  # the config's (key, value) pairs

    @property
    def exp_name(self) -> str:
        return (self.config or self.script).stem

    @property
    def key(self) -> str:
        return run_key(self.script.name, self.exp_name, self.config_id, self.env_id, self.seed, self.extra)

    @property
    def label(self) -> str:
        return f"{self.env_id} {self.exp_name} seed={self.seed}"

    def command(self, python: str, resume: str | None = None) -> list[str]:
        cmd = [python, str(self.script), "--env-id", self.env_id, "--seed", str(self.seed)]
        cmd += ["--exp-name", self.exp_name]
        if self.config:
            cmd += ["--config", str(self.config)]
        cmd += list(self.extra)
        return cmd + (["--resume", resume] if resume else [])

    def cpus(self, threads: int) -> int:
        """CPUs the run keeps busy: its threads, and one per env subprocess with --async-envs."""
        settings = dict(self.config_values)
        num_envs, async_envs = settings.get("num_envs", 1), bool(settings.get("async_envs", False))
        tokens = list(self.extra)
        for i, token in enumerate(tokens):
            flag, eq, value = token.partition("=")
            if flag == "--num-envs":
                value = value if eq else (tokens[i + 1] if i + 1 < len(tokens) else "")
                try:
                    num_envs = int(value)
                except ValueError:
                    pass  # the script will say what is wrong with it
            elif flag in ("--async-envs", "--no-async-envs"):
                async_envs = flag == "--async-envs"
        if not isinstance(num_envs, int) or num_envs < 1:
            num_envs = 1
        return max(threads, 1) + (num_envs if async_envs else 0)


# ----------------------------------------------------------------------------- where a run runs
# The functions of this section run in this process or in a Ray task on another node, so they
# use nothing but the standard library and each other.

_RUN_FOLDER_LINE = re.compile(r"run folder (\S+)")


def run_folder_from_log(log: str, cwd: str) -> str | None:
    """The run folder a child named in its log (`... run folder runs/NAME ...`), as an absolute path."""
    try:
        with open(log, errors="replace") as f:
            head = f.read(1 << 20)
    except OSError:
        return None
    for line in head.splitlines():
        if line.startswith("# "):  # run.py's own header lines
            continue
        m = _RUN_FOLDER_LINE.search(line)
        if m:
            return os.path.normpath(os.path.join(cwd, m.group(1)))
    return None


def newest_run_folder(runs_dir: str, env_id: str, exp_name: str, seed: int, not_before: float) -> str | None:
    """For scripts that do not print their run folder: the newest `{env_id}__{exp_name}__{seed}__{time}`
    made at or after `not_before`, by this machine's clock (the one that named it)."""
    prefix = f"{env_id.replace('/', '_')}__{exp_name}__{seed}__"  # the scripts write a "/" of the id as "_"
    best = None
    try:
        names = os.listdir(runs_dir)
    except OSError:
        return None
    for name in names:
        stamp = name[len(prefix) :]
        if not name.startswith(prefix) or not stamp.isdigit() or not os.path.isdir(os.path.join(runs_dir, name)):
            continue
        # The folder's time is int(time.time()) in the child, so allow the truncation.
        if int(stamp) + 1 >= not_before and (best is None or int(stamp) > best[0]):
            best = (int(stamp), os.path.join(runs_dir, name))
    return best[1] if best else None


def machine_info(python: str) -> dict:
    """Where a run ran: OS, CPU model and count, GPU names (from nvidia-smi, where there is one), and the
    torch version of the runs' interpreter `python`."""
    import platform as _platform
    import shutil as _shutil
    import subprocess as _subprocess

    cpu = _platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    gpus = []
    if _shutil.which("nvidia-smi"):
        try:
            out = _subprocess.run(
                ["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True, text=True, timeout=20
            ).stdout
            gpus = [line.strip() for line in out.splitlines() if line.strip()]
        except (OSError, _subprocess.SubprocessError):
            pass
    torch_version = None
    try:  # the runs' interpreter's torch, without importing it
        ask = "import importlib.metadata as m; print(m.version('torch'))"
        out = _subprocess.run([python, "-c", ask], capture_output=True, text=True, timeout=60)
        if out.returncode == 0:
            torch_version = out.stdout.strip() or None
    except (OSError, _subprocess.SubprocessError):
        pass
    return {
        "platform": _platform.platform(),
        "cpu": cpu or None,
        "cpus": os.cpu_count(),
        "gpu": ", ".join(gpus) or None,
        "torch": torch_version,
    }


def run_child(
    cmd: list[str],
    cwd: str,
    env: dict[str, str] | None,
    log: str,
    ident: dict,
    should_stop,
    stop_timeout: float,
    poll: float = 0.2,
) -> dict:
    """Run one command with its output in `log` until it ends; returns what happened, as seen here.

    `should_stop()` is polled: 1 asks the child to stop (SIGTERM), 2 asks again (stop at once);
    a child still running `stop_timeout` seconds after the first request is killed.
    ident: env_id, exp_name, seed, and resume (the run folder being continued, or None).
    """
    import signal as _signal
    import subprocess as _subprocess
    import time as _time

    result = {"returncode": None, "started": _time.time(), "asked_to_stop": False, "killed": False, "error": None}
    if should_stop():
        result["not_started"] = True
        return result
    with open(log, "w") as out:
        out.write(f"# {' '.join(_quote(c) for c in cmd)}\n# cwd: {cwd}\n")
        out.flush()
        try:
            proc = _subprocess.Popen(
                cmd, cwd=cwd, env=env, stdout=out, stderr=_subprocess.STDOUT, stdin=_subprocess.DEVNULL
            )
        except OSError as e:  # e.g. the interpreter could not be started
            result.update(returncode=-1, error=f"{type(e).__name__}: {e}", ended=_time.time())
            return result
        asked, asked_at = 0, None
        while True:
            try:
                rc = proc.wait(timeout=poll)
                break
            except _subprocess.TimeoutExpired:
                pass
            level = should_stop()
            if level > asked:
                proc.send_signal(_signal.SIGTERM)
                asked, asked_at = level, asked_at or _time.monotonic()
            elif asked_at is not None and _time.monotonic() - asked_at > stop_timeout:
                proc.kill()
                rc = proc.wait()
                result["killed"] = True
                break
    result.update(returncode=rc, ended=_time.time(), asked_to_stop=asked > 0)
    run_dir = run_folder_from_log(log, cwd) or ident.get("resume")
    if run_dir is None:
        runs_dir = os.path.join(cwd, "runs")
        run_dir = newest_run_folder(runs_dir, ident["env_id"], ident["exp_name"], ident["seed"], result["started"])
    result["run_dir"] = run_dir
    result["checkpoint"] = bool(run_dir) and os.path.isfile(os.path.join(run_dir, ident["checkpoint_name"]))
    result["machine"] = machine_info(cmd[0])
    return result


def _quote(token: str) -> str:
    import shlex

    return shlex.quote(token)


def _ray_task(cmd, cwd, log, ident, stop_flag, stop_timeout, use_worker_python):
    # Runs on a Ray worker, whose environment Ray's runtime_env has set up.
    import sys as _sys

    import ray as _ray

    if use_worker_python:
        cmd = [_sys.executable] + cmd[1:]
    state = {"level": 0, "checked": 0.0}

    def should_stop():
        import time as _time

        if _time.monotonic() - state["checked"] >= 1.0:  # ask the driver's flag at most once a second
            state["level"] = _ray.get(stop_flag.level.remote())
            state["checked"] = _time.monotonic()
        return state["level"]

    return run_child(cmd, cwd, None, log, ident, should_stop, stop_timeout)


class _StopFlag:
    """A Ray actor holding how urgently run.py asks its tasks to stop (0: not at all)."""

    def __init__(self):
        self._level = 0

    def set(self, level: int) -> None:
        self._level = max(self._level, level)

    def level(self) -> int:
        return self._level


# ----------------------------------------------------------------------------- grid and ledger


def load_config_values(path: Path) -> tuple:
    try:
        return tuple(tomllib.loads(path.read_text()).items())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return ()  # the script will report it


def build_grid(
    pairs: list[tuple[Path, Path | None]], env_ids: list[str], seeds: list[int], extra: list[str]
) -> list[Run]:
    """The runs of each (script, config) pair on each env id and seed."""
    identity = {c: (config_identity(c), load_config_values(c) if c else ()) for _, c in pairs}
    # Seeds outermost, so that a grid cut short still has every config on every env.
    runs = []
    for seed, env_id, (script, config) in itertools.product(seeds, env_ids, pairs):
        run = Run(script, config, env_id, seed, tuple(extra), *identity[config])
        if run not in runs:
            runs.append(run)
    owners: dict[tuple[str, str, int], Run] = {}
    for run in runs:
        other = owners.setdefault((run.exp_name, run.env_id, run.seed), run)
        if other is not run:
            advice = "give the configs distinct file names"
            if other.script != run.script:
                advice = "--pair runs each script with its own config; or " + advice
            raise UsageError(
                f"exp name {run.exp_name!r} would be used by both {other.script.name}"
                f" {other.config or ''} and {run.script.name} {run.config or ''}; {advice}"
            )
    return runs


def is_finished(record: dict | None, runs_dir: Path) -> bool:
    """Finished: the last attempt exited 0 and its run folder is known and still there."""
    if not record or record.get("status") != "finished":
        return False
    run_dir = record_run_dir(record, runs_dir)
    return run_dir is not None and run_dir.is_dir()


def resumable_dir(record: dict | None, runs_dir: Path) -> Path | None:
    """The run folder to continue: its last attempt was stopped early (or never recorded its end) with a checkpoint."""
    if not record or record.get("status") not in ("interrupted", "started"):
        return None
    run_dir = record_run_dir(record, runs_dir)
    return run_dir if run_dir is not None and (run_dir / CHECKPOINT_NAME).is_file() else None


def exported_keys(folder: Path) -> set[str]:
    """The run keys of the runs export.py wrote to `folder`; a folder that is not there holds none."""
    if not folder.is_dir():
        warn(f"--skip-exported: {folder} does not exist; no run is skipped as exported")
        return set()
    keys = set()
    for path in sorted(folder.iterdir()):
        if not is_export(path):
            continue
        try:
            keys.add(read_export(path, header_only=True)[0]["key"])
        except (OSError, EOFError, UnicodeDecodeError, ValueError, KeyError) as e:
            warn(f"--skip-exported: cannot read {path} ({type(e).__name__}: {e}); its run is not skipped")
    return keys


def classify(result: dict) -> str:
    """finished, interrupted (stopped early; resumable if it left a checkpoint) or failed."""
    rc = result["returncode"]
    if rc == 0:
        return "finished" if result.get("run_dir") else "failed"
    stopped_codes = (RESUMABLE_EXIT, 130, -signal.SIGINT, -signal.SIGTERM)
    if rc == RESUMABLE_EXIT or result.get("asked_to_stop") or (rc in stopped_codes and result.get("checkpoint")):
        return "interrupted"
    return "failed"


@dataclass
class Job:
    run: Run
    command: list[str]
    log: Path
    resume: Path | None
    run_dir: Path | None = None  # once known
    started: float = 0.0


@dataclass
class Outcome:
    run: Run
    status: str
    returncode: int
    log: Path
    started: float
    duration: float
    resumable: bool = False
    run_dir: Path | None = None
    error: str | None = None
    machine: dict | None = None
    says: str = ""  # a failed run's own error line, from its log


class Ledger:
    def __init__(self, path: Path, cwd: Path):
        self.path, self.cwd = path, cwd
        self._lock = threading.Lock()

    def _name(self, run_dir: Path | None) -> str | None:
        # Run folders are stored by name, relative to the ledger's folder, so that the grid folder can move
        # (and so that a Ray worker that mounts it elsewhere names the same folder).
        if run_dir is None:
            return None
        return run_dir.name if run_dir.parent.name == "runs" else str(run_dir)

    def _write(self, record: dict) -> None:
        with self._lock, self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")

    def _common(self, run: Run, command: list[str]) -> dict:
        return {
            "key": run.key,
            "env_id": run.env_id,
            "exp_name": run.exp_name,
            "seed": run.seed,
            "command": shell_join(command),
            "cwd": str(self.cwd),
        }

    def started(self, job: Job) -> None:
        record = self._common(job.run, job.command)
        record.update(status="started", log=str(job.log), run_dir=self._name(job.run_dir))
        record["started"] = datetime.fromtimestamp(job.started).isoformat(timespec="seconds")
        self._write(record)

    def append(self, outcome: Outcome, command: list[str]) -> None:
        record = self._common(outcome.run, command)
        record.update(
            status=outcome.status,
            returncode=outcome.returncode,
            resumable=outcome.resumable,
            log=str(outcome.log),
            run_dir=self._name(outcome.run_dir),
            started=datetime.fromtimestamp(outcome.started).isoformat(timespec="seconds"),
            duration_s=round(outcome.duration, 2),
        )
        if outcome.error or outcome.says:
            record["error"] = outcome.error or outcome.says
        if outcome.machine:
            record["machine"] = outcome.machine
        self._write(record)


# ----------------------------------------------------------------------------- progress


def plural(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"


class Progress:
    def __init__(self, total: int, status_every: float = 0.0, stop=None):
        self.total = total
        self.finished = self.failed = self.stopped = self.running = 0
        self.start = time.time()
        self.status_every, self.next_status = status_every, time.monotonic() + status_every
        self.stop = stop or (lambda: 0)  # how urgently the grid is being stopped
        self._lock = threading.Lock()

    def eta(self) -> str:
        """The rest of the grid at the pace of the runs that finished so far (the parallelism folded in).

        None while no run has finished (a run that failed at once says nothing of how long the others take)
        and once the grid is being stopped (the runs not started stay to do, for a later start).
        """
        done = self.finished + self.failed + self.stopped
        if done >= self.total:
            return "0:00:00"
        if self.stop():
            return "none (stopping)"
        if not self.finished:
            return "n/a until a run finishes"
        return format_duration((time.time() - self.start) / self.finished * (self.total - done))

    def status(self, running: list) -> None:
        """Every `status_every` seconds, a line per running run: what its log says of its progress."""
        if not self.status_every or time.monotonic() < self.next_status or not running:
            return
        self.next_status = time.monotonic() + self.status_every
        with self._lock:
            for job in running:
                shown = format_status(log_status(job.log))
                print(f"  running {job.run.label}: {shown} ({format_duration(time.time() - job.started)})", flush=True)

    def started(self) -> None:
        with self._lock:
            self.running += 1

    def done(self, outcome: Outcome) -> None:
        with self._lock:
            self.running -= 1
            if outcome.status == "finished":
                self.finished += 1
                status = "ok"
            elif outcome.status == "interrupted":
                self.stopped += 1
                then = "resumable" if outcome.resumable else "no checkpoint yet, will start afresh"
                status = f"stopped early (exit {outcome.returncode}; {then})"
            else:
                self.failed += 1
                status = f"FAILED (exit {outcome.returncode})"
            done = self.finished + self.failed + self.stopped
            print(
                f"[{done}/{self.total}] {status} {outcome.run.label} in {format_duration(outcome.duration)}"
                f" | finished {self.finished}, running {self.running}, failed {self.failed},"
                f" stopped {self.stopped}, total {self.total}, ETA {self.eta()}",
                flush=True,
            )
            if outcome.status == "failed" and (outcome.says or outcome.error):
                print(f"      {outcome.says or outcome.error}", flush=True)


class StopRequest:
    """SIGINT and SIGTERM while the grid runs: the first asks the runs to stop, the second to stop at once.

    A second signal within a second of the first is the same request delivered twice (Ctrl-C reaches
    run.py from the terminal and again from a launcher such as `uv run` that forwards it).
    """

    def __init__(self):
        self.level = 0
        self._first = None
        self._previous = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _handle(self, signum, frame):
        if self._first is None:
            self._first = time.monotonic()
        elif time.monotonic() - self._first < 1.0 or self.level == 2:
            return
        self.level += 1
        what = (
            "asking the runs to save a checkpoint and stop (again to stop them at once)"
            if self.level == 1
            else "asking the runs to stop at once"
        )
        print(f"\n{signal.Signals(signum).name}: {what}", file=sys.stderr, flush=True)

    def __call__(self) -> int:
        return self.level


# ----------------------------------------------------------------------------- executors


def log_path_for(log_dir: Path, run: Run) -> Path:
    # The start time in the name keeps the logs of earlier attempts.
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    return log_dir / f"{run.env_id.replace('/', '_')}__{run.exp_name}__{run.seed}__{stamp}.log"


def ident_of(job: Job) -> dict:
    return {
        "env_id": job.run.env_id,
        "exp_name": job.run.exp_name,
        "seed": job.run.seed,
        "resume": str(job.resume) if job.resume else None,
        "checkpoint_name": CHECKPOINT_NAME,
    }


class LocalPool:
    """Runs commands as child processes, at most `workers` at a time; one thread waits on each."""

    def __init__(self, workers: int, env: dict[str, str]):
        self.workers, self.env = workers, env

    def execute(self, jobs: list[Job], cwd: Path, stop: StopRequest, stop_timeout: float, hooks, threads: int) -> None:
        results: queue.Queue = queue.Queue()
        pending, running = list(jobs), []

        def work(job: Job) -> None:
            try:
                result = run_child(job.command, str(cwd), self.env, str(job.log), ident_of(job), stop, stop_timeout)
            except Exception as e:  # noqa: BLE001  (reported as a failed run, never lost)
                result = {"returncode": -1, "error": f"{type(e).__name__}: {e}", "started": job.started}
            results.put((job, result))

        while running or (pending and not stop.level):
            while pending and len(running) < self.workers and not stop.level:
                job = pending.pop(0)
                job.started = time.time()
                job.log = log_path_for(job.log.parent, job.run)
                running.append(job)
                hooks.started(job)
                threading.Thread(target=work, args=(job,), daemon=True).start()
            hooks.tick(running)
            try:
                job, result = results.get(timeout=0.2)
            except queue.Empty:
                continue
            running.remove(job)
            hooks.done(job, result)


class RayPool:
    """Runs commands as Ray tasks; Ray's resources decide how many run at a time."""

    def __init__(self, address: str, workers: int | None, cpus: int, gpus: float, env_vars: dict[str, str], python):
        try:
            import ray
        except ImportError:
            raise UsageError("--ray-address needs ray: install the 'ray' extra (uv sync --extra ray)") from None
        import logging

        self.ray = ray
        kwargs = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
        if address == "local":
            ray.init(num_cpus=(workers or os.cpu_count() or 1) * cpus, **kwargs)
        else:
            ray.init(address=address, **kwargs)
        if __name__ != "__main__":  # imported as benchmark.run: send the task's code, not a module reference
            ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
        self.max_in_flight = workers  # None: as many as the cluster takes
        self.use_worker_python = python is None
        self.gpus = gpus
        self.runtime_env = {"env_vars": env_vars}
        self.remote = ray.remote(max_retries=0)(_ray_task)
        self.flag = ray.remote(num_cpus=0)(_StopFlag).remote()

    def execute(self, jobs: list[Job], cwd: Path, stop: StopRequest, stop_timeout: float, hooks, threads: int) -> None:
        ray = self.ray
        pending = list(jobs)
        in_flight: dict = {}
        told, deadline = 0, None
        try:
            while in_flight or (pending and not stop.level):
                room = self.max_in_flight is None or len(in_flight) < self.max_in_flight
                while pending and not stop.level and room:
                    job = pending.pop(0)
                    job.started = time.time()
                    job.log = log_path_for(job.log.parent, job.run)
                    options = dict(num_cpus=job.run.cpus(threads), num_gpus=self.gpus, runtime_env=self.runtime_env)
                    ref = self.remote.options(**options).remote(
                        job.command, str(cwd), str(job.log), ident_of(job), self.flag, stop_timeout,
                        self.use_worker_python,
                    )  # fmt: skip
                    in_flight[ref] = job
                    hooks.started(job)
                    room = self.max_in_flight is None or len(in_flight) < self.max_in_flight
                if stop.level > told:
                    told = stop.level
                    ray.get(self.flag.set.remote(told))
                    # the tasks ask the flag once a second; give them that, the stop timeout and some slack
                    deadline = deadline or time.monotonic() + stop_timeout + 30
                if deadline is not None and time.monotonic() > deadline:
                    for ref, job in in_flight.items():
                        ray.cancel(ref, force=True)
                        hooks.done(job, {"returncode": -1, "error": "did not stop in time; cancelled", "lost": True})
                    return
                ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=1.0)
                if not ready:
                    hooks.tick(list(in_flight.values()))
                for ref in ready:
                    job = in_flight.pop(ref)
                    try:
                        result = ray.get(ref)
                    except Exception as e:  # a task or its worker died; the run counts as failed
                        result = {"returncode": -1, "error": f"{type(e).__name__}: {e}", "lost": True}
                    hooks.done(job, result)
        finally:
            ray.shutdown()


class Hooks:
    """What the pools report: a run started, its run folder became known, it ended."""

    def __init__(self, ledger: Ledger, progress: Progress, cwd: Path, runs_dir: Path):
        self.ledger, self.progress, self.cwd, self.runs_dir = ledger, progress, cwd, runs_dir
        self.outcomes: list[tuple[Outcome, list[str]]] = []

    def started(self, job: Job) -> None:
        self.progress.started()
        if job.resume is not None:
            job.run_dir = job.resume
            self.ledger.started(job)

    def tick(self, running: list[Job]) -> None:
        self.progress.status(running)
        # The driver's own look at the logs, for the ledger: if run.py dies, the next start knows the folders.
        for job in running:
            if job.run_dir is None:
                found = run_folder_from_log(str(job.log), str(self.cwd))
                if found:
                    job.run_dir = Path(found)
                    self.ledger.started(job)

    def done(self, job: Job, result: dict) -> None:
        if result.get("not_started"):
            self.progress.running -= 1
            return
        if result.get("lost"):  # the task's own report is lost: the driver's view of the log and the folder
            found = run_folder_from_log(str(job.log), str(self.cwd))
            result["run_dir"] = found or (str(job.resume) if job.resume else None)
            result["checkpoint"] = bool(result["run_dir"]) and (Path(result["run_dir"]) / CHECKPOINT_NAME).is_file()
        started = result.get("started") or job.started
        ended = result.get("ended") or time.time()
        run_dir = Path(result["run_dir"]) if result.get("run_dir") else job.run_dir
        result["run_dir"] = run_dir
        status = classify(result)
        error = result.get("error")
        if status == "failed" and result["returncode"] == 0:
            error = "exit 0, but its run folder is unknown (no `run folder ...` line in its log, no matching folder)"
        outcome = Outcome(
            job.run,
            status,
            result["returncode"],
            job.log,
            started,
            ended - started,  # both from the clock of the machine that ran it
            resumable=status == "interrupted" and bool(result.get("checkpoint")),
            run_dir=run_dir,
            error=error,
            machine=result.get("machine"),
            says=last_line(job.log) if status == "failed" else "",
        )
        self.ledger.append(outcome, job.command)
        self.progress.done(outcome)
        self.outcomes.append((outcome, job.command))


# ----------------------------------------------------------------------------- main


def parse_args(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    own, extra = split_extra_args(argv)
    p = ArgumentParser(prog="run.py", description=__doc__)
    p.add_argument("--scripts", nargs="+", required=True, help="training scripts")
    p.add_argument("--configs", nargs="+", default=["none"], help="TOML configs; 'none' for a run without one")
    p.add_argument(
        "--pair",
        action="store_true",
        help="run the i-th script with the i-th config (as many of each), not every script with every config",
    )
    p.add_argument("--env-ids", nargs="+", required=True, help="Gymnasium env ids")
    p.add_argument("--seeds", nargs="+", type=int, default=[1], help="seeds of each run")
    p.add_argument("--workers", type=int, default=None, help="runs at a time (default: cores / CPUs per run)")
    p.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP threads per run; 0: library default")
    p.add_argument("--cpus-per-run", type=int, default=None, help="CPUs a run needs (default: from its flags)")
    p.add_argument("--cwd", default=".", help="the grid's folder: working directory of the runs, output in CWD/runs")
    p.add_argument("--python", default=None, help="interpreter for the runs (default: this one)")
    p.add_argument("--stop-timeout", type=float, default=120.0, help="seconds stopped runs get to save and exit")
    p.add_argument(
        "--status-every", type=float, default=60.0, help="seconds between progress lines of the running runs; 0: none"
    )
    p.add_argument("--ray-address", default=None, help="Ray cluster address, or 'local' to start one here")
    p.add_argument("--ray-gpus", type=float, default=0.0, help="GPUs Ray reserves per run")
    p.add_argument(
        "--skip-exported",
        metavar="DIR",
        type=Path,
        help="skip the runs that benchmark/export.py exported to DIR (e.g. results made on another machine)",
    )
    p.add_argument("--dry-run", action="store_true", help="print the commands and start nothing")
    args = p.parse_args(own)
    if args.workers is not None and args.workers < 1:
        raise UsageError("--workers must be at least 1")
    if args.threads < 0:
        raise UsageError("--threads must be 0 or more")
    if args.cpus_per_run is not None and args.cpus_per_run < 1:
        raise UsageError("--cpus-per-run must be at least 1")
    if args.stop_timeout <= 0:
        raise UsageError("--stop-timeout must be positive")
    if args.status_every < 0:
        raise UsageError("--status-every must be 0 or more")
    check_extra_args(extra)
    if any(a.split("=", 1)[0] == "--resume" for a in extra):
        raise UsageError("--resume is set by the tool for runs it continues; leave it out of the extra arguments")
    return args, extra


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    args, extra = parse_args(sys.argv[1:] if argv is None else argv)
    scripts = [require_file(s, "script") for s in args.scripts]
    configs = [None if c.lower() == "none" else require_file(c, "config") for c in args.configs]
    if args.pair and len(scripts) != len(configs):
        raise UsageError(f"--pair needs as many configs as scripts, got {len(configs)} for {len(scripts)}")
    pairs = list(dict.fromkeys(zip(scripts, configs) if args.pair else itertools.product(scripts, configs)))
    cwd = Path(args.cwd).resolve()
    if cwd.exists() and not cwd.is_dir():
        raise UsageError(f"--cwd is not a directory: {args.cwd}")
    runs_dir = cwd / "runs"
    ledger_path, log_dir = runs_dir / LEDGER_NAME, runs_dir / LOG_DIR_NAME
    python = args.python or sys.executable

    grid = build_grid(pairs, args.env_ids, args.seeds, extra)
    records = read_ledger(ledger_path)
    finished = {run for run in grid if is_finished(records.get(run.key), runs_dir)}
    exported_elsewhere = exported_keys(args.skip_exported) if args.skip_exported else set()
    exported = {run for run in grid if run not in finished and run.key in exported_elsewhere}
    resume = {run: resumable_dir(records.get(run.key), runs_dir) for run in grid if run not in finished | exported}
    todo = [run for run in grid if run not in finished | exported]
    to_resume = [run for run in todo if resume[run] is not None]
    cpus = args.cpus_per_run or max(run.cpus(args.threads) for run in grid)

    def resume_arg(run: Run) -> str | None:
        # relative to the runs' cwd, which is the same folder on every node that mounts it
        return os.path.relpath(resume[run], cwd) if resume[run] is not None else None

    commands = {run: run.command(python, resume_arg(run)) for run in todo}
    if args.dry_run:
        caps = f"OMP_NUM_THREADS={args.threads} MKL_NUM_THREADS={args.threads} " if args.threads else ""
        for run in grid:
            if run in finished:
                mark, cmd = "# finished, would skip: ", run.command(python)
            elif run in exported:
                mark, cmd = "# exported, would skip: ", run.command(python)
            else:
                mark, cmd = ("# stopped early, would continue: " if resume[run] else ""), commands[run]
            print(f"{mark}(cd {shell_join([str(cwd)])} && {caps}{shell_join(cmd)})")
        in_export = f", {len(exported)} exported to {args.skip_exported}" if args.skip_exported else ""
        print(
            f"{len(grid)} runs in the grid, {len(finished)} already finished{in_export}, {len(todo)} to run"
            f" ({len(to_resume)} of them continued from a checkpoint)"
        )
        return 0

    if finished:
        print(f"skipping {len(finished)} of {len(grid)} runs that already finished (ledger: {ledger_path})")
    if exported:
        print(f"skipping {len(exported)} of {len(grid)} runs exported to {args.skip_exported}")
    if not todo:
        print(f"nothing to run: all {len(grid)} runs already finished")
        return 0
    if to_resume:
        were = "was" if len(to_resume) == 1 else "were"
        print(f"continuing {plural(len(to_resume), 'run')} that {were} stopped early from their checkpoints")

    log_dir.mkdir(parents=True, exist_ok=True)
    ledger = Ledger(ledger_path, cwd)
    progress = Progress(len(todo), args.status_every)
    hooks = Hooks(ledger, progress, cwd, runs_dir)
    jobs = [Job(run, commands[run], log_dir / "pending.log", resume[run]) for run in todo]  # named at start

    if args.ray_address:
        env_vars = child_env(args.threads, base={})  # only the overrides travel to the workers
        env_vars.update({k: os.environ[k] for k in RAY_PASSED_ENV if k in os.environ})
        pool = RayPool(args.ray_address, args.workers, cpus, args.ray_gpus, env_vars, args.python)
        where = f"Ray ({args.ray_address})"
    else:
        pool = LocalPool(args.workers or max(1, (os.cpu_count() or 1) // cpus), child_env(args.threads))
        where = plural(pool.workers, "local worker")
    print(f"running {plural(len(todo), 'run')} on {where}; logs in {log_dir}", flush=True)
    # After ray.init, which installs signal handlers of its own.
    with StopRequest() as stop:
        progress.stop = stop
        pool.execute(jobs, cwd, stop, args.stop_timeout, hooks, args.threads)

    outcomes = hooks.outcomes
    elapsed = format_duration(time.time() - progress.start)
    failures = [(o, cmd) for o, cmd in outcomes if o.status == "failed"]
    stopped = [o for o, _ in outcomes if o.status == "interrupted"]
    if failures:
        print(f"{len(failures)} of {len(todo)} runs failed ({elapsed}):", file=sys.stderr)
        for outcome, cmd in failures:
            says = f": {outcome.says}" if outcome.says else ""
            print(f"  FAILED (exit {outcome.returncode}) {outcome.run.label}{says}", file=sys.stderr)
            print(f"    command: {shell_join(cmd)}", file=sys.stderr)
            print(f"    log: {outcome.log}", file=sys.stderr)
            if outcome.error:
                print(f"    error: {outcome.error}", file=sys.stderr)
    not_started = len(todo) - len(outcomes)
    if stop.level or stopped:
        resumable = sum(o.resumable for o in stopped)
        print(
            f"stopped: {len(stopped)} runs stopped early ({resumable} resumable from a checkpoint),"
            f" {not_started} not started; start the same command again to continue (ledger: {ledger_path})",
            file=sys.stderr,
        )
        if stop.level:
            return 130
    if failures:
        return 1
    if stopped:
        return RESUMABLE_EXIT
    done_before = f", {len(finished | exported)} of them before this start" if finished | exported else ""
    print(f"all {len(grid)} runs of the grid finished{done_before} ({elapsed}); run folders in {runs_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
