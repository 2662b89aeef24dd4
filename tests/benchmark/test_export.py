"""benchmark/export.py on run folders and a ledger written here: what it keeps, that re-exporting is safe, and
that report.py gives the same tables from the export as from the run folders."""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path

import numpy as np
import pytest
from torch.utils.tensorboard import SummaryWriter

from benchmark import common, export, report
from tests.benchmark.test_report import run_report

MACHINE = {"platform": "Linux-test", "cpu": "Test CPU", "cpus": 2, "gpu": None, "torch": "9.9"}


def write_events(folder: Path, returns, step: int, test_returns=(), last_step: int = 0) -> None:
    with SummaryWriter(str(folder)) as writer:
        for i, r in enumerate(returns):
            writer.add_scalar("charts/episodic_return", float(r), (i + 1) * step)
            writer.add_scalar("charts/episodic_length", float(10 + i), (i + 1) * step)
        for i, r in enumerate(test_returns):
            writer.add_scalar("test/episodic_return", float(r), (i + 1) * step + 1)
            writer.add_scalar("test/episodic_length", 7.0, (i + 1) * step + 1)
        writer.add_scalar("charts/SPS", 1234.0, len(returns) * step)
        if last_step:
            writer.add_scalar("losses/value_loss", 0.5, last_step)


def key(exp: str, seed: int) -> str:
    return common.run_key("vsop_continuous.py", exp, None, "Hopper-v4", seed, ["--total-timesteps", "3000"])


@pytest.fixture
def grid(tmp_path: Path) -> Path:
    """A grid's runs folder: alpha seeds 1 and 2 finished (seed 2 after a resume), one failed, one stopped, one
    running, one finished whose folder is gone."""
    runs = tmp_path / "grid" / "runs"
    rng = np.random.default_rng(0)
    folders = {}
    for exp, seed in [("alpha", 1), ("alpha", 2), ("beta", 1), ("beta", 2), ("beta", 3)]:
        folders[exp, seed] = f"Hopper-v4__{exp}__{seed}__{1700000000 + seed}"
        write_events(runs / folders[exp, seed], rng.normal(100, 30, 30), 100, rng.normal(50, 9, 6), last_step=3072)
    records = [
        {"key": key("alpha", 1), "status": "started", "run_dir": folders["alpha", 1]},
        {"key": key("alpha", 1), "status": "finished", "returncode": 0, "run_dir": folders["alpha", 1]}
        | {"started": "2026-01-02T03:04:05", "duration_s": 60.5, "machine": MACHINE, "log": "missing.log"},
        {"key": key("alpha", 2), "status": "interrupted", "returncode": 75, "run_dir": folders["alpha", 2]}
        | {"duration_s": 10.0},
        {"key": key("alpha", 2), "status": "finished", "returncode": 0, "run_dir": folders["alpha", 2]}
        | {"started": "2026-01-02T03:04:05", "duration_s": 20.0},
        {"key": key("beta", 1), "status": "failed", "returncode": 3, "run_dir": folders["beta", 1]},
        {"key": key("beta", 2), "status": "interrupted", "returncode": 75, "run_dir": folders["beta", 2]},
        {"key": key("beta", 3), "status": "started", "run_dir": folders["beta", 3]},
        {"key": key("beta", 4), "status": "finished", "returncode": 0, "run_dir": "Hopper-v4__beta__4__1700000004"},
    ]
    (runs / common.LEDGER_NAME).write_text("".join(json.dumps(r) + "\n" for r in records))
    return runs


def test_an_attempt_whose_end_the_ledger_lacks_is_counted_and_named(tmp_path: Path):
    # a first attempt killed with its machine (a start, no end), then a resumed one that finished
    runs, folder = tmp_path / "runs", "Hopper-v4__alpha__1__1700000001"
    write_events(runs / folder, [1.0, 2.0], 100)
    started = {"key": key("alpha", 1), "status": "started", "run_dir": folder}
    finished = started | {"status": "finished", "returncode": 0, "duration_s": 20.0, "machine": MACHINE}
    (runs / common.LEDGER_NAME).write_text("".join(json.dumps(r) + "\n" for r in (started, started, finished)))
    assert export.main([str(runs), "--out", str(tmp_path / "export")]) == 0
    meta, _ = common.read_export(tmp_path / "export" / f"{folder}.csv.gz")
    assert (meta["attempts"], meta["attempts_unrecorded"], meta["wall_time_s"]) == (2, 1, 20.0)


def test_exports_finished_runs_with_their_metadata_and_episodes(grid: Path, tmp_path: Path, capsys):
    out = tmp_path / "export"
    assert export.main([str(grid.parent), "--out", str(out)]) == 0  # the grid's folder or its runs/
    stdout = capsys.readouterr().out
    assert "exported 2 finished run(s)" in stdout and "2 written, 0 unchanged" in stdout
    assert "left out: 1 failed, 1 folder gone, 1 stopped early, 1 running (or run.py was killed)" in stdout
    assert sorted(p.name for p in out.iterdir()) == [
        "Hopper-v4__alpha__1__1700000001.csv.gz",
        "Hopper-v4__alpha__2__1700000002.csv.gz",
    ]
    meta, rows = common.read_export(out / "Hopper-v4__alpha__1__1700000001.csv.gz")
    assert meta["run_folder"] == "Hopper-v4__alpha__1__1700000001" and meta["key"] == key("alpha", 1)
    assert (meta["script"], meta["exp_name"], meta["config"], meta["env_id"], meta["seed"]) == (
        "vsop_continuous.py",
        "alpha",
        None,
        "Hopper-v4",
        1,
    )
    assert meta["args"] == [["--total-timesteps", ["3000"]]]
    # steps run: the last step of any scalar; SPS: the last one logged
    assert (meta["steps_run"], meta["episodes"], meta["sps"]) == (3072, 30, 1234.0)
    assert (meta["wall_time_s"], meta["attempts"], meta["ended"]) == (60.5, 1, "2026-01-02T03:05:05")
    assert "attempts_unrecorded" not in meta  # every attempt's end is in the ledger
    assert (meta["machine"], meta["machine_source"]) == (MACHINE, "run")
    # The resumed run: both attempts counted; its ledger predates the machine record, so the exporting one's.
    meta2, _ = common.read_export(out / "Hopper-v4__alpha__2__1700000002.csv.gz")
    assert (meta2["wall_time_s"], meta2["attempts"], meta2["machine_source"]) == (30.0, 2, "export")
    assert meta2["machine"]["cpus"] == os.cpu_count() and meta2["machine"]["platform"]
    # Every episode, training and test, with the values tensorboard stored.
    scalars = common.load_scalars(
        grid / meta["run_folder"], ("charts/episodic_return", "test/episodic_return", "test/episodic_length")
    )
    charts = [r for r in rows if r[0] == "charts"]
    assert [int(r[1]) for r in charts] == [100 * k for k in range(1, 31)]
    assert [float(np.float32(r[2])) for r in charts] == [p[2] for p in scalars["charts/episodic_return"]]
    assert [r[3] for r in charts] == [str(10 + i) for i in range(30)]
    test = [r for r in rows if r[0] == "test"]
    assert [float(np.float32(r[2])) for r in test] == [p[2] for p in scalars["test/episodic_return"]]
    assert [int(r[1]) for r in test] == [p[0] for p in scalars["test/episodic_return"]] and test[0][3] == "7"


def test_export_again_is_idempotent_and_never_overwrites_silently(grid: Path, tmp_path: Path, capsys):
    out = tmp_path / "export"
    assert export.main([str(grid), "--out", str(out)]) == 0
    first = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    assert export.main([str(grid), "--out", str(out)]) == 0
    assert "0 written, 2 unchanged" in capsys.readouterr().out
    assert {p.name: p.read_bytes() for p in out.iterdir()} == first
    # A file there that says something else (another grid's run of that name, an edit) is not replaced...
    target = out / "Hopper-v4__alpha__1__1700000001.csv.gz"
    target.write_bytes(gzip.compress(b"something else"))
    edited = target.read_bytes()
    assert export.main([str(grid), "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("warning: Hopper-v4 beta seed 4: finished, but its folder") and len(err) == 2
    assert err[1].startswith("error: 1 exported file(s) differ") and str(target) in err[1] and "--overwrite" in err[1]
    assert target.read_bytes() == edited
    # ...unless asked to.
    assert export.main([str(grid), "--out", str(out), "--overwrite"]) == 0
    assert "1 written (1 of them replaced), 1 unchanged" in capsys.readouterr().out
    assert target.read_bytes() == first[target.name]


@pytest.mark.slow
def test_report_gives_the_same_from_the_export_as_from_the_run_folders(grid: Path, tmp_path: Path):
    out = tmp_path / "export"
    assert export.main([str(grid), "--out", str(out)]) == 0
    for tag in ("charts/episodic_return", "test/episodic_return"):
        reports = {}
        for source, path in (("runs", grid), ("export", out)):
            reports[source] = tmp_path / f"report_{source}_{tag.split('/')[0]}"
            argv = [str(path), "--out", str(reports[source]), "--reps", "100", "--last-n", "5", "--return-tag", tag]
            assert report.main(argv) == 0
        files = sorted(p.name for p in reports["runs"].iterdir())
        assert "final_scores_per_seed.csv" in files and sorted(p.name for p in reports["export"].iterdir()) == files
        for name in files:
            assert (reports["runs"] / name).read_bytes() == (reports["export"] / name).read_bytes(), (tag, name)


def test_a_namespaced_env_id_reads_the_same_from_the_export_as_from_the_run_folder(tmp_path: Path):
    """An export's header holds the env id as typed (MinAtar/Breakout-v1); its folder's name has "_" for "/".
    Both sources give the typed id, and the same tables."""
    runs = tmp_path / "grid" / "runs"
    folder = "MinAtar_Breakout-v1__vsop__1__1700000001"
    write_events(runs / folder, np.arange(30.0), 100)
    with SummaryWriter(str(runs / folder)) as writer:
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n|env_id|MinAtar/Breakout-v1|\n|seed|1|")
    k = common.run_key("vsop_discrete.py", "vsop", None, "MinAtar/Breakout-v1", 1, [])
    record = {"key": k, "status": "finished", "returncode": 0, "run_dir": folder, "duration_s": 5.0}
    (runs / common.LEDGER_NAME).write_text(json.dumps(record) + "\n")
    out = tmp_path / "export"
    assert export.main([str(runs), "--out", str(out)]) == 0
    tables = {}
    for source, path in (("runs", runs), ("export", out)):
        assert report.main([str(path), "--out", str(tmp_path / source), "--reps", "100", "--last-n", "5"]) == 0
        tables[source] = (tmp_path / source / "final_scores_per_seed.csv").read_text()
    assert tables["runs"] == tables["export"] and "\nMinAtar/Breakout-v1,vsop,1," in tables["export"]


@pytest.mark.slow
def test_a_long_run_exports_small(tmp_path: Path):
    """A 3M-step MuJoCo run of some 5,000 episodes is a few tens of kilobytes."""
    runs = tmp_path / "runs"
    rng = np.random.default_rng(1)
    folder = "Hopper-v4__alpha__1__1700000001"
    write_events(runs / folder, np.cumsum(rng.normal(0.7, 20, 5000)), 600)
    (runs / common.LEDGER_NAME).write_text(
        json.dumps({"key": key("alpha", 1), "status": "finished", "returncode": 0, "run_dir": folder}) + "\n"
    )
    assert export.main([str(runs), "--out", str(tmp_path / "export")]) == 0
    size = (tmp_path / "export" / f"{folder}.csv.gz").stat().st_size
    assert 10_000 < size < 80_000


def test_bad_input_is_one_line(tmp_path: Path, capsys):
    (tmp_path / "no_ledger").mkdir()
    assert export.main([str(tmp_path / "no_ledger"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: no run.py ledger (benchmark_ledger.jsonl) in") and err.count("\n") == 1
    assert export.main([str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err == f"error: runs folder not found: {tmp_path / 'missing'}\n"
    assert not (tmp_path / "o").exists()
    # report.py says what is wrong with a file that is not an export, and goes on
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "x.csv.gz").write_bytes(gzip.compress(b"a,b\n1,2\n"))
    rc, _, err = run_report([str(tmp_path / "bad"), "--out", str(tmp_path / "o")])
    assert rc == 2 and "x.csv.gz: not a readable export (ValueError: not a file of benchmark/export.py" in err
