"""Export the finished runs of a grid as small files to keep: one gzip-compressed CSV per run.

Usage:
    python benchmark/export.py grids/mujoco_3m/runs --out benchmark/results/mujoco_3m/runs
    python benchmark/report.py benchmark/results/mujoco_3m/runs --out benchmark/results/mujoco_3m

Each path is a grid's runs/ folder (or the grid's folder, run.py's `--cwd`):
the runs that its ledger (`runs/benchmark_ledger.jsonl`) says finished are
exported, and the others (running, stopped early, failed) are left out and
counted.  A run becomes `--out/{run folder name}.csv.gz`, a few tens of
kilobytes for a 3M-step MuJoCo run, holding

  a first line naming the format, then the run's metadata as `# name: value`
  lines (values in JSON): run_folder, script, exp_name, config (the hash of
  its content that run.py's ledger keys runs by, null without a config),
  env_id, seed, args (the extra arguments, normalised), key (run.py's key of
  the run, which `run.py --skip-exported` matches), steps_run (the last
  global step it logged a scalar at, evaluations aside), episodes (training
  episodes), sps (the last charts/SPS it logged: steps per second since its
  process started), wall_time_s and attempts (summed over the ledger's
  records of the run: a resumed run has several), attempts_unrecorded
  (only where some are: attempts that started and ended without the ledger
  seeing their end, as when the machine stopped; counted in attempts, their
  time missing from wall_time_s), ended, device (from its
  log's first line, where the log is still there) and machine (platform, CPU
  model and count, GPU names, torch version, as run.py recorded them where
  the run ran; `machine_source: export` where the ledger is older than that
  and the machine is the one exporting);
  then a CSV with the columns kind, global_step, episodic_return,
  episodic_length: one row per episode, kind being the tag's prefix
  (`charts`: training episodes; `test`: the ProcGen scripts' test levels;
  `eval`: `--eval-episodes`), in the order report.py reads them from the
  event files, with the values tensorboard stored (float32, written exactly).

report.py reads such a folder as it reads run folders, and gives the same
tables and figures from either.  Exporting again is safe: a file whose content
is the same is left as it is, and one that differs is only replaced with
`--overwrite` (without it nothing is written and the clashes are named).
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import os
import re
import sys
from datetime import datetime
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import (
    EXPORT_COLUMNS,
    EXPORT_FIRST_LINE,
    EXPORT_SUFFIX,
    LEDGER_NAME,
    SPS_TAG,
    ArgumentParser,
    UsageError,
    exit_on_usage_error,
    ledger_records,
    parse_run_name,
    read_export,
    read_scalars,
    record_run_dir,
    warn,
)
from benchmark.run import machine_info

KINDS = ("charts", "test", "eval")  # the prefixes of the scripts' episodic_return / episodic_length tags
_DEVICE = re.compile(r"\| device (\S+)")


def _float32(x: float) -> str:
    """The shortest text that reads back as the same float32: tensorboard stores scalars as float32."""
    import numpy as np

    return str(np.float32(x))


def _length(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else _float32(x)


def device_from_log(log: str | None) -> str | None:
    try:
        with open(log, errors="replace") as f:
            head = f.read(1 << 16)
    except (OSError, TypeError):
        return None
    m = _DEVICE.search(head)
    return m.group(1) if m else None


def finished_runs(runs_dir: Path) -> tuple[list[tuple[Path, list[dict]]], dict[str, int]]:
    """The run folders of a ledger's finished runs, each with every record of its key; and the others, counted
    by their last status."""
    by_key: dict[str, list[dict]] = {}
    for record in ledger_records(runs_dir / LEDGER_NAME):
        by_key.setdefault(record["key"], []).append(record)
    done, others = [], {}
    for records in by_key.values():
        last = records[-1]
        run_dir = record_run_dir(last, runs_dir)
        if last["status"] != "finished":
            others[last["status"]] = others.get(last["status"], 0) + 1
        elif run_dir is None or not run_dir.is_dir():
            run = json.loads(last["key"])
            warn(f"{run['env_id']} {run['exp_name']} seed {run['seed']}: finished, but its folder {run_dir} is gone")
            others["gone"] = others.get("gone", 0) + 1
        else:
            done.append((run_dir, records))
    return sorted(done, key=lambda pair: pair[0].name), others


def metadata(run_dir: Path, records: list[dict], steps_run: int, episodes: int, sps) -> dict:
    last = records[-1]
    key = json.loads(last["key"])
    ends = [r for r in records if r["status"] != "started"]
    starts = sum(r["status"] == "started" for r in records)  # none in ledgers older than the start records
    machine = last.get("machine")
    meta = {
        "run_folder": run_dir.name,
        "script": key.get("script"),
        "exp_name": key.get("exp_name"),
        "config": key.get("config"),
        "env_id": key.get("env_id"),
        "seed": key.get("seed"),
        "args": key.get("args"),
        "key": last["key"],
        "steps_run": steps_run,
        "episodes": episodes,
        "sps": sps,
        "wall_time_s": round(sum(float(r.get("duration_s") or 0) for r in ends), 2),
        "attempts": max(starts, len(ends)),
        **({"attempts_unrecorded": starts - len(ends)} if starts > len(ends) else {}),
        "ended": None,
        "device": device_from_log(last.get("log")),
        "machine": machine or machine_info(sys.executable),
        "machine_source": "run" if machine else "export",
    }
    try:
        started = datetime.fromisoformat(last["started"]).timestamp()
        meta["ended"] = datetime.fromtimestamp(started + float(last["duration_s"])).isoformat(timespec="seconds")
    except (KeyError, TypeError, ValueError):
        pass
    return meta


def export_text(run_dir: Path, records: list[dict]) -> str:
    tags = tuple(f"{kind}/{what}" for kind in KINDS for what in ("episodic_return", "episodic_length")) + (SPS_TAG,)
    scalars, last_step = read_scalars(run_dir, tags)
    rows = []
    for kind in KINDS:
        returns, lengths = scalars[f"{kind}/episodic_return"], scalars[f"{kind}/episodic_length"]
        paired = len(lengths) == len(returns) and all(a[0] == b[0] for a, b in zip(returns, lengths))
        for i, (step, _, value) in enumerate(returns):
            rows.append([kind, step, _float32(value), _length(lengths[i][2]) if paired else ""])
    sps = scalars[SPS_TAG][-1][2] if scalars[SPS_TAG] else None
    episodes = sum(row[0] == "charts" for row in rows)
    meta = metadata(run_dir, records, last_step, episodes, sps)
    out = io.StringIO()
    out.write(EXPORT_FIRST_LINE + "\n")
    for name, value in meta.items():
        out.write(f"# {name}: {json.dumps(value, sort_keys=True)}\n")
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(EXPORT_COLUMNS)
    writer.writerows(rows)
    return out.getvalue()


def existing_text(path: Path) -> str | None:
    if not path.exists():
        return None
    try:
        with gzip.open(path, "rt", encoding="utf-8", newline="") as f:
            return f.read()
    except (OSError, EOFError, UnicodeDecodeError):
        return "\0unreadable"  # differs from any export


def runs_folder(path: Path) -> Path:
    if (path / LEDGER_NAME).is_file():
        return path
    if (path / "runs" / LEDGER_NAME).is_file():
        return path / "runs"
    raise UsageError(f"no run.py ledger ({LEDGER_NAME}) in {path} or {path / 'runs'}: give a grid's runs folder")


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="export.py", description=__doc__)
    p.add_argument("paths", nargs="+", type=Path, help="grids' runs folders (or the grids' folders)")
    p.add_argument("--out", type=Path, required=True, help="folder for the exported runs")
    p.add_argument("--overwrite", action="store_true", help="replace exported files whose content differs")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out is a file: {args.out}")
    for path in args.paths:
        if not path.is_dir():
            raise UsageError(f"runs folder not found: {path}")

    texts: dict[Path, str] = {}
    others: dict[str, int] = {}
    for path in args.paths:
        runs, left = finished_runs(runs_folder(path))
        for status, n in left.items():
            others[status] = others.get(status, 0) + n
        for run_dir, records in runs:
            if parse_run_name(run_dir.name) is None:
                warn(f"skipping {run_dir}: its name is not {{env_id}}__{{exp_name}}__{{seed}}__{{time}}")
                continue
            target = args.out / f"{run_dir.name}{EXPORT_SUFFIX}"
            if target in texts:
                raise UsageError(f"two grids have a run folder named {run_dir.name}; export them to different folders")
            try:
                texts[target] = export_text(run_dir, records)
            except Exception as e:  # a truncated or foreign file; tensorboard raises many kinds
                warn(f"skipping {run_dir}: cannot read its event files ({type(e).__name__}: {e})")

    before = {target: existing_text(target) for target in texts}
    clashes = [t for t, text in texts.items() if before[t] is not None and before[t] != text]
    if clashes and not args.overwrite:
        shown = ", ".join(str(t) for t in clashes[:3]) + (" ..." if len(clashes) > 3 else "")
        raise UsageError(
            f"{len(clashes)} exported file(s) differ from what this export would write ({shown});"
            " pass --overwrite to replace them"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    new = 0
    for target, text in texts.items():
        if before[target] == text:
            continue
        tmp = target.with_name(target.name + ".tmp")
        # mtime 0: the same run gives the same bytes
        tmp.write_bytes(gzip.compress(text.encode("utf-8"), compresslevel=9, mtime=0))
        os.replace(tmp, target)
        new += 1
        read_export(target)  # what was written reads back
    unchanged = len(texts) - new
    replaced = f" ({len(clashes)} of them replaced)" if clashes else ""
    words = {"started": "running (or run.py was killed)", "interrupted": "stopped early", "gone": "folder gone"}
    left_out = ", ".join(f"{n} {words.get(status, status)}" for status, n in sorted(others.items()))
    print(
        f"exported {len(texts)} finished run(s) to {args.out}: {new} written{replaced}, {unchanged} unchanged"
        + (f"; left out: {left_out}" if left_out else "")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
