"""benchmark/tune.py: Table 4's search space, presets, studies shared by workers, failures, pruning, the best config."""

from __future__ import annotations

import dataclasses
import json
import shlex
import subprocess
import sys
import textwrap
import tomllib
from decimal import Decimal
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TUNE = ROOT / "benchmark" / "tune.py"
sys.path.insert(0, str(ROOT))

optuna = pytest.importorskip("optuna")

from benchmark import tune  # noqa: E402
from benchmark.common import UsageError  # noqa: E402

# A stand-in training script honouring the scripts' contract, without torch so that it starts fast: an
# Args dataclass (like ppo_continuous.py's, without dropout_rate), tyro-style flags, --config TOML, its run
# folder named on stdout, `charts/episodic_return` in tensorboard. Its return is a smooth function of the
# learning rate and GAE lambda, or, with --good-on SUFFIX, 100 for an exp name ending in SUFFIX and -100
# otherwise; --crash-on SUFFIX makes such a run raise; --sleep pauses after each logged iteration.
STANDIN = textwrap.dedent(
    """
    import argparse, dataclasses, json, os, sys, time, tomllib
    from dataclasses import dataclass

    @dataclass
    class Args:
        exp_name: str = "standin"
        seed: int = 1
        config: str | None = None
        env_id: str = "Toy-v0"
        total_timesteps: int = 1000
        learning_rate: float = 3e-4
        num_envs: int = 1
        num_steps: int = 100
        gae_lambda: float = 0.95
        num_minibatches: int = 4
        update_epochs: int = 4
        max_grad_norm: float = 0.5
        width: int = 64
        ent_coef: float = 0.0
        crash_on: str = ""
        good_on: str = ""
        sleep: float = 0.0

    def main():
        fields = {f.name: f for f in dataclasses.fields(Args)}
        p = argparse.ArgumentParser()
        for name, f in fields.items():
            kind = f.type if f.type in (int, float) else str
            p.add_argument("--" + name.replace("_", "-"), type=kind, default=None)
        given = {k: v for k, v in vars(p.parse_args()).items() if v is not None}
        values = {}
        if given.get("config"):
            values = tomllib.load(open(given["config"], "rb"))
            for key in values:
                if key not in fields:
                    print(f"standin.py: error: unknown key {key!r} in config file", file=sys.stderr)
                    sys.exit(2)
        args = Args(**{**values, **given})
        batch = args.num_envs * args.num_steps
        if batch % args.num_minibatches:
            print(f"standin.py: error: {batch} is not divisible by {args.num_minibatches}", file=sys.stderr)
            sys.exit(2)
        from tensorboard.compat.proto.event_pb2 import Event
        from tensorboard.compat.proto.summary_pb2 import Summary
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        stamp = int(time.time())
        while os.path.exists(f"runs/{args.env_id}__{args.exp_name}__{args.seed}__{stamp}"):
            stamp += 1
        run_dir = f"runs/{args.env_id}__{args.exp_name}__{args.seed}__{stamp}"
        os.makedirs(run_dir)
        json.dump(dataclasses.asdict(args), open(os.path.join(run_dir, "args.json"), "w"))
        print(f"standin.py: {args.env_id} | run folder {run_dir}", flush=True)
        if args.crash_on and args.exp_name.endswith(args.crash_on):
            raise RuntimeError("this run always crashes")
        if args.good_on:
            value = 100.0 if args.exp_name.endswith(args.good_on) else -100.0
        else:
            value = -((args.learning_rate - 5e-4) * 1e4) ** 2 - (args.gae_lambda - 0.6) ** 2 + 0.01 * args.seed
        writer = EventFileWriter(run_dir)
        for step in range(100, args.total_timesteps + 1, 100):
            summary = Summary(value=[Summary.Value(tag="charts/episodic_return", simple_value=value)])
            writer.add_event(Event(wall_time=time.time(), step=step, summary=summary))
            writer.flush()
            with open(os.path.join(run_dir, "steps.txt"), "a") as f:
                f.write(f"{step}\\n")
            print(f"global_step={step}, episodic_return={value:.2f}", flush=True)
            print(f"iteration {step // 100}, global_step={step}, SPS={5000 + step}, ETA=n/a", flush=True)
            time.sleep(args.sleep)
        writer.close()

    if __name__ == "__main__":
        main()
    """
)


@pytest.fixture(scope="module")
def standin(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("standin") / "standin.py"
    path.write_text(STANDIN)
    return path


def storage(tmp: Path) -> str:
    return f"sqlite:///{tmp / 'study.db'}"


def load(tmp: Path, name: str):
    return optuna.load_study(study_name=name, storage=storage(tmp))


def by_state(study, state: str) -> list:
    return [t for t in study.trials if t.state.name == state]


# every stand-in study runs batches of 1 env x 100 steps, which fit its step budgets
FAST = ["--num-envs", "1", "--num-steps", "100"]


def tune_cmd(standin: Path, tmp: Path, name: str, *more: str, url: str | None = None) -> list[str]:
    return [
        "--script",
        str(standin),
        "--env-ids",
        "Toy-v0",
        "--seeds",
        "1",
        "--storage",
        url or storage(tmp),
        "--study-name",
        name,
        "--cwd",
        str(tmp / name),
        "--sampler",
        "random",
        *more,
    ]


# ----------------------------------------------------------------------------- the search space


def grid(low: str, high: str, step: str) -> set[float]:
    lo, hi, st = Decimal(low), Decimal(high), Decimal(step)
    return {float(lo + k * st) for k in range(int((hi - lo) / st) + 1)}


TABLE4 = {
    "num_envs": {4, 8, 16, 32, 64, 128, 256},
    "num_steps": {4, 8, 16, 32, 64, 128, 256},
    "gae_lambda": grid("0", "1", "0.002"),
    "learning_rate": grid("0.0001", "0.001", "0.00005"),
    "max_grad_norm": grid("0.2", "5.0", "0.1"),
    "num_minibatches": {1, 2, 4, 8, 16, 32, 64},
    "update_epochs": set(range(1, 11)),
    "width": {64, 128, 256, 512, 1024},
}


def test_table4_dimensions_map_to_exactly_its_sets():
    assert tune.TABLE4 == list(TABLE4)
    assert len(TABLE4["gae_lambda"]) == 501 and len(TABLE4["learning_rate"]) == 19
    assert len(TABLE4["max_grad_norm"]) == 49
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    samples = {name: [] for name in TABLE4}
    for _ in range(1500):
        trial = study.ask()
        for name in TABLE4:
            samples[name].append(tune.CATALOGUE[name].suggest(trial))
        study.tell(trial, 0.0)
    for name, expected in TABLE4.items():
        dim = tune.CATALOGUE[name]
        # every value the Optuna parameter can take maps into the set, and the set is covered
        assert set(dim.values()) == expected, name
        assert set(samples[name]) <= expected, name
        kind = int if name in ("num_envs", "num_steps", "num_minibatches", "update_epochs", "width") else float
        assert all(type(v) is kind for v in samples[name]), name
    for name in ("num_envs", "num_steps", "num_minibatches", "update_epochs", "width"):
        assert set(samples[name]) == TABLE4[name], name
    # the ends are reachable and exact
    assert {0.0, 1.0} <= set(samples["gae_lambda"]) | {tune.CATALOGUE["gae_lambda"].value(x) for x in (0.0, 1.0)}
    assert tune.CATALOGUE["learning_rate"].value(1e-3 + 1e-12) == 0.001
    assert tune.CATALOGUE["learning_rate"].value(0.00015000000000000001) == 0.00015


def test_procgen_dimensions_our_choice():
    assert set(tune.CATALOGUE["dropout_rate"].values()) == grid("0", "0.2", "0.005")
    ent = tune.CATALOGUE["ent_coef"]
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=1))
    values = []
    for _ in range(500):
        trial = study.ask()
        values.append(ent.suggest(trial))
        study.tell(trial, 0.0)
    assert all(1e-5 <= v <= 0.1 for v in values)
    assert all(float(f"{v:.2g}") == v for v in values)
    assert min(values) < 1e-4 and max(values) > 1e-2  # log-uniform: every decade is sampled


PPO_FIELDS = {
    name: int if name in ("num_envs", "num_steps", "num_minibatches", "update_epochs", "width") else float
    for name in TABLE4
} | {"ent_coef": float, "total_timesteps": int}


def test_presets_leave_out_missing_fields_and_fixed_ones():
    gymnax = tune.build_space("gymnax", [], [], [], PPO_FIELDS, {})
    assert [d.name for d in gymnax.dims] == list(TABLE4) and not gymnax.fixed
    mujoco = tune.build_space("mujoco", [], [], [], PPO_FIELDS, {})
    assert [d.name for d in mujoco.dims] == [n for n in TABLE4 if n not in ("num_envs", "num_steps")]
    assert mujoco.fixed == {"num_envs": 1, "num_steps": 2048}
    # a value given after `--` wins over the preset's and is not searched
    over = tune.build_space("mujoco", [], [], [], PPO_FIELDS, {"num_steps": 256, "update_epochs": 2})
    assert over.fixed == {"num_envs": 1} and over.extra_fixed == {"num_steps": 256, "update_epochs": 2}
    assert "update_epochs" not in [d.name for d in over.dims]
    procgen = tune.build_space("procgen", [], [], [], PPO_FIELDS, {}, "ppo.py")
    assert [d.name for d in procgen.dims] == [
        "learning_rate",
        "gae_lambda",
        "num_minibatches",
        "update_epochs",
        "ent_coef",
    ]
    assert procgen.notes == ["dropout_rate left out: ppo.py has no such field"]
    assert "dropout_rate" in procgen.describe("ppo.py") and "ent_coef" in procgen.describe("ppo.py")
    # switched on and off, ranges changed
    ranges = [tune.parse_range("num_steps=64:1024"), tune.parse_range("learning-rate=1e-4:3e-4:1e-4")]
    space = tune.build_space("mujoco", ["num-steps"], ["width", "max_grad_norm"], ranges, PPO_FIELDS, {})
    dims = {d.name: d for d in space.dims}
    assert set(dims) == {"num_steps", "gae_lambda", "learning_rate", "num_minibatches", "update_epochs"}
    assert space.fixed == {"num_envs": 1}
    assert dims["num_steps"].values() == [64, 128, 256, 512, 1024]
    assert dims["learning_rate"].values() == [0.0001, 0.0002, 0.0003]
    for bad in ("num_steps=100:1024", "update_epochs=1.5:3", "learning_rate=1e-3:1e-4", "width", "nope=1:2"):
        with pytest.raises(UsageError):
            tune.parse_range(bad)
    with pytest.raises(UsageError, match="not searched"):
        tune.build_space("mujoco", [], [], [tune.parse_range("num_envs=1:4")], PPO_FIELDS, {})
    with pytest.raises(UsageError, match="no such field"):
        tune.build_space("gymnax", ["dropout_rate"], [], [], PPO_FIELDS, {}, "ppo.py")


def test_minibatch_repair_batch_checks_scores_and_toml():
    assert tune.repair_minibatches(64, 16) == 16
    assert tune.repair_minibatches(8, 2048) == 8
    assert tune.repair_minibatches(32, 48) == 24
    ok = {"num_envs": 4, "num_steps": 8, "num_minibatches": 4, "total_timesteps": 1000}
    assert tune.batch_problem(ok) is None
    assert "not divisible" in tune.batch_problem(ok | {"num_minibatches": 64})
    assert "larger than total_timesteps" in tune.batch_problem(ok | {"total_timesteps": 16})
    assert tune.final_return([1.0, 2.0, 3.0, 4.0], 2) == 3.5 and tune.final_return([1.0, 2.0], 20) == 1.5
    reference = {"A-v0": [0.0, 100.0], "B-v0": [-10.0, 10.0]}
    assert tune.normalise(50.0, "A-v0", reference) == 0.5 and tune.normalise(0.0, "B-v0", reference) == 0.5
    assert tune.normalise(7.0, "A-v0", None) == 7.0
    points = [(100, 0.0, 1.0), (200, 0.0, 3.0), (300, 0.0, 5.0)]
    assert tune.returns_up_to(points, 250) == [1.0, 3.0]
    assert tune.intermediate_value([0.2], [50.0, 100.0], "A-v0", reference, 1) == pytest.approx(0.6)
    assert tune.intermediate_value([0.2], [], "A-v0", reference, 1) == 0.2
    assert tune.intermediate_value([], [], "A-v0", reference, 1) is None
    values = {"a": 1, "b": 2.0, "c": 5e-05, "d": True, "e": "relu", "f": float("inf"), "g": 0.00015}
    text = "\n".join(f"{k} = {tune.toml_value(v)}" for k, v in values.items())
    parsed = tomllib.loads(text)
    assert parsed == values and type(parsed["b"]) is float and type(parsed["a"]) is int


def test_the_reason_of_a_failed_run_is_its_telling_line(tmp_path: Path):
    log = tmp_path / "run.log"
    tyro = ["\u256d\u2500 Unrecognized options \u2500\u2500\u256e", "\u2502 Unrecognized options: --nope \u2502"]
    tyro += ["\u2502 For full helptext, run x.py --help \u2502", "\u2570\u2500\u2500\u256f"]
    cases = {
        "x.py: run folder runs/x\nx.py: error: bad --width\n": "x.py: error: bad --width",
        "Traceback (most recent call last):\n  File x\nRuntimeError: boom\n": "RuntimeError: boom",
        "\n".join(tyro): "Unrecognized options: --nope",
        "step 1\nstep 2\n": "step 2",
    }
    for text, line in cases.items():
        log.write_text(text)
        assert tune.last_line(log) == line
    assert tune.exit_reason(3, log) == "diverged (exit 3): step 2" and tune.exit_reason(-9, log).startswith("killed")


# ----------------------------------------------------------------------------- bad input


def test_bad_input_is_one_line_and_exit_2(standin: Path, tmp_path: Path, capsys):
    proc = subprocess.run(
        [sys.executable, str(TUNE), "--script", "missing.py", "--env-ids", "Toy-v0"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert proc.returncode == 2 and proc.stderr == "error: script not found: missing.py\n"
    cases = {
        ("--search", "nope"): "unknown search dimension",
        ("--range", "learning_rate=1:0"): "LO must not exceed HI",
        ("--space", "mujoco", "--search", "dropout_rate"): "no such field",
        ("--trials", "0"): "--trials must be at least 1",
        ("--", "--seed", "3"): "--seed is set by the tool",
        ("--env-ids", "Toy-v0", "Other-v0"): "no reference scores for Toy-v0, Other-v0",
    }
    for more, message in cases.items():
        capsys.readouterr()
        assert tune.main(tune_cmd(standin, tmp_path, "bad", *more)) == 2, more
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and message in err, (more, err)
    assert tune.main(["--env-ids", "Toy-v0"]) == 2
    assert "--script is required" in capsys.readouterr().err
    assert tune.main(["--show", "--storage", storage(tmp_path), "--study-name", "none"]) == 2
    assert "no study 'none'" in capsys.readouterr().err


# ----------------------------------------------------------------------------- studies


@pytest.mark.slow
def test_two_workers_share_one_study(standin: Path, tmp_path: Path):
    cmd = [sys.executable, str(TUNE), *tune_cmd(standin, tmp_path, "shared", "--trials", "4")]
    cmd += ["--", *FAST, "--total-timesteps", "300", "--sleep", "0.4"]
    workers = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outputs = [w.communicate(timeout=120) for w in workers]
    assert [w.returncode for w in workers] == [0, 0], outputs
    study = load(tmp_path, "shared")
    assert len(by_state(study, "COMPLETE")) == 4 and len(study.trials) == 4
    lines = [[line for line in out.splitlines() if line.startswith("trial ")] for out, _ in outputs]
    numbers = [{int(line.split()[1]) for line in worker_lines} for worker_lines in lines]
    assert numbers[0] and numbers[1] and not numbers[0] & numbers[1] and numbers[0] | numbers[1] == {0, 1, 2, 3}
    assert len({t.user_attrs["worker"] for t in study.trials}) == 2
    for t in study.trials:
        run_dir = Path(t.user_attrs["run_dirs"][0])
        assert run_dir.is_dir() and run_dir.parent == tmp_path / "shared" / "runs"
        assert (
            json.loads((run_dir / "args.json").read_text())["learning_rate"]
            == t.user_attrs["hyperparameters"]["learning_rate"]
        )
    assert "best trial" in outputs[0][0] + outputs[1][0]


def test_crashed_trial_is_failed_with_its_log_and_the_study_goes_on(standin: Path, tmp_path: Path, capsys):
    extra = ["--", *FAST, "--total-timesteps", "300", "--crash-on", "trial1"]
    assert tune.main(tune_cmd(standin, tmp_path, "crash", "--trials", "2", *extra)) == 0
    out = capsys.readouterr().out
    study = load(tmp_path, "crash")
    assert [t.state.name for t in study.trials] == ["COMPLETE", "FAIL", "COMPLETE"]
    failed = study.trials[1]
    log = Path(failed.user_attrs["log"])
    assert "crashed (exit 1)" in failed.user_attrs["failure"] and "RuntimeError" in failed.user_attrs["failure"]
    assert "this run always crashes" in log.read_text()
    assert "trial 1 failed: Toy-v0 seed 1: crashed (exit 1)" in out and str(log) in out
    assert "0 trials left" in out
    # running it again with a larger budget resumes the study; other settings are refused
    assert tune.main(tune_cmd(standin, tmp_path, "crash", "--trials", "3", *extra)) == 0
    assert len(by_state(load(tmp_path, "crash"), "COMPLETE")) == 3
    capsys.readouterr()
    assert tune.main(tune_cmd(standin, tmp_path, "crash", "--trials", "4", "--seeds", "1", "2", *extra)) == 2
    assert "was started with other settings (seeds: [1] there, [1, 2] here)" in capsys.readouterr().err


def test_progress_of_running_trials_and_the_time_the_study_has_left(standin: Path, tmp_path: Path, capsys):
    more = ["--trials", "2", "--poll", "0.05", "--status-every", "0.2"]
    extra = ["--", *FAST, "--total-timesteps", "1500", "--sleep", "0.1", "--good-on", "trial0"]
    assert tune.main(tune_cmd(standin, tmp_path, "progress", *more, *extra)) == 0
    lines = capsys.readouterr().out.splitlines()
    status = [line for line in lines if line.startswith("trial 0 run 1/1 (Toy-v0 seed 1): step ")]
    assert len(status) >= 2 and all(", last return 100.0 (0:00:0" in line for line in status), lines
    steps = [int(line.split(": step ")[1].split()[0].rstrip(",").replace(",", "")) for line in status]
    assert steps == sorted(steps) and 100 <= steps[0] < 1500
    assert any(f", {5000 + step:,} SPS, " in line for line, step in zip(status, steps)), status
    ended = [line for line in lines if " run 1/1 (Toy-v0 seed 1): final return " in line]
    assert ended[0].startswith("trial 0 run 1/1 (Toy-v0 seed 1): final return 100 over 15 episodes, 6,500 SPS, in ")
    assert ended[1].startswith("trial 1 run 1/1 (Toy-v0 seed 1): final return -100 over 15 episodes, 6,500 SPS")
    # after the first trial: the one left at its pace; after the last: nothing to go
    first = next(line for line in lines if line.startswith("trial 0 value 100"))
    assert first.endswith(" a trial, 1 worker)") and "| 1 trial left, about 0:00:0" in first
    assert next(line for line in lines if line.startswith("trial 1 value -100")).endswith("| 0 trials left")
    study = load(tmp_path, "progress")
    mean = sum(t.duration.total_seconds() for t in study.trials) / 2
    assert tune.study_eta(study, 4) == f", about {tune.format_duration(4 * mean)} to go" + (
        f" ({tune.format_duration(mean)} a trial, 1 worker)"
    )


def test_several_envs_are_averaged_as_normalised_scores(standin: Path, tmp_path: Path):
    from benchmark.report import read_reference

    envs = ["Hopper-v4", "Walker2d-v4"]
    argv = tune_cmd(standin, tmp_path, "two", "--trials", "1", "--last-n", "2", "--", *FAST, "--total-timesteps", "300")
    argv[argv.index("--env-ids") + 1 : argv.index("--env-ids") + 2] = envs
    assert tune.main(argv) == 0
    trial = load(tmp_path, "two").trials[0]
    refs = read_reference(ROOT / "benchmark" / "reference_scores.csv")
    scores = trial.user_attrs["scores"]
    assert [s["env_id"] for s in scores] == envs
    expected = [
        (s["final_return"] - refs[s["env_id"]][0]) / (refs[s["env_id"]][1] - refs[s["env_id"]][0]) for s in scores
    ]
    assert [s["normalised"] for s in scores] == pytest.approx(expected)
    assert trial.value == pytest.approx(sum(expected) / 2)


def test_median_pruning_stops_a_worse_trial(standin: Path, tmp_path: Path):
    more = ["--trials", "2", "--prune", "--prune-startup", "1", "--prune-warmup", "0", "--poll", "0.05"]
    extra = ["--", *FAST, "--total-timesteps", "2000", "--sleep", "0.05", "--good-on", "trial0"]
    journal = tmp_path / "journal" / "study.log"  # Optuna's journal file, as on a shared file system
    assert tune.main(tune_cmd(standin, tmp_path, "prune", *more, *extra, url=f"journal:{journal}")) == 0
    study = optuna.load_study(study_name="prune", storage=tune.open_storage(f"journal:{journal}"))
    first, second = study.trials
    assert first.state.name == "COMPLETE" and first.value == 100.0
    assert set(first.intermediate_values) == {200 * k for k in range(1, 11)}
    assert second.state.name == "PRUNED" and second.intermediate_values
    assert set(second.intermediate_values.values()) == {-100.0}
    steps = (Path(second.user_attrs["run_dirs"][0]) / "steps.txt").read_text().split()
    assert len(steps) < 20  # stopped before its budget


def test_infeasible_trial_is_skipped(standin: Path, tmp_path: Path, capsys):
    # num_minibatches 64 fixed: no batch of 2^x envs x 4 steps (16 ... 1024) divides unless x >= 4
    more = ["--trials", "3", "--range", "num_envs=4:8", "num_steps=4:4"]
    extra = ["--", "--total-timesteps", "300", "--num-minibatches", "64"]
    assert tune.main(tune_cmd(standin, tmp_path, "skip", *more, *extra)) == 1  # no trial could finish
    study = load(tmp_path, "skip")
    assert {t.state.name for t in study.trials} == {"PRUNED"}
    assert "not divisible by num_minibatches 64" in study.trials[0].user_attrs["skipped"]
    assert "skipped: num_envs * num_steps" in capsys.readouterr().out


@pytest.mark.slow
def test_show_plots_and_test_seeds(standin: Path, tmp_path: Path, capsys):
    extra = ["--", *FAST, "--total-timesteps", "300"]
    assert tune.main(tune_cmd(standin, tmp_path, "show", "--trials", "3", *extra)) == 0
    capsys.readouterr()
    best = tmp_path / "best.toml"
    argv = ["--show", "--storage", storage(tmp_path), "--study-name", "show", "--cwd", str(tmp_path / "show")]
    argv += ["--best-config", str(best), "--plots", str(tmp_path / "plots"), "--test-seeds", "3", "4"]
    assert tune.main(argv + ["--script", str(standin)]) == 0
    out = capsys.readouterr().out
    study = load(tmp_path, "show")
    assert f"best trial {study.best_trial.number}: value {study.best_value:.6g}" in out
    config = tomllib.loads(best.read_text())
    assert config == {"num_envs": 1, "num_steps": 100, **study.best_trial.user_attrs["hyperparameters"]}
    for name in ("optimization_history", "param_importances", "slice"):
        assert (tmp_path / "plots" / f"{name}.png").stat().st_size > 0
    runs = sorted(p.name for p in (tmp_path / "show" / "test" / "runs").iterdir() if p.name.startswith("Toy"))
    trial = f"trial{study.best_trial.number}"
    assert [r.split("__")[1:3] for r in runs] == [[trial, "3"], [trial, "4"]]
    for run in runs:
        args = json.loads((tmp_path / "show" / "test" / "runs" / run / "args.json").read_text())
        assert {k: args[k] for k in config} == config and args["total_timesteps"] == 300
    report = (tmp_path / "show" / "test" / f"report_{trial}" / "final_scores.md").read_text()
    assert trial in report and "Toy-v0" in report


@pytest.mark.slow
def test_real_study_and_its_config_reproduces_the_trial(tmp_path: Path, capsys):
    """Two trials of vsop_continuous.py on Pendulum-v1 (1,024 steps each), then its best config through --config."""
    from tests.harness import load_script

    extra = ["--no-compile", "--num-steps", "256", "--update-epochs", "1", "--total-timesteps", "1024"]
    extra += ["--no-cuda", "--no-progress"]
    argv = ["--script", str(ROOT / "vsop_continuous.py"), "--env-ids", "Pendulum-v1", "--seeds", "1"]
    argv += ["--trials", "2", "--storage", storage(tmp_path), "--study-name", "vsop-pendulum", "--space", "mujoco"]
    argv += ["--cwd", str(tmp_path / "runs_here"), "--best-config", str(tmp_path / "best.toml"), "--", *extra]
    assert tune.main(argv) == 0
    out = capsys.readouterr().out
    assert "preset mujoco" in out and "fixed at 256 by the extra arguments" in out
    # the script's own SPS, read from its log, when a run ends
    ended = [line for line in out.splitlines() if line.startswith("trial 0 run 1/1 (Pendulum-v1 seed 1): final return")]
    assert len(ended) == 1 and " over 5 episodes, " in ended[0] and " SPS, in 0:0" in ended[0], out
    study = load(tmp_path, "vsop-pendulum")
    assert len(by_state(study, "COMPLETE")) == 2
    best = study.best_trial
    assert -2000 < best.value < 0 and best.user_attrs["scores"][0]["episodes"] == 5
    assert Path(best.user_attrs["run_dirs"][0]).is_dir()
    config = tomllib.loads((tmp_path / "best.toml").read_text())
    assert config == {"num_envs": 1, "num_steps": 256, "update_epochs": 1, **best.user_attrs["hyperparameters"]}
    vsop = load_script("vsop_continuous")
    trial_args = vsop.parse_args(shlex.split(best.user_attrs["commands"][0])[2:])
    from_config = vsop.parse_args(["--config", str(tmp_path / "best.toml"), "--env-id", "Pendulum-v1", *extra])
    skip = {"config", "exp_name"}
    mine = {k: v for k, v in dataclasses.asdict(from_config).items() if k not in skip}
    theirs = {k: v for k, v in dataclasses.asdict(trial_args).items() if k not in skip}
    assert mine == theirs
    for name, value in best.user_attrs["hyperparameters"].items():
        assert getattr(from_config, name) == value and type(getattr(from_config, name)) is type(value)
