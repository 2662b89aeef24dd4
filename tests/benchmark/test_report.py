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
from rliable import library as rly
from rliable import metrics
from torch.utils.tensorboard import SummaryWriter

from benchmark import report

ENVS = ["Hopper-v4", "Walker2d-v4"]
EXPS = ["alpha", "beta"]
SEEDS = [1, 2, 3]
EPISODES = 30
STEP = 100
LAST_N = 5
REPS, POI_REPS = 500, 200
# random and reference scores of the fixture's reference file: normalised = (x - lo) / (hi - lo)
REFS = {"Hopper-v4": (0.0, 100.0), "Walker2d-v4": (-50.0, 150.0)}


def returns_of(env: str, exp: str, seed: int) -> np.ndarray:
    """Episode k (1-based) of a run returns a line in k plus an offset per env, exp and seed."""
    k = np.arange(1, EPISODES + 1, dtype=np.float64)
    slope = {"alpha": 2.0, "beta": 1.5}[exp]
    offset = {"Hopper-v4": 0.0, "Walker2d-v4": 10.0, "Nowhere-v0": -3.0}[env] + {1: 0.0, 2: 7.0, 3: -4.0}[seed]
    offset += {"alpha": 0.0, "beta": 12.0}[exp] * (seed == 2)  # beta's seed 2 beats some alpha seeds
    return slope * k + offset


def write_run(
    runs: Path,
    env: str,
    exp: str,
    seed: int,
    returns,
    t: int = 1700000000,
    step: int = STEP,
    sps_to: int = 0,
    typed_env_id: str = "",
) -> Path:
    folder = runs / f"{env}__{exp}__{seed}__{t}"
    with SummaryWriter(str(folder)) as writer:
        if typed_env_id:  # the table of args the scripts log at a run's start
            writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n|exp_name|{exp}|\n|env_id|{typed_env_id}|")
        for i, r in enumerate(returns):
            writer.add_scalar("charts/episodic_return", float(r), (i + 1) * step)
            writer.add_scalar("charts/episodic_length", 10.0, (i + 1) * step)
        if sps_to:
            writer.add_scalar("charts/SPS", 1000.0, sps_to)
    return folder


def final(env: str, exp: str, seed: int) -> float:
    return float(np.mean(returns_of(env, exp, seed)[-LAST_N:]))


def auc(env: str, exp: str, seed: int) -> float:
    # The returns are linear in the step over steps 100..3000, so their mean is the value at the midpoint.
    k = np.arange(1, EPISODES + 1)
    return float(np.interp((1 + EPISODES) / 2, k, returns_of(env, exp, seed)))


def read_csv(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def write_refs(path: Path, refs: dict) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_id", "random_score", "random_source", "reference_score", "reference_source"])
        for env, (lo, hi) in refs.items():
            w.writerow([env, lo, "test", hi, "test"])


def run_report(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    capture = pytest.MonkeyPatch()
    capture.setattr(sys, "stdout", out)
    capture.setattr(sys, "stderr", err)
    try:
        rc = report.main(argv)
    finally:
        capture.undo()
    return rc, out.getvalue(), err.getvalue()


def rliable_ci(scores, func, reps: int, seed: int = 0, size: float = 0.95):
    """What rliable itself gives for the same matrix, function, resamples, seed and CI size."""
    np.random.seed(seed)
    point, ci = rly.get_interval_estimates({"x": scores}, func, reps=reps, confidence_interval_size=size)
    return point["x"], ci["x"]


@pytest.fixture(scope="module")
def fixture_runs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("report")
    runs = root / "runs"
    for env in ENVS + ["Nowhere-v0"]:
        for exp in EXPS:
            for seed in SEEDS:
                if (env, exp, seed) == ("Hopper-v4", "alpha", 3):
                    continue
                write_run(runs, env, exp, seed, returns_of(env, exp, seed))
    # Hopper alpha seed 3 was killed after episode 25 and resumed from a checkpoint at episode 20: what the
    # killed run logged after it (absurd returns) is hidden by the resumed run's purge step.
    resumed = runs / "Hopper-v4__alpha__3__1700000000"
    good = returns_of("Hopper-v4", "alpha", 3)
    write_run(runs, "Hopper-v4", "alpha", 3, list(good[:20]) + [1e6] * 5)
    with SummaryWriter(str(resumed), purge_step=20 * STEP + 1) as writer:
        for i in range(20, EPISODES):
            writer.add_scalar("charts/episodic_return", float(good[i]), (i + 1) * STEP)
    # Runs that run.py's ledger does not call finished: their (absurd) returns must not count. The failed one
    # is recorded as an older run.py did (absolute folder, no status), the others by name.
    failed = write_run(runs, "Hopper-v4", "alpha", 7, np.full(EPISODES, 1e6))
    write_run(runs, "Hopper-v4", "alpha", 11, np.full(EPISODES, 1e6))
    write_run(runs, "Hopper-v4", "alpha", 12, np.full(EPISODES, 1e6))
    records = [
        {"key": "k7", "returncode": 1, "run_dir": str(failed), "log": "x.log", "command": "x"},
        {"key": "k11", "status": "interrupted", "returncode": 75, "run_dir": "Hopper-v4__alpha__11__1700000000"},
        {"key": "k12", "status": "started", "run_dir": "Hopper-v4__alpha__12__1700000000"},
        # stopped early, then continued to the end: it counts
        {"key": "kn", "status": "interrupted", "returncode": 75, "run_dir": "Nowhere-v0__alpha__3__1700000000"},
        {"key": "kn", "status": "finished", "returncode": 0, "run_dir": "Nowhere-v0__alpha__3__1700000000"},
    ]
    (runs / "benchmark_ledger.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    # Malformed folders: a name that does not parse, an empty run folder, garbage event data.
    write_run(runs, "Hopper-v4", "alpha", 8, np.full(EPISODES, 1e6)).rename(runs / "not_a_run_folder")
    (runs / "Hopper-v4__alpha__9__1700000000").mkdir()
    garbage = runs / "Hopper-v4__alpha__10__1700000000"
    garbage.mkdir()
    (garbage / "events.out.tfevents.1700000000.host.1.0").write_bytes(b"\x00not an event file" * 10)
    write_refs(root / "refs.csv", REFS)
    return root


@pytest.fixture(scope="module")
def report_out(fixture_runs: Path, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    argv = [str(fixture_runs / "runs"), "--out", str(out), "--last-n", str(LAST_N), "--num-points", "11"]
    argv += ["--reference", str(fixture_runs / "refs.csv"), "--compare", "alpha", "beta"]
    argv += ["--reps", str(REPS), "--poi-reps", str(POI_REPS), "--rank-scores"]
    rc, stdout, err = run_report(argv)
    return rc, out, err, argv, stdout


def normalised_matrix(exp: str) -> np.ndarray:
    return np.array([[(final(e, exp, s) - REFS[e][0]) / (REFS[e][1] - REFS[e][0]) for e in ENVS] for s in SEEDS])


@pytest.mark.slow
def test_final_score_table(report_out):
    rc, out, _, _, _ = report_out
    assert rc == 0
    rows = {(r["env_id"], r["exp_name"]): r for r in read_csv(out / "final_scores.csv")}
    assert set(rows) == {(e, x) for e in ENVS + ["Nowhere-v0"] for x in EXPS}
    mean_of = lambda s: np.array([metrics.aggregate_mean(s)])  # noqa: E731
    for (env, exp), row in rows.items():
        scores = np.array([final(env, exp, s) for s in SEEDS])
        assert float(row["mean"]) == pytest.approx(np.mean(scores), rel=1e-12, abs=1e-12)
        assert row["num_seeds"] == "3" and row["seeds"] == "1 2 3"
        assert row["steps_min"] == row["steps_max"] == str(EPISODES * STEP) and row["final_episodes_min"] == "5"
        # The CI is rliable's for the same scores, resamples and seed, and has a width: the seeds differ.
        _, ci = rliable_ci(scores[:, None], mean_of, REPS)
        assert (float(row["ci_low"]), float(row["ci_high"])) == pytest.approx((ci[0, 0], ci[1, 0]), rel=1e-12)
        assert float(row["ci_high"]) - float(row["ci_low"]) > 1.0
        # AUC: the mean return over steps 100..3000, with its own CI.
        aucs = np.array([auc(env, exp, s) for s in SEEDS])
        assert float(row["auc"]) == pytest.approx(np.mean(aucs), rel=1e-12)
        _, ci = rliable_ci(aucs[:, None], mean_of, REPS)
        assert (float(row["auc_ci_low"]), float(row["auc_ci_high"])) == pytest.approx((ci[0, 0], ci[1, 0]), rel=1e-12)
        assert float(row["auc_ci_high"]) > float(row["auc_ci_low"])
        assert (row["auc_from_step"], row["auc_to_step"]) == ("100.0", "3000.0")
    md = (out / "final_scores.md").read_text()
    hopper_alpha = rows[("Hopper-v4", "alpha")]
    assert (
        f"| Hopper-v4 | alpha | 3k | 3 | {float(hopper_alpha['mean']):.1f} [{float(hopper_alpha['ci_low']):.1f}, " in md
    )
    assert "| env | exp | steps | seeds | final score | AUC |" in md and "†" not in md and "‡" not in md


def test_per_seed_table(report_out, fixture_runs):
    _, out, _, _, _ = report_out
    rows = read_csv(out / "final_scores_per_seed.csv")
    assert len(rows) == 3 * 2 * 3
    for row in rows:
        env, exp, seed = row["env_id"], row["exp_name"], int(row["seed"])
        assert float(row["final_score"]) == pytest.approx(final(env, exp, seed), rel=1e-12)
        assert float(row["auc"]) == pytest.approx(auc(env, exp, seed), rel=1e-12)
        assert (row["steps"], row["episodes"], row["final_episodes"]) == ("3000", "30", "5")
        assert row["run"] == f"{env}__{exp}__{seed}__1700000000"
    md = (out / "final_scores_per_seed.md").read_text()
    assert f"| Hopper-v4 | alpha | 3 | 3,000 | 30 | {final('Hopper-v4', 'alpha', 3):.1f} |" in md


def test_resumed_run_counts_once(report_out):
    _, out, _, _, _ = report_out
    rows = {(r["env_id"], r["exp_name"], r["seed"]): r for r in read_csv(out / "final_scores_per_seed.csv")}
    resumed = rows[("Hopper-v4", "alpha", "3")]
    assert resumed["episodes"] == str(EPISODES)
    assert float(resumed["final_score"]) == pytest.approx(final("Hopper-v4", "alpha", 3), rel=1e-12)


def test_learning_curves(report_out):
    _, out, _, _, _ = report_out
    rows = [r for r in read_csv(out / "curves.csv") if r["env_id"] == "Hopper-v4" and r["exp_name"] == "alpha"]
    steps = np.array([float(r["step"]) for r in rows])
    # Every run covers steps 100..3000, so the grid spans exactly that.
    np.testing.assert_allclose(steps, np.linspace(STEP, EPISODES * STEP, 11))
    # Returns are linear in the step, so interpolation is exact: mean over seeds of slope*k + offset.
    curves = np.array(
        [np.interp(steps, np.arange(1, EPISODES + 1) * STEP, returns_of("Hopper-v4", "alpha", s)) for s in SEEDS]
    )
    np.testing.assert_allclose([float(r["mean"]) for r in rows], curves.mean(axis=0), rtol=1e-12)
    _, ci = rliable_ci(curves[:, None, :], lambda s: np.mean(s, axis=0)[0], REPS)
    np.testing.assert_allclose([float(r["ci_low"]) for r in rows], ci[0], rtol=1e-12)
    np.testing.assert_allclose([float(r["ci_high"]) for r in rows], ci[1], rtol=1e-12)
    assert all(float(r["ci_high"]) - float(r["ci_low"]) > 1.0 for r in rows)
    for env in ENVS + ["Nowhere-v0"]:
        png = out / f"curves_{env}.png"
        assert png.stat().st_size > 1000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_curve_ci_size(fixture_runs: Path, report_out, tmp_path: Path):
    """--curve-ci 0.68 (the paper's appendix figures): rliable's 68% interval, inside the default 95% one."""
    out = tmp_path / "out68"
    argv = [str(fixture_runs / "runs"), "--out", str(out), "--num-points", "11", "--env-ids", "Hopper-v4"]
    argv += ["--reference", str(fixture_runs / "refs.csv"), "--reps", str(REPS), "--curve-ci", "0.68"]
    rc, _, err = run_report(argv)
    assert rc == 0, err
    rows = [r for r in read_csv(out / "curves.csv") if r["exp_name"] == "alpha"]
    wide = [r for r in read_csv(report_out[1] / "curves.csv") if (r["env_id"], r["exp_name"]) == ("Hopper-v4", "alpha")]
    steps = np.array([float(r["step"]) for r in rows])
    curves = np.array(
        [np.interp(steps, np.arange(1, EPISODES + 1) * STEP, returns_of("Hopper-v4", "alpha", s)) for s in SEEDS]
    )
    _, ci = rliable_ci(curves[:, None, :], lambda s: np.mean(s, axis=0)[0], REPS, size=0.68)
    np.testing.assert_allclose([float(r["ci_low"]) for r in rows], ci[0], rtol=1e-12)
    np.testing.assert_allclose([float(r["ci_high"]) for r in rows], ci[1], rtol=1e-12)
    for narrow, broad in zip(rows, wide):
        assert float(broad["ci_low"]) < float(narrow["ci_low"]) < float(narrow["ci_high"]) < float(broad["ci_high"])
    assert run_report([*argv[:-1], "1.5"])[0] == 2


def test_aggregate_matches_direct_computation(report_out):
    _, out, _, _, _ = report_out
    rows = {r["exp_name"]: r for r in read_csv(out / "aggregate.csv")}
    assert set(rows) == set(EXPS)
    for exp in EXPS:
        m = normalised_matrix(exp)
        assert float(rows[exp]["iqm"]) == pytest.approx(scipy.stats.trim_mean(m, 0.25, axis=None), rel=1e-12)
        assert float(rows[exp]["median"]) == pytest.approx(np.median(m.mean(axis=0)), rel=1e-12)
        assert float(rows[exp]["mean"]) == pytest.approx(m.mean(), rel=1e-12)
        assert float(rows[exp]["optimality_gap"]) == pytest.approx(1 - np.minimum(m, 1).mean(), rel=1e-12)
        _, ci = rliable_ci(m, report.aggregate_metrics, REPS)
        for i, metric in enumerate(("median", "iqm", "mean", "optimality_gap")):
            lo, hi = float(rows[exp][f"{metric}_ci_low"]), float(rows[exp][f"{metric}_ci_high"])
            assert (lo, hi) == pytest.approx((ci[0, i], ci[1, i]), rel=1e-12)
            assert hi - lo > 0.01
    md = (out / "aggregate.md").read_text()
    assert "Envs (2): Hopper-v4, Walker2d-v4" in md
    assert (out / "aggregate.png").stat().st_size > 1000


def test_probability_of_improvement(report_out):
    _, out, err, _, _ = report_out
    assert "--compare: P(alpha > beta) rests on 3 and 3 seeds per env; its interval only resamples" in err
    (row,) = read_csv(out / "probability_of_improvement.csv")
    # Direct: per env, the share of (alpha seed, beta seed) pairs that alpha wins (ties count half).
    per_env = []
    envs = ["Hopper-v4", "Nowhere-v0", "Walker2d-v4"]
    for env in envs:
        a = [final(env, "alpha", s) for s in SEEDS]
        b = [final(env, "beta", s) for s in SEEDS]
        per_env.append(np.mean([(x > y) + 0.5 * (x == y) for x in a for y in b]))
    assert 0 < np.mean(per_env) < 1  # the fixture is built so that neither side always wins
    assert float(row["probability"]) == pytest.approx(np.mean(per_env), rel=1e-12)
    assert row["envs"] == " ".join(envs)  # sorted
    xa = np.array([[final(e, "alpha", s) for e in envs] for s in SEEDS])
    xb = np.array([[final(e, "beta", s) for e in envs] for s in SEEDS])
    np.random.seed(0)
    _, ci = rly.get_interval_estimates(
        {"p": [xa, xb]}, lambda x, y: np.array([metrics.probability_of_improvement(x, y)]), reps=POI_REPS
    )
    assert (float(row["ci_low"]), float(row["ci_high"])) == pytest.approx((ci["p"][0, 0], ci["p"][1, 0]), rel=1e-12)
    assert float(row["ci_high"]) - float(row["ci_low"]) > 0.05
    assert (out / "probability_of_improvement.png").stat().st_size > 1000


def test_summary_on_stdout(report_out):
    _, out, _, _, stdout = report_out
    lines = stdout.splitlines()
    assert lines[0] == "found 18 runs: 3 envs, exp names alpha, beta"
    rows = {(r["env_id"], r["exp_name"]): r for r in read_csv(out / "final_scores.csv")}
    r = rows[("Hopper-v4", "alpha")]
    expect = report.fmt_ci(float(r["mean"]), float(r["ci_low"]), float(r["ci_high"]), 1)
    assert "Hopper-v4 (3k steps):" in lines
    assert any(line.startswith("  alpha  final " + expect + "  AUC ") and "(3 seeds)" in line for line in lines)
    assert any(line.startswith("IQM of normalised final scores: alpha ") for line in lines)
    assert any(line.startswith("P(alpha > beta) = ") and line.endswith("over 3 envs") for line in lines)
    assert lines[-2].startswith("average rank (paired t-test, p < 0.1, over 3 envs): alpha ")
    assert lines[-1].startswith("wrote 3 learning-curve figures and the tables to ")


def test_bad_folders_and_unfinished_runs_warned_and_skipped(report_out, fixture_runs):
    _, out, err, _, _ = report_out
    runs = fixture_runs / "runs"
    assert f"skipping {runs / 'not_a_run_folder'}: its name is not" in err
    assert f"skipping {runs / 'Hopper-v4__alpha__9__1700000000'}: empty run folder" in err
    assert f"skipping {runs / 'Hopper-v4__alpha__10__1700000000'}" in err
    assert f"skipping {runs / 'Hopper-v4__alpha__7__1700000000'}: run.py's ledger says this run failed (exit 1)" in err
    assert (
        f"skipping {runs / 'Hopper-v4__alpha__11__1700000000'}: run.py's ledger says this run was stopped early" in err
    )
    assert (
        f"skipping {runs / 'Hopper-v4__alpha__12__1700000000'}: run.py's ledger says this run has not finished" in err
    )
    assert "Nowhere-v0__alpha__3" not in err
    assert "Nowhere-v0: no random/reference score" in err
    seeds = {r["seeds"] for r in read_csv(out / "final_scores.csv")}
    assert seeds == {"1 2 3"}


@pytest.fixture(scope="module")
def thin_report(tmp_path_factory):
    """One seed with fewer episodes than --last-n, runs of different lengths, one seed per exp."""
    root = tmp_path_factory.mktemp("thin")
    runs = root / "runs"
    write_run(runs, "Toy-v0", "solo", 1, np.arange(1.0, 8.0), sps_to=2000)  # 7 episodes at 100..700
    write_run(runs, "Toy-v0", "other", 1, np.full(20, 50.0), sps_to=2000)  # 20 episodes at 100..2000
    write_run(runs, "Toy-v0", "long", 1, np.full(20, 10.0), step=200, sps_to=4000)
    write_run(runs, "Toy-v0", "long", 2, np.full(20, 30.0), step=200, sps_to=4000)
    write_refs(root / "refs.csv", {"Toy-v0": (0.0, 100.0)})
    out = root / "out"
    argv = [str(runs), "--out", str(out), "--last-n", "10", "--reference", str(root / "refs.csv"), "--reps", "100"]
    argv += ["--poi-reps", "50", "--compare", "solo", "other", "--exp-names", "solo", "other", "long"]
    rc, stdout, err = run_report(argv)
    assert rc == 0, err
    return out, stdout, err


def test_thin_data_is_flagged(thin_report):
    out, stdout, err = thin_report
    assert "Toy-v0 solo seed 1: 7 episodes, fewer than --last-n 10; its final score is the mean of all of them" in err
    assert "Toy-v0: runs of different lengths (solo: 2k, other: 2k, long: 4k steps)" in err
    assert "one seed only (Toy-v0 solo, Toy-v0 other): no confidence intervals there" in err
    assert "--compare: one seed each of solo and other" in err
    rows = {r["exp_name"]: r for r in read_csv(out / "final_scores.csv")}
    assert [r["exp_name"] for r in read_csv(out / "final_scores.csv")] == ["solo", "other", "long"]  # --exp-names
    assert float(rows["solo"]["mean"]) == 4.0 and rows["solo"]["ci_low"] == "" and rows["solo"]["ci_high"] == ""
    assert rows["solo"]["final_episodes_min"] == "7" and rows["solo"]["steps_min"] == "2000"
    assert rows["long"]["steps_min"] == rows["long"]["steps_max"] == "4000"
    assert float(rows["long"]["ci_low"]) < float(rows["long"]["ci_high"])  # two seeds that differ
    # AUC over the steps every run covers: from the latest first episode (long: 200) to the earliest last (solo: 700)
    assert (rows["solo"]["auc_from_step"], rows["solo"]["auc_to_step"]) == ("200.0", "700.0")
    md = (out / "final_scores.md").read_text()
    assert "| Toy-v0 | solo | 2k ‡ | 1 | 4.0 (1 seed, no CI) † |" in md
    assert "† some seed has fewer than 10 episodes" in md and "‡ Toy-v0: its runs have different lengths" in md
    agg = (out / "aggregate.md").read_text()
    assert "| solo | 1 | 0.040 (1 seed, no CI) |" in agg
    assert "P(solo > other) = 0.000 (one seed each, no CI) over 1 env (Toy-v0)." in agg
    assert "P(solo > other) = 0.000 (one seed each, no CI) over 1 env" in stdout
    assert "  solo   final 4.0 (1 seed, no CI)" in stdout


def test_smoothing_and_titles(tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    write_run(runs, "Toy-v0", "a", 1, np.array([0.0, 10.0, 0.0, 10.0, 0.0, 10.0]), sps_to=600)
    write_run(runs, "Toy-v0", "a", 2, np.array([0.0, 10.0, 0.0, 10.0, 0.0, 10.0]), sps_to=600)
    titles = []
    real = report.plot_curves
    monkeypatch.setattr(report, "plot_curves", lambda path, title, *a: (titles.append(title), real(path, title, *a)))
    argv = [str(runs), "--out", str(tmp_path / "out"), "--smooth", "2", "--num-points", "6", "--reps", "50"]
    assert run_report(argv)[0] == 0
    means = [float(r["mean"]) for r in read_csv(tmp_path / "out" / "curves.csv")]
    assert means == [0.0, 5.0, 5.0, 5.0, 5.0, 5.0]  # trailing mean of 2 episodes
    assert titles == ["Toy-v0: 600 steps, 2 seeds"]
    assert report.smooth(np.array([1.0, 2.0, 3.0, 4.0]), 3).tolist() == [1.0, 1.5, 2.0, 3.0]


def test_aggregate_plot_tick_labels_do_not_overlap():
    exps = [f"variant_{i}" for i in range(6)]
    rng = np.random.default_rng(0)
    points = {x: rng.uniform(0.12345, 1.7) * np.ones(4) for x in exps}
    cis = {x: np.stack([points[x] - 0.3, points[x] + 0.45]) for x in exps}
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.ticker import MaxNLocator
    from rliable import plot_utils

    # rliable's own layout overlaps on such numbers; the report's does not.
    fig, axes = plot_utils.plot_interval_estimates(points, cis, report.METRIC_NAMES, algorithms=exps, max_ticks=8)
    for ax in axes:
        ax.xaxis.set_major_locator(MaxNLocator(8))
    assert report.overlapping_tick_labels(fig)
    assert report.overlapping_tick_labels(report.plot_aggregate(points, cis, exps)) == []


def test_a_long_curve_title_stays_inside_its_figure():
    import matplotlib

    matplotlib.use("Agg")
    grid = np.linspace(0, 500_000, 5)
    curves = {"vsop": (grid, grid / 1000, None, 10), "ppo": (grid, grid / 2000, None, 10)}
    for title in (
        "MountainCarContinuous-v0: 499,712-500,000 steps, 10 seeds per exp name",
        "Toy-v0: 600 steps, 2 seeds",
    ):
        fig = report.curve_figure(title, curves, "episodic return")
        fig.canvas.draw()
        shown = fig.axes[0].title
        box = shown.get_window_extent(fig.canvas.get_renderer())
        assert 0 <= box.x0 and box.x1 <= fig.bbox.width and box.y1 <= fig.bbox.height, title
        assert shown.get_text().replace("\n", " ") == title


def test_refuses_to_overwrite(report_out, capsys):
    _, out, _, argv, _ = report_out
    before = (out / "final_scores.csv").read_bytes()
    assert report.main(argv) == 2
    assert "would overwrite" in capsys.readouterr().err
    assert (out / "final_scores.csv").read_bytes() == before


def test_help_shows_defaults(capsys):
    with pytest.raises(SystemExit) as exit_info:
        report.main(["--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--last-n LAST_N episodes per seed in the final score (default: 20)" in text
    assert "--smooth SMOOTH" in text and "(default: 10000)" in text and "(default: 1)" in text
    assert "curves_{env}.png per env" in text  # the docstring's layout, kept


def test_bad_input_exit_2(tmp_path, capsys):
    assert report.main([str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.strip() == f"error: run folder not found: {tmp_path / 'missing'}"
    (tmp_path / "empty").mkdir()
    assert report.main([str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "no runs with episodic returns" in capsys.readouterr().err
    assert report.main([str(tmp_path / "empty"), "--out", str(tmp_path / "o"), "--smooth", "0"]) == 2
    assert capsys.readouterr().err == "error: --smooth must be at least 1\n"
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_return_tag_reports_test_returns_apart_from_training_returns(tmp_path):
    """ProcGen runs log training episodes as charts/ and test-level episodes as test/: --return-tag picks one."""
    runs = tmp_path / "runs"
    for seed in SEEDS:
        folder = write_run(runs, "starpilot", "alpha", seed, returns_of("Hopper-v4", "alpha", seed))
        with SummaryWriter(str(folder)) as writer:
            for i, r in enumerate(returns_of("Hopper-v4", "alpha", seed)):
                writer.add_scalar("test/episodic_return", float(r) / 2, (i + 1) * STEP)
    refs = tmp_path / "refs.csv"
    write_refs(refs, {"starpilot": (2.5, 64.0)})
    common = ["--last-n", str(LAST_N), "--reference", str(refs), "--reps", str(REPS), "--poi-reps", str(POI_REPS)]
    finals = {}
    for tag in ("charts/episodic_return", "test/episodic_return"):
        out = tmp_path / tag.split("/")[0]
        rc, _, err = run_report([str(runs), "--out", str(out), "--return-tag", tag, *common])
        assert rc == 0, err
        finals[tag] = [float(r["final_score"]) for r in read_csv(out / "final_scores_per_seed.csv")]
    expected = sorted(final("Hopper-v4", "alpha", s) for s in SEEDS)
    assert sorted(finals["charts/episodic_return"]) == pytest.approx(expected)
    assert sorted(finals["test/episodic_return"]) == pytest.approx([x / 2 for x in expected])
    rc, _, err = run_report([str(runs), "--out", str(tmp_path / "x"), "--return-tag", "nope/episodic_return"])
    assert rc == 2 and "no runs with episodic returns (nope/episodic_return)" in err


def test_one_seed_is_marked_in_the_figures_and_step_counts_have_one_style(tmp_path):
    """One seed per exp: the aggregate figure's rows say so and draw no interval; P(A > B)'s axis ends at 1;
    a table's step counts are written one way even where one env's would round and another's would not."""
    runs = tmp_path / "runs"
    write_run(runs, "Hopper-v4", "a", 1, np.arange(20.0), step=1000, sps_to=20000)  # ran 20,000 steps
    write_run(runs, "Hopper-v4", "b", 1, np.arange(20.0) / 2, step=1000, sps_to=20000)
    write_run(runs, "Walker2d-v4", "a", 1, np.arange(18.0), step=1024, sps_to=18432)  # ran 18,432 steps
    write_run(runs, "Walker2d-v4", "b", 1, np.arange(18.0) / 2, step=1024, sps_to=18432)
    write_refs(tmp_path / "refs.csv", REFS)
    captured = {}
    with pytest.MonkeyPatch.context() as mp:
        real_aggregate, real_improvement = report.plot_aggregate, report.plot_improvement

        def aggregate(points, cis, labels):
            captured["aggregate"] = (points, cis, labels)
            return real_aggregate(points, cis, labels)

        def improvement(pair, p, ci):
            captured["improvement"] = ax = real_improvement(pair, p, ci)
            return ax

        mp.setattr(report, "plot_aggregate", aggregate)
        mp.setattr(report, "plot_improvement", improvement)
        argv = [str(runs), "--out", str(tmp_path / "out"), "--reference", str(tmp_path / "refs.csv"), "--reps", "50"]
        rc, stdout, err = run_report([*argv, "--poi-reps", "20", "--compare", "a", "b", "--last-n", "5"])
    assert rc == 0, err
    points, cis, labels = captured["aggregate"]
    assert labels == ["a (n=1, no CI)", "b (n=1, no CI)"]
    for label in labels:
        assert np.array_equal(cis[label][0], points[label]) and np.array_equal(cis[label][1], points[label])
    ax = captured["improvement"]
    assert ax.get_xlim() == (0.0, 1.0) and max(ax.get_xticks()) <= 1.0
    assert [t.get_text() for t in ax.get_yticklabels()] == ["a (n=1; no CI)"]
    md = (tmp_path / "out" / "final_scores.md").read_text()
    assert "| Hopper-v4 | a | 20,000 | 1 |" in md and "| Walker2d-v4 | a | 18,432 | 1 |" in md and "20k" not in md
    assert "Hopper-v4 (20,000 steps):" in stdout and "Walker2d-v4 (18,432 steps):" in stdout
    assert report.fmt_steps(20000) == "20k" and report.fmt_steps(20000, among=[18432]) == "20,000"
    assert report.fmt_steps(2_900_000, 3_000_000) == "2.9M-3M" and report.fmt_steps(3e6, among=[2e5]) == "3000k"


def test_rank_env_ties_share_a_rank_and_the_next_skips():
    seeds = [1, 2, 3, 4]
    scores = {
        "a": [10.0, 11.0, 12.0, 13.0],
        "b": [10.1, 11.2, 11.9, 13.1],  # differs from a by noise: p = 0.32, a tie
        "c": [5.0, 6.2, 6.9, 8.1],  # below a and b on every seed: both significantly better
        "d": [0.0, 1.3, 1.8, 3.5],  # below the other three
    }
    per_exp = {x: dict(zip(seeds, v)) for x, v in scores.items()}
    ranks, untested, tests = report.rank_env(per_exp, 0.1)
    assert ranks == {"a": 1, "b": 1, "c": 3, "d": 4}
    assert untested == set()
    # every pair once, in order, with its seeds, mean difference and scipy's p
    assert [(a, b, n) for a, b, n, _, _ in tests] == [
        ("a", "b", 4),
        ("a", "c", 4),
        ("a", "d", 4),
        ("b", "c", 4),
        ("b", "d", 4),
        ("c", "d", 4),
    ]
    a, b, _, diff, p = tests[0]
    assert diff == pytest.approx(-0.075) and p == pytest.approx(scipy.stats.ttest_rel(scores[a], scores[b]).pvalue)
    # the threshold is a flag: at p < 0.5, b's edge over a (mean 11.575 against 11.5, p = 0.32) counts
    assert scipy.stats.ttest_rel(scores["a"], scores["b"]).pvalue == pytest.approx(0.319, abs=1e-3)
    assert report.rank_env(per_exp, 0.5)[0] == {"a": 2, "b": 1, "c": 3, "d": 4}


def test_rank_env_pairs_by_seed_and_skips_pairs_without_two_shared_seeds():
    # b's scores are a's shifted down by 1 with small noise, but listed from another seed order: pairing by
    # seed number finds the difference, pairing by position would not.
    a = {1: 1.0, 2: 5.0, 3: 9.0, 4: 13.0}
    b = {4: 11.9, 3: 8.1, 2: 3.9, 1: 0.1}
    lone = {7: 100.0}  # no seed shared with the others: no test, so no difference
    ranks, untested, tests = report.rank_env({"a": a, "b": b, "lone": lone}, 0.1)
    assert ranks == {"a": 1, "b": 2, "lone": 1}
    assert untested == {frozenset(("a", "lone")), frozenset(("b", "lone"))}
    assert [(x, y, n) for x, y, n, _, _ in tests] == [("a", "b", 4)] and tests[0][3] == pytest.approx(1.0)
    # equal scores on every seed: the t-test is undefined (nan), taken as no difference
    ranks, untested, tests = report.rank_env({"a": a, "same": dict(a)}, 0.1)
    assert (ranks, untested) == ({"a": 1, "same": 1}, set())
    assert tests[0][:4] == ("a", "same", 4, 0.0) and np.isnan(tests[0][4])


def test_average_ranks_over_the_envs_each_exp_ran_on():
    ranks = {"e1": {"a": 1, "b": 1, "c": 3}, "e2": {"a": 2, "b": 1, "c": 2}, "e3": {"a": 1, "b": 3}}
    assert report.average_ranks(ranks, ["a", "b", "c", "absent"]) == pytest.approx({"a": 4 / 3, "b": 5 / 3, "c": 2.5})


def test_rank_scores_of_the_fixture_match_scipy(report_out):
    _, out, _, _, _ = report_out
    rows = {(r["env_id"], r["exp_name"]): r for r in read_csv(out / "rank_scores.csv")}
    expected = {}
    tests = {r["env_id"]: r for r in read_csv(out / "paired_t_tests.csv")}
    for env in ENVS + ["Nowhere-v0"]:
        xa = [final(env, "alpha", s) for s in SEEDS]
        xb = [final(env, "beta", s) for s in SEEDS]
        p = scipy.stats.ttest_rel(xa, xb).pvalue
        significant = p < 0.1
        assert (tests[env]["a"], tests[env]["b"], tests[env]["num_seeds"]) == ("alpha", "beta", "3")
        assert float(tests[env]["p_value"]) == pytest.approx(p)
        assert float(tests[env]["mean_a_minus_b"]) == pytest.approx(np.mean(xa) - np.mean(xb))
        expected[env] = {"alpha": 1, "beta": 2 if significant and np.mean(xa) > np.mean(xb) else 1}
        for exp in EXPS:
            assert int(rows[(env, exp)]["rank"]) == expected[env][exp]
            assert rows[(env, exp)]["num_seeds"] == "3"
    for exp in EXPS:
        assert float(rows[("average", exp)]["rank"]) == pytest.approx(np.mean([r[exp] for r in expected.values()]))
    md = (out / "rank_scores.md").read_text()
    assert "| exp | Hopper-v4 | Nowhere-v0 | Walker2d-v4 | average rank |" in md
    assert "| env | a | b | seeds | mean a - b | p |" in md
    assert f"| Hopper-v4 | alpha | beta | 3 | {float(tests['Hopper-v4']['mean_a_minus_b']):.1f} |" in md


def test_rank_scores_warn_of_missing_seeds_and_mark_untested_pairs(tmp_path):
    runs = tmp_path / "runs"
    k = np.arange(1, 11, dtype=np.float64)
    for seed in (1, 2, 3):
        write_run(runs, "CartPole-v1", "high", seed, 100.0 + k + seed * (seed - 2))
        write_run(runs, "CartPole-v1", "low", seed, 10.0 + k + seed)
    write_run(runs, "CartPole-v1", "mid", 1, 50.0 + k)  # one seed: nothing to pair it with
    write_run(runs, "Acrobot-v1", "high", 1, -100.0 + k)
    write_run(runs, "Acrobot-v1", "high", 2, -90.0 + k)
    write_run(runs, "Acrobot-v1", "low", 1, -300.0 + k)
    write_run(runs, "Acrobot-v1", "low", 2, -280.0 + k)
    out = tmp_path / "out"
    argv = [str(runs), "--out", str(out), "--last-n", "3", "--reps", "20", "--poi-reps", "20", "--rank-scores"]
    rc, stdout, err = run_report(argv + ["--exp-names", "high", "mid", "low"])
    assert rc == 0
    assert "CartPole-v1 mid: lacks seed 2 3, which other exp names have;" in err
    rows = {(r["env_id"], r["exp_name"]): r for r in read_csv(out / "rank_scores.csv")}
    # CartPole: high beats low by 88, 88 and 90 (p = 6e-5); mid is tested against neither
    assert [rows[("CartPole-v1", x)]["rank"] for x in ("high", "mid", "low")] == ["1", "1", "2"]
    assert rows[("CartPole-v1", "mid")]["untested_against"] == "high low"
    # Acrobot: two seeds, high ahead by 200 and 190 (p = 0.016)
    assert [rows[("Acrobot-v1", x)]["rank"] for x in ("high", "low")] == ["1", "2"]
    assert float(rows[("average", "low")]["rank"]) == 2.0 and float(rows[("average", "mid")]["rank"]) == 1.0
    md = (out / "rank_scores.md").read_text()
    assert "| mid | - | 1 | 1.00 |" in md
    # a pair without two shared seeds has no test row; Acrobot's pair has its p of 0.016
    tests = read_csv(out / "paired_t_tests.csv")
    assert [(r["env_id"], r["a"], r["b"]) for r in tests] == [
        ("Acrobot-v1", "high", "low"),
        ("CartPole-v1", "high", "low"),
    ]
    assert float(tests[0]["p_value"]) == pytest.approx(scipy.stats.ttest_rel([-91.0, -81.0], [-291.0, -271.0]).pvalue)
    assert "CartPole-v1: high and mid share fewer than 2 seeds; not tested, taken as no difference." in md
    assert "average rank (paired t-test, p < 0.1, over 2 envs): high 1.00, mid 1.00, low 2.00" in stdout
    # the flag's bad value is one line
    rc, _, err = run_report(argv + ["--overwrite", "--rank-p", "1.5"])
    assert rc == 2 and err.strip().count("\n") == 0 and "--rank-p must be between 0 and 1" in err


@pytest.mark.slow
def test_a_namespaced_env_id_is_reported_as_the_run_typed_it_and_env_ids_take_either_form(tmp_path):
    """The scripts write MinAtar/Breakout-v1's run folder as MinAtar_Breakout-v1__...; the tables name the env
    as the run's hyperparameters text records it, an id with "_" of its own stays as it is, a folder without the
    text (older runs) keeps its name's form, and --env-ids takes an id as typed or in its folder's form."""
    runs = tmp_path / "runs"
    write_run(
        runs, "MinAtar_Breakout-v1", "alpha", 1, returns_of("Hopper-v4", "alpha", 1), typed_env_id="MinAtar/Breakout-v1"
    )
    write_run(
        runs, "MinAtar_Breakout-v1", "alpha", 2, returns_of("Hopper-v4", "alpha", 2), typed_env_id="MinAtar/Breakout-v1"
    )
    write_run(runs, "Toy_Env-v0", "alpha", 1, returns_of("Hopper-v4", "alpha", 1), typed_env_id="Toy_Env-v0")
    write_run(runs, "MinAtar_Asterix-v1", "alpha", 1, returns_of("Hopper-v4", "alpha", 1))
    write_run(runs, "Hopper-v4", "alpha", 1, returns_of("Hopper-v4", "alpha", 1))
    common = ["--reps", str(REPS), "--poi-reps", str(POI_REPS)]
    rc, _, err = run_report([str(runs), "--out", str(tmp_path / "all"), *common])
    assert rc == 0, err
    rows = read_csv(tmp_path / "all" / "final_scores.csv")
    assert sorted(r["env_id"] for r in rows) == ["Hopper-v4", "MinAtar/Breakout-v1", "MinAtar_Asterix-v1", "Toy_Env-v0"]
    assert next(r for r in rows if r["env_id"] == "MinAtar/Breakout-v1")["num_seeds"] == "2"  # one env, not two
    assert (tmp_path / "all" / "curves_MinAtar_Breakout-v1.png").is_file()
    for typed in ("MinAtar/Breakout-v1", "MinAtar_Breakout-v1"):
        out = tmp_path / typed.replace("/", "-")
        rc, _, err = run_report([str(runs), "--out", str(out), "--env-ids", typed, *common])
        assert rc == 0, err
        assert [r["env_id"] for r in read_csv(out / "final_scores_per_seed.csv")] == ["MinAtar/Breakout-v1"] * 2
    rc, _, err = run_report([str(runs), "--out", str(tmp_path / "x"), "--env-ids", "MinAtar/Pong-v1", "Hopper-v4"])
    assert rc == 0 and "--env-ids: no runs of MinAtar/Pong-v1" in err
