"""Learning curves, final-score tables and aggregate metrics from tensorboard run folders.

Usage:
    python benchmark/report.py runs/ --out report/
    python benchmark/report.py runs/ other_runs/ --out report/ --last-n 20 --compare vsop vsop_no_relu

Each path is a run folder or a folder holding run folders (searched
recursively).  A run folder is named `{env_id}__{exp_name}__{seed}__{time}`
and holds the tensorboard event files of one training run; its
`charts/episodic_return` scalars (one point per finished episode, at its
global step) are what this tool reads.  Folders that are malformed (a name
that does not parse, unreadable or empty event files, no episodic returns)
are skipped with a warning naming them, and so are runs that run.py's ledger
records as failed.  When the same env, exp name and seed appear more than
once, the newest run is used.

Written to `--out` (an existing file there is only replaced with `--overwrite`):
  curves_{env}.png   per env, the mean episodic return over seeds with a 95%
  curves.csv         bootstrap CI, each seed's returns linearly interpolated
                     onto a common grid of global steps (`--num-points`) that
                     spans the steps every run of that env covers;
  final_scores.md    per env and exp name, the final score: the mean return of
  final_scores.csv   the last `--last-n` episodes of each seed, then the mean
                     over seeds and its 95% bootstrap CI;
  aggregate.md       median, IQM, mean and optimality gap across envs of the
  aggregate.csv      normalised final scores, (score - random) / (reference -
  aggregate.png      random) with the numbers of `--reference`, with 95%
                     stratified-bootstrap CIs (rliable); envs without reference
                     scores are left out with a warning;
  probability_of_improvement.png, .csv
                     with `--compare A B`: P(A > B), the chance that a run of
                     A beats a run of B on an env, averaged over the envs both
                     have (also in aggregate.md).

All bootstrap CIs come from `rliable.library.get_interval_estimates`
(percentile method, `--reps` resamples, seeded by `--seed`).
"""

from __future__ import annotations

import csv
import os
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import (
    LEDGER_NAME,
    LOG_DIR_NAME,
    RETURN_TAG,
    ArgumentParser,
    RunName,
    UsageError,
    exit_on_usage_error,
    has_event_files,
    load_scalars,
    parse_run_name,
    read_ledger,
    refuse_overwrite,
    safe_filename,
    warn,
)

DEFAULT_REFERENCE = Path(__file__).resolve().parent / "reference_scores.csv"
METRIC_NAMES = ["Median", "IQM", "Mean", "Optimality Gap"]


@dataclass
class RunData:
    name: RunName
    path: Path
    steps: np.ndarray  # global step of each finished episode, ascending
    returns: np.ndarray  # its episodic return


# ----------------------------------------------------------------------------- loading


def _failed_run_dirs(folder: Path) -> dict[Path, int]:
    """Run folders that run.py's ledger in `folder` (if any) records as failed, with their exit code."""
    failed = {}
    for record in read_ledger(folder / LEDGER_NAME).values():
        if record.get("run_dir") and record.get("returncode") != 0:
            failed[Path(record["run_dir"]).resolve()] = record["returncode"]
    return failed


def load_run(path: Path, name: RunName, tag: str) -> RunData | None:
    try:
        points = load_scalars(path, (tag,))[tag]
    except Exception as e:  # a truncated or foreign file; tensorboard raises many kinds
        warn(f"skipping {path}: cannot read its event files ({type(e).__name__}: {e})")
        return None
    if not points:
        warn(f"skipping {path}: no {tag} points in its event files")
        return None
    steps = np.array([p[0] for p in points], dtype=np.float64)
    values = np.array([p[2] for p in points], dtype=np.float64)
    if not np.all(np.isfinite(values)):
        warn(f"{path}: dropping {int(np.sum(~np.isfinite(values)))} non-finite returns")
        keep = np.isfinite(values)
        steps, values = steps[keep], values[keep]
        if len(values) == 0:
            return None
    return RunData(name, path, steps, values)


def discover(paths: list[Path], tag: str = RETURN_TAG) -> list[RunData]:
    runs: list[RunData] = []
    seen: set[Path] = set()
    for root in paths:
        if not root.exists():
            raise UsageError(f"run folder not found: {root}")
        for dirpath, dirnames, _ in os.walk(root):
            folder = Path(dirpath).resolve()
            if folder in seen:
                continue
            seen.add(folder)
            failed = _failed_run_dirs(folder)
            dirnames[:] = sorted(d for d in dirnames if d != LOG_DIR_NAME)
            for d in list(dirnames):
                sub = (folder / d).resolve()
                if sub in failed:
                    warn(f"skipping {sub}: run.py's ledger says this run failed (exit {failed[sub]})")
                    dirnames.remove(d)
                    seen.add(sub)
            if not has_event_files(folder):
                if parse_run_name(folder.name) is not None:
                    warn(f"skipping {folder}: empty run folder (no tensorboard event files)")
                    dirnames[:] = []
                continue
            dirnames[:] = []  # a run folder's subfolders are its own business (videos, checkpoints)
            name = parse_run_name(folder.name)
            if name is None:
                warn(f"skipping {folder}: its name is not {{env_id}}__{{exp_name}}__{{seed}}__{{time}}")
                continue
            run = load_run(folder, name, tag)
            if run is not None:
                runs.append(run)
    return runs


def deduplicate(runs: list[RunData]) -> list[RunData]:
    newest: dict[tuple[str, str, int], RunData] = {}
    for run in sorted(runs, key=lambda r: r.name.time):
        key = (run.name.env_id, run.name.exp_name, run.name.seed)
        if key in newest:
            warn(f"{key[0]} {key[1]} seed {key[2]}: using {run.path.name}, ignoring older {newest[key].path.name}")
        newest[key] = run
    return list(newest.values())


def group(runs: list[RunData]) -> dict[str, dict[str, list[RunData]]]:
    """{env_id: {exp_name: [runs sorted by seed]}}."""
    out: dict[str, dict[str, list[RunData]]] = defaultdict(lambda: defaultdict(list))
    for run in runs:
        out[run.name.env_id][run.name.exp_name].append(run)
    for by_exp in out.values():
        for lst in by_exp.values():
            lst.sort(key=lambda r: r.name.seed)
    return {env: dict(by_exp) for env, by_exp in sorted(out.items())}


def read_reference(path: Path) -> dict[str, tuple[float, float]]:
    """{env_id: (random_score, reference_score)}; rows without both numbers are left out."""
    refs = {}
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        missing = {"env_id", "random_score", "reference_score"} - set(reader.fieldnames or [])
        if missing:
            raise UsageError(f"{path} lacks the column(s) {', '.join(sorted(missing))}")
        for row in reader:
            try:
                lo, hi = float(row["random_score"]), float(row["reference_score"])
            except (TypeError, ValueError):
                continue
            if hi != lo:
                refs[row["env_id"].strip()] = (lo, hi)
    return refs


# ----------------------------------------------------------------------------- statistics


def interval(scores: np.ndarray, func, reps: int, seed: int):
    """Point estimate and 95% CI of func(scores) by rliable's stratified bootstrap."""
    from rliable import library as rly

    np.random.seed(seed)  # rliable resamples with numpy's global generator
    point, ci = rly.get_interval_estimates({"x": scores}, func, reps=reps)
    return point["x"], ci["x"]


def episode_curve(run: RunData) -> tuple[np.ndarray, np.ndarray]:
    """Episodes that ended on the same global step (vector envs) are averaged, so steps are strictly increasing."""
    steps, inverse = np.unique(run.steps, return_inverse=True)
    sums = np.bincount(inverse, weights=run.returns)
    counts = np.bincount(inverse)
    return steps, sums / counts


def step_grid(runs: list[RunData], num_points: int) -> np.ndarray:
    first = max(r.steps[0] for r in runs)
    last = min(r.steps[-1] for r in runs)
    if last <= first:
        return np.array([last])
    return np.linspace(first, last, num_points)


def final_score(run: RunData, last_n: int) -> float:
    # run.steps is sorted, so the tail is the last episodes in training order.
    return float(np.mean(run.returns[-last_n:]))


def aggregate_metrics(scores: np.ndarray) -> np.ndarray:
    from rliable import metrics

    return np.array(
        [
            metrics.aggregate_median(scores),
            metrics.aggregate_iqm(scores),
            metrics.aggregate_mean(scores),
            metrics.aggregate_optimality_gap(scores),
        ]
    )


def score_matrix(per_env: dict[str, np.ndarray], envs: list[str], who: str) -> np.ndarray:
    """(num_seeds x num_envs) matrix; envs with more seeds than the fewest are cut to the first ones."""
    n = min(len(per_env[e]) for e in envs)
    if any(len(per_env[e]) != n for e in envs):
        counts = ", ".join(f"{e}: {len(per_env[e])}" for e in envs)
        warn(f"{who}: seed counts differ across envs ({counts}); using the first {n} seeds of each")
    return np.stack([per_env[e][:n] for e in envs], axis=1)


# ----------------------------------------------------------------------------- output


def fmt_ci(point: float, lo: float, hi: float, digits: int) -> str:
    return f"{point:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def plot_curves(path: Path, env_id: str, curves: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, int]]) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for exp, (grid, mean, ci, n) in curves.items():
        (line,) = ax.plot(grid, mean, label=f"{exp} (n={n})", marker="o" if len(grid) == 1 else None)
        ax.fill_between(grid, ci[0], ci[1], color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_title(env_id)
    ax.set_xlabel("global step")
    ax.set_ylabel("episodic return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)


def md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- main


def parse_args(argv: list[str]):
    p = ArgumentParser(prog="report.py", description=__doc__)
    p.add_argument("paths", nargs="+", type=Path, help="run folders, or folders holding them")
    p.add_argument("--out", type=Path, required=True, help="folder for the figures and tables")
    p.add_argument("--last-n", type=int, default=20, help="episodes per seed in the final score")
    p.add_argument("--num-points", type=int, default=100, help="points of the learning-curve step grid")
    p.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE, help="CSV of random and reference scores")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"), help="probability that exp A improves on exp B")
    p.add_argument("--exp-names", nargs="+", help="only these exp names, in this order")
    p.add_argument("--env-ids", nargs="+", help="only these env ids")
    p.add_argument("--reps", type=int, default=10000, help="bootstrap resamples for the CIs")
    p.add_argument("--poi-reps", type=int, default=2000, help="bootstrap resamples for the probability of improvement")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    p.add_argument("--overwrite", action="store_true", help="replace existing files in --out")
    args = p.parse_args(argv)
    for flag in ("last_n", "num_points", "reps", "poi_reps"):
        if getattr(args, flag) < 1:
            raise UsageError(f"--{flag.replace('_', '-')} must be at least 1")
    if not args.reference.is_file():
        raise UsageError(f"reference score file not found: {args.reference}")
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out is a file: {args.out}")
    return args


def select(data: dict[str, dict[str, list[RunData]]], args) -> tuple[dict[str, dict[str, list[RunData]]], list[str]]:
    """Apply --env-ids and --exp-names; returns the data and the exp names in table order."""
    if args.env_ids:
        for e in args.env_ids:
            if e not in data:
                warn(f"--env-ids: no runs of {e}")
        data = {e: data[e] for e in args.env_ids if e in data}
    exps = sorted({exp for by_exp in data.values() for exp in by_exp})
    if args.exp_names:
        for x in args.exp_names:
            if x not in exps:
                warn(f"--exp-names: no runs of {x}")
        exps = [x for x in dict.fromkeys(args.exp_names) if x in exps]
    data = {env: {x: by_exp[x] for x in exps if x in by_exp} for env, by_exp in data.items()}
    return {env: by_exp for env, by_exp in data.items() if by_exp}, exps


def write_curves(out: Path, data: dict[str, dict[str, list[RunData]]], args) -> None:
    rows = []
    for env, by_exp in data.items():
        all_runs = [r for runs in by_exp.values() for r in runs]
        grid = step_grid(all_runs, args.num_points)
        longest = max(r.steps[-1] for r in all_runs)
        if grid[-1] < 0.9 * longest:
            warn(f"{env}: curves stop at step {grid[-1]:.0f}, where the shortest run ends (the longest: {longest:.0f})")
        curves = {}
        for exp, runs in by_exp.items():
            ys = np.stack([np.interp(grid, *episode_curve(r)) for r in runs])  # (seeds, points)
            mean, ci = interval(ys[:, None, :], lambda s: np.mean(s, axis=0)[0], args.reps, args.seed)
            curves[exp] = (grid, mean, ci, len(runs))
            rows += [[env, exp, len(runs), *map(_num, point)] for point in zip(grid, mean, ci[0], ci[1])]
        plot_curves(out / f"curves_{safe_filename(env)}.png", env, curves)
    write_csv(out / "curves.csv", ["env_id", "exp_name", "num_seeds", "step", "mean", "ci_low", "ci_high"], rows)


def write_final_scores(out: Path, data, exps: list[str], args) -> dict[str, dict[str, np.ndarray]]:
    """Writes the tables; returns {exp: {env: per-seed final scores}}."""
    from rliable import metrics

    finals: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
    rows, md_rows = [], []
    for env, by_exp in data.items():
        md_row = [env]
        for exp in exps:
            runs = by_exp.get(exp)
            if not runs:
                md_row.append("–")
                continue
            scores = np.array([final_score(r, args.last_n) for r in runs])
            finals[exp][env] = scores
            point, ci = interval(scores[:, None], lambda s: np.array([metrics.aggregate_mean(s)]), args.reps, args.seed)
            seeds = " ".join(str(r.name.seed) for r in runs)
            rows.append([env, exp, len(runs), seeds, _num(point[0]), _num(ci[0, 0]), _num(ci[1, 0])])
            md_row.append(fmt_ci(point[0], ci[0, 0], ci[1, 0], 1) + f" (n={len(runs)})")
        md_rows.append(md_row)
    write_csv(out / "final_scores.csv", ["env_id", "exp_name", "num_seeds", "seeds", "mean", "ci_low", "ci_high"], rows)
    (out / "final_scores.md").write_text(
        f"# Final scores\n\nMean episodic return of the last {args.last_n} episodes of each seed; mean over seeds"
        f" with a 95% bootstrap CI in brackets, n = number of seeds.\n\n" + md_table(["env"] + exps, md_rows)
    )
    return finals


def write_aggregate(out: Path, envs: list[str], exps: list[str], finals, args) -> str:
    """Aggregate metrics over the envs with reference scores; returns the markdown."""
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    refs = read_reference(args.reference)
    agg_envs = []
    for env in envs:
        if env not in refs:
            warn(f"{env}: no random/reference score in {args.reference}; left out of the aggregate")
            continue
        lacking = [x for x in exps if env not in finals[x]]
        if lacking:
            warn(
                f"{env}: no runs of {', '.join(lacking)}; left out of the aggregate, which needs the same envs for all"
            )
            continue
        agg_envs.append(env)
    header = ["exp_name", "num_seeds"]
    header += [f"{m.lower().replace(' ', '_')}{s}" for m in METRIC_NAMES for s in ("", "_ci_low", "_ci_high")]
    if not agg_envs:
        warn("no env has reference scores and runs of every exp name: no aggregate metrics")
        write_csv(out / "aggregate.csv", header, [])
        return "# Aggregate metrics\n\nNo env had reference scores and runs of every exp name.\n"

    rows, md_rows, points, cis = [], [], {}, {}
    for exp in exps:
        normalised = {e: (finals[exp][e] - refs[e][0]) / (refs[e][1] - refs[e][0]) for e in agg_envs}
        matrix = score_matrix(normalised, agg_envs, exp)
        points[exp], cis[exp] = p, ci = interval(matrix, aggregate_metrics, args.reps, args.seed)
        rows.append(
            [exp, matrix.shape[0]] + [_num(v) for i in range(len(METRIC_NAMES)) for v in (p[i], ci[0, i], ci[1, i])]
        )
        md_rows.append(
            [exp, str(matrix.shape[0])] + [fmt_ci(p[i], ci[0, i], ci[1, i], 3) for i in range(len(METRIC_NAMES))]
        )
    write_csv(out / "aggregate.csv", header, rows)

    # rliable sizes rows for many algorithms; keep a few readable and the x label clear of the ticks.
    height = max(0.37 * len(exps), 1.6)
    fig, _ = plot_utils.plot_interval_estimates(
        points,
        cis,
        METRIC_NAMES,
        algorithms=exps,
        xlabel="Normalized score",
        row_height=height / len(exps),
        xlabel_y_coordinate=-0.45 / height,
    )
    fig.savefig(out / "aggregate.png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return (
        "# Aggregate metrics\n\n"
        f"Final scores normalised per env as (score - random) / (reference - random) with {args.reference.name};"
        f" 95% stratified-bootstrap CIs (rliable, {args.reps} resamples) in brackets.\n\n"
        f"Envs ({len(agg_envs)}): {', '.join(agg_envs)}\n\n" + md_table(["exp", "seeds"] + METRIC_NAMES, md_rows)
    )


def write_improvement(out: Path, a: str, b: str, shared: list[str], finals, args) -> str:
    """P(a > b) with its CI; returns the markdown."""
    import matplotlib.pyplot as plt
    from rliable import library as rly
    from rliable import metrics, plot_utils

    # P(A > B) compares runs within each env, so it needs no normalisation and uses every shared env.
    xa, xb = score_matrix(finals[a], shared, a), score_matrix(finals[b], shared, b)
    np.random.seed(args.seed)  # rliable resamples with numpy's global generator
    pair = f"{a},{b}"
    point, ci = rly.get_interval_estimates(
        {pair: [xa, xb]}, lambda x, y: np.array([metrics.probability_of_improvement(x, y)]), reps=args.poi_reps
    )
    p, lo, hi = float(point[pair][0]), float(ci[pair][0, 0]), float(ci[pair][1, 0])
    write_csv(
        out / "probability_of_improvement.csv",
        ["a", "b", "probability", "ci_low", "ci_high", "envs"],
        [[a, b, _num(p), _num(lo), _num(hi), " ".join(shared)]],
    )
    ax = plot_utils.plot_probability_of_improvement({pair: np.array([p])}, {pair: np.array([lo, hi])})
    ax.figure.savefig(out / "probability_of_improvement.png", dpi=120, bbox_inches="tight")
    plt.close(ax.figure)
    print(f"P({a} > {b}) = {fmt_ci(p, lo, hi, 3)}")
    return (
        f"\n## Probability of improvement\n\nP({a} > {b}) = {fmt_ci(p, lo, hi, 3)} over {len(shared)} envs"
        f" ({', '.join(shared)}), 95% stratified-bootstrap CI ({args.poi_reps} resamples).\n"
    )


def _num(x) -> str:
    return repr(float(x))  # full precision in the CSVs


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import matplotlib

    matplotlib.use("Agg")

    data, exps = select(group(deduplicate(discover(args.paths))), args)
    if not data:
        raise UsageError("no runs with episodic returns found under " + ", ".join(map(str, args.paths)))
    envs = list(data)
    shared: list[str] = []
    if args.compare:
        a, b = args.compare
        for name in (a, b):
            if name not in exps:
                raise UsageError(f"--compare: no runs of exp name {name!r} (found: {', '.join(exps)})")
        shared = [e for e in envs if a in data[e] and b in data[e]]
        if not shared:
            raise UsageError(f"--compare: {a} and {b} share no env")
    num_runs = sum(len(runs) for by_exp in data.values() for runs in by_exp.values())
    print(f"found {num_runs} runs: {len(envs)} envs, exp names {', '.join(exps)}")

    out: Path = args.out
    names = ["curves.csv", "final_scores.md", "final_scores.csv", "aggregate.md", "aggregate.csv", "aggregate.png"]
    if args.compare:
        names += ["probability_of_improvement.png", "probability_of_improvement.csv"]
    if not args.overwrite:
        refuse_overwrite([out / f"curves_{safe_filename(env)}.png" for env in envs] + [out / n for n in names])
    out.mkdir(parents=True, exist_ok=True)

    write_curves(out, data, args)
    finals = write_final_scores(out, data, exps, args)
    md = write_aggregate(out, envs, exps, finals, args)
    if args.compare:
        md += write_improvement(out, *args.compare, shared, finals, args)
    (out / "aggregate.md").write_text(md)
    print(f"wrote {len(envs)} learning-curve figures and the tables to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
