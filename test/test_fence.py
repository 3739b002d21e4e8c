"""The pure core and the parameter contract never import rclpy or message types."""

import subprocess
import sys

from conftest import ROOT

BLOCKED = ('rclpy', 'sensor_msgs', 'nav_msgs', 'geometry_msgs', 'tf2_msgs', 'std_msgs',
           'visualization_msgs', 'std_srvs', 'rcl_interfaces', 'builtin_interfaces',
           'lifecycle_msgs', 'slam_toolbox')


def test_core_imports_without_ros():
    """Importing every core module with the ROS packages blocked succeeds."""
    code = (
        'import sys, pkgutil, importlib\n'
        f'for name in {BLOCKED!r}:\n'
        '    sys.modules[name] = None\n'
        'import slam_py.params, slam_py.core\n'
        'for mod in pkgutil.walk_packages(slam_py.core.__path__, "slam_py.core."):\n'
        '    importlib.import_module(mod.name)\n'
        'loaded = [m for m in sys.modules if m.split(".")[0] in '
        f'{BLOCKED!r} and sys.modules[m] is not None]\n'
        'assert not loaded, loaded\n'
        'print("fence ok")\n')
    result = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert 'fence ok' in result.stdout


def test_blocking_really_blocks():
    """The fence test would notice: importing the ROS layer with rclpy blocked fails."""
    code = "import sys; sys.modules['rclpy'] = None; import slam_py.ros.parameters"
    result = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode != 0 and 'rclpy' in result.stderr
