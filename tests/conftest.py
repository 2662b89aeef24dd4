import sys

import pytest

from tests.cuda_fakes import host_reads, running_on_one_gpu, two_visible_gpus  # noqa: F401 (fixtures of every test module)
from tests.harness import ROOT

sys.path.insert(0, str(ROOT))


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    """`-n auto` by default, set here and not in addopts, so that `-p no:xdist` still runs (`-n 0` does too)."""
    if config.pluginmanager.hasplugin("xdist") and config.option.numprocesses is None:
        if not hasattr(config, "workerinput"):  # an xdist worker has its own settings
            config.option.numprocesses = "auto"
