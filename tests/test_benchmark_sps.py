"""benchmark/sps.py and sps_vs_sb3.py: the SPS measurement, interleaving and the table, with a stand-in script."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

pytest.importorskip("tensorboard")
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
    if not sps_vs_sb3.VSOP.exists():
        pytest.skip("vsop_continuous.py is not in the repository yet")
    variants = sps_vs_sb3.build_variants(["--num-envs 8 --async-envs --total-timesteps 163840"], with_sb3=True)
    assert [v.label for v in variants] == ["vsop", "sb3_ppo", "vsop --num-envs 8 --async-envs --total-timesteps 163840"]
    assert [v.script.name for v in variants] == ["vsop_continuous.py", "sb3_ppo.py", "vsop_continuous.py"]
    one_thread = ("--no-cuda", "--torch-threads", "1")
    assert variants[0].args == one_thread and variants[1].args == one_thread
    assert variants[2].args == one_thread + ("--num-envs", "8", "--async-envs", "--total-timesteps", "163840")
    assert sps_vs_sb3.build_variants([], with_sb3=False, threads=0)[0].args == ("--no-cuda",)
    # The variant's own budget wins over the shared one.
    assert sps.has_flag(variants[2].args, "--total-timesteps") and not sps.has_flag(
        variants[0].args, "--total-timesteps"
    )
