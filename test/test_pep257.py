"""Lint: docstrings with ament_pep257, as ament_python packages run it."""

from ament_pep257.main import main
from conftest import ROOT
import pytest

LINTED = [str(ROOT / p) for p in ['slam_py', 'test', 'bench', 'launch'] if (ROOT / p).exists()]


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    """The package, tests and benchmarks pass ament_pep257."""
    rc = main(argv=LINTED)
    assert rc == 0, 'Found code style errors / warnings'
