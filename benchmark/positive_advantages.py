"""The share of positive advantages in VSOP's finished runs, and when its few-positive-advantages note comes.

Usage:
    python benchmark/positive_advantages.py grids/negative_returns/runs \\
        --out benchmark/results/negative_returns/positive_advantages.csv

relu(A) gives VSOP's policy a gradient only where the advantage A is positive, so the VSOP scripts log the
share of positive advantages of each iteration as `charts/positive_advantage_fraction`. They print one note
when it was below FEW_POSITIVE in 9 of 10 of the last tenth of the run's iterations (at least 10). The
exported runs (benchmark/export.py) keep the episodes only, so this tool reads the event files of a grid's
finished runs (run.py's ledger says which; runs without the tag are left out) and writes one CSV row per
run: env_id, exp_name, seed, iterations (the values logged: one per iteration where log_every is at most a
batch), the minimum and median share, the window (a tenth of the iterations, at least 10), the most
iterations below FEW_POSITIVE in any window, and the iteration at which the note comes (empty if it does
not). Rows are sorted by env, exp name and seed; the same runs give the same bytes.
"""

from __future__ import annotations

import csv
import io
import json
import statistics
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import ArgumentParser, UsageError, exit_on_usage_error, read_scalars
from benchmark.export import finished_runs, runs_folder

TAG = "charts/positive_advantage_fraction"
FEW_POSITIVE = 0.15  # vsop_continuous.py's FEW_POSITIVE (a test keeps the two equal)
COLUMNS = ["env_id", "exp_name", "seed", "iterations", "min", "median", "window", "most_below", "note_at"]


def note_at(shares: list[float]) -> tuple[int, int, int | None]:
    """The window, the most iterations below FEW_POSITIVE in any window of it, and the 1-based iteration at
    which the scripts' note comes: the first whose window is full with 9 in 10 of it below (None if none)."""
    window = max(10, len(shares) // 10)
    below = [share < FEW_POSITIVE for share in shares]
    counts = [sum(below[max(0, i + 1 - window) : i + 1]) for i in range(len(below))]
    first = next((i + 1 for i in range(window - 1, len(below)) if counts[i] >= 0.9 * window), None)
    return window, max(counts, default=0), first


def rows(runs_dir: Path) -> list[dict]:
    """A row per finished run of the grid that logged TAG."""
    out = []
    for run_dir, records in finished_runs(runs_dir)[0]:
        shares = [value for _, _, value in read_scalars(run_dir, (TAG,))[0][TAG]]
        if not shares:
            continue
        window, most_below, first = note_at(shares)
        run = json.loads(records[-1]["key"])  # run.py's key: script, exp_name, config, env_id, seed, args
        out.append(
            {
                "env_id": run["env_id"],
                "exp_name": run["exp_name"],
                "seed": run["seed"],
                "iterations": len(shares),
                "min": f"{min(shares):.3f}",
                "median": f"{statistics.median(shares):.3f}",
                "window": window,
                "most_below": most_below,
                "note_at": first if first is not None else "",
            }
        )
    return out


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="positive_advantages.py", description=__doc__)
    p.add_argument("paths", nargs="+", type=Path, help="grids' runs folders (or the grids' folders)")
    p.add_argument("--out", type=Path, required=True, help="the CSV file to write")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    for path in args.paths:
        if not path.is_dir():
            raise UsageError(f"runs folder not found: {path}")
    table = [row for path in args.paths for row in rows(runs_folder(path))]
    table.sort(key=lambda row: (row["env_id"], row["exp_name"], row["seed"]))
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text.getvalue())
    noted = sum(bool(row["note_at"]) for row in table)
    print(f"{len(table)} runs with {TAG} written to {args.out}; the note comes in {noted} of them")
    return 0


if __name__ == "__main__":
    sys.exit(main())
