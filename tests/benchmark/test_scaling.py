"""benchmark/scaling.py: the points it runs, their order, the ratio to the baseline, the phases, its files."""

from __future__ import annotations

import csv
import dataclasses
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from benchmark import scaling  # noqa: E402

# A stand-in training script: Args as the scripts have them; it logs charts/SPS and time/* once per iteration,
# its iterations `num_envs * num_steps / (100 * num_envs * speed)` seconds apart, so that its SPS is
# 100 * num_envs * speed, and time/env a quarter of each iteration; it notes its turn in order.txt.
STANDIN = textwrap.dedent(
    """
    import argparse, dataclasses, time
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.compat.proto.summary_pb2 import Summary
    from tensorboard.summary.writer.event_file_writer import EventFileWriter

    @dataclasses.dataclass
    class Args:
        num_envs: int = 64
        num_steps: int = 10
        num_minibatches: int = 2
        log_every: int = 1
        speed: float = SPEED

    if __name__ == "__main__":
        p = argparse.ArgumentParser()
        for flag in ("--env-id", "--exp-name", "--order-file"):
            p.add_argument(flag)
        for flag in ("--checkpoint-every", "--num-envs", "--num-minibatches", "--total-timesteps"):
            p.add_argument(flag, type=int)
        a = p.parse_args()
        with open(a.order_file, "a") as f:
            f.write(f"{__file__.rsplit('/', 1)[-1]} {a.env_id} {a.num_envs} {a.num_minibatches} {a.total_timesteps}\\n")
        w = EventFileWriter(f"runs/{a.env_id}__{a.exp_name}__1__{int(time.time())}")
        batch = a.num_envs * Args.num_steps
        dt = batch / (100 * a.num_envs * Args.speed)
        for i, step in enumerate(range(batch, a.total_timesteps + 1, batch)):
            for tag, value in (("charts/SPS", 1.0), ("time/env", dt / 4), ("time/update", dt / 2)):
                summary = Summary(value=[Summary.Value(tag=tag, simple_value=value)])
                w.add_event(Event(wall_time=1000.0 + i * dt, step=step, summary=summary))
        w.close()
    """
)


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    (tmp_path / "fast.py").write_text(STANDIN.replace("SPEED", "2.0"))
    (tmp_path / "base.py").write_text(STANDIN.replace("SPEED", "1.0"))
    return tmp_path


def test_point_flags_keep_the_minibatch_size_and_whole_iterations(folder):
    defaults = scaling.import_script(folder / "fast.py", "standin_fast").Args()  # minibatch 64 * 10 / 2 = 320
    assert scaling.point_flags(defaults, 2048, 40960, 3) == [
        "--num-envs", "2048", "--num-minibatches", "64", "--total-timesteps", "61440",
    ]  # fmt: skip
    assert scaling.point_flags(defaults, 8, 1000, 3) == [
        "--num-envs", "8", "--num-minibatches", "1", "--total-timesteps", "1040",
    ]  # fmt: skip
    with pytest.raises(scaling.UsageError, match="no multiple of the minibatch 320"):
        scaling.point_flags(defaults, 48, 1000, 3)
    # a script that logs every 256 steps: 3 logged iterations of 20 steps are 3 x 13 iterations
    logged = dataclasses.replace(defaults, log_every=256, num_steps=10)
    assert scaling.point_flags(logged, 2, 100, 3)[-1] == str(3 * 13 * 20)


def test_a_point_reads_the_sps_and_the_phases_of_its_run(folder):
    order = folder / "order.txt"
    flags = ["--num-envs", "32", "--num-minibatches", "2", "--total-timesteps", "1280"]
    sps, phases = scaling.run_point(folder / "fast.py", flags, 320, "Toy-v0", ["--order-file", str(order)], 1, 60)
    assert order.read_text().split() == ["fast.py", "Toy-v0", "32", "2", "1280"]
    # 4 iterations of 320 steps 0.05 s apart: 960 steps in 0.15 s; a quarter and a half of each iteration,
    # per 1,000 steps, no time/act or time/values logged, and the rest of 1,000 / SPS as other
    assert sps == pytest.approx(6400)
    assert phases == pytest.approx({"env": 1000 / 6400 / 4, "update": 1000 / 6400 / 2, "other": 1000 / 6400 / 4})


def test_interleaved_points_ratios_and_files(folder, monkeypatch, capsys):
    turns = []

    def fake_point(script, flags, batch, env_id, extra, threads, timeout):
        """SPS 100 per env for base.py, 200 per env for fast.py; env steps a quarter of the time."""
        n = int(flags[flags.index("--num-envs") + 1])
        turns.append((script.name, env_id, n))
        assert batch == n * 10
        sps = 100.0 * n * (2 if script.name == "fast.py" else 1)
        return sps, {"env": 250 / sps}

    monkeypatch.chdir(folder)
    monkeypatch.setattr(scaling, "run_point", fake_point)
    argv = ["--env-ids", "Toy-v0", "Toy-v1", "--num-envs", "1", "32", "--scripts", "fast.py", "--baseline"]
    argv += ["base.py", "--steps", "640", "--out-dir", "out"]
    assert scaling.main(argv) == 0
    # the baseline (one env) before each env count, then the script
    assert turns == [
        ("base.py", "Toy-v0", 1), ("fast.py", "Toy-v0", 1), ("base.py", "Toy-v0", 1), ("fast.py", "Toy-v0", 32),
        ("base.py", "Toy-v1", 1), ("fast.py", "Toy-v1", 1), ("base.py", "Toy-v1", 1), ("fast.py", "Toy-v1", 32),
    ]  # fmt: skip
    rows = list(csv.DictReader((folder / "out" / "scaling.csv").open()))
    assert [(r["num_envs"], float(r["sps"]), float(r["baseline_sps"]), float(r["ratio"])) for r in rows[:2]] == [
        ("1", 200.0, 100.0, 2.0),
        ("32", 6400.0, 100.0, 64.0),
    ]
    assert rows[1]["total_timesteps"] == "960" and rows[1]["update_s_per_1k"] == ""  # 3 iterations at least
    table = (folder / "out" / "scaling.md").read_text()
    assert "| Toy-v0 | `fast.py` | 32 | 6400 | 64.00 | 0.039 |  |  |  |  |" in table
    assert (folder / "out" / "scaling.png").stat().st_size > 0
    assert table in capsys.readouterr().out
    # a second measurement into the same folder is refused
    assert scaling.main(argv) == 2
    assert "would overwrite" in capsys.readouterr().err
