"""How much of the gap between two exp names a third one closes, per env, with a bootstrap interval.

Usage:
    python benchmark/gap_closed.py benchmark/results/negative_returns --base vsop_continuous \\
        --new vsop_negative_returns --reference ppo_continuous

Reads the `final_scores_per_seed.csv` that report.py writes into its --out folder. For each env where all
three exp names ran, over the seeds they share: the share closed, (mean(new) - mean(base)) / (mean(reference)
- mean(base)), 1 where new reaches the reference and below 0 where it moves away from it; and its 95%
interval from resampling those seeds with replacement, the same seeds for the three (--reps times, numpy's
default_rng(--seed)), resamples whose gap is 0 left out.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import ArgumentParser, UsageError, exit_on_usage_error


def gap_closed(base: np.ndarray, new: np.ndarray, reference: np.ndarray, reps: int, seed: int):
    """The share closed and its 2.5 and 97.5 percentiles; the arrays hold the same seeds in the same order."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(base), (reps, len(base)))
    gaps = reference[idx].mean(1) - base[idx].mean(1)
    shares = (new[idx].mean(1) - base[idx].mean(1))[gaps != 0] / gaps[gaps != 0]
    share = (new.mean() - base.mean()) / (reference.mean() - base.mean())
    return share, *np.percentile(shares, [2.5, 97.5])


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="gap_closed.py", description=__doc__)
    p.add_argument("report", type=Path, help="a report.py --out folder")
    p.add_argument("--base", required=True, help="the exp name the gap starts from")
    p.add_argument("--new", required=True, help="the exp name that closes it")
    p.add_argument("--reference", required=True, help="the exp name the gap reaches to")
    p.add_argument("--reps", type=int, default=10000, help="bootstrap resamples")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    path = args.report / "final_scores_per_seed.csv"
    if not path.is_file():
        raise UsageError(f"{path} not found: give a report.py --out folder")
    scores: dict[str, dict[str, dict[int, float]]] = {}
    for row in csv.DictReader(path.open()):
        scores.setdefault(row["env_id"], {}).setdefault(row["exp_name"], {})[int(row["seed"])] = float(
            row["final_score"]
        )
    names = (args.base, args.new, args.reference)
    shown = 0
    for env_id, by_exp in scores.items():
        if not all(name in by_exp for name in names):
            continue
        seeds = sorted(set.intersection(*(set(by_exp[name]) for name in names)))
        base, new, reference = (np.array([by_exp[name][s] for s in seeds]) for name in names)
        if len(seeds) < 2 or reference.mean() == base.mean():
            print(f"{env_id}: {len(seeds)} shared seed(s), no gap to close")
            continue
        share, low, high = gap_closed(base, new, reference, args.reps, args.seed)
        print(
            f"{env_id} ({len(seeds)} seeds): {args.new} closes {share:.0%} [{low:.0%}, {high:.0%}] of the gap "
            f"from {args.base} ({base.mean():.1f}) to {args.reference} ({reference.mean():.1f}): {new.mean():.1f}"
        )
        shown += 1
    if not shown:
        raise UsageError(f"no env of {path} has all of {', '.join(names)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
