"""benchmark/gap_closed.py: the share of a gap between two exp names that a third closes, per env."""

from pathlib import Path

import numpy as np

from benchmark import gap_closed


def test_the_share_closed_and_its_interval_on_hand_made_scores(tmp_path: Path, capsys):
    # new is halfway from base to reference on every seed, so every resample closes half the gap
    assert gap_closed.gap_closed(np.zeros(3), np.full(3, 5.0), np.full(3, 10.0), 100, 0) == (0.5, 0.5, 0.5)
    share, low, high = gap_closed.gap_closed(np.zeros(3), np.array([2.0, 5.0, 14.0]), np.full(3, 10.0), 1000, 0)
    assert share == 0.7 and 0.2 <= low < 0.7 < high <= 1.4
    rows = ["env_id,exp_name,seed,final_score"]
    rows += [f"A-v0,{exp},{seed},{score}" for exp, score in (("base", -10), ("new", -1), ("ref", 0)) for seed in (1, 2)]
    rows += ["A-v0,new,3,5.0", "B-v0,base,1,1.0"]  # a seed the others lack; an env without the other two
    (tmp_path / "final_scores_per_seed.csv").write_text("\n".join(rows) + "\n")
    flags = [str(tmp_path), "--base", "base", "--new", "new", "--reference", "ref"]
    assert gap_closed.main(flags) == 0
    assert (
        capsys.readouterr().out
        == "A-v0 (2 seeds): new closes 90% [90%, 90%] of the gap from base (-10.0) to ref (0.0): -1.0\n"
    )
    assert gap_closed.main([str(tmp_path / "nope"), *flags[1:]]) == 2
    assert gap_closed.main([*flags[:-1], "other"]) == 2
