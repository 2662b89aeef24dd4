"""benchmark/script_sizes.py: the line counts of a script, above and below the plumbing banner and of main."""

from benchmark import script_sizes

SCRIPT = '''"""A made-up script."""


def main(args) -> int:
    x = 1
    return x


# ==========
# Plumbing: what it needs.
# ==========


def helper():
    pass
'''


def test_counts_of_a_hand_made_script(tmp_path):
    path = tmp_path / "x_continuous.py"
    path.write_text(SCRIPT)
    # 8 lines before the banner's block of three rules, 7 from it on; main is its 3 lines
    assert script_sizes.sizes(path) == {"total": 15, "above": 8, "below": 7, "main": 3}
    table = script_sizes.table([path, path]).splitlines()
    assert table[2] == "| `x_continuous.py` | 15 | 8 | 7 | 3 |"
    assert table[-1] == "| all 2 | 30 | 16 | 14 | |"


def test_a_script_without_the_banner_and_a_missing_file_are_one_line_errors(tmp_path, capsys):
    path = tmp_path / "y_discrete.py"
    path.write_text("def main():\n    pass\n")
    assert script_sizes.main(["--scripts", str(path)]) == 2
    assert capsys.readouterr().err == "error: y_discrete.py: no '# Plumbing:' banner line\n"
    assert script_sizes.main(["--scripts", "nope.py"]) == 2
    assert "error: --scripts: no such file: " in capsys.readouterr().err


def test_every_training_script_is_counted(capsys):
    assert script_sizes.main([]) == 0
    rows = capsys.readouterr().out.splitlines()
    assert rows[-1].startswith("| all 16 | ")
    assert "| `vsop_continuous.py` | " in "\n".join(rows)
