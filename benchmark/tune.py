"""Bayesian hyperparameter search for a training script, resumable and shared by several workers (Optuna).

Usage:
    python benchmark/tune.py --script vsop_continuous.py --env-ids Pendulum-v1 --seeds 1 2 \\
        --trials 100 --storage sqlite:///vsop.db --study-name vsop-pendulum --best-config best.toml \\
        -- --total-timesteps 100000 --no-cuda
    python benchmark/tune.py --storage sqlite:///vsop.db --study-name vsop-pendulum --show --plots plots
    python benchmark/tune.py --storage sqlite:///vsop.db --study-name vsop-pendulum --show \\
        --test-seeds 3 4 5 6 7 --script vsop_continuous.py

Needs the `tune` extra (Optuna); `uv sync` installs it with the dev environment.

The paper's protocol (Appendix E.2, after Eimer et al. 2023): a study of 100
trials per algorithm and suite, each trial trained on a few seeds (2), and the
best configuration then tested on other seeds (20).

A study is one script, one or more env ids, the seeds of each trial, a trial
budget (`--trials`) and the step budget of each run (`--total-timesteps` among
the extra arguments, else the script's default).  Everything after `--` goes to
every run, and a search-space dimension fixed there (`-- --num-steps 256`) is
not searched.  A trial runs the script once per env id and seed, one run after
another, as the command a user would type:

    PYTHON SCRIPT --env-id ENV --seed SEED --exp-name STUDY-trialN [--config BASE] [--FLAG VALUE ...] [EXTRA...]

in `--cwd` (default `tuning/STUDY`), so that its run folder lands in
`CWD/runs/` and its log in `CWD/runs/tune_logs/`.  The commands, run folders,
logs, the worker (host and process id), the hyperparameters and each run's
score are the trial's user attributes.  The trial's value, which the search
maximises, is the mean over its runs of the final return (the mean return of
the last `--last-n` episodes, all of them if a run has fewer); with more than
one env id each run's final return is first normalised, (score - random) /
(reference - random), with the reference scores of benchmark/report.py
(`--reference`).

Search space (`--space`, printed at the start; the paper's Table 4):
  num_envs, num_steps    2^x for integer x in [2, 8]
  gae_lambda             [0, 1] rounded to 0.002
  learning_rate          [1e-4, 1e-3] rounded to 5e-5
  max_grad_norm          [0.2, 5.0] rounded to 0.1
  num_minibatches        2^x for integer x in [0, 6]
  update_epochs          integer in [1, 10]
  width                  2^x for integer x in [6, 10]
  dropout_rate           [0, 0.2] rounded to 0.005 (not in Table 4: our choice)
  ent_coef               log-uniform in [1e-5, 1e-1], 2 significant digits (our choice)
Presets: `gymnax` (the default) is Table 4 as printed; `mujoco` is Table 4
without num_envs and num_steps, which are fixed at 1 and 2048 as in the
paper's MuJoCo search; `procgen` is Appendix E.3's list (learning rate, GAE
lambda, minibatches, epochs, dropout rate, entropy coefficient), for which the
paper gives no ranges: Table 4's ranges where it has the dimension, and the
dropout and entropy ranges above, are our choice.  A dimension the script's
Args does not have (dropout_rate for PPO) is left out.  `--search NAME...`
adds dimensions, `--no-search NAME...` removes them (they keep the script's
default or the base config's value), `--range NAME=LO:HI` (floats:
`LO:HI:STEP`; 2^x dimensions: powers of two, `--range num_steps=64:1024`)
changes a range.  `--base-config FILE` is every run's `--config`; searched
values override it.

A batch (num_envs * num_steps) that num_minibatches does not divide is
repaired when num_minibatches is searched: the trial uses the largest divisor
of the batch not above the sampled value (the repair is a trial attribute).
A trial that cannot train at all (a fixed num_minibatches that does not divide
the batch, a batch larger than the step budget) is skipped without a run and
marked pruned, which the TPE sampler counts as worse than every finished trial.

Samplers (`--sampler`): `tpe` (default; multivariate TPE that treats the
running trials of other workers as bad, so that workers do not all try the same
point), `gp` (Gaussian process, as in the paper's Bayesian optimisation; it
does not see other workers' running trials) or `random`; the first
`--startup-trials` trials are random.  `--prune` stops a trial early whose best
intermediate value is below the median of the finished trials at the same
point (median pruning): each run's return so far is read from its tensorboard
folder every `--poll` seconds at `--prune-points` points of its budget, and the
intermediate value after run r at step g is the mean over runs 1..r-1's final
returns and run r's mean return of the last N episodes up to step g (reported
at step (r - 1) * total_timesteps + g); no trial is pruned before
`--prune-startup` trials have finished or in the first `--prune-warmup` of its
first run.

Storage (`--storage`): an Optuna RDB URL, `sqlite:///tuning/optuna.db` by
default (a relative path: relative to the current directory), or
`postgresql://user:password@host/db` (with a driver such as psycopg2
installed), or `journal:PATH` for Optuna's journal file, which also works on
NFS.  Workers with the same `--storage` and `--study-name` share one study:
start the same command on several machines (pointing at one PostgreSQL
server, or at one journal file on a shared file system; SQLite is for one
machine) or several times on one, and each worker runs trials until the study
has `--trials` finished (complete or pruned) or running trials.  Running the
command again resumes the study; a study started with another script, env ids,
seeds, extra arguments, base config or search space is refused.  A crashed run
(or one that diverged, exit 3) marks its trial failed, with the reason and the
log's path as trial attributes, and the study goes on; failed trials do not
count towards the budget, and a worker stops after `--max-failures` failed
trials in a row.  Ctrl-C or SIGTERM stops the running run, marks its trial
failed and exits 130; with an RDB storage a worker killed outright leaves a
running trial that the next worker marks failed after five minutes without a
heartbeat (a journal file has no heartbeat: such a trial stays running and
counts towards the budget).

Output: while a run goes, a line every `--status-every` seconds (its step,
SPS and latest return, from its log), and one when it ends (its final return
and SPS); one line per finished trial (its value, the best so far, the trials
left and, once a trial has run, about how long they may take); at the end,
or with `--show` (which runs nothing), the best trial, and its
hyperparameters as a TOML file for the script's `--config`
(`--best-config`, default CWD/best.toml): the base config, the fixed
dimensions and the searched values, so `SCRIPT --config best.toml` reproduces
the trial's hyperparameters.  `--plots DIR` writes Optuna's optimisation
history, parameter importances (PED-ANOVA), slice plot and, with pruning,
intermediate values as PNG.  `--test-seeds 3 4 5 ...` runs the best config on
those seeds through benchmark/run.py in CWD/test (locally with
`--test-workers`, or on Ray with `--ray-address`), with the study's extra
arguments, and reports them with benchmark/report.py in CWD/test/report_trialN.

Exit codes: 0 the study has its trials (or `--show` worked); 1 the worker
stopped after `--max-failures` failed trials, no trial has finished, or a
test run failed; 2 bad input; 130 stopped by a signal.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
import tomllib
import typing
import warnings
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import (
    RETURN_TAG,
    ArgumentParser,
    UsageError,
    check_extra_args,
    child_env,
    exit_on_usage_error,
    find_run_folder,
    format_duration,
    format_status,
    import_script,
    last_line,
    log_status,
    normalise_args,
    read_scalars,
    safe_filename,
    split_extra_args,
    warn,
)

BENCHMARK_DIR = Path(__file__).resolve().parent
DEFAULT_STORAGE = "sqlite:///tuning/optuna.db"
LOG_DIR = "tune_logs"
STOP_TIMEOUT = 30.0  # seconds a stopped run gets to exit before it is killed
HEARTBEAT_INTERVAL = 60  # seconds; an RDB trial without a heartbeat for GRACE_PERIOD is stale
GRACE_PERIOD = 300
SPEC_ATTR = "tune"  # the study's user attribute that holds what the study is
RUN_FOLDER = re.compile(r"run folder (\S+)")


# ----------------------------------------------------------------------------- search space


def _decimals(x: float) -> int:
    exponent = Decimal(repr(float(x))).normalize().as_tuple().exponent
    return max(0, -int(exponent))


@dataclass(frozen=True)
class Dimension:
    """One hyperparameter: an Args field and how its values are drawn.

    kind "pow2": 2^x for integer x in [low, high]; "int": an integer in [low, high];
    "float": uniform in [low, high], on the grid low + k * step when step is given;
    "log": log-uniform in [low, high], rounded to `digits` significant digits.
    """

    name: str
    kind: str
    low: float
    high: float
    step: float | None = None
    digits: int = 2
    note: str = ""

    @property
    def param(self) -> str:
        """The name of the Optuna parameter: the exponent for 2^x dimensions."""
        return f"log2_{self.name}" if self.kind == "pow2" else self.name

    def value(self, raw):
        """The hyperparameter for the Optuna parameter's value `raw`."""
        if self.kind == "pow2":
            return 2 ** int(raw)
        if self.kind == "int":
            return int(raw)
        if self.kind == "log":
            return min(max(float(f"{float(raw):.{self.digits}g}"), self.low), self.high)
        if self.step is None:
            return float(raw)
        k = round((float(raw) - self.low) / self.step)
        k = min(max(k, 0), math.floor((self.high - self.low) / self.step + 1e-9))
        return round(self.low + k * self.step, max(_decimals(self.step), _decimals(self.low)))

    def suggest(self, trial):
        if self.kind in ("pow2", "int"):
            return self.value(trial.suggest_int(self.param, int(self.low), int(self.high)))
        if self.kind == "log":
            return self.value(trial.suggest_float(self.param, self.low, self.high, log=True))
        return self.value(trial.suggest_float(self.param, self.low, self.high, step=self.step))

    def values(self) -> list:
        """Every value the dimension can take (not for continuous kinds)."""
        if self.kind in ("pow2", "int"):
            return [self.value(x) for x in range(int(self.low), int(self.high) + 1)]
        if self.kind == "float" and self.step is not None:
            n = math.floor((self.high - self.low) / self.step + 1e-9)
            return [self.value(self.low + k * self.step) for k in range(n + 1)]
        raise ValueError(f"{self.name} is continuous")

    def describe(self) -> str:
        if self.kind == "pow2":
            lo, hi = int(self.low), int(self.high)
            text = f"2^x for integer x in [{lo}, {hi}] ({2**lo} ... {2**hi})"
        elif self.kind == "int":
            text = f"integer in [{int(self.low)}, {int(self.high)}]"
        elif self.kind == "log":
            text = f"log-uniform in [{self.low:g}, {self.high:g}], {self.digits} significant digits"
        else:
            text = f"[{self.low:g}, {self.high:g}]" + (f" rounded to {self.step:g}" if self.step else "")
        return text + (f" ({self.note})" if self.note else "")

    def spec(self) -> dict:
        return {"name": self.name, "kind": self.kind, "low": self.low, "high": self.high, "step": self.step}


# The paper's Table 4, plus the two ProcGen dimensions of Appendix E.3 whose ranges are our choice.
CATALOGUE: dict[str, Dimension] = {
    d.name: d
    for d in (
        Dimension("num_envs", "pow2", 2, 8),
        Dimension("num_steps", "pow2", 2, 8),
        Dimension("gae_lambda", "float", 0.0, 1.0, 0.002),
        Dimension("learning_rate", "float", 1e-4, 1e-3, 5e-5),
        Dimension("max_grad_norm", "float", 0.2, 5.0, 0.1),
        Dimension("num_minibatches", "pow2", 0, 6),
        Dimension("update_epochs", "int", 1, 10),
        Dimension("width", "pow2", 6, 10),
        Dimension("dropout_rate", "float", 0.0, 0.2, 0.005, note="our choice"),
        Dimension("ent_coef", "log", 1e-5, 1e-1, note="our choice"),
    )
}
TABLE4 = [
    "num_envs",
    "num_steps",
    "gae_lambda",
    "learning_rate",
    "max_grad_norm",
    "num_minibatches",
    "update_epochs",
    "width",
]


@dataclass(frozen=True)
class Preset:
    dims: tuple[str, ...]
    fixed: dict = field(default_factory=dict)
    about: str = ""


PRESETS = {
    "gymnax": Preset(tuple(TABLE4), {}, "the paper's Table 4 as printed"),
    "mujoco": Preset(
        tuple(d for d in TABLE4 if d not in ("num_envs", "num_steps")),
        {"num_envs": 1, "num_steps": 2048},
        "Table 4 with num_envs and num_steps fixed at 1 and 2048, as in the paper's MuJoCo search",
    ),
    "procgen": Preset(
        ("learning_rate", "gae_lambda", "num_minibatches", "update_epochs", "dropout_rate", "ent_coef"),
        {},
        "Appendix E.3's dimensions; Table 4's ranges where it has them, the rest our choice",
    ),
}


def dim_name(text: str) -> str:
    name = text.strip().lstrip("-").replace("-", "_")
    if name not in CATALOGUE:
        raise UsageError(f"unknown search dimension {text!r} (known: {', '.join(CATALOGUE)})")
    return name


def parse_range(text: str) -> Dimension:
    """`NAME=LO:HI` or `NAME=LO:HI:STEP`, in the dimension's own units (values, not exponents)."""
    name, eq, rest = text.partition("=")
    if not eq:
        raise UsageError(f"--range {text}: expected NAME=LO:HI")
    base = CATALOGUE[dim_name(name)]
    parts = rest.split(":")
    if len(parts) not in (2, 3) or (len(parts) == 3 and base.kind != "float"):
        raise UsageError(f"--range {text}: expected NAME=LO:HI" + (":STEP" if base.kind == "float" else ""))
    try:
        numbers = [float(p) for p in parts]
    except ValueError:
        raise UsageError(f"--range {text}: not a number") from None
    lo, hi = numbers[:2]
    if not lo <= hi:
        raise UsageError(f"--range {text}: LO must not exceed HI")
    if base.kind == "pow2":
        exps = []
        for v in (lo, hi):
            if v < 1 or v != int(v) or int(v) & (int(v) - 1):
                raise UsageError(f"--range {text}: {base.name} takes powers of two, not {v:g}")
            exps.append(int(v).bit_length() - 1)
        return dataclasses.replace(base, low=exps[0], high=exps[1], note="")
    if base.kind == "int":
        if lo != int(lo) or hi != int(hi):
            raise UsageError(f"--range {text}: {base.name} takes integers")
        return dataclasses.replace(base, low=int(lo), high=int(hi), note="")
    if base.kind == "log":
        if lo <= 0:
            raise UsageError(f"--range {text}: a log-uniform range needs LO > 0")
        return dataclasses.replace(base, low=lo, high=hi, note="")
    step = numbers[2] if len(numbers) == 3 else base.step
    if step is not None and not step > 0:
        raise UsageError(f"--range {text}: STEP must be positive")
    if step is not None and hi - lo < step and hi > lo:
        raise UsageError(f"--range {text}: the range is narrower than its step {step:g}")
    return dataclasses.replace(base, low=lo, high=hi, step=step, note="")


@dataclass
class Space:
    dims: list[Dimension]
    fixed: dict  # field -> value that every trial passes as a flag (a preset's fixed values)
    extra_fixed: dict  # field -> value fixed by the extra arguments
    notes: list[str]  # one line per dimension left out, and why
    preset: str

    def describe(self, script: str) -> str:
        lines = [f"search space: preset {self.preset} ({PRESETS[self.preset].about}), {len(self.dims)} dimensions:"]
        width = max([len(d.name) for d in self.dims] + [len(n.split(" ", 1)[0]) for n in self.notes] + [1])
        lines += [f"  {d.name:<{width}}  {d.describe()}" for d in self.dims]
        lines += [f"  {name:<{width}}  fixed at {value!r}" for name, value in self.fixed.items()]
        lines += [
            f"  {name:<{width}}  fixed at {value!r} by the extra arguments" for name, value in self.extra_fixed.items()
        ]
        for note in self.notes:
            name, _, why = note.partition(" ")
            lines.append(f"  {name:<{width}}  {why}")
        return "\n".join(lines)


def build_space(
    preset: str,
    search: list[str],
    no_search: list[str],
    ranges: list[Dimension],
    fields: dict[str, type],
    extra_values: dict,
    script: str = "the script",
) -> Space:
    """The dimensions a study searches: the preset's, plus `search`, minus `no_search`, minus those fixed by
    the extra arguments; dimensions the script's Args lacks are left out (an error if asked for by name)."""
    p = PRESETS[preset]
    names = list(p.dims)
    wanted = [dim_name(n) for n in search]
    for name in wanted:
        if name not in fields:
            raise UsageError(f"--search {name}: {script} has no such field")
        if name not in names:
            names.append(name)
    dropped = {dim_name(n) for n in no_search}
    by_range = {d.name: d for d in ranges}
    notes = []
    dims = []
    for name in names:
        if name in dropped:
            notes.append(f"{name} not searched (--no-search)")
        elif name not in fields:
            notes.append(f"{name} left out: {script} has no such field")
        elif name in extra_values:
            pass  # described as fixed by the extra arguments
        else:
            dims.append(by_range.get(name, CATALOGUE[name]))
    for name in by_range:
        if name not in {d.name for d in dims}:
            raise UsageError(f"--range {name}: {name} is not searched (add it with --search {name})")
    fixed = {
        k: v for k, v in p.fixed.items() if k in fields and k not in extra_values and k not in {d.name for d in dims}
    }
    extra_fixed = {k: v for k, v in extra_values.items() if k in CATALOGUE}
    if not dims:
        raise UsageError("the search space is empty: every dimension is left out or fixed")
    return Space(dims, fixed, extra_fixed, notes, preset)


def repair_minibatches(sampled: int, batch: int) -> int:
    """The largest divisor of `batch` that is not above the sampled number of minibatches."""
    return max(d for d in range(1, sampled + 1) if batch % d == 0)


# ----------------------------------------------------------------------------- the training script


@dataclass
class ScriptInfo:
    path: Path
    types: dict[str, type]  # Args field -> its type
    defaults: dict  # Args field -> its default

    @property
    def name(self) -> str:
        return self.path.name


def inspect_script(path: Path) -> ScriptInfo:
    """Import a training script (its `__main__` part does not run) and read the fields of its Args."""
    module = import_script(path, f"_tuned_{safe_filename(path.stem)}")
    args_cls = getattr(module, "Args", None)
    if args_cls is None or not dataclasses.is_dataclass(args_cls):
        raise UsageError(f"{path} has no dataclass Args: not a training script of this repository")
    hints = typing.get_type_hints(args_cls)
    instance = args_cls()
    names = [f.name for f in dataclasses.fields(args_cls)]
    return ScriptInfo(path, {n: hints[n] for n in names}, {n: getattr(instance, n) for n in names})


def plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def flag_value(value) -> str:
    return repr(value) if isinstance(value, float) else str(value)


def coerce(info: ScriptInfo, name: str, value):
    """A value for field `name`, typed as the script's Args types it (ints as ints, floats as floats)."""
    hint = info.types.get(name)
    try:
        if hint is bool:
            return value if isinstance(value, bool) else str(value).lower() in ("true", "1")
        if hint is int:
            return int(value)
        if hint is float:
            return float(value)
    except ValueError:
        raise UsageError(f"{flag(name)} {value}: not a valid {hint.__name__}") from None
    return value


def extra_values(extra: list[str], info: ScriptInfo) -> dict:
    """Values of Args fields that the extra arguments set (the last occurrence of a flag counts)."""
    out = {}
    for name_flag, values in normalise_args(extra):
        name = name_flag.lstrip("-").replace("-", "_")
        if name in info.types and len(values) == 1:
            out[name] = coerce(info, name, values[0])
    return out


def read_base_config(path: Path | None, info: ScriptInfo) -> dict:
    if path is None:
        return {}
    try:
        values = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise UsageError(f"--base-config {path}: {e}") from None
    unknown = [k for k in values if k not in info.types or k in ("config", "env_id", "seed", "exp_name")]
    if unknown:
        raise UsageError(f"--base-config {path}: {info.name} has no field {unknown[0]!r} (or tune.py sets it)")
    return {k: coerce(info, k, v) for k, v in values.items()}


# ----------------------------------------------------------------------------- scores


def final_return(returns: list[float], last_n: int) -> float:
    return float(sum(returns[-last_n:]) / len(returns[-last_n:]))


def normalise(score: float, env_id: str, reference: dict | None) -> float:
    if not reference:
        return score
    lo, hi = reference[env_id]
    return (score - lo) / (hi - lo)


def returns_up_to(points: list[tuple[int, float, float]], step: float) -> list[float]:
    return [value for s, _, value in points if s <= step]


def intermediate_value(finished: list[float], current: list[float], env_id: str, reference, last_n: int):
    """Mean over the runs done (their normalised final returns) and the running one (its return so far)."""
    scores = list(finished)
    if current:
        scores.append(normalise(final_return(current, last_n), env_id, reference))
    return sum(scores) / len(scores) if scores else None


# ----------------------------------------------------------------------------- storage


def open_storage(url: str):
    import optuna

    if url.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend, JournalStorage

        path = Path(url[len("journal:") :].removeprefix("//"))
        if not path.name:
            raise UsageError(f"--storage {url}: give a file, journal:PATH")
        path.parent.mkdir(parents=True, exist_ok=True)
        return JournalStorage(JournalFileBackend(str(path)))
    if "://" not in url:
        raise UsageError(f"--storage {url}: expected an RDB URL (sqlite:///FILE, postgresql://...) or journal:PATH")
    engine_kwargs = {}
    if url.startswith("sqlite:///"):
        db = url[len("sqlite:///") :]
        if db and db != ":memory:":
            Path(db).parent.mkdir(parents=True, exist_ok=True)
        engine_kwargs = {"connect_args": {"timeout": 60}}  # several workers on one file wait for its lock
    for attempt in range(5):
        try:
            return optuna.storages.RDBStorage(
                url, engine_kwargs=engine_kwargs, heartbeat_interval=HEARTBEAT_INTERVAL, grace_period=GRACE_PERIOD
            )
        except ImportError as e:  # the URL's database driver
            raise UsageError(f"--storage {url}: {e}") from None
        except Exception as e:  # two workers creating the tables at once; a wrong URL; a server that does not answer
            error = e
            time.sleep(0.5 * (attempt + 1))
    message = str(error).strip().splitlines()[0] if str(error).strip() else ""
    raise UsageError(f"--storage {url}: {type(error).__name__}: {message}")


# ----------------------------------------------------------------------------- trials


class TrialFailed(Exception):
    """A run of the trial failed; the trial is marked failed and the study goes on."""


class Stop(Exception):
    """The worker was asked to stop by a signal."""


@dataclass
class Study:
    """What one worker knows about the study it works on."""

    info: ScriptInfo
    env_ids: list[str]
    seeds: list[int]
    extra: list[str]
    base_config: Path | None
    base_values: dict
    space: Space
    reference: dict | None
    last_n: int
    cwd: Path
    study_name: str
    python: str
    threads: int
    total_timesteps: int
    trials: int
    prune: bool = False
    prune_points: int = 10
    poll: float = 10.0
    status_every: float = 60.0
    worker: str = field(default_factory=lambda: f"{socket.gethostname()}:{os.getpid()}")

    def spec(self) -> dict:
        """What defines the study: workers that share it must agree on all of it."""
        spec = {
            "script": self.info.name,
            "env_ids": self.env_ids,
            "seeds": self.seeds,
            "last_n": self.last_n,
            "extra": normalise_args(self.extra),
            "base_config": self.base_values,
            "space": [d.spec() for d in self.space.dims],
            "fixed": {**self.space.fixed, **self.space.extra_fixed},
            "reference": self.reference,
        }
        return json.loads(json.dumps(spec))

    def describe(self) -> dict:
        """The spec plus what a later `--show` or `--test-seeds` needs (not compared between workers)."""
        return {
            **self.spec(),
            "script_path": str(self.info.path),
            "extra_args": self.extra,
            "preset": self.space.preset,
        }


def batch_problem(values: dict) -> str | None:
    batch = values["num_envs"] * values["num_steps"]
    if batch % values["num_minibatches"]:
        return f"num_envs * num_steps = {batch} is not divisible by num_minibatches {values['num_minibatches']}"
    if values["total_timesteps"] < batch:
        return f"a batch (num_envs * num_steps = {batch}) is larger than total_timesteps {values['total_timesteps']}"
    return None


def count_states(study) -> dict[str, int]:
    from collections import Counter

    return dict(Counter(t.state.name for t in study.get_trials(deepcopy=False)))


def budget_used(study, before: int | None = None) -> int:
    """Trials that count towards the budget (finished, pruned, running or waiting), those numbered below
    `before` if given."""
    from optuna.trial import TrialState

    states = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING, TrialState.WAITING)
    trials = study.get_trials(deepcopy=False, states=states)
    return sum(1 for t in trials if before is None or t.number < before)


def study_eta(study, left: int) -> str:
    """The time the trials left may take, at the mean duration of the study's trials that ran to their end
    or were pruned (skipped ones ran nothing), shared among the workers running now (this one and those
    with a running trial); empty while no trial has such a duration."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED))
    durations = [t.duration.total_seconds() for t in trials if t.duration and "skipped" not in t.user_attrs]
    if not left or not durations:
        return ""
    mean = sum(durations) / len(durations)
    workers = 1 + len(study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)))
    rounds = math.ceil(left / workers)
    pace = f"{format_duration(mean)} a trial, {plural(workers, 'worker')}"
    return f", about {format_duration(mean * rounds)} to go ({pace})"


def stop_child(proc: subprocess.Popen) -> None:
    """SIGTERM (the scripts save a checkpoint and exit), then SIGKILL after STOP_TIMEOUT seconds."""
    if proc.poll() is not None:
        return
    try:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=STOP_TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    except ProcessLookupError:
        pass


def find_run_dir(log: Path, cwd: Path, env_id: str, exp_name: str, seed: int, started: float) -> Path | None:
    try:
        for line in log.read_text(errors="replace").splitlines():
            if m := RUN_FOLDER.search(line):
                return (cwd / m[1]).resolve()
    except OSError:
        pass
    return find_run_folder(cwd / "runs", env_id, exp_name, seed, started)


def exit_reason(rc: int, log: Path) -> str:
    what = {2: "bad input", 3: "diverged", 75: "stopped by a signal", 130: "stopped by a signal"}.get(rc, "crashed")
    if rc < 0:
        what = f"killed by signal {-rc}"
    line = last_line(log)
    return f"{what} (exit {rc})" + (f": {line}" if line else "")


class TrialRunner:
    """One trial: every env id and seed of the study, one run after another, as separate processes."""

    def __init__(self, s: Study, trial):
        self.s = s
        self.trial = trial
        self.exp_name = f"{safe_filename(s.study_name)}-trial{trial.number}"
        self.finished: list[float] = []  # the normalised final return of each run done
        self.records: list[dict] = []
        self.commands: list[str] = []
        self.logs: list[str] = []
        self.run_dirs: list[str] = []
        step = s.total_timesteps / s.prune_points
        self.points = [step * k for k in range(1, s.prune_points + 1)]  # where each run reports

    def attr(self, key: str, value) -> None:
        self.trial.set_user_attr(key, value)

    def fail(self, env_id: str, seed: int, reason: str, log: Path):
        self.attr("failure", f"{env_id} seed {seed}: {reason}")
        self.attr("log", str(log))
        return TrialFailed(self.trial.user_attrs["failure"])

    def hyperparameters(self) -> dict:
        """The trial's values of the searched dimensions, the number of minibatches repaired to divide the batch."""
        import optuna

        s = self.s
        sampled = {d.name: d.suggest(self.trial) for d in s.space.dims}
        hyper = dict(sampled)
        known = {**s.info.defaults, **s.base_values, **s.space.fixed, **s.space.extra_fixed, **hyper}
        known["total_timesteps"] = s.total_timesteps
        if "num_minibatches" in sampled and "num_envs" in known and "num_steps" in known:
            repaired = repair_minibatches(sampled["num_minibatches"], known["num_envs"] * known["num_steps"])
            if repaired != sampled["num_minibatches"]:
                self.attr("repaired", {"num_minibatches": [sampled["num_minibatches"], repaired]})
                hyper["num_minibatches"] = known["num_minibatches"] = repaired
        self.attr("hyperparameters", hyper)
        if all(k in known for k in ("num_envs", "num_steps", "num_minibatches")):
            problem = batch_problem(known)
            if problem:
                self.attr("skipped", problem)
                raise optuna.TrialPruned(problem)
        return hyper

    def __call__(self) -> float:
        s = self.s
        self.attr("worker", s.worker)
        if budget_used(self.trial.study, before=self.trial.number) >= s.trials:
            self.attr("failure", "over the budget: another worker started the last trial at the same time")
            raise TrialFailed("over budget")
        flags = []
        for name, value in {**s.space.fixed, **self.hyperparameters()}.items():
            flags += [flag(name), flag_value(value)]
        (s.cwd / "runs" / LOG_DIR).mkdir(parents=True, exist_ok=True)
        runs = [(env_id, seed) for env_id in s.env_ids for seed in s.seeds]
        self.num_runs = len(runs)
        for r, (env_id, seed) in enumerate(runs):
            self.run(r, env_id, seed, flags, last=r + 1 == len(runs))
        return sum(self.finished) / len(self.finished)

    def note_run_dir(self, log: Path, env_id: str, seed: int, started: float) -> Path | None:
        run_dir = find_run_dir(log, self.s.cwd, env_id, self.exp_name, seed, started)
        if run_dir is not None:
            self.run_dirs.append(str(run_dir))
            self.attr("run_dirs", self.run_dirs)
        return run_dir

    def report(self, r: int, env_id: str, run_dir: Path, next_point: int, upto_end: bool) -> int:
        """Report the intermediate values that the run's logs now cover; returns the next point to report."""
        try:
            data, last = read_scalars(run_dir, (RETURN_TAG,))
        except Exception:  # an event file being written: try again at the next poll
            return next_point
        while next_point < len(self.points) and (upto_end or last >= self.points[next_point]):
            g = self.points[next_point]
            current = returns_up_to(data[RETURN_TAG], g)
            value = intermediate_value(self.finished, current, env_id, self.s.reference, self.s.last_n)
            if value is not None:
                self.trial.report(value, int(r * self.s.total_timesteps + g))
            next_point += 1
        return next_point

    def prune(self, env_id: str, seed: int, log: Path):
        import optuna

        self.attr("pruned_at", {"env_id": env_id, "seed": seed, "log": str(log)})
        return optuna.TrialPruned()

    def run(self, r: int, env_id: str, seed: int, flags: list[str], last: bool) -> None:
        s = self.s
        cmd = [s.python, str(s.info.path), "--env-id", env_id, "--seed", str(seed), "--exp-name", self.exp_name]
        if s.base_config is not None:
            cmd += ["--config", str(s.base_config)]
        cmd += flags + s.extra
        log = s.cwd / "runs" / LOG_DIR / f"{self.exp_name}__{safe_filename(env_id)}__{seed}.log"
        self.commands.append(shlex.join(cmd))
        self.logs.append(str(log))
        self.attr("commands", self.commands)
        self.attr("logs", self.logs)
        started = time.time()
        with log.open("w") as out:
            proc = subprocess.Popen(
                cmd,
                cwd=s.cwd,
                env=child_env(s.threads),
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,  # a terminal's Ctrl-C reaches tune.py, which stops the run itself
            )
        run_dir, next_point = None, 0
        which = f"trial {self.trial.number} run {r + 1}/{self.num_runs} ({env_id} seed {seed})"
        next_status = time.monotonic() + s.status_every
        try:
            while True:
                try:
                    rc = proc.wait(timeout=min(s.poll, s.status_every or s.poll))
                    break
                except subprocess.TimeoutExpired:
                    pass
                if s.status_every and time.monotonic() >= next_status:
                    next_status = time.monotonic() + s.status_every
                    status = format_status(log_status(log))
                    print(f"{which}: {status} ({format_duration(time.time() - started)})", flush=True)
                if run_dir is None:
                    run_dir = self.note_run_dir(log, env_id, seed, started)
                if s.prune and run_dir is not None:
                    next_point = self.report(r, env_id, run_dir, next_point, upto_end=False)
                    if self.trial.should_prune():
                        stop_child(proc)
                        raise self.prune(env_id, seed, log)
        except (KeyboardInterrupt, Stop):
            stop_child(proc)
            self.attr("failure", f"{env_id} seed {seed}: stopped by a signal")
            self.attr("log", str(log))
            raise
        if run_dir is None:
            run_dir = self.note_run_dir(log, env_id, seed, started)
        if rc != 0:
            raise self.fail(env_id, seed, exit_reason(rc, log), log)
        if run_dir is None:
            raise self.fail(env_id, seed, "no run folder found (the log names none)", log)
        returns = [v for _, _, v in read_scalars(run_dir, (RETURN_TAG,))[0][RETURN_TAG]]
        if not returns:
            raise self.fail(env_id, seed, "no episode finished (raise --total-timesteps)", log)
        if s.prune and not last:
            next_point = self.report(r, env_id, run_dir, next_point, upto_end=True)
        score = final_return(returns, s.last_n)
        sps = log_status(log).get("sps")
        print(
            f"{which}: final return {score:.6g} over {plural(len(returns), 'episode')}"
            f"{f', {sps:,} SPS' if sps else ''}, in {format_duration(time.time() - started)}",
            flush=True,
        )
        self.finished.append(normalise(score, env_id, s.reference))
        self.records.append(
            {"env_id": env_id, "seed": seed, "final_return": score, "normalised": self.finished[-1]}
            | {"episodes": len(returns)}
        )
        self.attr("scores", self.records)
        if s.prune and not last and self.trial.should_prune():
            raise self.prune(env_id, seed, log)


# ----------------------------------------------------------------------------- the best trial


def toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        text = repr(value)
        return text if any(c in text for c in ".en") else text + ".0"
    if isinstance(value, str):
        return json.dumps(value)
    raise TypeError(f"cannot write {value!r} to TOML")


def best_config_values(spec: dict, trial) -> dict:
    """The base config, then the fixed dimensions, then the searched values: what --config needs."""
    return {**(spec.get("base_config") or {}), **spec.get("fixed", {}), **trial.user_attrs.get("hyperparameters", {})}


def write_best_config(path: Path, study, trial) -> Path:
    spec = study.user_attrs.get(SPEC_ATTR, {})
    values = best_config_values(spec, trial)
    extra = shlex.join(spec.get("extra_args", []))
    header = [
        f"# {spec.get('script', 'the script')}: the best trial ({trial.number}) of study {study.study_name!r},",
        f"# value {trial.value:.6g} over {', '.join(spec.get('env_ids', []))}, seeds {spec.get('seeds')}.",
    ]
    if extra:
        header.append(f"# Tuned with the extra arguments: {extra}")
    body = [f"{k} = {toml_value(v)}" for k, v in values.items()]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(header + body) + "\n")
    return path


def format_best(study, trial) -> str:
    spec = study.user_attrs.get(SPEC_ATTR, {})
    n = len(spec.get("env_ids", [])) * len(spec.get("seeds", []))
    what = "normalised final return" if spec.get("reference") else "final return"
    lines = [
        f"best trial {trial.number}: value {trial.value:.6g} (mean {what} over {plural(n, 'run')}, "
        f"last {spec.get('last_n')} episodes each), worker {trial.user_attrs.get('worker', '?')}"
    ]
    for k, v in trial.user_attrs.get("hyperparameters", {}).items():
        lines.append(f"  {k} = {toml_value(v)}")
    for record, run_dir in zip(trial.user_attrs.get("scores", []), trial.user_attrs.get("run_dirs", [])):
        lines.append(f"  {record['env_id']} seed {record['seed']}: {record['final_return']:.6g}  {run_dir}")
    return "\n".join(lines)


def format_counts(study) -> str:
    counts = count_states(study)
    order = ("COMPLETE", "PRUNED", "FAIL", "RUNNING", "WAITING")
    parts = [f"{counts.get(s, 0)} {s.lower()}" for s in order if counts.get(s)]
    return f"study {study.study_name!r}: {plural(sum(counts.values()), 'trial')}" + (
        f" ({', '.join(parts)})" if parts else ""
    )


def complete_trials(study):
    from optuna.trial import TrialState

    return study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))


def write_plots(study, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    from optuna.importance import PedAnovaImportanceEvaluator
    from optuna.visualization import matplotlib as ovm

    out.mkdir(parents=True, exist_ok=True)
    plots = {
        "optimization_history": lambda: ovm.plot_optimization_history(study),
        "param_importances": lambda: ovm.plot_param_importances(study, evaluator=PedAnovaImportanceEvaluator()),
        "slice": lambda: ovm.plot_slice(study),
    }
    if any(t.intermediate_values for t in study.get_trials(deepcopy=False)):
        plots["intermediate_values"] = lambda: ovm.plot_intermediate_values(study)
    written = []
    for name, make in plots.items():
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                warnings.simplefilter("ignore", UserWarning)
                axes = make()
        except Exception as e:  # too few trials for importances, a study without finished trials, ...
            warn(f"--plots: no {name}.png: {type(e).__name__}: {e}")
            continue
        ax = axes.flat[0] if hasattr(axes, "flat") else axes
        path = out / f"{name}.png"
        ax.figure.savefig(path, dpi=100, bbox_inches="tight")
        plt.close(ax.figure)
        written.append(path)
    return written


def run_test_seeds(study, trial, args, cwd: Path, config: Path) -> int:
    """The best config on other seeds through run.py (local pool or Ray), then report.py on those runs."""
    spec = study.user_attrs.get(SPEC_ATTR, {})
    script = args.script or spec.get("script_path")
    if not script or not Path(script).is_file():
        raise UsageError(f"--test-seeds: the script {script or '?'} is not here; name it with --script")
    test_dir = cwd / "test"
    name = f"trial{trial.number}"
    test_config = test_dir / f"{name}.toml"
    test_dir.mkdir(parents=True, exist_ok=True)
    test_config.write_text(config.read_text())
    cmd = [sys.executable, str(BENCHMARK_DIR / "run.py"), "--scripts", str(Path(script).resolve())]
    cmd += ["--configs", str(test_config), "--env-ids", *spec["env_ids"], "--seeds", *map(str, args.test_seeds)]
    cmd += ["--cwd", str(test_dir), "--threads", str(args.threads)]
    if args.test_workers:
        cmd += ["--workers", str(args.test_workers)]
    if args.ray_address:
        cmd += ["--ray-address", args.ray_address]
    cmd += ["--", *spec.get("extra_args", [])]
    print(f"testing trial {trial.number} on seeds {' '.join(map(str, args.test_seeds))}: {shlex.join(cmd)}", flush=True)
    rc = subprocess.call(cmd)
    if rc != 0:
        warn(f"--test-seeds: run.py exited with {rc}")
        return 1
    report_dir = test_dir / f"report_{name}"
    cmd = [sys.executable, str(BENCHMARK_DIR / "report.py"), str(test_dir / "runs"), "--out", str(report_dir)]
    cmd += ["--exp-names", name, "--last-n", str(spec.get("last_n", 20)), "--overwrite"]
    print(f"reporting: {shlex.join(cmd)}", flush=True)
    rc = subprocess.call(cmd)
    if rc != 0:
        warn(f"--test-seeds: report.py exited with {rc}")
        return 1
    return 0


# ----------------------------------------------------------------------------- main


def parse_args(argv: list[str]):
    p = ArgumentParser(prog="tune.py", description=__doc__)
    p.add_argument("--script", help="the training script (vsop_continuous.py, ...)")
    p.add_argument("--env-ids", nargs="+", help="env ids of every trial")
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2], help="seeds of every trial")
    p.add_argument("--trials", type=int, default=100, help="the study's budget: finished (or pruned) trials")
    p.add_argument("--storage", default=DEFAULT_STORAGE, help="Optuna RDB URL or journal:PATH")
    p.add_argument("--study-name", help="the study (default: SCRIPT-ENV_IDS); the same name resumes it")
    p.add_argument("--cwd", type=Path, help="working directory of the runs (default: tuning/STUDY)")
    p.add_argument("--space", choices=sorted(PRESETS), default="gymnax", help="search-space preset")
    p.add_argument("--search", nargs="+", default=[], metavar="NAME", help="also search these dimensions")
    p.add_argument("--no-search", nargs="+", default=[], metavar="NAME", help="do not search these dimensions")
    p.add_argument("--range", nargs="+", default=[], metavar="NAME=LO:HI", help="change dimensions' ranges")
    p.add_argument("--base-config", type=Path, help="TOML config of every run (searched values override it)")
    p.add_argument("--last-n", type=int, default=20, help="episodes per run in its final return")
    p.add_argument(
        "--reference",
        type=Path,
        default=BENCHMARK_DIR / "reference_scores.csv",
        help="reference scores to normalise with when there are several env ids (default: report.py's)",
    )
    p.add_argument("--sampler", choices=("tpe", "gp", "random"), default="tpe", help="how trials are proposed")
    p.add_argument("--startup-trials", type=int, default=10, help="random trials before the sampler's model")
    p.add_argument("--sampler-seed", type=int, help="seed of this worker's sampler (give each worker its own)")
    p.add_argument("--prune", action="store_true", help="median pruning on intermediate returns")
    p.add_argument("--prune-startup", type=int, default=5, help="finished trials before any pruning")
    p.add_argument("--prune-warmup", type=float, default=0.25, help="share of the first run never pruned")
    p.add_argument("--prune-points", type=int, default=10, help="points of each run's budget that are reported")
    p.add_argument("--poll", type=float, default=10.0, help="seconds between reads of a running run's returns")
    p.add_argument(
        "--status-every", type=float, default=60.0, help="seconds between progress lines of a running run; 0: none"
    )
    p.add_argument(
        "--max-failures", type=int, default=3, help="stop this worker after this many failed trials in a row"
    )
    p.add_argument("--best-config", type=Path, help="where the best trial's TOML goes (default: CWD/best.toml)")
    p.add_argument("--show", action="store_true", help="run no trial: show the best one, write its config")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write Optuna's plots of the study as PNG")
    p.add_argument("--test-seeds", nargs="+", type=int, help="run the best config on these seeds (run.py, report.py)")
    p.add_argument("--test-workers", type=int, help="run.py's --workers for the test runs")
    p.add_argument("--ray-address", help="run the test runs on this Ray cluster (run.py's --ray-address)")
    p.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP threads per run; 0: library default")
    p.add_argument("--python", default=sys.executable, help="interpreter of the runs (default: this one)")
    own, extra = split_extra_args(argv)
    args = p.parse_args(own)
    args.extra = extra
    for name in ("trials", "last_n", "prune_points", "max_failures"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be at least 1")
    if args.startup_trials < 0 or args.prune_startup < 0 or args.threads < 0:
        raise UsageError("--startup-trials, --prune-startup and --threads must not be negative")
    if not 0 <= args.prune_warmup <= 1:
        raise UsageError("--prune-warmup must be in [0, 1]")
    if not args.poll > 0:
        raise UsageError("--poll must be positive")
    if args.status_every < 0:
        raise UsageError("--status-every must be 0 or more")
    if args.test_seeds is not None and not args.test_seeds:
        raise UsageError("--test-seeds needs at least one seed")
    if not args.show:
        if not args.script:
            raise UsageError("--script is required (or --show to look at a study)")
        if not args.env_ids:
            raise UsageError("--env-ids is required")
        if len(set(args.env_ids)) != len(args.env_ids) or len(set(args.seeds)) != len(args.seeds):
            raise UsageError("--env-ids and --seeds must not repeat")
        check_extra_args(extra)
        for arg in extra:
            if arg.split("=", 1)[0] in ("--resume", "--eval-only"):
                raise UsageError(f"{arg.split('=', 1)[0]} does not belong among a study's extra arguments")
    return args


def setup_study(args) -> Study:
    script = Path(args.script)
    if not script.is_file():
        raise UsageError(f"script not found: {args.script}")
    base_config = None
    if args.base_config is not None:
        if not args.base_config.is_file():
            raise UsageError(f"--base-config not found: {args.base_config}")
        base_config = args.base_config.resolve()
    ranges = [parse_range(r) for r in args.range]
    for name in args.search + args.no_search:
        dim_name(name)
    info = inspect_script(script.resolve())
    fixed_by_extra = extra_values(args.extra, info)
    base_values = read_base_config(base_config, info)
    space = build_space(args.space, args.search, args.no_search, ranges, info.types, fixed_by_extra, info.name)
    reference = None
    if len(args.env_ids) > 1:
        from benchmark.report import read_reference

        if not args.reference.is_file():
            raise UsageError(f"reference score file not found: {args.reference}")
        refs = read_reference(args.reference)
        missing = [e for e in args.env_ids if e not in refs]
        if missing:
            raise UsageError(
                f"no reference scores for {', '.join(missing)} in {args.reference}: several env ids are averaged as"
                " normalised scores; add their random and reference returns there (or pass --reference FILE)"
            )
        reference = {e: list(refs[e]) for e in args.env_ids}
    total = fixed_by_extra.get(
        "total_timesteps", base_values.get("total_timesteps", info.defaults.get("total_timesteps"))
    )
    if not isinstance(total, int) or total <= 0:
        raise UsageError(f"{info.name} has no positive total_timesteps; pass --total-timesteps after --")
    study_name = args.study_name or f"{script.stem}-{'-'.join(args.env_ids)}"
    return Study(
        info=info,
        env_ids=list(args.env_ids),
        seeds=list(args.seeds),
        extra=list(args.extra),
        base_config=base_config,
        base_values=base_values,
        space=space,
        reference=reference,
        last_n=args.last_n,
        cwd=(args.cwd or Path("tuning") / safe_filename(study_name)).resolve(),
        study_name=study_name,
        python=args.python,
        threads=args.threads,
        total_timesteps=total,
        trials=args.trials,
        prune=args.prune,
        prune_points=args.prune_points,
        poll=args.poll,
        status_every=args.status_every,
    )


def make_sampler(args, optuna):
    if args.sampler == "random":
        return optuna.samplers.RandomSampler(seed=args.sampler_seed)
    if args.sampler == "gp":
        return optuna.samplers.GPSampler(seed=args.sampler_seed, n_startup_trials=args.startup_trials)
    return optuna.samplers.TPESampler(
        seed=args.sampler_seed, n_startup_trials=args.startup_trials, multivariate=True, constant_liar=True
    )


def quiet_optuna(optuna) -> None:
    """Optuna's own per-trial lines are replaced by ours; its other warnings stay."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)

    class DropTrialLines:
        def filter(self, record):
            return not str(record.getMessage()).startswith("Trial ")

    import logging

    for handler in logging.getLogger("optuna").handlers:
        handler.addFilter(DropTrialLines())


def check_spec(study, s: Study) -> None:
    mine = s.spec()
    theirs = study.user_attrs.get(SPEC_ATTR)
    if theirs is None:
        study.set_user_attr(SPEC_ATTR, s.describe())
        return
    diffs = [k for k in mine if theirs.get(k) != mine[k]]
    if diffs:
        k = diffs[0]
        raise UsageError(
            f"study {s.study_name!r} was started with other settings ({k}: {json.dumps(theirs.get(k))} there, "
            f"{json.dumps(mine[k])} here); use the same ones, or another --study-name"
        )


def load_existing(args, optuna):
    storage = open_storage(args.storage)
    names = optuna.get_all_study_names(storage)
    name = args.study_name
    if name is None:
        if len(names) != 1:
            shown = ", ".join(names) if names else "none"
            raise UsageError(f"--show: name the study with --study-name (studies in {args.storage}: {shown})")
        name = names[0]
    if name not in names:
        raise UsageError(f"no study {name!r} in {args.storage} (studies there: {', '.join(names) or 'none'})")
    return optuna.load_study(study_name=name, storage=storage)


def finish(study, args, cwd: Path) -> int:
    """Show the best trial, write its config, the plots, and test it on other seeds."""
    print(format_counts(study))
    if not complete_trials(study):
        warn("no trial of the study has finished yet: no best trial")
        if args.plots:
            write_plots(study, args.plots)
        return 1
    best = study.best_trial
    print(format_best(study, best))
    config = write_best_config(args.best_config or cwd / "best.toml", study, best)
    print(f"wrote {config}")
    if args.plots:
        written = write_plots(study, args.plots)
        print(f"wrote {len(written)} plots to {args.plots}")
    if args.test_seeds:
        return run_test_seeds(study, best, args, cwd, config)
    return 0


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        import optuna
    except ImportError:
        raise UsageError("tune.py needs Optuna: install the tune extra (uv sync --extra tune)") from None
    quiet_optuna(optuna)
    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)

    if args.show:
        study = load_existing(args, optuna)
        cwd = (args.cwd or Path("tuning") / safe_filename(study.study_name)).resolve()
        return finish(study, args, cwd)

    s = setup_study(args)
    print(s.space.describe(s.info.name))
    pruner = (
        optuna.pruners.MedianPruner(
            n_startup_trials=args.prune_startup, n_warmup_steps=int(args.prune_warmup * s.total_timesteps)
        )
        if args.prune
        else optuna.pruners.NopPruner()
    )
    storage = open_storage(args.storage)
    study = optuna.create_study(
        storage=storage,
        study_name=s.study_name,
        direction="maximize",
        sampler=make_sampler(args, optuna),
        pruner=pruner,
        load_if_exists=True,
    )
    check_spec(study, s)
    s.cwd.mkdir(parents=True, exist_ok=True)
    runs = len(s.env_ids) * len(s.seeds)
    print(
        f"study {s.study_name!r} in {args.storage}: {plural(args.trials, 'trial')} of {plural(runs, 'run')} "
        f"of {s.total_timesteps:,} steps ({', '.join(s.env_ids)}; seeds {' '.join(map(str, s.seeds))}); "
        f"runs in {s.cwd}",
        flush=True,
    )
    failures = [0]

    def progress(study, trial) -> None:
        state = trial.state.name
        complete = complete_trials(study)
        best = max(complete, key=lambda t: t.value) if complete else None
        best_text = f"best {best.value:.6g} (trial {best.number})" if best else "no best yet"
        left = max(args.trials - budget_used(study), 0)
        if state == "COMPLETE":
            what = f"value {trial.value:.6g}"
            failures[0] = 0
        elif state == "PRUNED":
            reason = trial.user_attrs.get("skipped")
            what = f"skipped: {reason}" if reason else f"pruned at step {trial.last_step}"
            failures[0] = 0
        else:
            attrs = trial.user_attrs
            what = f"failed: {attrs.get('failure', 'unknown error')}" + (
                f" (log {attrs['log']})" if "log" in attrs else ""
            )
            if "over the budget" not in attrs.get("failure", ""):
                failures[0] += 1
        eta = study_eta(study, left)
        print(f"trial {trial.number} {what} | {best_text} | {plural(left, 'trial')} left{eta}", flush=True)
        if left == 0 or failures[0] >= args.max_failures:
            study.stop()

    def on_signal(signum, frame):
        raise Stop(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, on_signal)
    try:
        if budget_used(study) < args.trials:
            study.optimize(
                lambda trial: TrialRunner(s, trial)(),
                callbacks=[progress],
                catch=(TrialFailed,),
                gc_after_trial=False,
            )
    except (KeyboardInterrupt, Stop):
        print(
            "stopped: the running trial is marked failed; run the same command again to continue the study",
            file=sys.stderr,
        )
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    if failures[0] >= args.max_failures:
        warn(f"stopped after {failures[0]} failed trials in a row; see their logs")
    running = count_states(study).get("RUNNING", 0)
    if running:
        print(
            f"{plural(running, 'trial')} still running in other workers: the best may change (see it later with --show)"
        )
    rc = finish(study, args, s.cwd)
    return 1 if failures[0] >= args.max_failures else rc


if __name__ == "__main__":
    sys.exit(main())
