"""benchmark/run.py: grids, the ledger (skip what finished), failures, Ray, and real vsop_continuous.py runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RUN = ROOT / "benchmark" / "run.py"

# A stand-in training script honouring the scripts' contract: it makes its run folder,
# prints a line, and fails (exit 3) when its config says so. No torch, so it starts fast.
STANDIN = textwrap.dedent(
    """
    import argparse, os, sys, time, tomllib
    p = argparse.ArgumentParser()
    for flag in ("--env-id", "--exp-name", "--config"):
        p.add_argument(flag)
    p.add_argument("--seed", type=int)
    p.add_argument("--total-timesteps", type=int, default=1000)
    a = p.parse_args()
    cfg = tomllib.load(open(a.config, "rb")) if a.config else {}
    os.makedirs(f"runs/{a.env_id}__{a.exp_name}__{a.seed}__{int(time.time())}")
    print(f"threads={os.environ.get('OMP_NUM_THREADS')} steps={a.total_timesteps}")
    if cfg.get("fail"):
        print("error: this config always fails", file=sys.stderr)
        sys.exit(3)
    time.sleep(cfg.get("sleep", 0.3))
    print(f"global_step={a.total_timesteps}, episodic_return=1.0")
    """
)


def run_tool(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(RUN), *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def ledger(cwd: Path) -> list[dict]:
    path = cwd / "runs" / "benchmark_ledger.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def run_folders(cwd: Path) -> list[str]:
    return sorted(p.name for p in (cwd / "runs").iterdir() if p.is_dir() and "__" in p.name)


@pytest.fixture
def grid_dir(tmp_path: Path) -> Path:
    (tmp_path / "train.py").write_text(STANDIN)
    (tmp_path / "fast.toml").write_text("sleep = 0.2\n")
    (tmp_path / "slow.toml").write_text("sleep = 0.5\n")
    (tmp_path / "broken.toml").write_text("fail = true\n")
    return tmp_path


def grid(*configs: str, seeds: tuple[str, ...] = ("1", "2")) -> list[str]:
    """The stand-in script on one env for each config and seed, 2 workers."""
    return ["--scripts", "train.py", "--configs", *configs, "--env-ids", "Toy-v0", "--seeds", *seeds, "--workers", "2"]


GRID = grid("fast.toml", "slow.toml")


def test_grid_runs_once_then_skips(grid_dir: Path):
    first = run_tool(*GRID, "--", "--total-timesteps", "300", cwd=grid_dir)
    assert first.returncode == 0, first.stderr
    assert "[4/4]" in first.stdout and "finished 4, running 0, failed 0, total 4" in first.stdout
    assert "ETA" in first.stdout
    # exp names are the config stems, one folder per run, in the cwd's runs/.
    folders = run_folders(grid_dir)
    assert [f.rsplit("__", 1)[0] for f in folders] == [
        "Toy-v0__fast__1",
        "Toy-v0__fast__2",
        "Toy-v0__slow__1",
        "Toy-v0__slow__2",
    ]
    records = ledger(grid_dir)
    assert len(records) == 4 and all(r["returncode"] == 0 for r in records)
    assert {Path(r["run_dir"]).name for r in records} == set(folders)
    for r in records:
        assert "--total-timesteps 300" in r["command"] and f"--exp-name {r['exp_name']}" in r["command"]
        # The child got one thread and the extra arguments; its output is in its log.
        assert "threads=1 steps=300" in Path(r["log"]).read_text()

    second = run_tool(*GRID, "--", "--total-timesteps", "300", cwd=grid_dir)
    assert second.returncode == 0, second.stderr
    assert "nothing to run: all 4 runs already finished" in second.stdout
    assert run_folders(grid_dir) == folders and len(ledger(grid_dir)) == 4

    # Other extra arguments make other runs: nothing is skipped.
    third = run_tool(*GRID, "--dry-run", "--", "--total-timesteps", "400", cwd=grid_dir)
    assert third.returncode == 0 and "4 runs in the grid, 0 already finished, 4 to run" in third.stdout
    # A run whose folder was deleted is no longer finished.
    for p in (grid_dir / "runs").glob("Toy-v0__slow__2__*"):
        p.rmdir()
    fourth = run_tool(*GRID, "--", "--total-timesteps", "300", cwd=grid_dir)
    assert (
        fourth.returncode == 0
        and "skipping 3 of 4 runs" in fourth.stdout
        and "[1/1] ok Toy-v0 slow seed=2" in fourth.stdout
    )


def test_failed_runs_reported_others_finish(grid_dir: Path):
    broken_grid = grid("broken.toml", "fast.toml")
    result = run_tool(*broken_grid, cwd=grid_dir)
    assert result.returncode == 1
    assert "2 of 4 runs failed" in result.stderr
    records = {(r["exp_name"], r["seed"]): r for r in ledger(grid_dir)}
    assert {k: r["returncode"] for k, r in records.items()} == {
        ("broken", 1): 3,
        ("broken", 2): 3,
        ("fast", 1): 0,
        ("fast", 2): 0,
    }
    for seed in (1, 2):
        r = records[("broken", seed)]
        assert f"FAILED (exit 3): {r['command']}" in result.stderr
        assert f"log: {r['log']}" in result.stderr
        assert "error: this config always fails" in Path(r["log"]).read_text()
    assert "finished 2, running 0, failed 2, total 4" in result.stdout

    # Only the failed runs are tried again.
    again = run_tool(*broken_grid, cwd=grid_dir)
    assert again.returncode == 1
    assert "skipping 2 of 4 runs that already finished" in again.stdout
    assert "[2/2]" in again.stdout and "fast seed" not in again.stdout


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
        ("--scripts", "train.py", "--env-ids", "Toy-v0", "--workers", "0"): "error: --workers must be at least 1",
    }
    for args, message in cases.items():
        result = run_tool(*args, cwd=grid_dir)
        assert result.returncode == 2, args
        assert result.stderr.startswith(message) and result.stderr.count("\n") == 1, result.stderr
        assert "Traceback" not in result.stderr
    assert not (grid_dir / "runs").exists()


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
    assert not (grid_dir / "runs").exists()


def test_ray_local(grid_dir: Path):
    pytest.importorskip("ray", reason="the Ray path needs the 'ray' extra")
    ray_grid = grid("fast.toml", "broken.toml", seeds=("1",))
    result = run_tool(*ray_grid, "--ray-address", "local", "--", "--total-timesteps", "200", cwd=grid_dir, timeout=180)
    assert result.returncode == 1, result.stderr
    assert "on Ray (local)" in result.stdout
    records = {r["exp_name"]: r for r in ledger(grid_dir)}
    assert records["fast"]["returncode"] == 0 and records["broken"]["returncode"] == 3
    assert "threads=1 steps=200" in Path(records["fast"]["log"]).read_text()
    assert Path(records["fast"]["run_dir"]).is_dir()
    assert f"log: {records['broken']['log']}" in result.stderr


def test_real_vsop_runs_and_report(tmp_path: Path):
    script = ROOT / "vsop_continuous.py"
    configs = [ROOT / "configs" / "mujoco" / f"{n}.toml" for n in ("vsop", "vsop_no_relu")]
    pytest.importorskip("rliable", reason="the report half needs the 'benchmark' extra")
    short = [
        "--total-timesteps",
        "256",
        "--num-steps",
        "128",
        "--num-minibatches",
        "2",
        "--update-epochs",
        "1",
        "--no-cuda",
    ]
    grid = [
        "--scripts",
        str(script),
        "--configs",
        *map(str, configs),
        "--env-ids",
        "InvertedPendulum-v4",
        "--seeds",
        "1",
        "--workers",
        "2",
    ]
    result = run_tool(*grid, "--", *short, cwd=tmp_path, timeout=300)
    assert result.returncode == 0, result.stderr + result.stdout
    records = {r["exp_name"]: r for r in ledger(tmp_path)}
    assert set(records) == {"vsop", "vsop_no_relu"}
    for r in records.values():
        assert r["returncode"] == 0
        assert "episodic_return=" in Path(r["log"]).read_text()
        assert any(p.name.startswith("events.out.tfevents.") for p in Path(r["run_dir"]).iterdir())

    sys.path.insert(0, str(ROOT))
    from benchmark import report

    out = tmp_path / "report"
    assert (
        report.main(
            [
                str(tmp_path / "runs"),
                "--out",
                str(out),
                "--reps",
                "200",
                "--poi-reps",
                "50",
                "--compare",
                "vsop",
                "vsop_no_relu",
            ]
        )
        == 0
    )
    rows = (out / "final_scores.csv").read_text().splitlines()
    assert rows[0].startswith("env_id,exp_name") and len(rows) == 3
    assert {row.split(",")[1] for row in rows[1:]} == {"vsop", "vsop_no_relu"}
    assert (out / "curves_InvertedPendulum-v4.png").stat().st_size > 1000


def test_ablation_preset_grid(tmp_path: Path):
    configs = [
        ROOT / "configs" / "mujoco" / f"{n}.toml"
        for n in ("vsop", "vsop_no_spectral", "vsop_no_thompson", "vsop_no_relu")
    ]
    if not (ROOT / "vsop_continuous.py").exists() or not all(c.exists() for c in configs):
        pytest.skip("vsop_continuous.py and its configs are not in the repository yet")
    env = {**os.environ, "PYTHON": sys.executable}
    result = subprocess.run(
        ["bash", str(ROOT / "benchmark" / "ablation.sh"), "--dry-run", "--cwd", str(tmp_path), "--", "--num-envs", "2"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    commands = [line for line in result.stdout.splitlines() if line.startswith("(cd ")]
    assert len(commands) == 4 * 11 * 10 and "440 runs in the grid" in result.stdout
    assert {c.split("--exp-name ")[1].split()[0] for c in commands} == {
        "vsop",
        "vsop_no_spectral",
        "vsop_no_thompson",
        "vsop_no_relu",
    }
    assert len({c.split("--env-id ")[1].split()[0] for c in commands}) == 11
    # The preset's budget comes first, so flags after `--` are appended and can override it.
    assert all(c.endswith("--total-timesteps 3000000 --no-cuda --num-envs 2)") for c in commands)
