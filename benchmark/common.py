"""Helpers shared by the benchmark tools (run.py, report.py, sps.py, sps_vs_sb3.py).

Nothing here imports torch, tensorboard or ray at module level, so that the
tools start quickly and `run.py --dry-run` works without them.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

# Files a run folder holds: written by torch.utils.tensorboard.SummaryWriter.
EVENT_FILE_PREFIX = "events.out.tfevents."
RETURN_TAG = "charts/episodic_return"
SPS_TAG = "charts/SPS"
HYPERPARAMETERS_TAG = "hyperparameters/text_summary"  # the table of args each script logs at its start
# run.py's bookkeeping inside a runs/ folder.
LEDGER_NAME = "benchmark_ledger.jsonl"
CHECKPOINT_NAME = "checkpoint.pt"
# The training scripts' exit code for "stopped early by a signal, checkpoint written, resumable".
RESUMABLE_EXIT = 75
LOG_DIR_NAME = "benchmark_logs"
# Flags the grid tools set themselves; a user passing them as extra arguments is a mistake.
GRID_FLAGS = ("--env-id", "--seed", "--exp-name", "--config")
# The training scripts at the repository root, one per algorithm and family, by file name.
TRAINING_SCRIPTS = sorted(
    p.name
    for family in ("continuous", "discrete", "envpool", "procgen")
    for p in Path(__file__).parent.parent.glob(f"*_{family}.py")
)


class UsageError(Exception):
    """Bad input from the user: reported as one line on stderr with exit code 2."""


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The description as written (the module docstring), and each option's default after its help.

    Defaults that say nothing (None, an off switch, a required option) are left out.
    """

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if (
            "%(default)" in text
            or "(default:" in text
            or action.required
            or default is None
            or default is False
            or default == argparse.SUPPRESS
            or not (action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE))
        ):
            return text
        shown = " ".join(map(str, default)) if isinstance(default, list | tuple) else "%(default)s"
        return f"{text} (default: {shown})" if text else f"(default: {shown})"


class ArgumentParser(argparse.ArgumentParser):
    """argparse with the module docstring as help, defaults shown, and errors as one line with exit code 2."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        raise UsageError(message)


def exit_on_usage_error(main):
    """Wrap a `main(argv) -> int` so that a UsageError becomes `error: ...` and exit code 2."""

    def wrapped(argv: list[str] | None = None) -> int:
        try:
            return main(argv)
        except UsageError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2

    wrapped.__doc__ = main.__doc__
    return wrapped


def warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)


def split_extra_args(argv: list[str]) -> tuple[list[str], list[str]]:
    """Split `[tool args] -- [args for every child]` at the first `--`."""
    if "--" in argv:
        i = argv.index("--")
        return argv[:i], argv[i + 1 :]
    return argv, []


def check_extra_args(extra: list[str]) -> None:
    for arg in extra:
        flag = arg.split("=", 1)[0]
        if flag in GRID_FLAGS:
            raise UsageError(f"{flag} is set by the tool for each run; leave it out of the extra arguments")


def require_file(path: str | Path, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{what} not found: {path}")
    return p.resolve()


def resolve_script(name: str, root: Path | None = None) -> Path:
    """A training script given by path, or by its name at the repository root."""
    path = Path(name)
    if path.is_file():
        return path.resolve()
    at_root = (root or Path(__file__).resolve().parent.parent) / name
    if not path.is_absolute() and at_root.is_file():
        return at_root.resolve()
    raise UsageError(f"script not found: {name}")


def import_script(path: Path, module_name: str):
    """Import a training script as a module; its `__main__` part does not run."""
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise UsageError(f"cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module  # dataclasses look their module up while the class is made
    try:
        spec.loader.exec_module(module)
    except Exception as e:
        raise UsageError(f"cannot import {path}: {type(e).__name__}: {e}") from None
    return module


def absolutize_path_args(args: list[str], base: Path | None = None) -> list[str]:
    """Make arguments that name existing files absolute, so a child can run in another cwd.

    Only tokens that look like paths (contain a separator or a file suffix) are
    touched, in both `--flag PATH` and `--flag=PATH` forms.
    """
    base = base or Path.cwd()

    def fix(token: str) -> str:
        if token.startswith("-") or not ("/" in token or Path(token).suffix):
            return token
        p = base / token
        return str(p.resolve()) if p.exists() else token

    out = []
    for arg in args:
        if arg.startswith("--") and "=" in arg:
            flag, value = arg.split("=", 1)
            out.append(f"{flag}={fix(value)}")
        else:
            out.append(fix(arg))
    return out


def child_env(threads: int, base: dict[str, str] | None = None) -> dict[str, str]:
    """Environment for a training child: `threads` > 0 caps the BLAS/OpenMP thread pools.

    torch reads OMP_NUM_THREADS at start-up for its intra-op pool, so one
    variable per library is enough; nothing in the scripts has to cooperate.
    """
    env = dict(os.environ if base is None else base)
    if threads > 0:
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
            env[var] = str(threads)
    # Children print `global_step=...` lines; unbuffered output keeps the log current.
    env["PYTHONUNBUFFERED"] = "1"
    return env


def shell_join(cmd: list[str]) -> str:
    return shlex.join(cmd)


# ----------------------------------------------------------------------------- a run's log

FRAME = "\u2502\u256d\u256e\u2570\u256f\u2500 "  # the box tyro draws around its errors


def last_line(log: Path) -> str:
    """The line of a failed run's log that says why: its last error line (`...: error: ...`, a Python
    exception), else the first line of a framed message (tyro's), else its last line.  run.py's own
    header lines (`# ...`) are not the run's."""
    try:
        lines = [line.strip() for line in Path(log).read_text(errors="replace").splitlines()]
    except OSError:
        return ""
    lines = [line for line in lines if line and not line.startswith("# ")]
    errors = [line for line in lines if "error:" in line.lower()]
    framed = [line.strip(FRAME).strip() for line in lines if line.startswith("\u2502")]
    framed = [line for line in framed if line]
    chosen = errors[-1:] or framed[:1] or lines[-1:]
    return chosen[0][:300] if chosen else ""


_LOG_PATTERNS = {
    "total": re.compile(r" for ([\d,]+) steps"),  # the scripts' first line
    "step": re.compile(r"global_step=(\d+)"),
    "sps": re.compile(r"\bSPS=(\d+)|^(\d+) SPS:", re.MULTILINE),
    "last_return": re.compile(r"episodic_return=(\S+?),?(?:\s|$)", re.MULTILINE),
    "mean_return": re.compile(r"mean_return\(last 20\)=(\S+?),"),
}


def log_status(log: Path, tail: int = 1 << 16) -> dict:
    """What a running script's log says of its progress: the last global step, its total steps, SPS,
    last episodic return and mean of the last 20, where the log has them (read from its first and last
    `tail` bytes, so a long log costs no more than a short one)."""
    try:
        with open(log, "rb") as f:
            head = f.read(tail).decode(errors="replace")
            f.seek(0, os.SEEK_END)
            start = max(f.tell() - tail, 0)
            f.seek(start)
            end = f.read().decode(errors="replace")
        if start:
            end = end.partition("\n")[2]  # the first line read may be cut
    except OSError:
        return {}
    status = {}
    for name, pattern in _LOG_PATTERNS.items():
        found = pattern.findall(head if name == "total" else end)
        if found:
            value = found[0] if name == "total" else found[-1]
            value = next(v for v in value if v) if isinstance(value, tuple) else value
            try:
                status[name] = float(value.replace(",", "")) if "return" in name else int(value.replace(",", ""))
            except ValueError:
                pass
    return status


def format_duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}"


def format_status(status: dict) -> str:
    """`step 12,345/100,000, 812 SPS, return mean of 20: 10.1` (with `last return 12.3 (mean of 20: 10.1)` where
    the log has a line per episode), or what of it the log had."""
    if "step" not in status:
        return "starting (no step in its log yet)"
    parts = [f"step {status['step']:,}" + (f"/{status['total']:,}" if "total" in status else "")]
    if "sps" in status:
        parts.append(f"{status['sps']:,} SPS")
    mean = f"mean of 20: {status['mean_return']:.1f}" if "mean_return" in status else ""
    if "last_return" in status:  # a log with a line per episode (--print-episodes, the SB3 baseline)
        parts.append(f"last return {status['last_return']:.1f}" + (f" ({mean})" if mean else ""))
    elif mean:
        parts.append(f"return {mean}")
    return ", ".join(parts)


# ----------------------------------------------------------------------------- run folders

_RUN_NAME = re.compile(r"^(?P<env_id>.+?)__(?P<exp_name>.+)__(?P<seed>-?\d+)__(?P<time>\d+)$")


@dataclass(frozen=True)
class RunName:
    env_id: str
    exp_name: str
    seed: int
    time: int

    @property
    def folder(self) -> str:
        return f"{self.env_id}__{self.exp_name}__{self.seed}__{self.time}"


def parse_run_name(name: str) -> RunName | None:
    """Parse `{env_id}__{exp_name}__{seed}__{unix_time}`; env ids contain no `__`."""
    m = _RUN_NAME.match(name)
    if not m:
        return None
    return RunName(m["env_id"], m["exp_name"], int(m["seed"]), int(m["time"]))


def has_event_files(folder: Path) -> bool:
    try:
        return any(p.name.startswith(EVENT_FILE_PREFIX) and p.is_file() for p in folder.iterdir())
    except OSError:
        return False


def find_run_folder(runs_dir: Path, env_id: str, exp_name: str, seed: int, not_before: float) -> Path | None:
    """The newest run folder for (env_id, exp_name, seed) created at or after `not_before`."""
    best: tuple[int, Path] | None = None
    if not runs_dir.is_dir():
        return None
    for p in runs_dir.iterdir():
        name = parse_run_name(p.name)
        if name is None or not p.is_dir():
            continue
        # the scripts write a "/" of the env id as "_" (MinAtar_Breakout-v1__...)
        if (name.env_id, name.exp_name, name.seed) != (env_id.replace("/", "_"), exp_name, seed):
            continue
        # The folder's time is int(time.time()) in the child, so allow the truncation.
        if name.time + 1 < not_before:
            continue
        if best is None or name.time > best[0]:
            best = (name.time, p)
    return best[1] if best else None


def _is_flag(token: str) -> bool:
    if not token.startswith("-") or token == "-":
        return False
    try:
        float(token)  # -1, -3e-4, -inf: a value
    except ValueError:
        return True
    return False


def normalise_args(tokens: list[str] | tuple[str, ...]) -> list[list]:
    """Extra arguments as `[[flag, [values...]], ...]`, sorted by flag, so that spellings of one command agree.

    `--x=1` and `--x 1` give the same pair, and so do flags given in another
    order; a flag given twice keeps both occurrences in their order (the
    last one is the one that counts for argparse and tyro).
    """
    pairs: list[list] = []
    for token in tokens:
        if _is_flag(token):
            flag, eq, value = token.partition("=") if token.startswith("--") else (token, "", "")
            pairs.append([flag, [value] if eq else []])
        elif pairs:
            pairs[-1][1].append(token)
        else:
            pairs.append(["", [token]])  # a positional argument before any flag
    return sorted(pairs, key=lambda pair: pair[0])


def config_identity(path: Path | None) -> str | None:
    """What a config says, not how it is written: a hash of its parsed TOML (of its bytes if it does not parse)."""
    if path is None:
        return None
    import hashlib
    import tomllib

    data = Path(path).read_bytes()
    try:
        canonical = json.dumps(tomllib.loads(data.decode()), sort_keys=True, default=str).encode()
    except (UnicodeDecodeError, tomllib.TOMLDecodeError):
        canonical = b"unparsed:" + data
    return hashlib.sha256(canonical).hexdigest()[:16]


def run_key(script_name: str, exp_name: str, config_id: str | None, env_id: str, seed: int, extra) -> str:
    """What defines a run, for the ledger: no paths, no interpreter, the extra arguments normalised."""
    return json.dumps(
        {
            "script": script_name,
            "exp_name": exp_name,
            "config": config_id,
            "env_id": env_id,
            "seed": seed,
            "args": normalise_args(list(extra)),
        },
        sort_keys=True,
    )


def _legacy_key(key: str) -> str:
    """Older ledgers keyed runs by `[script path, config path, env id, seed, raw extra tokens]`; translate them."""
    try:
        script, config, env_id, seed, extra = json.loads(key)
        config_id = config_identity(Path(config)) if config else None
        exp_name = Path(config or script).stem
        return run_key(Path(script).name, exp_name, config_id, env_id, int(seed), [str(a) for a in extra])
    except (OSError, ValueError, TypeError):
        return key  # its config is gone: it matches no run of a grid any more


def ledger_records(path: Path) -> list[dict]:
    """Every readable record of a ledger, in the order written; unreadable lines (an interrupted write) are left out.

    Records of older ledgers get a `status` from their exit code and a key of today's form.
    """
    records = []
    if not path.exists():
        return records
    for line in path.read_text(errors="replace").splitlines():
        try:
            record = json.loads(line)
            key = record["key"]
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
        if not isinstance(record, dict) or not isinstance(key, str):
            continue
        if "status" not in record:
            record["status"] = "finished" if record.get("returncode") == 0 else "failed"
        if key.startswith("["):
            record["key"] = _legacy_key(key)
        records.append(record)
    return records


def read_ledger(path: Path) -> dict[str, dict]:
    """run.py's ledger: the last record of each run key."""
    return {record["key"]: record for record in ledger_records(path)}


def record_run_dir(record: dict, ledger_dir: Path) -> Path | None:
    """A record's run folder: its name, relative to the ledger's folder (older ledgers hold absolute paths)."""
    run_dir = record.get("run_dir")
    if not run_dir or not isinstance(run_dir, str):
        return None
    return ledger_dir / run_dir


def read_scalars(run_dir: Path, tags: tuple[str, ...]) -> tuple[dict[str, list[tuple[int, float, float]]], int]:
    """All points of the given scalar tags in a run folder, {tag: [(step, wall_time, value), ...]}, and the
    last training step it logged any scalar at (evaluation tags, `eval/...`, left out).

    The folder is read as one: its event files in the order they were written,
    by one accumulator, so that the purge step a resumed run writes (tensorboard
    drops what a killed run logged at or after it) applies to the earlier files
    too and no step is counted twice.  Points are sorted by step.  Tags that the
    run never wrote map to an empty list.
    """
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict[str, list[tuple[int, float, float]]] = {tag: [] for tag in tags}
    # size_guidance 0 keeps every point instead of tensorboard's default reservoir sample.
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    available = acc.Tags().get("scalars", [])
    for tag in tags:
        if tag in available:
            out[tag] = sorted(((e.step, e.wall_time, float(e.value)) for e in acc.Scalars(tag)), key=lambda p: p[:2])
    last = max((e.step for tag in available if not tag.startswith("eval/") for e in acc.Scalars(tag)), default=0)
    return out, int(last)


def read_env_id(run_dir: Path) -> str | None:
    """The env id as the run typed it, from the `hyperparameters` text the scripts log (the last one, should
    the run have been resumed); None where the folder has no such text.  A folder's name writes an id's "/" as
    "_", so only this tells `MinAtar/Breakout-v1` from an env named `MinAtar_Breakout-v1`."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"tensors": 0, "scalars": 1})
    acc.Reload()
    if HYPERPARAMETERS_TAG not in acc.Tags().get("tensors", []):
        return None
    texts = acc.Tensors(HYPERPARAMETERS_TAG)
    values = texts[-1].tensor_proto.string_val if texts else []
    m = re.search(r"^\|env_id\|(.+)\|$", values[0].decode("utf-8", "replace"), re.M) if values else None
    return m[1] if m else None


def load_scalars(run_dir: Path, tags: tuple[str, ...]) -> dict[str, list[tuple[int, float, float]]]:
    """read_scalars without the last step."""
    return read_scalars(run_dir, tags)[0]


def safe_filename(text: str) -> str:
    """Env ids such as `ALE/Pong-v5` or `procgen:coinrun` made safe as a file name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text)


def refuse_overwrite(paths: list[Path], flag: str = "--overwrite") -> None:
    existing = [str(p) for p in paths if p.exists()]
    if existing:
        shown = ", ".join(existing[:3]) + (" ..." if len(existing) > 3 else "")
        raise UsageError(f"would overwrite {shown}; pass {flag} to allow it")


# ----------------------------------------------------------------------------- exported runs
# export.py writes one file per finished run: a first line that says what it is, the run's metadata as
# `# name: JSON value` lines, then a CSV of its episodes, gzip-compressed.

EXPORT_SUFFIX = ".csv.gz"
EXPORT_FIRST_LINE = "# benchmark/export.py: one run's episodes, format 1"
EXPORT_COLUMNS = ["kind", "global_step", "episodic_return", "episodic_length"]


def is_export(path: Path) -> bool:
    return path.name.endswith(EXPORT_SUFFIX) and path.is_file()


def read_export_text(text: str, header_only: bool = False) -> tuple[dict, list[list[str]]]:
    """An export's metadata and its CSV rows (as text); ValueError if the text is not an export."""
    import csv

    lines = text.splitlines()
    if not lines or lines[0] != EXPORT_FIRST_LINE:
        raise ValueError("not a file of benchmark/export.py (its first line differs)")
    meta, i = {}, 1
    while i < len(lines) and lines[i].startswith("# "):
        name, sep, value = lines[i][2:].partition(": ")
        if not sep:
            raise ValueError(f"line {i + 1} is not `# name: value`")
        meta[name] = json.loads(value)
        i += 1
    if header_only:
        return meta, []
    rows = list(csv.reader(lines[i:]))
    if not rows or rows[0] != EXPORT_COLUMNS:
        raise ValueError(f"its CSV header is not {','.join(EXPORT_COLUMNS)}")
    return meta, rows[1:]


def read_export(path: Path, header_only: bool = False) -> tuple[dict, list[list[str]]]:
    """read_export_text of a file; OSError, EOFError (a truncated file) or ValueError if it cannot be read."""
    import gzip

    with gzip.open(path, "rt", encoding="utf-8", newline="") as f:
        if not header_only:
            return read_export_text(f.read())
        head = []
        for line in f:
            if head and not line.startswith("# "):
                break
            head.append(line)
        return read_export_text("".join(head), header_only=True)
