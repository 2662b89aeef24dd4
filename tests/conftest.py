import sys

from tests.harness import ROOT

sys.path.insert(0, str(ROOT))
