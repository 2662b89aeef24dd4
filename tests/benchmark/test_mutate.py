"""benchmark/mutate.py's mutations: how one is applied, that each still applies to its script, and how a
failed test is read from pytest's output; and a tiny run of benchmark/torso_passes.py."""

import subprocess
import sys

import pytest

from benchmark import mutate
from tests.harness import ROOT, script_env


def test_a_mutation_replaces_its_piece_once():
    m = mutate.Mutation("x.py", "sign", "a - b", "a + b", ("tests",))
    assert mutate.apply_mutation("y = a - b\nz = 1\n", m) == "y = a + b\nz = 1\n"
    with pytest.raises(ValueError, match=r"x.py, 'sign': its code is not found"):
        mutate.apply_mutation("y = a * b\n", m)
    with pytest.raises(ValueError, match="found 2 times"):
        mutate.apply_mutation("a - b\na - b\n", m)


@pytest.mark.parametrize("m", mutate.MUTATIONS, ids=lambda m: f"{m.script}: {m.name}")
def test_every_mutation_applies_to_its_script_and_runs_behavioural_tests(m):
    source = (ROOT / m.script).read_text()
    mutated = mutate.apply_mutation(source, m)
    assert mutated != source
    compile(mutated, m.script, "exec")  # still Python: a mutation plants a bug, not a syntax error
    assert mutate.FAMILY_TEST not in m.tests and any(t.startswith("tests/test_") for t in m.tests)
    for t in m.tests:
        assert not t.startswith("tests/") or (ROOT / t).is_file()


def test_the_issue_s_planted_bugs_are_among_the_mutations():
    names = {(m.script, m.name) for m in mutate.MUTATIONS}
    assert {("vsop_procgen.py", "relu removed"), ("vsop_procgen.py", "values in the other mode")} <= names
    ppo = {"ratio not clamped", "no advantage normalisation", "value loss unclipped", "entropy sign flipped"}
    assert {("ppo_procgen.py", n) for n in ppo} <= names


def test_first_failure_is_the_first_failed_test_pytest_names():
    out = "..F\n=== short test summary info ===\nFAILED tests/a.py::test_x - assert 1\nFAILED tests/b.py::test_y\n"
    assert mutate.first_failure(out) == "tests/a.py::test_x"
    assert mutate.first_failure("ERROR tests/c.py - ImportError\n") == "tests/c.py"
    assert mutate.first_failure("3 passed\n") is None


def test_unknown_mutation_is_a_one_line_error(capsys):
    assert mutate.main(["--only", "no such mutation"]) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0


@pytest.mark.slow
def test_torso_passes_prints_both_times_and_their_ratio():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmark" / "torso_passes.py"), "--minibatch", "2", "--repeats", "1"],
        capture_output=True,
        text=True,
        env=script_env(),
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "minibatch 2: one pass" in proc.stdout and "ratio" in proc.stdout
