"""benchmark/fixed_seed.py: a fixed-seed run's logged values, recorded and compared exactly."""

import json

import pytest

from benchmark import fixed_seed


def test_first_difference_names_the_tag_the_step_and_both_values():
    a = {"losses/value_loss": [[256, 0.5], [512, 0.25]], "charts/episodic_return": [[17, 12.0]]}
    assert fixed_seed.first_difference(a, json.loads(json.dumps(a))) is None  # floats survive the JSON file
    b = {**a, "losses/value_loss": [[256, 0.5], [512, 0.2500001]]}
    assert fixed_seed.first_difference(a, b) == "losses/value_loss at step 512: 0.25 against 0.2500001 (step 512)"
    assert fixed_seed.first_difference(a, {**a, "charts/episodic_return": []}) == (
        "charts/episodic_return: 1 values against 0"
    )
    # a tag that only the new tree logs is new, one that it no longer logs is a difference
    assert fixed_seed.first_difference(a, {"charts/episodic_return": [[17, 12.0]]}) is None
    assert fixed_seed.first_difference({"charts/episodic_return": [[17, 12.0]]}, a) == (
        "tags no longer logged: ['losses/value_loss']"
    )


@pytest.mark.slow
def test_a_recorded_run_is_identical_to_itself_and_a_changed_value_fails(tmp_path, capsys):
    folder = tmp_path / "before"
    assert fixed_seed.main(["--record", str(folder), "--scripts", "vsop_discrete.py"]) == 0
    saved = json.loads((folder / "vsop_discrete.py.json").read_text())
    assert {"charts/episodic_return", "losses/policy_loss", "losses/value_loss"} <= set(saved)
    assert not any(tag.startswith(("time/", "charts/SPS")) for tag in saved)  # the machine's, not the algorithm's
    capsys.readouterr()
    assert fixed_seed.main(["--against", str(folder), "--scripts", "vsop_discrete.py"]) == 0
    assert "vsop_discrete.py: identical (" in capsys.readouterr().out
    saved["losses/value_loss"][-1][1] += 1e-6
    (folder / "vsop_discrete.py.json").write_text(json.dumps(saved))
    assert fixed_seed.main(["--against", str(folder), "--scripts", "vsop_discrete.py"]) == 1
    out = capsys.readouterr().out
    assert "vsop_discrete.py: losses/value_loss at step " in out and "0 of 1 scripts give identical values" in out


def test_bad_input_is_one_line_and_exit_code_2(tmp_path, capsys):
    assert fixed_seed.main(["--against", str(tmp_path / "none")]) == 2
    assert fixed_seed.main(["--rev", "HEAD", "--scripts", "nothing.py"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"error: --against: {tmp_path / 'none'} is not a folder",
        "error: nothing.py is not a training script at the repository root",
    ]
