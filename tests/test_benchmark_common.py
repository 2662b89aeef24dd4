"""benchmark/common.py: reading run folders (resumed ones included), run keys, the ledger, help text."""

from __future__ import annotations

from pathlib import Path

from torch.utils.tensorboard import SummaryWriter

from benchmark import common


def test_resumed_run_is_read_as_one(tmp_path: Path):
    # A run logs steps 1..10, is killed, and is resumed from a checkpoint at step 5: the resumed
    # writer's purge step (6) hides what the killed run logged after the checkpoint.
    run = tmp_path / "Toy-v0__x__1__1700000000"
    with SummaryWriter(str(run)) as w:
        for step in range(1, 11):
            w.add_scalar("charts/SPS", 100.0 + step, step)
            w.add_scalar("charts/episodic_return", 1.0, step)
    with SummaryWriter(str(run), purge_step=6) as w:
        for step in range(6, 11):
            w.add_scalar("charts/SPS", 200.0 + step, step)
    assert len([p for p in run.iterdir() if p.name.startswith(common.EVENT_FILE_PREFIX)]) == 2

    points = common.load_scalars(run, ("charts/SPS", "charts/episodic_return", "losses/none"))
    assert [p[0] for p in points["charts/SPS"]] == list(range(1, 11))
    assert [p[2] for p in points["charts/SPS"]] == [101, 102, 103, 104, 105, 206, 207, 208, 209, 210]
    # The purge applies to every tag, also one the resumed run did not log again.
    assert [p[0] for p in points["charts/episodic_return"]] == [1, 2, 3, 4, 5]
    assert points["losses/none"] == []
