"""Lint: flake8 with ament's configuration, as ament_python packages run it."""

import subprocess
import sys

from conftest import ROOT
import pytest

LINTED = [str(ROOT / p) for p in ['slam_py', 'test', 'bench', 'launch', 'setup.py']
          if (ROOT / p).exists()]

# In a fresh interpreter: flake8 forks a process pool, and forking this test process once
# rclpy's threads run in it (the node tests before this one) can crash the children.
LINT = '\n'.join([
    'import sys',
    'from ament_flake8.main import main_with_errors',
    'rc, errors = main_with_errors(argv=sys.argv[1:])',
    'print("\\n".join(errors))',
    'sys.exit(rc)',
])


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    """The package, tests and benchmarks pass ament_flake8."""
    done = subprocess.run([sys.executable, '-c', LINT, *LINTED], capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, f'code style errors / warnings:\n{done.stdout}{done.stderr}'
