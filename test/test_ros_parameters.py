"""The node declares the whole contract and applies a --params-file, in and across processes."""

from pathlib import Path
import subprocess
import sys
import time

from conftest import CONFIG_DIR
import pytest
from rcl_interfaces.srv import GetParameters
import rclpy
from rclpy.parameter import parameter_value_to_python
from slam_py.params import load_params, SlamParams, SPECS
from slam_py.ros.node import SlamToolboxNode

ASYNC_YAML = CONFIG_DIR / 'mapper_params_online_async.yaml'
# Where colcon and setup.cfg install it, and where `ros2 run slam_py` finds it.
NODE_EXE = Path(sys.prefix) / 'lib' / 'slam_py' / 'async_slam_toolbox_node'


def _same(a, b):
    return list(a) == list(b) if isinstance(b, tuple) else a == b


@pytest.fixture
def context():
    """Give the test a private rclpy context, shut down after it."""
    ctx = rclpy.context.Context()
    yield ctx
    ctx.try_shutdown()


def test_params_file_read_back_in_process(context, tmp_path):
    """Every parameter of a slam_toolbox-style file is declared with the file's value."""
    path = tmp_path / 'robot.yaml'
    path.write_text(ASYNC_YAML.read_text().replace('resolution: 0.05', 'resolution: 0.1')
                    .replace('mode: mapping', 'mode: localization')
                    + '/**:\n  ros__parameters:\n    scan_queue_size: 5\n')
    rclpy.init(args=['--ros-args', '--params-file', str(path)], context=context)
    node = SlamToolboxNode('async', context=context)
    try:
        expected = load_params(path).as_dict()
        assert expected['resolution'] == 0.1 and expected['scan_queue_size'] == 5
        for name, value in expected.items():
            assert _same(node.get_parameter(name).value, value), name
        assert node.params.mode == 'localization'
        descriptor = node.describe_parameter('resolution')
        assert descriptor.floating_point_range[0].from_value == pytest.approx(0.001)
        assert descriptor.read_only and 'cell size' in descriptor.description
    finally:
        node.destroy_node()


def test_int_for_double_is_accepted_by_the_node(context):
    """`-p tf_buffer_duration:=60` (an integer) is accepted for the double parameter."""
    rclpy.init(args=['--ros-args', '-p', 'tf_buffer_duration:=60'], context=context)
    node = SlamToolboxNode('sync', context=context)
    try:
        assert node.get_parameter('tf_buffer_duration').value == 60.0
    finally:
        node.destroy_node()


def test_bad_parameter_stops_the_executable(tmp_path):
    """The console script refuses a bad value, naming it and its range, with status 2."""
    path = tmp_path / 'bad.yaml'
    path.write_text('slam_toolbox:\n  ros__parameters:\n    occupancy_threshold: 2.0\n')
    result = subprocess.run([str(NODE_EXE), '--ros-args', '--params-file', str(path)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "'occupancy_threshold': value 2.0" in result.stderr and '[0, 1]' in result.stderr


def test_params_file_read_back_across_processes(context):
    """The executable started with --params-file serves every value on get_parameters."""
    proc = subprocess.Popen([str(NODE_EXE), '--ros-args', '--params-file', str(ASYNC_YAML)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rclpy.init(context=context)
    client_node = rclpy.create_node('param_reader', context=context)
    try:
        client = client_node.create_client(GetParameters, '/slam_toolbox/get_parameters')
        deadline = time.monotonic() + 30.0
        while not client.wait_for_service(timeout_sec=0.5):
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, 'node never offered its parameter service'
        names = [spec.name for spec in SPECS]
        future = client.call_async(GetParameters.Request(names=names))
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(client_node)
        executor.spin_until_future_complete(future, timeout_sec=10.0)
        values = [parameter_value_to_python(v) for v in future.result().values]
        expected = load_params(ASYNC_YAML).as_dict()
        assert expected == SlamParams().as_dict()
        for name, value in zip(names, values):
            assert _same(value, expected[name]), name
    finally:
        client_node.destroy_node()
        proc.terminate()
        proc.wait(timeout=20)
