"""The small executables start without the SLAM core's heavy libraries."""

import subprocess
import sys

import pytest

HEAVY = ('numba', 'gtsam')


@pytest.mark.parametrize('module', ['slam_py.ros.play', 'slam_py.ros.sim_publisher',
                                    'slam_py.ros.common'])
def test_helpers_import_neither_numba_nor_gtsam(module):
    """Importing play, the synthetic publisher or the shared helpers loads no numba or gtsam."""
    code = (f'import sys, {module}; '
            f'print(",".join(m for m in {HEAVY!r} if m in sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120, check=True).stdout.strip()
    assert out == '', f'{module} imports {out}'


def test_the_node_does_import_the_core():
    """The check above can fail: the SLAM node module does load numba and gtsam."""
    code = ('import sys, slam_py.ros.node; '
            f'print(",".join(m for m in {HEAVY!r} if m in sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120, check=True).stdout.strip()
    assert out == ','.join(HEAVY)
