"""Learning curves, final-score tables and aggregate metrics from tensorboard run folders or their exports.

Usage:
    python benchmark/report.py grids/short/runs --out grids/short/report
    python benchmark/report.py grids/a/runs grids/b/runs --out report/ab --last-n 20 \\
        --compare vsop vsop_no_relu --exp-names vsop vsop_no_relu --smooth 10

Each path is a run folder or a folder holding run folders (searched
recursively); give it a grid's own folder (run.py's `--cwd`), not a runs/
that collects ad-hoc runs too.  A run folder is named
`{env_id}__{exp_name}__{seed}__{time}` and holds the tensorboard event files
of one training run, read as one (a resumed run's files together, with what
its purge step hides left out); its `charts/episodic_return` scalars (one
point per finished episode, at its global step; `--return-tag` picks another,
e.g. `test/episodic_return`, the test levels of the ProcGen scripts, so that
train and test returns are two reports) are what this tool reads, and
the last step it logged any scalar at (evaluations aside) is how long it ran.
The tables name an env as the run typed it (`MinAtar/Breakout-v1`, from the
hyperparameters text the scripts log; the folder's name writes it
`MinAtar_Breakout-v1`).
Runs exported by export.py (`{run folder}.csv.gz`: its episodes and metadata)
are read wherever they are found among the paths, or given as files, and give
the same tables and figures as their run folders; committed results are such a
folder.  Folders that are malformed (a name that does not parse, unreadable or empty
event files, no episodic returns) are skipped with a warning naming them, and
so are runs that run.py's ledger says failed, were stopped early or have not
ended.  When the same env, exp name and seed appear more than once, the newest
run is used.

Written to `--out` (an existing file there is only replaced with `--overwrite`):
  curves_{env}.png   per env, the mean episodic return over seeds with a 95%
  curves.csv         bootstrap CI (`--curve-ci 0.68` for the 68% of the paper's
                     appendix figures), each seed's returns (with `--smooth K`, their
                     trailing mean over K episodes) linearly interpolated onto a
                     common grid of global steps (`--num-points`) that spans the
                     steps every run of that env covers; the title gives the
                     steps and the number of seeds;
  final_scores.md    per env and exp name: the steps the seeds ran, the number
  final_scores.csv   of seeds, the final score (the mean return of the last
                     `--last-n` episodes of each seed) and the AUC (area under
                     the curve, a sample-efficiency score: the mean return over
                     the steps that every run of the env covers), each as the
                     mean over seeds with its 95% bootstrap CI;
  final_scores_per_seed.md, .csv
                     the same per seed, with its run folder;
  aggregate.md       median, IQM, mean and optimality gap across envs of the
  aggregate.csv      normalised final scores, (score - random) / (reference -
  aggregate.png      random) with the numbers of `--reference`, with 95%
                     stratified-bootstrap CIs (rliable; the figure's rows give
                     their seeds, `n=1, no CI` drawing no interval); envs
                     without reference scores are left out with a warning;
  probability_of_improvement.png, .csv
                     with `--compare A B`: P(A > B), the chance that a run of
                     A beats a run of B on an env, averaged over the envs both
                     have (also in aggregate.md);
  rank_scores.md     with `--rank-scores`: the rank scores of the paper's
  rank_scores.csv    Table 9.  Per env, each pair of exp names is compared by a
  paired_t_tests.csv paired t-test (scipy.stats.ttest_rel, two-sided) on the
                     final scores of the seeds both have, paired by seed number;
                     p < `--rank-p` (default 0.1) is a difference.  An exp name's
                     rank is 1 + the number of exp names significantly better
                     than it: ties share a rank and the next rank skips (two tied
                     at 1, then 3), the paper's "the proceeding score will be the
                     last rank plus the number of additional methods" (the
                     authors' notebooks hold the scores, not this ranking).  A pair
                     with fewer than 2 seeds in common is not tested (no
                     difference), and the table says so.  Then each exp name's
                     average rank over the envs it ran on, and every pair's
                     test: seeds, mean difference and p-value (the p-values the
                     paper's Figures 11-13 give in brackets).
A short summary (per env the final score and AUC of each exp name, the IQM,
P(A > B), the average ranks) goes to stdout.  What makes numbers less than they look is warned
about on stderr and marked in the tables: a seed with fewer than `--last-n`
episodes (its final score is the mean of all it has), a single seed (no CI:
resampling one seed gives it back), runs of one env with different lengths.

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
    EXPORT_SUFFIX,
    LEDGER_NAME,
    LOG_DIR_NAME,
    RETURN_TAG,
    ArgumentParser,
    RunName,
    UsageError,
    exit_on_usage_error,
    has_event_files,
    ledger_records,
    parse_run_name,
    read_env_id,
    read_export,
    read_scalars,
    record_run_dir,
    refuse_overwrite,
    safe_filename,
    warn,
)

DEFAULT_REFERENCE = Path(__file__).resolve().parent / "reference_scores.csv"
FEW_SEEDS = 5  # --compare warns below this many seeds per env
METRIC_NAMES = ["Median", "IQM", "Mean", "Optimality Gap"]


@dataclass
class RunData:
    name: RunName
    path: Path
    steps: np.ndarray  # global step of each finished episode, ascending
    returns: np.ndarray  # its episodic return
    last_step: int = 0  # the last global step the run logged a scalar at: how long it ran
    env_id: str = ""  # as the run typed it (MinAtar/Breakout-v1); its folder's name has "_" for "/"


# ----------------------------------------------------------------------------- loading


def _ledger_verdicts(folder: Path) -> dict[Path, str]:
    """Run folders that run.py's ledger in `folder` (if any) says are not finished, each with the reason.

    A folder's verdict is its last record's: an interrupted run that was continued and finished is fine.
    """
    last: dict[Path, dict] = {}
    for record in ledger_records(folder / LEDGER_NAME):
        run_dir = record_run_dir(record, folder)
        if run_dir is not None:
            last[run_dir.resolve()] = record
    verdicts = {}
    for run_dir, record in last.items():
        status, rc = record.get("status"), record.get("returncode")
        if status == "failed":
            verdicts[run_dir] = f"run.py's ledger says this run failed (exit {rc})"
        elif status == "interrupted":
            verdicts[run_dir] = (
                f"run.py's ledger says this run was stopped early (exit {rc}) and has not finished;"
                " start its grid again to continue it"
            )
        elif status != "finished":
            verdicts[run_dir] = "run.py's ledger says this run has not finished (it is running, or run.py was killed)"
    return verdicts


def load_run(path: Path, name: RunName, tag: str) -> RunData | None:
    try:
        scalars, last_step = read_scalars(path, (tag,))
    except Exception as e:  # a truncated or foreign file; tensorboard raises many kinds
        warn(f"skipping {path}: cannot read its event files ({type(e).__name__}: {e})")
        return None
    points = scalars[tag]
    if not points:
        warn(f"skipping {path}: no {tag} points in its event files")
        return None
    steps = np.array([p[0] for p in points], dtype=np.float64)
    values = np.array([p[2] for p in points], dtype=np.float64)
    # an "_" in the folder's env id may stand for a "/"; the run's own record of it says
    env_id = (read_env_id(path) if "_" in name.env_id else None) or name.env_id
    return _finite(RunData(name, path, steps, values, last_step, env_id))


def load_export(path: Path, tag: str) -> RunData | None:
    """A run exported by export.py: its episodes of the tag's kind (`charts/episodic_return`: charts), in the
    order written, with the float32 values tensorboard stored, as load_run gives them from the run folder."""
    try:
        meta, rows = read_export(path)
        name = parse_run_name(meta["run_folder"])
        last_step = int(meta["steps_run"])
    except (OSError, EOFError, UnicodeDecodeError, ValueError, KeyError, TypeError) as e:
        warn(f"skipping {path}: not a readable export ({type(e).__name__}: {e})")
        return None
    if name is None:
        warn(f"skipping {path}: its run folder's name {meta['run_folder']!r} does not parse")
        return None
    kind, _, what = tag.partition("/")
    if what != "episodic_return":
        warn(f"skipping {path}: exports hold episodic returns only, not {tag}")
        return None
    try:
        mine = [row for row in rows if row[0] == kind]
        steps = np.array([int(row[1]) for row in mine], dtype=np.float64)
        values = np.array([row[2] for row in mine], dtype=np.float32).astype(np.float64)
    except (IndexError, ValueError) as e:
        warn(f"skipping {path}: a malformed row ({type(e).__name__}: {e})")
        return None
    if len(values) == 0:
        warn(f"skipping {path}: no {tag} points in it")
        return None
    env_id = meta.get("env_id") if isinstance(meta.get("env_id"), str) else name.env_id
    return _finite(RunData(name, path, steps, values, last_step, env_id))


def _finite(run: RunData) -> RunData | None:
    keep = np.isfinite(run.returns)
    if not np.all(keep):
        warn(f"{run.path}: dropping {int(np.sum(~keep))} non-finite returns")
        run.steps, run.returns = run.steps[keep], run.returns[keep]
        if len(run.returns) == 0:
            return None
    return run


def discover(paths: list[Path], tag: str = RETURN_TAG) -> list[RunData]:
    runs: list[RunData] = []
    seen: set[Path] = set()
    for root in paths:
        if not root.exists():
            raise UsageError(f"run folder not found: {root}")
        if root.is_file() and root.name.endswith(EXPORT_SUFFIX):
            runs += [run] if (run := load_export(root, tag)) is not None else []
            continue
        for dirpath, dirnames, filenames in os.walk(root):
            folder = Path(dirpath).resolve()
            if folder in seen:
                continue
            seen.add(folder)
            verdicts = _ledger_verdicts(folder)
            dirnames[:] = sorted(d for d in dirnames if d != LOG_DIR_NAME)
            for d in list(dirnames):
                sub = (folder / d).resolve()
                if sub in verdicts:
                    warn(f"skipping {sub}: {verdicts[sub]}")
                    dirnames.remove(d)
                    seen.add(sub)
            for filename in sorted(f for f in filenames if f.endswith(EXPORT_SUFFIX)):
                run = load_export(folder / filename, tag)
                if run is not None:
                    runs.append(run)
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
        key = (run.env_id, run.name.exp_name, run.name.seed)
        if key in newest:
            warn(f"{key[0]} {key[1]} seed {key[2]}: using {run.name.folder}, ignoring older {newest[key].name.folder}")
        newest[key] = run
    return list(newest.values())


def group(runs: list[RunData]) -> dict[str, dict[str, list[RunData]]]:
    """{env_id: {exp_name: [runs sorted by seed]}}."""
    out: dict[str, dict[str, list[RunData]]] = defaultdict(lambda: defaultdict(list))
    for run in runs:
        out[run.env_id][run.name.exp_name].append(run)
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


def interval(scores: np.ndarray, func, reps: int, seed: int, size: float = 0.95):
    """Point estimate and CI (95% unless size says otherwise) of func(scores) by rliable's stratified bootstrap."""
    from rliable import library as rly

    np.random.seed(seed)  # rliable resamples with numpy's global generator
    point, ci = rly.get_interval_estimates({"x": scores}, func, reps=reps, confidence_interval_size=size)
    return point["x"], ci["x"]


def mean_over_seeds(scores: np.ndarray, reps: int, seed: int) -> tuple[float, tuple[float, float] | None]:
    """The mean of per-seed scores and its 95% bootstrap CI; no CI from a single seed."""
    from rliable import metrics

    if len(scores) < 2:
        return float(np.mean(scores)), None
    point, ci = interval(scores[:, None], lambda s: np.array([metrics.aggregate_mean(s)]), reps, seed)
    return float(point[0]), (float(ci[0, 0]), float(ci[1, 0]))


def episode_curve(run: RunData) -> tuple[np.ndarray, np.ndarray]:
    """Episodes that ended on the same global step (vector envs) are averaged, so steps are strictly increasing."""
    steps, inverse = np.unique(run.steps, return_inverse=True)
    sums = np.bincount(inverse, weights=run.returns)
    counts = np.bincount(inverse)
    return steps, sums / counts


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last `window` points (fewer at the start); window 1 leaves the values as they are."""
    if window <= 1:
        return values
    sums = np.cumsum(np.concatenate([[0.0], values]))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(idx - window, 0)
    return (sums[idx] - sums[lo]) / (idx - lo)


def common_range(runs: list[RunData]) -> tuple[float, float]:
    """The steps every run covers: from the latest first episode to the earliest last episode."""
    first = max(r.steps[0] for r in runs)
    last = min(r.steps[-1] for r in runs)
    return first, max(first, last)


def step_grid(runs: list[RunData], num_points: int) -> np.ndarray:
    first, last = common_range(runs)
    if last <= first:
        return np.array([last])
    return np.linspace(first, last, num_points)


def final_score(run: RunData, last_n: int) -> float:
    # run.steps is sorted, so the tail is the last episodes in training order.
    return float(np.mean(run.returns[-last_n:]))


def area_under_curve(run: RunData, lo: float, hi: float) -> float:
    """The mean return over steps [lo, hi]: the area under the run's (linearly interpolated) curve over its width."""
    xs, ys = episode_curve(run)
    if hi <= lo:
        return float(np.interp(lo, xs, ys))
    knots = np.concatenate([[lo], xs[(xs > lo) & (xs < hi)], [hi]])  # exact for a piecewise linear curve
    return float(np.trapezoid(np.interp(knots, xs, ys), knots) / (hi - lo))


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


@dataclass
class Scores:
    """One env and exp name: per-seed and summarised final scores and AUCs."""

    runs: list[RunData]
    finals: np.ndarray
    aucs: np.ndarray
    final: tuple[float, tuple[float, float] | None]
    auc: tuple[float, tuple[float, float] | None]
    short: list[RunData]  # seeds with fewer than --last-n episodes

    @property
    def steps(self) -> tuple[int, int]:
        return min(r.last_step for r in self.runs), max(r.last_step for r in self.runs)


# ----------------------------------------------------------------------------- output


def fmt_ci(point: float, lo: float, hi: float, digits: int) -> str:
    return f"{point:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def fmt_estimate(point: float, ci: tuple[float, float] | None, digits: int, no_ci: str = "1 seed, no CI") -> str:
    return fmt_ci(point, *ci, digits) if ci is not None else f"{point:.{digits}f} ({no_ci})"


def fmt_steps(lo: float, hi: float | None = None, among=()) -> str:
    """3000000 -> 3M, 200000 -> 200k, 200704 -> 200,704; `lo-hi` where they differ, both in one style, and
    the style that suits every step count of `among` too (the others of a table), so that a table has one."""
    values = [int(round(lo))] + ([int(round(hi))] if hi is not None and int(round(hi)) != int(round(lo)) else [])
    every = values + [int(round(x)) for x in among]
    if all(x >= 1_000_000 and x % 100_000 == 0 for x in every):
        shown = [f"{x / 1_000_000:g}M" for x in values]
    elif all(x >= 1_000 and x % 100 == 0 for x in every):
        shown = [f"{x / 1_000:g}k" for x in values]
    else:
        shown = [f"{x:,}" for x in values]
    return "-".join(shown)


def plural(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"


def fmt_count(lo: int, hi: int, what: str) -> str:
    return f"{lo} {what}{'s' if hi != 1 else ''}" if lo == hi else f"{lo}-{hi} {what}s"


def plot_curves(
    path: Path, title: str, curves: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None, int]], ylabel: str
) -> None:
    import matplotlib.pyplot as plt

    fig = curve_figure(title, curves, ylabel)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def curve_figure(title: str, curves: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None, int]], ylabel: str):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for exp, (grid, mean, ci, n) in curves.items():
        (line,) = ax.plot(grid, mean, label=f"{exp} (n={n})", marker="o" if len(grid) == 1 else None)
        if ci is not None:
            ax.fill_between(grid, ci[0], ci[1], color=line.get_color(), alpha=0.2, linewidth=0)
    shown = ax.set_title(title)
    ax.set_xlabel("global step")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    if shown.get_window_extent(fig.canvas.get_renderer()).width > fig.bbox.width:
        shown.set_text(title.replace(": ", ":\n", 1))  # a long env id: the counts on a line of their own
        fig.tight_layout()
    return fig


def overlapping_tick_labels(fig) -> list[tuple[str, str]]:
    """Pairs of x tick labels of a figure's axes whose boxes overlap, within an axis or across neighbours."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    boxes = []
    for ax in fig.axes:
        labels = [t for t in ax.get_xticklabels() if t.get_visible() and t.get_text()]
        lo, hi = ax.get_xlim()
        labels = [t for t in labels if min(lo, hi) - 1e-9 <= t.get_position()[0] <= max(lo, hi) + 1e-9]
        boxes += [(t.get_text(), t.get_window_extent(renderer)) for t in labels]
    clashes = []
    for i, (text_a, a) in enumerate(boxes):
        for text_b, b in boxes[i + 1 :]:
            if a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1:
                clashes.append((text_a, text_b))
    return clashes


def plot_aggregate(points: dict, cis: dict, exps: list[str]):
    """rliable's interval plot, with as many x ticks per metric as fit without overlapping labels.

    `exps` label the rows, and are the keys of points and cis."""
    from matplotlib.ticker import MaxNLocator
    from rliable import plot_utils

    # rliable sizes rows for many algorithms; keep a few readable and the x label clear of the ticks.
    height = max(0.37 * len(exps), 1.6)
    fig, axes = plot_utils.plot_interval_estimates(
        points,
        cis,
        METRIC_NAMES,
        algorithms=exps,
        xlabel="Normalized score",
        row_height=height / len(exps),
        xlabel_y_coordinate=-0.45 / height,
        wspace=0.25,
    )
    for ticks in (4, 3, 2):
        for ax in np.atleast_1d(axes):
            ax.xaxis.set_major_locator(MaxNLocator(ticks))
            ax.tick_params(axis="x", labelsize="large")
        if not overlapping_tick_labels(fig):
            break
    return fig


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
    p.add_argument("--smooth", type=int, default=1, help="plot each seed's trailing mean over this many episodes")
    p.add_argument("--curve-ci", type=float, default=0.95, help="size of the learning curves' bootstrap CI")
    p.add_argument(
        "--reference",
        type=Path,
        default=DEFAULT_REFERENCE,
        help="CSV of random and reference scores (default: benchmark/reference_scores.csv)",
    )
    p.add_argument("--compare", nargs=2, metavar=("A", "B"), help="probability that exp A improves on exp B")
    p.add_argument("--rank-scores", action="store_true", help="rank exp names per env by paired t-tests (Table 9)")
    p.add_argument("--rank-p", type=float, default=0.1, help="p-value below which --rank-scores sees a difference")
    p.add_argument("--exp-names", nargs="+", help="only these exp names, in this order (default: all)")
    p.add_argument("--env-ids", nargs="+", help="only these env ids (default: all)")
    p.add_argument("--reps", type=int, default=10000, help="bootstrap resamples for the CIs")
    p.add_argument("--poi-reps", type=int, default=2000, help="bootstrap resamples for the probability of improvement")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    p.add_argument("--overwrite", action="store_true", help="replace existing files in --out")
    p.add_argument(
        "--return-tag",
        default=RETURN_TAG,
        help="the scalar of episodic returns to report, e.g. test/episodic_return for ProcGen's test levels "
        f"(default: {RETURN_TAG})",
    )
    args = p.parse_args(argv)
    for flag in ("last_n", "num_points", "smooth", "reps", "poi_reps"):
        if getattr(args, flag) < 1:
            raise UsageError(f"--{flag.replace('_', '-')} must be at least 1")
    if not 0 < args.rank_p < 1:
        raise UsageError("--rank-p must be between 0 and 1")
    if not 0 < args.curve_ci < 1:
        raise UsageError("--curve-ci must be between 0 and 1")
    if not args.reference.is_file():
        raise UsageError(f"reference score file not found: {args.reference}")
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out is a file: {args.out}")
    return args


def select(data: dict[str, dict[str, list[RunData]]], args) -> tuple[dict[str, dict[str, list[RunData]]], list[str]]:
    """Apply --env-ids and --exp-names; returns the data and the exp names in table order."""
    if args.env_ids:
        # an id as typed, or as a run's folder writes it ("_" for "/": MinAtar_Breakout-v1)
        chosen = {}
        for e in args.env_ids:
            found = [env for env in data if env.replace("/", "_") == e.replace("/", "_")]
            if not found:
                warn(f"--env-ids: no runs of {e}")
            chosen.update((env, data[env]) for env in found)
        data = chosen
    exps = sorted({exp for by_exp in data.values() for exp in by_exp})
    if args.exp_names:
        for x in args.exp_names:
            if x not in exps:
                warn(f"--exp-names: no runs of {x}")
        exps = [x for x in dict.fromkeys(args.exp_names) if x in exps]
    data = {env: {x: by_exp[x] for x in exps if x in by_exp} for env, by_exp in data.items()}
    return {env: by_exp for env, by_exp in data.items() if by_exp}, exps


def curve_title(env: str, by_exp: dict[str, list[RunData]]) -> str:
    all_runs = [r for runs in by_exp.values() for r in runs]
    seeds = [len(runs) for runs in by_exp.values()]
    steps = fmt_steps(min(r.last_step for r in all_runs), max(r.last_step for r in all_runs))
    per_exp = " per exp name" if len(by_exp) > 1 else ""
    return f"{env}: {steps} steps, {fmt_count(min(seeds), max(seeds), 'seed')}{per_exp}"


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
            ys = []
            for r in runs:
                xs, values = episode_curve(r)
                ys.append(np.interp(grid, xs, smooth(values, args.smooth)))
            ys = np.stack(ys)  # (seeds, points)
            if len(runs) > 1:
                mean, ci = interval(
                    ys[:, None, :], lambda s: np.mean(s, axis=0)[0], args.reps, args.seed, args.curve_ci
                )
            else:
                mean, ci = ys[0], None
            curves[exp] = (grid, mean, ci, len(runs))
            lows = ci[0] if ci is not None else [""] * len(grid)
            highs = ci[1] if ci is not None else [""] * len(grid)
            rows += [
                [env, exp, len(runs), *map(_num, p), _num(lo), _num(hi)]
                for p, lo, hi in zip(zip(grid, mean), lows, highs)
            ]
        ylabel = "episodic return" + (f" (trailing mean of {args.smooth} episodes)" if args.smooth > 1 else "")
        plot_curves(out / f"curves_{safe_filename(env)}.png", curve_title(env, by_exp), curves, ylabel)
    write_csv(out / "curves.csv", ["env_id", "exp_name", "num_seeds", "step", "mean", "ci_low", "ci_high"], rows)


def compute_scores(data, args) -> dict[str, dict[str, Scores]]:
    """{env: {exp: Scores}}, with warnings for what makes the numbers less than they look."""
    out: dict[str, dict[str, Scores]] = {}
    for env, by_exp in data.items():
        all_runs = [r for runs in by_exp.values() for r in runs]
        lo, hi = common_range(all_runs)
        out[env] = {}
        for exp, runs in by_exp.items():
            finals = np.array([final_score(r, args.last_n) for r in runs])
            aucs = np.array([area_under_curve(r, lo, hi) for r in runs])
            short = [r for r in runs if len(r.returns) < args.last_n]
            for r in short:
                warn(
                    f"{env} {exp} seed {r.name.seed}: {len(r.returns)} episodes, fewer than --last-n {args.last_n};"
                    " its final score is the mean of all of them"
                )
            out[env][exp] = Scores(
                runs,
                finals,
                aucs,
                mean_over_seeds(finals, args.reps, args.seed),
                mean_over_seeds(aucs, args.reps, args.seed),
                short,
            )
        lengths = {exp: s.steps for exp, s in out[env].items()}
        shortest, longest = min(v[0] for v in lengths.values()), max(v[1] for v in lengths.values())
        if longest > shortest:
            every = [x for v in lengths.values() for x in v]
            shown = ", ".join(f"{exp}: {fmt_steps(*v, among=every)}" for exp, v in lengths.items())
            warn(
                f"{env}: runs of different lengths ({shown} steps); final scores compare runs at different"
                f" points of training, and AUCs cover steps {lo:.0f}-{hi:.0f} only"
            )
    single = [f"{env} {exp}" for env, by_exp in out.items() for exp, s in by_exp.items() if len(s.runs) == 1]
    if single:
        warn(f"one seed only ({', '.join(single)}): no confidence intervals there")
    return out


def write_final_scores(out: Path, scores: dict[str, dict[str, Scores]], exps: list[str], args) -> str:
    """Writes the per-env and per-seed tables; returns the markdown of the per-env one."""
    rows, md_rows, seed_rows, seed_md = [], [], [], []
    notes: list[str] = []
    every = [x for by_exp in scores.values() for s in by_exp.values() for x in s.steps]  # one style in the table
    for env, by_exp in scores.items():
        lo, hi = common_range([r for s in by_exp.values() for r in s.runs])
        lengths = {s.steps for s in by_exp.values()}
        uneven = min(v[0] for v in lengths) != max(v[1] for v in lengths)
        for exp in exps:
            s = by_exp.get(exp)
            if s is None:
                continue
            (f, fci), (a, aci) = s.final, s.auc
            seeds = " ".join(str(r.name.seed) for r in s.runs)
            fewest = min(len(r.returns) for r in s.runs)
            rows.append(
                [env, exp, len(s.runs), seeds, *s.steps, min(fewest, args.last_n)]
                + [_num(f), *(map(_num, fci) if fci else ["", ""]), _num(a), *(map(_num, aci) if aci else ["", ""])]
                + [_num(lo), _num(hi)]
            )
            mark = " †" if s.short else ""
            steps = fmt_steps(*s.steps, among=every) + (" ‡" if uneven else "")
            md_rows.append([env, exp, steps, str(len(s.runs)), fmt_estimate(f, fci, 1) + mark, fmt_estimate(a, aci, 1)])
            for r, fs, au in zip(s.runs, s.finals, s.aucs):
                used = min(len(r.returns), args.last_n)
                seed_rows.append(
                    [env, exp, r.name.seed, r.last_step, len(r.returns), used, _num(fs), _num(au), r.name.folder]
                )
                seed_md.append(
                    [
                        env,
                        exp,
                        str(r.name.seed),
                        f"{r.last_step:,}",
                        str(len(r.returns)),
                        f"{fs:.1f}" + (" †" if used < args.last_n else ""),
                        f"{au:.1f}",
                    ]
                )
        if uneven:
            notes.append(f"‡ {env}: its runs have different lengths; AUCs cover steps {lo:,.0f}-{hi:,.0f}.")
    if any(s.short for by_exp in scores.values() for s in by_exp.values()):
        notes.insert(
            0, f"† some seed has fewer than {args.last_n} episodes: its final score is the mean of all it has."
        )
    header = ["env_id", "exp_name", "num_seeds", "seeds", "steps_min", "steps_max", "final_episodes_min"]
    header += ["mean", "ci_low", "ci_high", "auc", "auc_ci_low", "auc_ci_high", "auc_from_step", "auc_to_step"]
    write_csv(out / "final_scores.csv", header, rows)
    seed_header = ["env_id", "exp_name", "seed", "steps", "episodes", "final_episodes", "final_score", "auc", "run"]
    write_csv(out / "final_scores_per_seed.csv", seed_header, seed_rows)
    explain = (
        f"Final score: the mean episodic return of the last {args.last_n} episodes of a seed. AUC (area under the"
        " curve, a sample-efficiency score): the mean episodic return over training, i.e. the area under the seed's"
        " learning curve over the steps that every run of the env covers, divided by the number of those steps."
        " Steps: the global steps the seeds ran."
    )
    md = (
        "# Final scores\n\n"
        + explain
        + " Mean over seeds with a 95% bootstrap CI in brackets (none from one seed).\n\n"
        + md_table(["env", "exp", "steps", "seeds", "final score", "AUC"], md_rows)
        + ("\n" + "\n\n".join(notes) + "\n" if notes else "")
    )
    (out / "final_scores.md").write_text(md)
    (out / "final_scores_per_seed.md").write_text(
        "# Final scores per seed\n\n"
        + explain
        + "\n\n"
        + md_table(["env", "exp", "seed", "steps", "episodes", "final score", "AUC"], seed_md)
        + (
            f"\n† fewer than {args.last_n} episodes: the mean of all it has.\n"
            if any(r[-2].endswith("†") for r in seed_md)
            else ""
        )
    )
    return md


def write_aggregate(out: Path, envs: list[str], exps: list[str], finals, args) -> tuple[str, dict]:
    """Aggregate metrics over the envs with reference scores; returns the markdown and {exp: (point, ci, seeds)}."""
    import matplotlib.pyplot as plt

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
        return "# Aggregate metrics\n\nNo env had reference scores and runs of every exp name.\n", {}

    rows, md_rows, points, cis, summary = [], [], {}, {}, {}
    for exp in exps:
        normalised = {e: (finals[exp][e] - refs[e][0]) / (refs[e][1] - refs[e][0]) for e in agg_envs}
        matrix = score_matrix(normalised, agg_envs, exp)
        points[exp], cis[exp] = p, ci = interval(matrix, aggregate_metrics, args.reps, args.seed)
        one = matrix.shape[0] == 1  # resampling one seed per env gives that seed back: no interval
        summary[exp] = (p, None if one else ci, matrix.shape[0])
        values = [v for i in range(len(METRIC_NAMES)) for v in (p[i], *(("", "") if one else (ci[0, i], ci[1, i])))]
        rows.append([exp, matrix.shape[0]] + [v if v == "" else _num(v) for v in values])
        md_rows.append(
            [exp, str(matrix.shape[0])]
            + [fmt_estimate(p[i], None if one else (ci[0, i], ci[1, i]), 3) for i in range(len(METRIC_NAMES))]
        )
    write_csv(out / "aggregate.csv", header, rows)

    # Each row says its seeds; one seed has no interval to draw (its zero-width bar would look like a sure one).
    labels = {x: f"{x} (n={summary[x][2]}{', no CI' if summary[x][1] is None else ''})" for x in exps}
    fig = plot_aggregate(
        {labels[x]: points[x] for x in exps},
        {labels[x]: cis[x] if summary[x][1] is not None else np.stack([points[x], points[x]]) for x in exps},
        [labels[x] for x in exps],
    )
    fig.savefig(out / "aggregate.png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    md = (
        "# Aggregate metrics\n\n"
        f"Final scores normalised per env as (score - random) / (reference - random) with {args.reference.name};"
        f" 95% stratified-bootstrap CIs (rliable, {args.reps} resamples) in brackets (none from one seed).\n\n"
        f"Envs ({len(agg_envs)}): {', '.join(agg_envs)}\n\n" + md_table(["exp", "seeds"] + METRIC_NAMES, md_rows)
    )
    return md, summary


def plot_improvement(pair: str, p: float, ci: tuple[float, float]):
    """rliable's plot of P(A > B) for `pair` ("A,B": the labels of the two sides), its axis held to what a
    probability can be."""
    from rliable import plot_utils

    ax = plot_utils.plot_probability_of_improvement({pair: np.array([p])}, {pair: np.array(ci)})
    ax.set_xlim(0.0, 1.0)
    return ax


def rank_env(
    per_exp: dict[str, dict[int, float]], p_value: float
) -> tuple[dict[str, int], set[frozenset], list[tuple[str, str, int, float, float]]]:
    """Ranks of one env's exp names from their final scores by seed ({exp: {seed: score}}), the pairs
    not tested (fewer than 2 seeds in common), and the tests: (a, b, shared seeds, mean a - b, p).

    An exp name's rank is 1 + the number of others whose paired t-test over the shared seeds gives
    p < p_value with a higher mean."""
    from scipy import stats

    better: dict[str, int] = {x: 0 for x in per_exp}
    untested: set[frozenset] = set()
    tests = []
    names = list(per_exp)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            shared = sorted(set(per_exp[a]) & set(per_exp[b]))
            if len(shared) < 2:
                untested.add(frozenset((a, b)))
                continue
            xa = np.array([per_exp[a][s] for s in shared])
            xb = np.array([per_exp[b][s] for s in shared])
            diff = float(np.mean(xa - xb))
            # equal on every seed: the t-test is undefined (nan), and there is no difference
            p = float(stats.ttest_rel(xa, xb).pvalue) if np.any(xa != xb) else float("nan")
            tests.append((a, b, len(shared), diff, p))
            if diff != 0.0 and p < p_value:
                better[b if diff > 0 else a] += 1
    return {x: 1 + n for x, n in better.items()}, untested, tests


def average_ranks(ranks: dict[str, dict[str, int]], exps: list[str]) -> dict[str, float]:
    """{exp: mean rank over the envs ranking it}, from {env: {exp: rank}}."""
    out = {}
    for x in exps:
        mine = [r[x] for r in ranks.values() if x in r]
        if mine:
            out[x] = float(np.mean(mine))
    return out


def write_rank_scores(out: Path, scores: dict[str, dict[str, Scores]], exps: list[str], args) -> str:
    """rank_scores.md and .csv; returns the summary line."""
    ranks: dict[str, dict[str, int]] = {}
    notes: list[str] = []
    rows = []
    test_rows = []
    for env, by_exp in scores.items():
        per_exp = {x: {r.name.seed: float(f) for r, f in zip(s.runs, s.finals)} for x, s in by_exp.items()}
        every = set().union(*per_exp.values())
        for x, seeds in per_exp.items():
            if len(per_exp) > 1 and set(seeds) != every:
                missing = " ".join(str(s) for s in sorted(every - set(seeds)))
                warn(
                    f"{env} {x}: lacks seed {missing}, which other exp names have;"
                    " its t-tests use the seeds each pair shares"
                )
        ranks[env], untested, tests = rank_env(per_exp, args.rank_p)
        test_rows += [[env, a, b, n, diff, p] for a, b, n, diff, p in tests]
        for pair in sorted(sorted(p) for p in untested):
            notes.append(
                f"{env}: {pair[0]} and {pair[1]} share fewer than 2 seeds; not tested, taken as no difference."
            )
        for x in exps:
            if x in ranks[env]:
                lacking = " ".join(sorted(y for p in untested if x in p for y in p if y != x))
                rows.append([env, x, len(per_exp[x]), ranks[env][x], lacking])
    average = average_ranks(ranks, exps)
    rows += [["average", x, "", _num(average[x]), ""] for x in exps if x in average]
    write_csv(out / "rank_scores.csv", ["env_id", "exp_name", "num_seeds", "rank", "untested_against"], rows)
    write_csv(
        out / "paired_t_tests.csv",
        ["env_id", "a", "b", "num_seeds", "mean_a_minus_b", "p_value"],
        [row[:4] + [_num(row[4]), _num(row[5])] for row in test_rows],
    )
    envs = list(scores)
    md_rows = [
        [x]
        + [str(ranks[e][x]) if x in ranks[e] else "-" for e in envs]
        + [f"{average[x]:.2f}" if x in average else "-"]
        for x in exps
    ]
    md = (
        "# Rank scores\n\n"
        f"Per env, a paired t-test (scipy.stats.ttest_rel) on the final scores (the mean return of the last"
        f" {args.last_n} episodes) of each pair of exp names, over the seeds both have; p < {args.rank_p:g} is a"
        " difference. Rank: 1 + the number of exp names significantly better (ties share a rank, the next skips);"
        " lower is better. Average: over the envs an exp name ran on.\n\n"
        + md_table(["exp"] + envs + ["average rank"], md_rows)
        + ("\n" + "\n\n".join(notes) + "\n" if notes else "")
        + "\n## Paired t-tests\n\n"
        + md_table(
            ["env", "a", "b", "seeds", "mean a - b", "p"],
            [
                [env, a, b, str(n), f"{diff:.1f}", "-" if np.isnan(p) else f"{p:.3g}"]
                for env, a, b, n, diff, p in test_rows
            ],
        )
    )
    (out / "rank_scores.md").write_text(md)
    shown = ", ".join(f"{x} {average[x]:.2f}" for x in exps if x in average)
    return f"average rank (paired t-test, p < {args.rank_p:g}, over {plural(len(envs), 'env')}): {shown}"


def write_improvement(out: Path, a: str, b: str, shared: list[str], finals, args) -> tuple[str, str]:
    """P(a > b) with its CI; returns the markdown and a one-line summary."""
    import matplotlib.pyplot as plt
    from rliable import library as rly
    from rliable import metrics

    # P(A > B) compares runs within each env, so it needs no normalisation and uses every shared env.
    xa, xb = score_matrix(finals[a], shared, a), score_matrix(finals[b], shared, b)
    np.random.seed(args.seed)  # rliable resamples with numpy's global generator
    pair = f"{a},{b}"
    point, ci = rly.get_interval_estimates(
        {pair: [xa, xb]}, lambda x, y: np.array([metrics.probability_of_improvement(x, y)]), reps=args.poi_reps
    )
    p, lo, hi = float(point[pair][0]), float(ci[pair][0, 0]), float(ci[pair][1, 0])
    one = xa.shape[0] == 1 and xb.shape[0] == 1
    if one:
        warn(f"--compare: one seed each of {a} and {b}: P({a} > {b}) has no confidence interval")
    elif min(xa.shape[0], xb.shape[0]) < FEW_SEEDS:
        # a bootstrap over two seeds that one side wins everywhere gives [1, 1]: a sure-looking interval
        warn(
            f"--compare: P({a} > {b}) rests on {xa.shape[0]} and {xb.shape[0]} seeds per env; its interval only "
            f"resamples those, so with fewer than {FEW_SEEDS} it says little"
        )
    write_csv(
        out / "probability_of_improvement.csv",
        ["a", "b", "probability", "ci_low", "ci_high", "envs"],
        [[a, b, _num(p), "" if one else _num(lo), "" if one else _num(hi), " ".join(shared)]],
    )
    note = "; no CI" if one else ""  # rliable splits the pair at its comma
    labels = f"{a} (n={xa.shape[0]}{note}),{b} (n={xb.shape[0]}{note})"
    ax = plot_improvement(labels, p, (p, p) if one else (lo, hi))
    ax.figure.savefig(out / "probability_of_improvement.png", dpi=120, bbox_inches="tight")
    plt.close(ax.figure)
    text = f"P({a} > {b}) = {fmt_estimate(p, None if one else (lo, hi), 3, 'one seed each, no CI')}"
    how = "" if one else f", 95% stratified-bootstrap CI ({args.poi_reps} resamples)"
    md = f"\n## Probability of improvement\n\n{text} over {plural(len(shared), 'env')} ({', '.join(shared)}){how}.\n"
    return md, f"{text} over {plural(len(shared), 'env')}"


def print_summary(
    scores: dict[str, dict[str, Scores]], exps: list[str], aggregate: dict, improvement: str | None
) -> None:
    width = max(len(x) for x in exps)
    every = [r.last_step for by_exp in scores.values() for s in by_exp.values() for r in s.runs]
    for env, by_exp in scores.items():
        runs = [r for s in by_exp.values() for r in s.runs]
        steps = fmt_steps(min(r.last_step for r in runs), max(r.last_step for r in runs), among=every)
        print(f"{env} ({steps} steps):")
        for exp in exps:
            s = by_exp.get(exp)
            if s is not None:
                print(
                    f"  {exp:<{width}}  final {fmt_estimate(*s.final, 1)}  AUC {fmt_estimate(*s.auc, 1)}"
                    f"  ({fmt_count(len(s.runs), len(s.runs), 'seed')})"
                )
    if aggregate:
        iqm = METRIC_NAMES.index("IQM")
        shown = ", ".join(
            f"{exp} {fmt_estimate(p[iqm], None if ci is None else (ci[0, iqm], ci[1, iqm]), 3)}"
            for exp, (p, ci, _) in aggregate.items()
        )
        print(f"IQM of normalised final scores: {shown}")
    if improvement:
        print(improvement)


def _num(x) -> str:
    return "" if isinstance(x, str) and x == "" else repr(float(x))  # full precision in the CSVs; "" for none


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import matplotlib

    matplotlib.use("Agg")

    data, exps = select(group(deduplicate(discover(args.paths, args.return_tag))), args)
    if not data:
        raise UsageError(
            f"no runs with episodic returns ({args.return_tag}) found under " + ", ".join(map(str, args.paths))
        )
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
    print(f"found {plural(num_runs, 'run')}: {plural(len(envs), 'env')}, exp names {', '.join(exps)}")

    out: Path = args.out
    names = ["curves.csv", "final_scores.md", "final_scores.csv", "final_scores_per_seed.md"]
    names += ["final_scores_per_seed.csv", "aggregate.md", "aggregate.csv", "aggregate.png"]
    if args.compare:
        names += ["probability_of_improvement.png", "probability_of_improvement.csv"]
    if args.rank_scores:
        names += ["rank_scores.md", "rank_scores.csv", "paired_t_tests.csv"]
    if not args.overwrite:
        refuse_overwrite([out / f"curves_{safe_filename(env)}.png" for env in envs] + [out / n for n in names])
    out.mkdir(parents=True, exist_ok=True)

    write_curves(out, data, args)
    scores = compute_scores(data, args)
    write_final_scores(out, scores, exps, args)
    finals = {exp: {env: by_exp[exp].finals for env, by_exp in scores.items() if exp in by_exp} for exp in exps}
    md, aggregate = write_aggregate(out, envs, exps, finals, args)
    improvement = None
    if args.compare:
        more, improvement = write_improvement(out, *args.compare, shared, finals, args)
        md += more
    (out / "aggregate.md").write_text(md)
    print_summary(scores, exps, aggregate, improvement)
    if args.rank_scores:
        print(write_rank_scores(out, scores, exps, args))
    print(f"wrote {plural(len(envs), 'learning-curve figure')} and the tables to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
