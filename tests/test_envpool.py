"""The EnvPool family's tests (tests/envpool_cases.py), in a pytest process of their own.

Their runs set torch's thread count and start EnvPool's thread pools, which live as long as the process; the
exact comparisons of other tests depend on the thread count (tests/test_equivalence.py). So the EnvPool tests
never share a test worker with them.
"""

import subprocess
import sys

import pytest

from tests.harness import ROOT


@pytest.mark.slow
def test_envpool_family_in_a_process_of_its_own():
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider", "tests/envpool_cases.py"]
    result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-6000:] + result.stderr[-2000:]
    assert " passed" in result.stdout.splitlines()[-1] and "failed" not in result.stdout.splitlines()[-1]
