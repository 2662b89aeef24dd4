"""Lines of every training script: in all, above the plumbing banner (Args, the algorithm, main), below it, and
main's own.

Usage:
    python benchmark/script_sizes.py                        # every *_continuous/_discrete/_envpool/_procgen.py
    python benchmark/script_sizes.py --scripts vsop_continuous.py ppo_envpool.py

A markdown table, one row per script and one of totals. Lines are physical lines of the file (blank lines,
comments and docstrings included); main's count runs from its `def` line to its last line.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import TRAINING_SCRIPTS, ArgumentParser, UsageError, exit_on_usage_error

ROOT = Path(__file__).resolve().parent.parent
BANNER = "# Plumbing:"


def sizes(path: Path) -> dict[str, int]:
    """{"total", "above", "below", "main"} line counts of one script."""
    source = path.read_text()
    lines = source.splitlines()
    banner = next((i for i, line in enumerate(lines) if line.startswith(BANNER)), None)
    if banner is None:
        raise UsageError(f"{path.name}: no {BANNER!r} banner line")
    # the banner is the middle line of a three-line block of "# ====" rules: the block counts as plumbing
    above = banner - 1 if banner > 0 and lines[banner - 1].startswith("# ===") else banner
    main = next(
        (n for n in ast.parse(source).body if isinstance(n, ast.FunctionDef) and n.name == "main"),
        None,
    )
    main_lines = 0 if main is None else main.end_lineno - main.lineno + 1
    return {"total": len(lines), "above": above, "below": len(lines) - above, "main": main_lines}


def table(paths: list[Path]) -> str:
    rows = ["| script | total | above the banner | below it | `main` |", "|---|---:|---:|---:|---:|"]
    totals = dict.fromkeys(("total", "above", "below"), 0)
    for path in paths:
        s = sizes(path)
        for key in totals:
            totals[key] += s[key]
        rows.append(f"| `{path.name}` | {s['total']:,} | {s['above']:,} | {s['below']:,} | {s['main']} |")
    rows.append(f"| all {len(paths)} | {totals['total']:,} | {totals['above']:,} | {totals['below']:,} | |")
    return "\n".join(rows)


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="script_sizes.py", description=__doc__)
    p.add_argument("--scripts", nargs="+", help="the scripts to count (default: every training script)")
    args = p.parse_args(argv)
    if args.scripts:
        paths = [Path(s) if Path(s).is_absolute() else ROOT / s for s in args.scripts]
        for path in paths:
            if not path.is_file():
                raise UsageError(f"--scripts: no such file: {path}")
    else:
        paths = [ROOT / name for name in TRAINING_SCRIPTS]
    print(table(paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
