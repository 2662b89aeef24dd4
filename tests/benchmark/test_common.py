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
    # How long the run ran: the last step of any scalar, whichever tag logged it, evaluations aside.
    with SummaryWriter(str(run), purge_step=11) as w:
        w.add_scalar("charts/learning_rate", 0.1, 12)
        w.add_scalar("eval/episodic_return", 5.0, 99)
    assert common.read_scalars(run, ("charts/SPS",))[1] == 12


def test_normalised_args():
    norm = common.normalise_args
    assert norm(["--x=1", "--y", "a", "b", "--flag"]) == norm(["--flag", "--y", "a", "b", "--x", "1"])
    assert norm(["--x=1"]) == [["--x", ["1"]]]
    # negative numbers are values, not flags
    assert norm(["--lr", "-3e-4", "--n", "-1", "--inf", "-inf"]) == [
        ["--inf", ["-inf"]],
        ["--lr", ["-3e-4"]],
        ["--n", ["-1"]],
    ]
    # a repeated flag keeps both occurrences in order: which one counts is the script's business
    assert norm(["--x", "1", "--x", "2"]) != norm(["--x", "2", "--x", "1"])
    assert norm(["--x", "1"]) != norm(["--x", "2"]) and norm(["--a"]) != norm(["--a", "v"])


def test_run_key_and_config_identity(tmp_path: Path):
    a, b, c = tmp_path / "a.toml", tmp_path / "b.toml", tmp_path / "c.toml"
    a.write_text("lr = 0.001\nwidth = 64\n")
    b.write_text("# the same settings\nwidth = 64\nlr = 1e-3\n")
    c.write_text("lr = 0.002\nwidth = 64\n")
    assert common.config_identity(a) == common.config_identity(b) != common.config_identity(c)
    assert common.config_identity(None) is None
    key = common.run_key("t.py", "a", common.config_identity(a), "Toy-v0", 1, ["--x=1"])
    assert key == common.run_key("t.py", "a", common.config_identity(b), "Toy-v0", 1, ["--x", "1"])
    assert key != common.run_key("t.py", "a", common.config_identity(c), "Toy-v0", 1, ["--x", "1"])
    assert key != common.run_key("t.py", "a", common.config_identity(a), "Toy-v0", 2, ["--x", "1"])
    assert str(tmp_path) not in key


def test_help_shows_defaults_and_keeps_the_description(capsys):
    p = common.ArgumentParser(prog="t", description="Usage:\n    t --n 3\n\nkept   as written")
    p.add_argument("--n", type=int, default=20, help="how many")
    p.add_argument("--names", nargs="+", default=["a", "b"], help="names")
    p.add_argument("--off", action="store_true", help="a switch")
    p.add_argument("--maybe", default=None, help="nothing by default")
    p.add_argument("--zero", type=float, default=0.0, help="zero")
    text = " ".join(p.format_help().split())
    assert "Usage: t --n 3" in text and "\n    t --n 3\n" in p.format_help() and "kept   as written" in p.format_help()
    assert "how many (default: 20)" in text and "names (default: a b)" in text and "zero (default: 0.0)" in text
    assert "a switch (default" not in text and "nothing by default (default" not in text


def test_a_run_folder_of_an_env_id_with_a_slash_is_found_by_its_id(tmp_path: Path):
    """The scripts write the "/" of MinAtar/Breakout-v1 as "_" in the run folder's name; the tools that find a
    run's folder by its env id (tune.py here, run.py for a script that does not print its folder) look for that."""
    from benchmark import run

    runs = tmp_path / "runs"
    for name in ("MinAtar_Breakout-v1__vsop__1__100", "MinAtar_Breakout-v1__vsop__1__200", "Breakout-v1__vsop__1__300"):
        (runs / name).mkdir(parents=True)
    newest = runs / "MinAtar_Breakout-v1__vsop__1__200"
    assert common.find_run_folder(runs, "MinAtar/Breakout-v1", "vsop", 1, not_before=50) == newest
    assert run.newest_run_folder(str(runs), "MinAtar/Breakout-v1", "vsop", 1, not_before=50) == str(newest)
    assert common.find_run_folder(runs, "MinAtar/Breakout-v1", "vsop", 2, not_before=50) is None
