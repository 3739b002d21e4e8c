"""Lint: flake8 with ament's configuration, as ament_python packages run it."""

from ament_flake8.main import main_with_errors
from conftest import ROOT
import pytest

LINTED = [str(ROOT / p) for p in ['slam_py', 'test', 'bench', 'launch', 'setup.py']
          if (ROOT / p).exists()]


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    """The package, tests and benchmarks pass ament_flake8."""
    rc, errors = main_with_errors(argv=LINTED)
    assert rc == 0, 'Found %d code style errors / warnings:\n' % len(errors) + '\n'.join(errors)
