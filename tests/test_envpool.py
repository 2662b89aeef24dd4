"""The EnvPool family's tests (tests/envpool_cases.py), in a pytest process of their own.

EnvPool carries its own MuJoCo library: once it is loaded into a process, Gymnasium's MuJoCo envs in that process
step with different float rounding, which the exact comparisons of the continuous scripts' tests notice. So the
EnvPool tests never share a test worker with them.
"""

import subprocess
import sys

from tests.harness import ROOT


def test_envpool_family_in_a_process_of_its_own():
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider", "tests/envpool_cases.py"]
    result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-6000:] + result.stderr[-2000:]
    assert " passed" in result.stdout.splitlines()[-1] and "failed" not in result.stdout.splitlines()[-1]
