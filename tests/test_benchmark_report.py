"""benchmark/report.py on event files written here with known returns."""

from __future__ import annotations

import csv
import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

pytest.importorskip("rliable", reason="report.py needs the 'benchmark' extra (rliable, matplotlib)")
from benchmark import report  # noqa: E402

ENVS = ["Hopper-v4", "Walker2d-v4"]
EXPS = ["alpha", "beta"]
SEEDS = [1, 2, 3]
EPISODES = 30
STEP = 100
LAST_N = 5
# random and reference scores of the fixture's reference file: normalised = (x - lo) / (hi - lo)
REFS = {"Hopper-v4": (0.0, 100.0), "Walker2d-v4": (-50.0, 150.0)}


def returns_of(env: str, exp: str, seed: int) -> np.ndarray:
    """Episode k (1-based) of a run returns a line in k plus an offset per env, exp and seed."""
    k = np.arange(1, EPISODES + 1, dtype=np.float64)
    slope = {"alpha": 2.0, "beta": 1.5}[exp]
    offset = {"Hopper-v4": 0.0, "Walker2d-v4": 10.0, "Nowhere-v0": -3.0}[env] + {1: 0.0, 2: 7.0, 3: -4.0}[seed]
    offset += {"alpha": 0.0, "beta": 12.0}[exp] * (seed == 2)  # beta's seed 2 beats some alpha seeds
    return slope * k + offset


def write_run(runs: Path, env: str, exp: str, seed: int, returns: np.ndarray, t: int = 1700000000) -> Path:
    from torch.utils.tensorboard import SummaryWriter

    folder = runs / f"{env}__{exp}__{seed}__{t}"
    writer = SummaryWriter(str(folder))
    for i, r in enumerate(returns):
        writer.add_scalar("charts/episodic_return", float(r), (i + 1) * STEP)
        writer.add_scalar("charts/episodic_length", 10.0, (i + 1) * STEP)
    writer.close()
    return folder


def final(env: str, exp: str, seed: int) -> float:
    return float(np.mean(returns_of(env, exp, seed)[-LAST_N:]))


def read_csv(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def fixture_runs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("report")
    runs = root / "runs"
    for env in ENVS + ["Nowhere-v0"]:
        for exp in EXPS:
            for seed in SEEDS:
                write_run(runs, env, exp, seed, returns_of(env, exp, seed))
    # A run that run.py's ledger records as failed: its (absurd) returns must not count.
    failed = write_run(runs, "Hopper-v4", "alpha", 7, np.full(EPISODES, 1e6))
    record = {"key": "k", "returncode": 1, "run_dir": str(failed), "log": "x.log", "command": "x"}
    (runs / "benchmark_ledger.jsonl").write_text(json.dumps(record) + "\n")
    # Malformed folders: a name that does not parse, an empty run folder, garbage event data.
    write_run(runs, "Hopper-v4", "alpha", 8, np.full(EPISODES, 1e6)).rename(runs / "not_a_run_folder")
    (runs / "Hopper-v4__alpha__9__1700000000").mkdir()
    garbage = runs / "Hopper-v4__alpha__10__1700000000"
    garbage.mkdir()
    (garbage / "events.out.tfevents.1700000000.host.1.0").write_bytes(b"\x00not an event file" * 10)
    ref = root / "refs.csv"
    with ref.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_id", "random_score", "random_source", "reference_score", "reference_source"])
        for env, (lo, hi) in REFS.items():
            w.writerow([env, lo, "test", hi, "test"])
    return root


@pytest.fixture(scope="module")
def report_out(fixture_runs: Path, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    argv = [str(fixture_runs / "runs"), "--out", str(out), "--last-n", str(LAST_N), "--num-points", "11"]
    argv += [
        "--reference",
        str(fixture_runs / "refs.csv"),
        "--compare",
        "alpha",
        "beta",
        "--reps",
        "500",
        "--poi-reps",
        "200",
    ]
    capture = pytest.MonkeyPatch()
    err = io.StringIO()
    capture.setattr(sys, "stderr", err)
    try:
        rc = report.main(argv)
    finally:
        capture.undo()
    return rc, out, err.getvalue(), argv


def normalised_matrix(exp: str) -> np.ndarray:
    return np.array([[(final(e, exp, s) - REFS[e][0]) / (REFS[e][1] - REFS[e][0]) for e in ENVS] for s in SEEDS])


def test_final_score_table(report_out):
    rc, out, _, _ = report_out
    assert rc == 0
    rows = {(r["env_id"], r["exp_name"]): r for r in read_csv(out / "final_scores.csv")}
    assert set(rows) == {(e, x) for e in ENVS + ["Nowhere-v0"] for x in EXPS}
    for (env, exp), row in rows.items():
        scores = [final(env, exp, s) for s in SEEDS]
        assert float(row["mean"]) == pytest.approx(np.mean(scores), rel=1e-12, abs=1e-12)
        assert row["num_seeds"] == "3" and row["seeds"] == "1 2 3"
        # A percentile bootstrap CI of a mean lies within the seeds' range and brackets the mean.
        assert min(scores) <= float(row["ci_low"]) <= float(row["mean"]) <= float(row["ci_high"]) <= max(scores)
    md = (out / "final_scores.md").read_text()
    hopper_alpha = rows[("Hopper-v4", "alpha")]
    assert f"| Hopper-v4 | {float(hopper_alpha['mean']):.1f} [{float(hopper_alpha['ci_low']):.1f}, " in md
    assert "(n=3)" in md


def test_learning_curves(report_out):
    _, out, _, _ = report_out
    rows = [r for r in read_csv(out / "curves.csv") if r["env_id"] == "Hopper-v4" and r["exp_name"] == "alpha"]
    steps = np.array([float(r["step"]) for r in rows])
    # Every run covers steps 100..3000, so the grid spans exactly that.
    np.testing.assert_allclose(steps, np.linspace(STEP, EPISODES * STEP, 11))
    # Returns are linear in the step, so interpolation is exact: mean over seeds of slope*k + offset.
    expected = np.mean(
        [np.interp(steps, np.arange(1, EPISODES + 1) * STEP, returns_of("Hopper-v4", "alpha", s)) for s in SEEDS],
        axis=0,
    )
    np.testing.assert_allclose([float(r["mean"]) for r in rows], expected, rtol=1e-12)
    assert all(float(r["ci_low"]) <= float(r["mean"]) <= float(r["ci_high"]) for r in rows)
    for env in ENVS + ["Nowhere-v0"]:
        png = out / f"curves_{env}.png"
        assert png.stat().st_size > 1000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_aggregate_matches_direct_computation(report_out):
    _, out, _, _ = report_out
    rows = {r["exp_name"]: r for r in read_csv(out / "aggregate.csv")}
    assert set(rows) == set(EXPS)
    for exp in EXPS:
        m = normalised_matrix(exp)
        assert float(rows[exp]["iqm"]) == pytest.approx(scipy.stats.trim_mean(m, 0.25, axis=None), rel=1e-12)
        assert float(rows[exp]["median"]) == pytest.approx(np.median(m.mean(axis=0)), rel=1e-12)
        assert float(rows[exp]["mean"]) == pytest.approx(m.mean(), rel=1e-12)
        assert float(rows[exp]["optimality_gap"]) == pytest.approx(1 - np.minimum(m, 1).mean(), rel=1e-12)
        for metric in ("median", "iqm", "mean", "optimality_gap"):
            assert float(rows[exp][f"{metric}_ci_low"]) <= float(rows[exp][metric]) + 1e-12
            assert float(rows[exp][metric]) <= float(rows[exp][f"{metric}_ci_high"]) + 1e-12
    md = (out / "aggregate.md").read_text()
    assert "Envs (2): Hopper-v4, Walker2d-v4" in md
    assert (out / "aggregate.png").stat().st_size > 1000


def test_probability_of_improvement(report_out):
    _, out, _, _ = report_out
    (row,) = read_csv(out / "probability_of_improvement.csv")
    # Direct: per env, the share of (alpha seed, beta seed) pairs that alpha wins (ties count half).
    per_env = []
    for env in ENVS + ["Nowhere-v0"]:
        a = [final(env, "alpha", s) for s in SEEDS]
        b = [final(env, "beta", s) for s in SEEDS]
        per_env.append(np.mean([(x > y) + 0.5 * (x == y) for x in a for y in b]))
    assert 0 < np.mean(per_env) < 1  # the fixture is built so that neither side always wins
    assert float(row["probability"]) == pytest.approx(np.mean(per_env), rel=1e-12)
    assert row["envs"] == "Hopper-v4 Nowhere-v0 Walker2d-v4"  # sorted
    assert float(row["ci_low"]) <= float(row["probability"]) <= float(row["ci_high"])
    assert (out / "probability_of_improvement.png").stat().st_size > 1000


def test_bad_folders_warned_and_skipped(report_out, fixture_runs):
    _, out, err, _ = report_out
    runs = fixture_runs / "runs"
    assert f"skipping {runs / 'not_a_run_folder'}: its name is not" in err
    assert f"skipping {runs / 'Hopper-v4__alpha__9__1700000000'}: empty run folder" in err
    assert f"skipping {runs / 'Hopper-v4__alpha__10__1700000000'}" in err
    assert f"skipping {runs / 'Hopper-v4__alpha__7__1700000000'}: run.py's ledger says this run failed" in err
    assert "Nowhere-v0: no random/reference score" in err
    seeds = {r["seeds"] for r in read_csv(out / "final_scores.csv")}
    assert seeds == {"1 2 3"}


def test_refuses_to_overwrite(report_out, capsys):
    _, out, _, argv = report_out
    before = (out / "final_scores.csv").read_bytes()
    assert report.main(argv) == 2
    assert "would overwrite" in capsys.readouterr().err
    assert (out / "final_scores.csv").read_bytes() == before


def test_bad_input_exit_2(tmp_path, capsys):
    assert report.main([str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.strip() == f"error: run folder not found: {tmp_path / 'missing'}"
    (tmp_path / "empty").mkdir()
    assert report.main([str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "no runs with episodic returns" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
