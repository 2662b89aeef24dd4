"""benchmark/run.py: grids, the ledger (skip what finished), failures, Ray, and real vsop_continuous.py runs."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RUN = ROOT / "benchmark" / "run.py"

# A stand-in training script honouring the scripts' contract, without torch so that it starts fast:
# it makes its run folder and names it on stdout, runs `--total-timesteps / 100` iterations of
# `sleep` seconds each (its config's keys), appending each iteration's global step to steps.txt;
# on SIGINT/SIGTERM it finishes the iteration, writes checkpoint.pt and exits 75, and a second
# signal stops it at once (130); `--resume RUN_DIR` continues from the checkpoint. Config keys
# make it fail (exit 3), stop itself at an iteration, ignore SIGTERM, not name its run folder, or
# make no run folder at all.
STANDIN = textwrap.dedent(
    """
    import argparse, json, os, signal, sys, time, tomllib
    p = argparse.ArgumentParser()
    for flag in ("--env-id", "--exp-name", "--config", "--resume"):
        p.add_argument(flag)
    p.add_argument("--seed", type=int)
    p.add_argument("--total-timesteps", type=int, default=1000)
    p.add_argument("--num-envs", type=int, default=1)
    p.add_argument("--async-envs", action="store_true")
    a = p.parse_args()
    cfg = tomllib.load(open(a.config, "rb")) if a.config else {}
    print(f"threads={os.environ.get('OMP_NUM_THREADS')} steps={a.total_timesteps} gl={os.environ.get('MUJOCO_GL')}")
    if a.resume:
        run_dir = a.resume.rstrip("/")
        iteration = json.load(open(os.path.join(run_dir, "checkpoint.pt")))["iteration"]
    else:
        stamp = int(time.time())
        while os.path.exists(f"runs/{a.env_id}__{a.exp_name}__{a.seed}__{stamp}"):
            stamp += 1
        run_dir, iteration = f"runs/{a.env_id}__{a.exp_name}__{a.seed}__{stamp}", 0
        if not cfg.get("no_folder"):
            os.makedirs(run_dir)
    if not cfg.get("quiet"):
        print(f"train.py: {a.env_id} for {a.total_timesteps} steps | exp_name {a.exp_name} | run folder {run_dir}")
    if a.resume:
        print(f"resuming {run_dir} at global_step={iteration * 100}")
    if cfg.get("fail"):
        print("error: this config always fails", file=sys.stderr)
        sys.exit(3)
    stop = []
    def handle(signum, frame):
        if stop:
            sys.exit(130)
        stop.append(signum)
    signal.signal(signal.SIGINT, handle)
    signal.signal(signal.SIGTERM, signal.SIG_IGN if cfg.get("ignore_term") else handle)
    for iteration in range(iteration + 1, a.total_timesteps // 100 + 1):
        time.sleep(cfg.get("sleep", 0.05))
        if not cfg.get("no_folder"):
            with open(os.path.join(run_dir, "steps.txt"), "a") as f:
                f.write(f"{iteration * 100}\\n")
        print(f"global_step={iteration * 100}, episodic_return=1.0", flush=True)
        if iteration == cfg.get("stop_at"):
            os.kill(os.getpid(), signal.SIGTERM)
        if stop and iteration < a.total_timesteps // 100:
            with open(os.path.join(run_dir, "checkpoint.pt"), "w") as f:
                json.dump({"iteration": iteration}, f)
            print(f"stopped at global_step={iteration * 100}")
            sys.exit(75)
    """
)


def run_tool(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(RUN), *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def start_tool(*args: str, cwd: Path, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, str(RUN), *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )


def ledger(cwd: Path) -> list[dict]:
    path = cwd / "runs" / "benchmark_ledger.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def ends(cwd: Path) -> list[dict]:
    """The ledger's records of ended attempts (not those that a run's folder became known)."""
    return [r for r in ledger(cwd) if r["status"] != "started"]


def run_folders(cwd: Path) -> list[str]:
    return sorted(p.name for p in (cwd / "runs").iterdir() if p.is_dir() and "__" in p.name)


def steps_of(cwd: Path, folder: str) -> list[int]:
    return [int(x) for x in (cwd / "runs" / folder / "steps.txt").read_text().split()]


def wait_for(condition, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


@pytest.fixture
def grid_dir(tmp_path: Path) -> Path:
    (tmp_path / "train.py").write_text(STANDIN)
    (tmp_path / "fast.toml").write_text("sleep = 0.05\n")
    (tmp_path / "slow.toml").write_text("sleep = 0.15\n")
    (tmp_path / "broken.toml").write_text("fail = true\n")
    return tmp_path


def grid(*configs: str, seeds: tuple[str, ...] = ("1", "2"), script: str = "train.py") -> list[str]:
    """The stand-in script on one env for each config and seed, 2 workers."""
    return ["--scripts", script, "--configs", *configs, "--env-ids", "Toy-v0", "--seeds", *seeds, "--workers", "2"]


GRID = grid("fast.toml", "slow.toml")


def test_grid_runs_once_then_skips(grid_dir: Path):
    first = run_tool(*GRID, "--", "--total-timesteps", "300", cwd=grid_dir)
    assert first.returncode == 0, first.stderr
    assert "[4/4]" in first.stdout and "finished 4, running 0, failed 0, stopped 0, total 4" in first.stdout
    assert "ETA" in first.stdout
    # exp names are the config stems, one folder per run, in the cwd's runs/.
    folders = run_folders(grid_dir)
    assert [f.rsplit("__", 1)[0] for f in folders] == [
        "Toy-v0__fast__1",
        "Toy-v0__fast__2",
        "Toy-v0__slow__1",
        "Toy-v0__slow__2",
    ]
    records = ends(grid_dir)
    assert len(records) == 4 and all(r["returncode"] == 0 and r["status"] == "finished" for r in records)
    # Run folders are recorded by name, relative to the ledger's folder.
    assert {r["run_dir"] for r in records} == set(folders)
    for r in records:
        assert "--total-timesteps 300" in r["command"] and f"--exp-name {r['exp_name']}" in r["command"]
        # The child got one thread and the extra arguments; its output is in its log.
        assert "threads=1 steps=300" in Path(r["log"]).read_text()
        assert steps_of(grid_dir, r["run_dir"]) == [100, 200, 300]

    # The same grid spelled differently (`--flag=value`) is the same grid.
    second = run_tool(*GRID, "--", "--total-timesteps=300", cwd=grid_dir)
    assert second.returncode == 0, second.stderr
    assert "nothing to run: all 4 runs already finished" in second.stdout
    assert run_folders(grid_dir) == folders and len(ends(grid_dir)) == 4

    # Other extra arguments make other runs: nothing is skipped.
    third = run_tool(*GRID, "--dry-run", "--", "--total-timesteps", "400", cwd=grid_dir)
    assert third.returncode == 0 and "4 runs in the grid, 0 already finished, 4 to run" in third.stdout
    # A run whose folder was deleted is no longer finished.
    for p in (grid_dir / "runs").glob("Toy-v0__slow__2__*"):
        shutil.rmtree(p)
    fourth = run_tool(*GRID, "--", "--total-timesteps", "300", cwd=grid_dir)
    assert (
        fourth.returncode == 0
        and "skipping 3 of 4 runs" in fourth.stdout
        and "[1/1] ok Toy-v0 slow seed=2" in fourth.stdout
    )


def test_moved_grid_is_the_same_grid(grid_dir: Path, tmp_path_factory):
    first = run_tool(*grid("fast.toml", seeds=("1",)), "--", "--total-timesteps", "200", cwd=grid_dir)
    assert first.returncode == 0, first.stderr
    # The checkout and the grid's folder move elsewhere; a comment in the config changes nothing.
    moved = tmp_path_factory.mktemp("moved") / "grid"
    shutil.copytree(grid_dir, moved)
    (moved / "fast.toml").write_text("# per iteration\nsleep = 0.05\n")
    again = run_tool(*grid("fast.toml", seeds=("1",)), "--", "--total-timesteps", "200", cwd=moved)
    assert again.returncode == 0 and "nothing to run: all 1 runs already finished" in again.stdout, again.stdout
    # What the config says is part of the run: another value is another run.
    (moved / "fast.toml").write_text("sleep = 0.06\n")
    third = run_tool(*grid("fast.toml", seeds=("1",)), "--dry-run", "--", "--total-timesteps", "200", cwd=moved)
    assert "1 runs in the grid, 0 already finished, 1 to run" in third.stdout


def test_old_ledger_is_read(grid_dir: Path):
    first = run_tool(*grid("fast.toml", seeds=("1",)), "--", "--total-timesteps", "200", cwd=grid_dir)
    assert first.returncode == 0, first.stderr
    (record,) = ends(grid_dir)
    # The same run as an older run.py recorded it: absolute paths and raw tokens in its key, no status,
    # an absolute run folder; plus lines that are not records at all.
    key = [str(grid_dir / "train.py"), str(grid_dir / "fast.toml"), "Toy-v0", 1, ["--total-timesteps", "200"]]
    old = {
        "key": json.dumps(key),
        "returncode": 0,
        "run_dir": str(grid_dir / "runs" / record["run_dir"]),
        "command": record["command"],
        "log": record["log"],
    }
    lines = [json.dumps(old), "{not json", json.dumps([1, 2]), json.dumps({"key": 3}), ""]
    (grid_dir / "runs" / "benchmark_ledger.jsonl").write_text("\n".join(lines))
    again = run_tool(*grid("fast.toml", seeds=("1",)), "--", "--total-timesteps", "200", cwd=grid_dir)
    assert again.returncode == 0, again.stderr
    assert "nothing to run: all 1 runs already finished" in again.stdout


def test_failed_runs_reported_others_finish(grid_dir: Path):
    broken_grid = grid("broken.toml", "fast.toml")
    result = run_tool(*broken_grid, cwd=grid_dir)
    assert result.returncode == 1
    assert "2 of 4 runs failed" in result.stderr
    records = {(r["exp_name"], r["seed"]): r for r in ends(grid_dir)}
    assert {k: (r["returncode"], r["status"]) for k, r in records.items()} == {
        ("broken", 1): (3, "failed"),
        ("broken", 2): (3, "failed"),
        ("fast", 1): (0, "finished"),
        ("fast", 2): (0, "finished"),
    }
    for seed in (1, 2):
        r = records[("broken", seed)]
        # The run's own error line beside its exit code, at the end and as it fails; and in the ledger.
        assert f"FAILED (exit 3) Toy-v0 broken seed={seed}: error: this config always fails\n" in result.stderr
        assert f"    command: {r['command']}\n    log: {r['log']}\n" in result.stderr
        assert r["error"] == "error: this config always fails"
        assert f"FAILED (exit 3) Toy-v0 broken seed={seed} in " in result.stdout
    assert result.stdout.count("\n      error: this config always fails\n") == 2
    assert "finished 2, running 0, failed 2, stopped 0, total 4" in result.stdout
    assert "running 4 runs on 2 local workers" in result.stdout

    # Only the failed runs are tried again.
    again = run_tool(*broken_grid, cwd=grid_dir)
    assert again.returncode == 1
    assert "skipping 2 of 4 runs that already finished" in again.stdout
    assert "[2/2]" in again.stdout and "fast seed" not in again.stdout


def test_exported_runs_are_not_run_again(grid_dir: Path, tmp_path_factory):
    """Runs exported on one machine (say, committed results) are skipped by the same grid on another."""
    from torch.utils.tensorboard import SummaryWriter

    from benchmark import export

    first = run_tool(*grid("fast.toml"), "--", "--total-timesteps", "200", cwd=grid_dir)
    assert first.returncode == 0, first.stderr
    for record in ends(grid_dir):
        assert record["machine"]["cpus"] == os.cpu_count() and record["machine"]["platform"]
        with SummaryWriter(str(grid_dir / "runs" / record["run_dir"])) as writer:  # the stand-in writes no events
            writer.add_scalar("charts/episodic_return", 1.0, 200)
    exported = tmp_path_factory.mktemp("results") / "runs"
    assert export.main([str(grid_dir / "runs"), "--out", str(exported)]) == 0
    elsewhere = tmp_path_factory.mktemp("elsewhere")
    shutil.copy(grid_dir / "train.py", elsewhere)
    shutil.copy(grid_dir / "fast.toml", elsewhere)
    args = [*grid("fast.toml", seeds=("1", "2", "3")), "--skip-exported", str(exported)]
    dry = run_tool(*args, "--dry-run", "--", "--total-timesteps", "200", cwd=elsewhere)
    assert "3 runs in the grid, 0 already finished, 2 exported to" in dry.stdout and "1 to run" in dry.stdout
    assert dry.stdout.count("# exported, would skip: ") == 2
    again = run_tool(*args, "--", "--total-timesteps", "200", cwd=elsewhere)
    assert again.returncode == 0, again.stderr
    assert f"skipping 2 of 3 runs exported to {exported}" in again.stdout
    assert [r["seed"] for r in ends(elsewhere)] == [3]
    assert "all 3 runs of the grid finished, 2 of them before this start" in again.stdout
    # Other extra arguments are other runs; a folder that is not there skips nothing, with a warning.
    other = run_tool(*args, "--dry-run", "--", "--total-timesteps", "300", cwd=elsewhere)
    assert "0 exported to" in other.stdout and "3 to run" in other.stdout
    missing = run_tool(*grid("fast.toml"), "--skip-exported", "nowhere", "--dry-run", cwd=elsewhere)
    assert missing.returncode == 0 and "warning: --skip-exported: nowhere does not exist" in missing.stderr


def test_running_runs_report_their_progress(grid_dir: Path):
    """A line per running run every --status-every seconds, from its log; the ETA once a run has finished."""
    (grid_dir / "steady.toml").write_text("sleep = 0.1\n")
    args = [*grid("steady.toml", "fast.toml", seeds=("1",)), "--workers", "1", "--status-every", "0.3"]
    result = run_tool(*args, "--", "--total-timesteps", "1000", cwd=grid_dir)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].startswith("running 2 runs on 1 local worker; logs in")
    status = [line for line in lines if line.startswith("  running Toy-v0 steady seed=1: step ")]
    assert len(status) >= 2 and all("/1,000, last return 1.0 (0:00:0" in line for line in status), lines
    steps = [int(line.split(": step ")[1].split("/")[0].replace(",", "")) for line in status]
    assert steps == sorted(steps) and steps[0] < 1000
    # The first run to end has finished: the ETA is its pace; none before (one worker: nothing ended yet).
    first_end = next(line for line in lines if line.startswith("[1/2] ok"))
    assert "ETA 0:00:0" in first_end and "ETA n/a" not in first_end
    assert run_tool(*args, "--status-every", "-1", cwd=grid_dir).stderr == "error: --status-every must be 0 or more\n"


def test_log_status_reads_the_scripts_lines(tmp_path: Path):
    from benchmark import common

    log = tmp_path / "run.log"
    lines = [
        "# python vsop_continuous.py --env-id Hopper-v4",
        "vsop_continuous.py: Hopper-v4 for 3,000,000 steps | exp_name vsop | run folder runs/x | device cpu",
        "global_step=2048, episodic_return=12.35",
        "iteration 1/1464, global_step=2048, SPS=n/a, mean_return(last 20)=12.3, ETA=n/a",
        "812 SPS: about 1:01:00 for the remaining 2,995,904 steps",
        "global_step=4100, episodic_return=-3.5e+01",
    ]
    log.write_text("\n".join(lines) + "\n")
    status = common.log_status(log)
    assert status == {"total": 3_000_000, "step": 4100, "sps": 812, "last_return": -35.0, "mean_return": 12.3}
    assert common.format_status(status) == "step 4,100/3,000,000, 812 SPS, last return -35.0 (mean of 20: 12.3)"
    with log.open("a") as f:  # a long log: only its ends are read, and the line cut at the tail's start is not
        f.write("x" * 70000 + "global_step=999999\n" + "iteration 2/1464, global_step=4096, SPS=790, ETA=1:00:00\n")
    assert common.log_status(log, tail=1000) == {"total": 3_000_000, "step": 4096, "sps": 790}
    # the scripts' own logs print no episode (without --print-episodes): the mean of the iteration lines
    status = {"total": 3_000_000, "step": 4096, "sps": 790, "mean_return": 12.3}
    assert common.format_status(status) == "step 4,096/3,000,000, 790 SPS, return mean of 20: 12.3"
    assert common.format_status({}) == "starting (no step in its log yet)"
    assert common.log_status(tmp_path / "missing.log") == {}


def test_unknown_run_folder_is_not_finished(grid_dir: Path):
    # One script names no run folder but makes one (found by its name and time); one makes none and exits 0.
    (grid_dir / "quiet.toml").write_text("quiet = true\n")
    (grid_dir / "nofolder.toml").write_text("no_folder = true\nquiet = true\n")
    result = run_tool(*grid("quiet.toml", "nofolder.toml", seeds=("1",)), cwd=grid_dir)
    assert result.returncode == 1, result.stderr
    records = {r["exp_name"]: r for r in ends(grid_dir)}
    assert records["quiet"]["status"] == "finished" and records["quiet"]["run_dir"].startswith("Toy-v0__quiet__1__")
    assert records["nofolder"]["status"] == "failed" and records["nofolder"]["run_dir"] is None
    assert "exit 0, but its run folder is unknown" in result.stderr
    again = run_tool(*grid("quiet.toml", "nofolder.toml", seeds=("1",)), "--dry-run", cwd=grid_dir)
    assert "2 runs in the grid, 1 already finished, 1 to run" in again.stdout


def test_stopped_grid_continues_each_run_once(grid_dir: Path):
    # 4 runs of 10 iterations, 2 at a time; run.py is stopped while the first two run.
    (grid_dir / "steady.toml").write_text("sleep = 0.1\n")
    args = [*grid("steady.toml", seeds=("1", "2", "3", "4")), "--", "--total-timesteps", "1000"]
    proc = start_tool(*args, cwd=grid_dir)
    # The folders are known (and recorded) while the runs run.
    wait_for(lambda: len([r for r in ledger(grid_dir) if r["status"] == "started"]) == 2)
    wait_for(lambda: sum(len(list(p.glob("steps.txt"))) for p in (grid_dir / "runs").glob("Toy-v0__*")) == 2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "SIGINT: asking the runs to save a checkpoint and stop" in err
    assert "stopped: 2 runs stopped early (2 resumable from a checkpoint), 2 not started" in err
    # No time to go for a grid being stopped: its other runs wait for the next start.
    stopped_lines = [line for line in out.splitlines() if "stopped early" in line]
    assert len(stopped_lines) == 2 and all(line.endswith("ETA none (stopping)") for line in stopped_lines), out
    records = ends(grid_dir)
    assert [(r["status"], r["returncode"], r["resumable"]) for r in records] == [("interrupted", 75, True)] * 2
    first_two = {r["run_dir"] for r in records}
    assert all(1 <= len(steps_of(grid_dir, d)) < 10 for d in first_two)
    assert {r["run_dir"] for r in ledger(grid_dir) if r["status"] == "started"} == first_two

    again = run_tool(*args, cwd=grid_dir)
    assert again.returncode == 0, again.stderr
    assert "continuing 2 runs that were stopped early from their checkpoints" in again.stdout
    # Every run once, at its full budget, each step once.
    folders = run_folders(grid_dir)
    assert [f.rsplit("__", 1)[0] for f in folders] == [f"Toy-v0__steady__{s}" for s in (1, 2, 3, 4)]
    assert first_two <= set(folders)
    for folder in folders:
        assert steps_of(grid_dir, folder) == list(range(100, 1001, 100))
    resumed = [r for r in ends(grid_dir)[2:] if r["run_dir"] in first_two]
    assert len(resumed) == 2 and all(r["command"].endswith(f"--resume runs/{r['run_dir']}") for r in resumed)
    assert all("resuming runs/" in Path(r["log"]).read_text() for r in resumed)
    assert "nothing to run" in run_tool(*args, cwd=grid_dir).stdout


def test_run_stopped_from_outside_is_resumed(grid_dir: Path):
    # The run gets a SIGTERM that run.py did not send (a cluster's pre-emption): exit 75, run.py exits 75.
    (grid_dir / "preempted.toml").write_text("stop_at = 3\n")
    args = [*grid("preempted.toml", seeds=("1",)), "--", "--total-timesteps", "600"]
    first = run_tool(*args, cwd=grid_dir)
    assert first.returncode == 75, first.stderr
    assert "stopped early (exit 75; resumable) Toy-v0 preempted seed=1" in first.stdout
    assert "start the same command again to continue" in first.stderr
    (folder,) = run_folders(grid_dir)
    assert steps_of(grid_dir, folder) == [100, 200, 300]
    # Resumed, it stops itself again at iteration 3, which it has passed: it runs to the end.
    again = run_tool(*args, cwd=grid_dir)
    assert again.returncode == 0, again.stderr
    assert run_folders(grid_dir) == [folder] and steps_of(grid_dir, folder) == [100, 200, 300, 400, 500, 600]


def test_run_that_ignores_the_stop_is_killed_and_restarted(grid_dir: Path):
    (grid_dir / "stubborn.toml").write_text("sleep = 0.1\nignore_term = true\n")
    args = [*grid("stubborn.toml", seeds=("1",)), "--stop-timeout", "1", "--", "--total-timesteps", "3000"]
    proc = start_tool(*args, cwd=grid_dir)
    wait_for(lambda: any((grid_dir / "runs").glob("Toy-v0__*/steps.txt")))
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and time.monotonic() - t0 < 10, err
    (record,) = ends(grid_dir)
    assert (record["status"], record["returncode"], record["resumable"]) == ("interrupted", -signal.SIGKILL, False)
    # No checkpoint: the next start begins afresh (and the report leaves the old folder out, see its tests).
    dry = run_tool("--dry-run", *args, cwd=grid_dir)
    assert "1 to run (0 of them continued from a checkpoint)" in dry.stdout and "--resume" not in dry.stdout


def test_second_signal_stops_runs_at_once(grid_dir: Path):
    (grid_dir / "long.toml").write_text("sleep = 5\n")  # an iteration outlasts the test
    args = [*grid("long.toml", seeds=("1",)), "--", "--total-timesteps", "1000"]
    proc = start_tool(*args, cwd=grid_dir)
    wait_for(lambda: any(r["status"] == "started" for r in ledger(grid_dir)))
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGINT)  # the same Ctrl-C delivered twice: one request
    time.sleep(1.5)
    assert proc.poll() is None
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130
    assert err.count("SIGINT: asking the runs to save a checkpoint and stop") == 1
    assert err.count("SIGINT: asking the runs to stop at once") == 1
    (record,) = ends(grid_dir)
    assert (record["status"], record["returncode"], record["resumable"]) == ("interrupted", 130, False)


def test_bad_input_is_one_line_and_exit_2(grid_dir: Path):
    cases = {
        ("--scripts", "missing.py", "--env-ids", "Toy-v0"): "error: script not found: missing.py",
        (
            "--scripts",
            "train.py",
            "--configs",
            "nope.toml",
            "--env-ids",
            "Toy-v0",
        ): "error: config not found: nope.toml",
        ("--scripts", "train.py"): "error: the following arguments are required: --env-ids",
        ("--scripts", "train.py", "--env-ids"): "error: argument --env-ids: expected at least one argument",
        ("--scripts", "train.py", "--env-ids", "Toy-v0", "--", "--seed", "3"): "error: --seed is set by the tool",
        ("--scripts", "train.py", "--env-ids", "Toy-v0", "--", "--resume=x"): "error: --resume is set by the tool",
        ("--scripts", "train.py", "--env-ids", "Toy-v0", "--workers", "0"): "error: --workers must be at least 1",
        ("--scripts", "train.py", "--env-ids", "Toy-v0", "--stop-timeout", "0"): "error: --stop-timeout must be",
        ("--scripts", "train.py", "--env-ids", "Toy-v0", "--cwd", "train.py"): "error: --cwd is not a directory",
    }
    for args, message in cases.items():
        result = run_tool(*args, cwd=grid_dir)
        assert result.returncode == 2, args
        assert result.stderr.startswith(message) and result.stderr.count("\n") == 1, result.stderr
        assert "Traceback" not in result.stderr
    assert not (grid_dir / "runs").exists()


def test_help_shows_defaults(grid_dir: Path):
    result = run_tool("--help", cwd=grid_dir)
    assert result.returncode == 0
    flat = " ".join(result.stdout.split())
    assert "--threads THREADS BLAS/OpenMP threads per run; 0: library default (default: 1)" in flat
    assert (
        "(default: 120.0)" in flat and "(default: none)" in flat and "GPUs Ray reserves per run (default: 0.0)" in flat
    )
    assert "--seeds SEEDS [SEEDS ...] seeds of each run (default: 1)" in flat
    assert "start nothing (default" not in flat  # an off switch's default says nothing
    assert "    PYTHON SCRIPT --env-id ENV" in result.stdout  # the docstring as written


def test_pair_runs_each_script_with_its_own_config(grid_dir: Path):
    (grid_dir / "other.py").write_text(STANDIN)
    pair = ["--scripts", "train.py", "other.py", "--configs", "fast.toml", "slow.toml", "--env-ids", "Toy-v0"]
    crossed = run_tool(*pair, "--dry-run", cwd=grid_dir)  # both scripts would log as exp name fast
    assert crossed.returncode == 2 and crossed.stderr.count("\n") == 1
    assert "exp name 'fast' would be used by both" in crossed.stderr and "--pair runs each script" in crossed.stderr
    paired = run_tool(*pair, "--pair", "--seeds", "1", "2", "--dry-run", cwd=grid_dir)
    assert paired.returncode == 0, paired.stderr
    commands = [line for line in paired.stdout.splitlines() if line.startswith("(cd ")]
    ran = [re.search(r"(\w+\.py) .*--seed (\d).*--config \S*?(\w+\.toml)", c).group(1, 3, 2) for c in commands]
    assert ran == [("train.py", "fast.toml", "1"), ("other.py", "slow.toml", "1")] + [
        ("train.py", "fast.toml", "2"),
        ("other.py", "slow.toml", "2"),
    ]
    uneven = run_tool(*pair, "--configs", "fast.toml", "--pair", "--dry-run", cwd=grid_dir)
    assert uneven.returncode == 2
    assert uneven.stderr == "error: --pair needs as many configs as scripts, got 1 for 2\n"


def test_dry_run_starts_nothing(grid_dir: Path):
    result = run_tool(
        "--scripts",
        "train.py",
        "--env-ids",
        "A-v0",
        "B-v0",
        "--seeds",
        "1",
        "2",
        "3",
        "--dry-run",
        "--cwd",
        "grids/new",
        "--",
        "--total-timesteps",
        "5",
        cwd=grid_dir,
    )
    assert result.returncode == 0
    commands = [line for line in result.stdout.splitlines() if line.startswith("(cd ")]
    assert len(commands) == 6
    # No config: the script's stem is the exp name.
    assert all("--exp-name train --total-timesteps 5)" in c and "OMP_NUM_THREADS=1" in c for c in commands)
    assert all(c.startswith(f"(cd {grid_dir / 'grids' / 'new'} && ") for c in commands)
    assert not (grid_dir / "runs").exists() and not (grid_dir / "grids").exists()


def test_grid_folder_is_made(grid_dir: Path):
    result = run_tool(
        *grid("fast.toml", seeds=("1",)), "--cwd", "grids/a", "--", "--total-timesteps", "100", cwd=grid_dir
    )
    assert result.returncode == 0, result.stderr
    assert len(run_folders(grid_dir / "grids" / "a")) == 1 and not (grid_dir / "runs").exists()


def test_cpus_per_run():
    from benchmark.run import Run

    def cpus(extra=(), config=(), threads=1):
        return Run(Path("t.py"), None, "Toy-v0", 1, tuple(extra), None, tuple(config)).cpus(threads)

    assert cpus() == 1 and cpus(threads=4) == 4 and cpus(threads=0) == 1
    assert cpus(["--num-envs", "8"]) == 1  # sync envs step in the run's own process
    assert cpus(["--num-envs", "8", "--async-envs"]) == 9 and cpus(["--async-envs", "--num-envs=4"], threads=2) == 6
    assert cpus(["--async-envs"], config=[("num_envs", 4)]) == 5
    assert cpus(config=[("num_envs", 4), ("async_envs", True)]) == 5
    assert cpus(["--no-async-envs"], config=[("num_envs", 4), ("async_envs", True)]) == 1


@pytest.mark.slow
def test_ray_local(grid_dir: Path):
    (grid_dir / "steady.toml").write_text("sleep = 0.5\n")
    ray_grid = grid("fast.toml", "broken.toml", "steady.toml", seeds=("1",))
    env = {**os.environ, "MUJOCO_GL": "osmesa"}
    args = [*ray_grid, "--ray-address", "local", "--", "--total-timesteps", "2000"]
    proc = start_tool(*args, cwd=grid_dir, env=env)
    wait_for(lambda: any((grid_dir / "runs").glob("Toy-v0__steady__*/steps.txt")), timeout=90)
    wait_for(lambda: len(ends(grid_dir)) == 2, timeout=60)  # fast and broken are done, steady runs on
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=90)
    assert proc.returncode == 130, err
    assert "on Ray (local)" in out
    records = {r["exp_name"]: r for r in ends(grid_dir)}
    assert records["fast"]["status"] == "finished" and records["broken"]["returncode"] == 3
    # The thread cap and MUJOCO_GL came through Ray's runtime environment.
    assert "threads=1 steps=2000 gl=osmesa" in Path(records["fast"]["log"]).read_text()
    assert (grid_dir / "runs" / records["fast"]["run_dir"]).is_dir()
    steady = records["steady"]
    assert (steady["status"], steady["returncode"], steady["resumable"]) == ("interrupted", 75, True)
    assert len(steps_of(grid_dir, steady["run_dir"])) < 20


def test_ablation_preset_grid(tmp_path: Path):
    env = {**os.environ, "PYTHON": sys.executable}

    def dry(*args: str) -> list[str]:
        cmd = ["bash", str(ROOT / "benchmark" / "ablation.sh"), "--dry-run", *args]
        result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60, cwd=tmp_path)
        assert result.returncode == 0, result.stderr
        # Table 2: VSOP and its three ablations, then the all-actions column (RMPG), as two grids
        assert "440 runs in the grid" in result.stdout and "110 runs in the grid" in result.stdout
        return [line for line in result.stdout.splitlines() if line.startswith("(cd ")]

    commands = dry("--cwd", str(tmp_path), "--", "--num-envs", "2")
    assert len(commands) == 5 * 11 * 10
    assert {c.split("--exp-name ")[1].split()[0] for c in commands} == {
        "vsop",
        "vsop_no_spectral",
        "vsop_no_thompson",
        "vsop_no_relu",
        "rmpg",
    }
    rmpg = [c for c in commands if "--exp-name rmpg " in c]
    assert len(rmpg) == 110 and all("rmpg_continuous.py" in c and "configs/mujoco/rmpg.toml" in c for c in rmpg)
    assert len({c.split("--env-id ")[1].split()[0] for c in commands}) == 11
    # The preset's budget comes first, so flags after `--` are appended and can override it.
    assert all(c.endswith("--total-timesteps 3000000 --no-cuda --num-envs 2)") for c in commands)
    assert all(c.startswith(f"(cd {tmp_path} && ") for c in commands)
    # Without --cwd the grid gets a folder of its own, not the repository's runs/.
    assert dry()[0].startswith(f"(cd {ROOT / 'grids' / 'ablation'} && ")


def test_mujoco_3m_preset_grid_skips_the_committed_results(tmp_path: Path):
    env = {**os.environ, "PYTHON": sys.executable}
    cmd = ["bash", str(ROOT / "benchmark" / "mujoco_3m.sh"), "--dry-run", "--cwd", str(tmp_path)]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    commands = [line for line in result.stdout.splitlines() if line.startswith(("(cd ", "# "))]
    assert len(commands) == 60 and all(c.endswith("--total-timesteps 3000000 --no-cuda)") for c in commands)
    runs = [(c.split("--env-id ")[1].split()[0], c.split("--exp-name ")[1].split()[0]) for c in commands]
    # six tasks (Pusher-v5: Pusher-v4 needs mujoco < 3), the first three those of the first 18 runs
    tasks = ["Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Ant-v4", "Humanoid-v4", "Pusher-v5"]
    assert list(dict.fromkeys(env for env, _ in runs)) == tasks
    # seed by seed, env by env, the two scripts alternating
    assert runs[:4] == [
        ("Hopper-v4", "vsop_continuous"),
        ("Hopper-v4", "ppo_continuous"),
        ("Walker2d-v4", "vsop_continuous"),
        ("Walker2d-v4", "ppo_continuous"),
    ]
    # the runs already exported to the committed results are not run again; the folder also holds the
    # other scripts' runs (SCRIPTS=...), which belong to their own grid and are skipped there
    committed = ROOT / "benchmark" / "results" / "mujoco_3m" / "runs"
    for scripts in ("vsop_continuous.py ppo_continuous.py", "a3c_continuous.py vsppo_continuous.py"):
        stems = {name.removesuffix(".py") for name in scripts.split()}
        result = subprocess.run(
            cmd, capture_output=True, text=True, env={**env, "SCRIPTS": scripts}, timeout=60, cwd=tmp_path
        )
        assert result.returncode == 0, result.stderr
        files = committed.glob("*.csv.gz") if committed.is_dir() else []
        # the grid's own seeds (1-5 by default): the folder may also hold the runs of a grid of more seeds
        seeds = {"1", "2", "3", "4", "5"}
        exported = sum(f.name.split("__")[1] in stems and f.name.split("__")[2] in seeds for f in files)
        summary = f"60 runs in the grid, 0 already finished, {exported} exported to benchmark/results/mujoco_3m/runs, "
        assert summary in result.stdout
        assert result.stdout.count("# exported, would skip: ") == exported


def test_negative_returns_grid_runs_every_method_on_every_task_seed_by_seed(tmp_path: Path):
    env = {**os.environ, "PYTHON": sys.executable}
    cmd = ["bash", str(ROOT / "benchmark" / "negative_returns.sh"), "--dry-run", "--cwd", str(tmp_path)]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    commands = [line for line in result.stdout.splitlines() if line.startswith(("(cd ", "# "))]
    runs = [
        (c.split("--env-id ")[1].split()[0], c.split("--seed ")[1].split()[0], c.split("--exp-name ")[1].split()[0])
        for c in commands
    ]
    methods = ["vsop_continuous", "vsop_negative_returns", "vsop_gae_lambda_095", "ppo_continuous"]
    assert runs[:5] == [("Pusher-v5", "1", m) for m in methods] + [("Reacher-v4", "1", "vsop_continuous")]
    steps = {env: c.split("--total-timesteps ")[1].split()[0] for (env, _, _), c in zip(runs, commands)}
    assert steps == {
        "Pusher-v5": "1000000",
        "Reacher-v4": "1000000",
        "benchmark.point_mass:PointMass-v0": "100000",
        "Hopper-v4": "1000000",
    }
    assert sorted(runs) == sorted(
        [(env, seed, m) for env in steps if env != "Hopper-v4" for seed in "123" for m in methods]
        + [("Hopper-v4", seed, m) for seed in "12" for m in methods[:2]]
    )
    for exp, folder in (("vsop_negative_returns", "configs/mujoco"), ("vsop_gae_lambda_095", "benchmark/configs")):
        configs = {c.split("--config ")[1].split()[0] for c in commands if f"--exp-name {exp} " in c}
        assert configs == {str(ROOT / folder / f"{exp}.toml")}


@pytest.mark.slow
def test_classic_preset_grid_pairs_each_script_family_with_its_envs(tmp_path: Path):
    env = {**os.environ, "PYTHON": sys.executable, "SEEDS": "1 2 3"}
    cmd = ["bash", str(ROOT / "benchmark" / "classic.sh"), "--dry-run", "--cwd", str(tmp_path), "--", "--num-envs", "2"]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    # one grid call per seed, method and family, seed after seed, discrete envs first, in the one grid folder
    assert result.stdout.count("2 runs in the grid") == 8 * 3
    commands = [line for line in result.stdout.splitlines() if line.startswith(("(cd ", "# "))]
    assert len(commands) == 4 * 4 * 3 and all(c.startswith(f"(cd {tmp_path} && ") for c in commands)
    runs = []
    for c in commands:
        script = Path(c.split(" --env-id ")[0].split()[-1]).name
        config = Path(c.split("--config ")[1].split()[0])
        exp = c.split("--exp-name ")[1].split()[0]
        runs.append((script, config.parent.name, config.name, exp, c.split("--env-id ")[1].split()[0]))
        assert c.split("--seed ")[1].split()[0] in {"1", "2", "3"}
        # the budget is the config's; flags after `--` come after the preset's own; the continuous scripts hand
        # the env the raw action, as the authors' gymnax envs get it (the README's row on MountainCarContinuous)
        own = "--no-cuda --no-clip-action" if "_continuous.py" in c else "--no-cuda"
        assert c.endswith(f"{own} --num-envs 2)")
    families = {"CartPole-v1": "discrete", "Acrobot-v1": "discrete"}
    families |= {"Pendulum-v1": "continuous", "MountainCarContinuous-v0": "continuous"}
    for script, folder, config, exp, env_id in runs:
        assert script == f"{exp}_{families[env_id]}.py" and (folder, config) == ("classic", f"{exp}.toml")
    assert sorted(set(runs)) == sorted(
        {
            (f"{m}_{f}.py", "classic", f"{m}.toml", m, e)
            for m in ("vsop", "ppo", "a3c", "dpo")
            for e, f in families.items()
        }
    )
    seeds = [int(c.split("--seed ")[1].split()[0]) for c in commands]
    assert seeds == sorted(seeds) and {r[1:] for r in runs[:16]} == {r[1:] for r in runs}
    assert [r[4] for r in runs[:2]] == ["CartPole-v1", "Acrobot-v1"] and runs[0][3] == "vsop"
    assert {r[4] for r in runs[:8]} == {"CartPole-v1", "Acrobot-v1"}
    # every call skips what was exported to the committed results
    assert result.stdout.count(" exported to benchmark/results/classic/runs, ") == 8 * 3
    # ten seeds by default
    del env["SEEDS"]
    default = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path)
    assert default.returncode == 0 and default.stdout.count("2 runs in the grid") == 8 * 10
    # an empty env list leaves its family out: the continuous column alone
    env |= {"SEEDS": "1", "DISCRETE_ENV_IDS": "", "CONTINUOUS_ENV_IDS": "MountainCarContinuous-v0"}
    one = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path)
    assert one.returncode == 0 and one.stdout.count("1 runs in the grid") == 4, one.stderr
    assert one.stdout.count("--env-id MountainCarContinuous-v0 ") == 4 and "CartPole" not in one.stdout


@pytest.mark.parametrize(
    ("codes", "calls", "expected"),
    [
        ("0 0 0 0 0 0 0 0 " * 2, 16, 0),
        ("0 75 0 1 0 0 0 0 " * 2, 16, 1),  # failed runs outrank stopped ones, and the other grids still ran
        ("75 0 0 0 0 0 0 0 " * 2, 16, 75),
        ("0 0 130 0 0 0 0 0 " * 2, 3, 130),  # run.py stopped: the preset stops
        ("0 2 0 0 0 0 0 0 " * 2, 2, 2),  # bad input: the same
    ],
)
def test_classic_preset_combines_the_exit_codes_of_its_grids(tmp_path: Path, codes: str, calls: int, expected: int):
    # a stand-in for the interpreter that records each run.py call and exits with the next code of a list
    fake = tmp_path / "python"
    fake.write_text(
        '#!/usr/bin/env bash\necho "$*" >> "$CALLS"\nn=$(wc -l < "$CALLS")\n'
        'codes=($CODES)\nexit "${codes[$((n - 1))]}"\n'
    )
    fake.chmod(0o755)
    env = {**os.environ, "PYTHON": str(fake), "CALLS": str(tmp_path / "calls"), "CODES": codes, "SEEDS": "1 2"}
    cmd = ["bash", str(ROOT / "benchmark" / "classic.sh")]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60, cwd=tmp_path)
    assert result.returncode == expected, result.stderr
    lines = (tmp_path / "calls").read_text().splitlines()
    assert len(lines) == calls and all(line.startswith("benchmark/run.py --cwd grids/classic ") for line in lines)


@pytest.mark.slow
def test_real_vsop_grid_stopped_continued_and_reported(tmp_path: Path):
    """vsop_continuous.py itself: a grid stopped halfway and started again ends with every run at its full budget."""
    from benchmark import common, report

    total, batch = 10240, 256
    configs = [str(ROOT / "configs" / "mujoco" / f"{n}.toml") for n in ("vsop", "vsop_no_relu")]
    args = ["--scripts", str(ROOT / "vsop_continuous.py"), "--configs", *configs, "--env-ids", "InvertedPendulum-v4"]
    args += ["--seeds", "1", "--workers", "2", "--status-every", "2"]
    args += ["--", "--total-timesteps", str(total), "--num-steps", str(batch)]
    args += ["--num-minibatches", "4", "--update-epochs", "1", "--no-cuda", "--no-compile", "--no-progress"]
    args += ["--checkpoint-every", "1"]
    proc = start_tool(*args, cwd=tmp_path)

    def both_training() -> bool:
        logs = list((tmp_path / "runs" / "benchmark_logs").glob("*.log"))
        return len(logs) == 2 and all("iteration 3/" in log.read_text() for log in logs)

    try:
        wait_for(both_training, timeout=120)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, out + err
    records = ends(tmp_path)
    assert [(r["status"], r["returncode"], r["resumable"]) for r in records] == [("interrupted", 75, True)] * 2

    again = run_tool(*args, cwd=tmp_path, timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "continuing 2 runs that were stopped early from their checkpoints" in again.stdout
    # run.py's progress lines read the script's own log lines
    status = [line for line in again.stdout.splitlines() if line.startswith("  running InvertedPendulum-v4 vsop")]
    assert any("/10,240, " in line and " SPS, return mean of 20: " in line for line in status), again.stdout
    folders = run_folders(tmp_path)
    assert [f.rsplit("__", 1)[0] for f in folders] == [
        "InvertedPendulum-v4__vsop__1",
        "InvertedPendulum-v4__vsop_no_relu__1",
    ]
    every_iteration = list(range(batch, total + 1, batch))
    for folder in folders:
        points = common.load_scalars(tmp_path / "runs" / folder, (common.SPS_TAG, "charts/learning_rate"))
        assert [p[0] for p in points["charts/learning_rate"]] == every_iteration, folder
        # SPS is left out where a process has no measurement yet (its first iteration), never doubled.
        sps_steps = [p[0] for p in points[common.SPS_TAG]]
        assert sps_steps == sorted(set(sps_steps)) and set(sps_steps) <= set(every_iteration)
        assert sps_steps[-1] == total and len(sps_steps) >= len(every_iteration) - 2

    out_dir = tmp_path / "report"
    argv = [str(tmp_path / "runs"), "--out", str(out_dir), "--reps", "200", "--poi-reps", "50"]
    assert report.main([*argv, "--compare", "vsop", "vsop_no_relu"]) == 0
    rows = {r["exp_name"]: r for r in csv.DictReader((out_dir / "final_scores.csv").open())}
    assert set(rows) == {"vsop", "vsop_no_relu"}
    assert all(r["num_seeds"] == "1" and r["steps_min"] == r["steps_max"] == str(total) for r in rows.values())
    per_seed = list(csv.DictReader((out_dir / "final_scores_per_seed.csv").open()))
    assert sorted(r["run"] for r in per_seed) == folders
    assert (out_dir / "curves_InvertedPendulum-v4.png").stat().st_size > 1000

    # Exported, the grid gives the same report, byte for byte.
    from benchmark import export

    assert export.main([str(tmp_path / "runs"), "--out", str(tmp_path / "exported")]) == 0
    assert sorted(p.name for p in (tmp_path / "exported").iterdir()) == [f"{f}.csv.gz" for f in folders]
    from_export = tmp_path / "report_from_export"
    compare = ["--compare", "vsop", "vsop_no_relu"]
    assert report.main([str(tmp_path / "exported"), "--out", str(from_export), *argv[3:], *compare]) == 0
    files = sorted(p.name for p in out_dir.iterdir())
    assert sorted(p.name for p in from_export.iterdir()) == files and len(files) == 11
    for name in files:
        assert (out_dir / name).read_bytes() == (from_export / name).read_bytes(), name


def test_minatar_preset_grid_is_the_four_methods_on_the_four_games_seed_after_seed(tmp_path: Path):
    env = {**os.environ, "PYTHON": sys.executable, "SEEDS": "1 2"}
    cmd = ["bash", str(ROOT / "benchmark" / "minatar.sh"), "--dry-run", "--cwd", str(tmp_path), "--", "--num-envs", "8"]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    # one grid call per seed and method, in the one grid folder, each skipping the committed results
    assert result.stdout.count("4 runs in the grid") == 4 * 2
    assert result.stdout.count(" exported to benchmark/results/minatar/runs, ") == 4 * 2
    commands = [line for line in result.stdout.splitlines() if line.startswith(("(cd ", "# "))]
    assert len(commands) == 4 * 4 * 2 and all(c.startswith(f"(cd {tmp_path} && ") for c in commands)
    runs = []
    for c in commands:
        script = Path(c.split(" --env-id ")[0].split()[-1]).name
        config = Path(c.split("--config ")[1].split()[0])
        exp, seed = c.split("--exp-name ")[1].split()[0], int(c.split("--seed ")[1].split()[0])
        runs.append((seed, script, config.parent.name, config.name, exp, c.split("--env-id ")[1].split()[0]))
        # the budget is the config's (1e7 steps); flags after `--` come after the preset's own
        assert c.endswith("--no-cuda --num-envs 8)")
    games = [f"MinAtar/{game}-v1" for game in ("Asterix", "Breakout", "Freeway", "SpaceInvaders")]
    methods = ["vsop", "ppo", "a3c", "dpo"]
    # seed after seed, method after method, every game of a method in its call
    assert runs == [
        (seed, f"{m}_discrete.py", "minatar", f"{m}.toml", m, game)
        for seed in (1, 2)
        for m in methods
        for game in games
    ]


def test_minatar_preset_runs_ten_seeds_and_stops_with_run_py(tmp_path: Path):
    # a stand-in for the interpreter that records each run.py call and exits with the next code of a list
    fake = tmp_path / "python"
    fake.write_text(
        '#!/usr/bin/env bash\necho "$*" >> "$CALLS"\nn=$(wc -l < "$CALLS")\n'
        'codes=($CODES)\nexit "${codes[$((n - 1))]:-0}"\n'
    )
    fake.chmod(0o755)
    env = {**os.environ, "PYTHON": str(fake), "CALLS": str(tmp_path / "calls"), "CODES": "0 75 0 1"}
    env.pop("SEEDS", None)
    cmd = ["bash", str(ROOT / "benchmark" / "minatar.sh")]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60, cwd=tmp_path)
    assert result.returncode == 1, result.stderr  # failed runs outrank stopped ones, and the other grids still ran
    lines = (tmp_path / "calls").read_text().splitlines()
    assert len(lines) == 4 * 10 and all(
        line.startswith("benchmark/run.py --cwd grids/minatar --skip-exported benchmark/results/minatar/runs ")
        for line in lines
    )
    assert [line.split("--seeds ")[1].split()[0] for line in lines[::4]] == [str(s) for s in range(1, 11)]
    (tmp_path / "calls").unlink()
    env["CODES"] = "0 0 130"  # run.py stopped: the preset stops
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60, cwd=tmp_path)
    assert result.returncode == 130 and len((tmp_path / "calls").read_text().splitlines()) == 3
