"""benchmark/positive_advantages.py: the share of positive advantages per run, and when VSOP's note comes."""

import json
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter

from benchmark import common, positive_advantages
from tests.harness import load_script


def test_the_note_comes_at_the_first_full_window_with_9_in_10_below():
    note_at = positive_advantages.note_at
    # 20 iterations: a window of 10; below 0.15 from the 4th to the 12th, so the window of iterations 3-12 holds 9
    assert note_at([0.5] * 3 + [0.1] * 9 + [0.5] * 8) == (10, 9, 12)
    # one iteration of positive advantages among ten does not hold the note back, two do
    assert note_at([0.1] * 4 + [1.0] + [0.1] * 5) == (10, 9, 10)
    assert note_at([0.1] * 4 + [1.0] * 2 + [0.1] * 4) == (10, 8, None)
    # 300 iterations: a window of 30, of which 27 must be below
    assert note_at([0.5] * 100 + [0.0] * 26 + [0.5] * 174) == (30, 26, None)
    assert note_at([0.5] * 100 + [0.0] * 27 + [0.5] * 173)[::2] == (30, 127)  # at the 27th of them
    assert positive_advantages.FEW_POSITIVE == load_script("vsop_continuous").FEW_POSITIVE


def test_a_grid_s_finished_vsop_runs_become_one_row_each(tmp_path: Path, capsys):
    runs = tmp_path / "runs"
    records = []
    for exp, seed, status, shares in [
        ("vsop", 2, "finished", [0.0] * 10 + [0.5] * 2),
        ("vsop", 1, "finished", [0.5, 0.25] * 6),
        ("ppo", 1, "finished", []),  # no such tag: not a VSOP run
        ("vsop", 3, "started", [0.0] * 12),  # still running
    ]:
        folder = f"benchmark.point_mass_PointMass-v0__{exp}__{seed}__1700000000"
        with SummaryWriter(str(runs / folder)) as writer:
            writer.add_scalar("charts/SPS", 100.0, 1)
            for i, share in enumerate(shares):
                writer.add_scalar(positive_advantages.TAG, share, 64 * (i + 1))
        key = common.run_key(f"{exp}_continuous.py", exp, None, "benchmark.point_mass:PointMass-v0", seed, [])
        records.append({"key": key, "status": status, "run_dir": folder})
    (runs / common.LEDGER_NAME).write_text("".join(json.dumps(r) + "\n" for r in records))
    out = tmp_path / "results" / "shares.csv"
    assert positive_advantages.main([str(runs), "--out", str(out)]) == 0
    assert out.read_text().splitlines() == [
        "env_id,exp_name,seed,iterations,min,median,window,most_below,note_at",
        "benchmark.point_mass:PointMass-v0,vsop,1,12,0.250,0.375,10,0,",
        "benchmark.point_mass:PointMass-v0,vsop,2,12,0.000,0.000,10,10,10",
    ]
    assert "2 runs with charts/positive_advantage_fraction written" in capsys.readouterr().out
    assert positive_advantages.main([str(tmp_path / "nope"), "--out", str(out)]) == 2
