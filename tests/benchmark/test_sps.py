"""benchmark/sps.py and sps_vs_sb3.py: the SPS measurement, interleaving and the table, with a stand-in script."""

from __future__ import annotations

import signal
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from benchmark import sps, sps_vs_sb3  # noqa: E402

# Logs charts/SPS every 250 steps with wall times `--dt` seconds apart, starting 100 s
# "late" (start-up, which must not count), and notes its turn in an order file.
STANDIN = textwrap.dedent(
    """
    import argparse, os, time
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.compat.proto.summary_pb2 import Summary
    from tensorboard.summary.writer.event_file_writer import EventFileWriter
    p = argparse.ArgumentParser()
    for flag in ("--env-id", "--exp-name", "--order-file"):
        p.add_argument(flag)
    p.add_argument("--seed", type=int)
    p.add_argument("--total-timesteps", type=int)
    p.add_argument("--dt", type=float)
    a = p.parse_args()
    with open(a.order_file, "a") as f:
        f.write(f"{a.dt} {os.environ['OMP_NUM_THREADS']}\\n")
    w = EventFileWriter(f"runs/{a.env_id}__{a.exp_name}__{a.seed}__{int(time.time())}")
    for i, step in enumerate(range(250, a.total_timesteps + 1, 250)):
        value = Summary.Value(tag="charts/SPS", simple_value=1.0)
        w.add_event(Event(wall_time=1000.0 + 100 + i * a.dt, step=step, summary=Summary(value=[value])))
    w.close()
    """
)


@pytest.fixture
def standin(tmp_path: Path) -> Path:
    (tmp_path / "standin.py").write_text(STANDIN)
    return tmp_path


def test_interleaved_median_and_ratio(standin: Path, capsys, monkeypatch):
    monkeypatch.chdir(standin)
    order = standin / "order.txt"
    commands = [f"standin.py --dt 0.5 --order-file {order}", f"standin.py --dt 0.25 --order-file {order}"]
    rc = sps.main(
        [
            "--env-id",
            "Toy-v0",
            "--repeats",
            "2",
            "--total-timesteps",
            "1000",
            "--commands",
            *commands,
            "--labels",
            "slow",
            "fast",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0
    # Points at steps 250..1000: 750 steps over 3 * dt seconds; the 100 s before the first point are left out.
    assert "| `slow` | 500 | 1.00 | 1.00 | 500, 500 |" in out
    assert "| `fast` | 1000 | 2.00 | 2.00 | 1000, 1000 |" in out
    assert order.read_text().split("\n")[:-1] == ["0.5 1", "0.25 1", "0.5 1", "0.25 1"]  # A B A B, one thread


def test_table_median_of_uneven_repeats():
    results = {"a": [100.0, 300.0, 200.0], "b": [50.0, 150.0, 100.0]}
    table = sps.format_table(results, "Toy-v0")
    assert "| `a` | 200 | 1.00 | 1.00 | 100, 300, 200 |" in table and "| `b` | 100 | 0.50 | 0.50 |" in table


def test_table_ratio_within_repeats_differs_from_ratio_of_medians():
    # b is twice as fast as a in every repeat, but the machine was slow in a's best repeat
    results = {"a": [100.0, 400.0, 110.0], "b": [200.0, 120.0, 220.0]}
    table = sps.format_table(results, "Toy-v0")
    assert "| `b` | 200 | 1.82 | 2.00 | 200, 120, 220 |" in table


def test_break_even_of_start_up_and_speed():
    # 10 s more start-up at 2000 SPS instead of 1000: 10 s = n / 1000 - n / 2000 at n = 20,000 steps
    assert sps.break_even(15.0, 2000.0, 5.0, 1000.0) == "less beyond 20,000 steps"
    assert sps.break_even(5.0, 1000.0, 15.0, 2000.0) == "less below 20,000 steps"
    assert sps.break_even(5.0, 2000.0, 15.0, 1000.0) == "less at every budget"
    assert sps.break_even(15.0, 1000.0, 5.0, 1000.0) == "more at every budget"
    assert sps.break_even(5.0, 1000.0, 5.0, 1000.0) == "the same"
    table = sps.format_table({"a": [1000.0], "b": [2000.0]}, "Toy-v0", startups={"a": [5.0], "b": [15.0]})
    assert "| `b` | 2000 | 2.00 | 2.00 | 2000 | 15.0 | less beyond 20,000 steps |" in table


def test_too_short_run_is_an_error(standin: Path, capsys, monkeypatch):
    monkeypatch.chdir(standin)
    rc = sps.main(
        [
            "--env-id",
            "Toy-v0",
            "--repeats",
            "1",
            "--total-timesteps",
            "250",
            "--commands",
            f"standin.py --dt 1 --order-file {standin / 'o'}",
        ]
    )
    assert rc == 1
    assert "logged charts/SPS 1 time(s); measuring needs at least 2 iterations" in capsys.readouterr().err


def test_bad_input(standin: Path, capsys, monkeypatch):
    monkeypatch.chdir(standin)
    assert sps.main(["--env-id", "Toy-v0", "--commands", "missing.py"]) == 2
    assert capsys.readouterr().err == "error: script not found: missing.py\n"
    assert sps.main(["--env-id", "Toy-v0", "--commands", "standin.py --seed 3"]) == 2
    assert "--seed is set by the tool" in capsys.readouterr().err
    assert sps.main(["--env-id", "Toy-v0", "--commands", "standin.py", "standin.py"]) == 2
    assert "same label" in capsys.readouterr().err


def test_sps_vs_sb3_variants():
    variants = sps_vs_sb3.build_variants(["--num-envs 8 --async-envs --total-timesteps 163840"], with_sb3=True)
    assert [v.label for v in variants][-2:] == ["sb3_ppo", "vsop --num-envs 8 --async-envs --total-timesteps 163840"]
    assert variants[0].label == "vsop" and variants[0].script.name == "vsop_continuous.py"
    assert variants[-1].script.name == "vsop_continuous.py"
    one_thread = ("--no-cuda", "--torch-threads", "1")
    assert all(v.args == one_thread for v in variants[:-1])
    assert variants[-1].args == one_thread + ("--num-envs", "8", "--async-envs", "--total-timesteps", "163840")
    assert sps_vs_sb3.build_variants([], with_sb3=False, threads=0)[0].args == ("--no-cuda",)
    # The variant's own budget wins over the shared one.
    assert sps.has_flag(variants[-1].args, "--total-timesteps") and not sps.has_flag(
        variants[0].args, "--total-timesteps"
    )


def test_family_scripts_are_those_that_exist(tmp_path: Path):
    assert sps_vs_sb3.family_scripts(tmp_path) == []
    for name in ("rmpg_continuous.py", "vsop_continuous.py", "ppo_continuous.py", "other.py"):
        (tmp_path / name).write_text("")
    assert [p.name for p in sps_vs_sb3.family_scripts(tmp_path)] == [
        "vsop_continuous.py",
        "ppo_continuous.py",
        "rmpg_continuous.py",
    ]
    # The repository has vsop_continuous.py at least, and every script of the family there is timed.
    assert [v.label for v in sps_vs_sb3.build_variants([], with_sb3=False)] == [
        sps_vs_sb3.label_of(p) for p in sps_vs_sb3.family_scripts()
    ]


# A family member that logs charts/SPS at 250-step points `DT[its file name]` seconds apart,
# takes the scripts' --no-cuda and --torch-threads, and notes its turn in order.txt beside it.
FAMILY_STANDIN = textwrap.dedent(
    """
    import argparse, os, time
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.compat.proto.summary_pb2 import Summary
    from tensorboard.summary.writer.event_file_writer import EventFileWriter
    DT = {"vsop_continuous.py": 0.25, "ppo_continuous.py": 0.5, "sb3_ppo.py": 1.0}
    p = argparse.ArgumentParser()
    for flag in ("--env-id", "--exp-name"):
        p.add_argument(flag)
    p.add_argument("--seed", type=int)
    p.add_argument("--total-timesteps", type=int)
    p.add_argument("--torch-threads", type=int)
    p.add_argument("--no-cuda", action="store_true")
    a = p.parse_args()
    me = os.path.basename(__file__)
    with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "order.txt"), "a") as f:
        f.write(f"{me} {a.torch_threads} {a.no_cuda}\\n")
    w = EventFileWriter(f"runs/{a.env_id}__{a.exp_name}__{a.seed}__{int(time.time())}")
    for i, step in enumerate(range(250, a.total_timesteps + 1, 250)):
        value = Summary.Value(tag="charts/SPS", simple_value=1.0)
        w.add_event(Event(wall_time=1000.0 + i * DT[me], step=step, summary=Summary(value=[value])))
    w.close()
    """
)


@pytest.mark.slow
def test_sps_vs_sb3_times_the_family_against_sb3(tmp_path: Path, monkeypatch, capsys):
    for name in ("vsop_continuous.py", "ppo_continuous.py", "sb3_ppo.py"):
        (tmp_path / name).write_text(FAMILY_STANDIN)
    monkeypatch.setattr(sps_vs_sb3, "ROOT", tmp_path)
    monkeypatch.setattr(sps_vs_sb3, "VSOP", tmp_path / "vsop_continuous.py")
    monkeypatch.setattr(sps_vs_sb3, "SB3_PPO", tmp_path / "sb3_ppo.py")
    # the stand-in plays SB3's part, so the test needs no stable-baselines3 (the optional sb3 extra)
    find_spec = sps_vs_sb3.importlib.util.find_spec
    monkeypatch.setattr(
        sps_vs_sb3.importlib.util,
        "find_spec",
        lambda name: object() if name == "stable_baselines3" else find_spec(name),
    )
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")  # script names are looked up at the (stand-in) repository root
    rc = sps_vs_sb3.main(["--env-id", "Toy-v0", "--repeats", "2", "--total-timesteps", "1000"])
    out = capsys.readouterr().out
    assert rc == 0
    # 750 steps over 3 * DT seconds, and each one's ratio to SB3.
    assert "| command (Toy-v0) | median SPS | ratio to `sb3_ppo` |" in out
    assert "| `vsop` | 1000 | 4.00 | 4.00 | 1000, 1000 |" in out
    assert "| `ppo` | 500 | 2.00 | 2.00 | 500, 500 |" in out
    assert "| `sb3_ppo` | 250 | 1.00 | 1.00 | 250, 250 |" in out
    turns = (tmp_path / "order.txt").read_text().split("\n")[:-1]
    assert turns == ["vsop_continuous.py 1 True", "ppo_continuous.py 1 True", "sb3_ppo.py 1 True"] * 2  # interleaved

    # --scripts picks some, by name at the root or by path; without SB3 the first is the base.
    (tmp_path / "order.txt").unlink()
    argv = ["--env-id", "Toy-v0", "--repeats", "1", "--total-timesteps", "1000", "--no-sb3"]
    assert sps_vs_sb3.main([*argv, "--scripts", "ppo_continuous.py", str(tmp_path / "vsop_continuous.py")]) == 0
    out = capsys.readouterr().out
    assert "ratio to `ppo`" in out and "| `vsop` | 1000 | 2.00 | 2.00 | 1000 |" in out
    assert sps_vs_sb3.main([*argv, "--scripts", "nope_continuous.py"]) == 2
    assert capsys.readouterr().err == "error: script not found: nope_continuous.py\n"
    monkeypatch.setattr(sps_vs_sb3, "ROOT", tmp_path / "empty")
    assert sps_vs_sb3.main(argv) == 2
    assert "name scripts with --scripts" in capsys.readouterr().err


def test_random_actions_steps_a_script_s_env_and_sps_reads_it(tmp_path: Path, monkeypatch, capsys):
    from benchmark import random_actions

    monkeypatch.chdir(tmp_path)
    argv = ["--env-id", "Pendulum-v1", "--total-timesteps", "3000", "--log-every", "1000", "--script"]
    assert random_actions.main([*argv, "ppo_continuous.py", "--", "--num-envs", "2"]) == 0
    out = capsys.readouterr().out
    assert "env of ppo_continuous.py (2 envs)" in out and "3,000 steps at" in out
    (run,) = (tmp_path / "runs").iterdir()
    rate, last_step = sps.sps_from_run(run)
    assert last_step == 3000 and rate > 0  # points at steps 1000, 2000 and 3000
    # actions uniform in Pendulum's box [-2, 2], not in the real line of the ClipAction-wrapped vector env
    space = random_actions.action_space("Pendulum-v1", 2)
    space.seed(0)
    draws = np.stack([space.sample() for _ in range(2000)])
    assert draws.shape == (2000, 2, 1) and draws.min() >= -2 and draws.max() <= 2
    assert np.histogram(draws, bins=4, range=(-2, 2))[0].min() > 850  # about 1000 per quarter of the box
    # The script's own checks of its flags apply, as one line.
    assert random_actions.main([*argv, "ppo_continuous.py", "--", "--env-id", "Nope-v0"]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("error: cannot make environment 'Nope-v0'")
    assert random_actions.main([*argv, "missing.py"]) == 2
    assert capsys.readouterr().err == "error: script not found: missing.py\n"


@pytest.mark.slow
def test_phases_account_for_every_step_after_the_first_iteration(capsys):
    from benchmark import phases

    handler = signal.getsignal(signal.SIGINT)
    argv = ["--script", "a3c_continuous.py", "--env-id", "Pendulum-v1", "--total-timesteps", "200"]
    assert phases.main([*argv, "--", "--no-compile"]) == 0
    out = capsys.readouterr().out
    # 40 iterations of 5 steps; the first one (which would compile) is left out
    assert out.startswith("a3c_continuous.py on Pendulum-v1: 195 env steps after the first iteration, ")
    rows = dict(line.strip("|").rsplit("|", 1) for line in out.splitlines()[3:])
    micros = {name.strip(): int(value) for name, value in rows.items()}
    assert list(micros)[:6] == [
        "env step (with its wrappers)",
        "policy forward in the rollout",
        "rest of the rollout",
        "values for GAE",
        "GAE",
        "update",
    ]
    parts = {name: micros.pop(name) for name in list(micros) if name.startswith("- ")}
    assert list(parts) == [
        "- loss and gradient (forward, backward, clipping)",
        "- optimizer step",
        "- rest of the update (shuffling, indexing, checks, statistics)",
    ]
    assert all(v > 0 for v in [*micros.values(), *parts.values()])
    # the parts add up to the update, the phases to the total, up to rounding
    assert abs(sum(parts.values()) - micros["update"]) <= len(parts)
    total = micros.pop("total")
    assert abs(sum(micros.values()) - total) <= len(micros)
    assert phases.main([*argv, "--", "--num-workers", "2"]) == 2
    assert "asynchronous A3C" in capsys.readouterr().err
    assert phases.main([*argv[:4], "--total-timesteps", "5"]) == 2
    assert "raise --total-timesteps" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGINT) is handler  # the script's own handlers do not outlive the measurement
    # a discrete script, with its Classic Control defaults: 8 envs x 8 steps an iteration
    flags = ["--script", "ppo_discrete.py", "--env-id", "CartPole-v1", "--total-timesteps", "256"]
    assert phases.main([*flags, "--", "--no-compile"]) == 0
    assert capsys.readouterr().out.startswith("ppo_discrete.py on CartPole-v1: 192 env steps after the first iteration")
