"""Starting the node: debug_logging, and start-up refusals told apart from runtime errors."""

import logging

import pytest
import rclpy
from rclpy.parameter import Parameter
from slam_py.params import ParameterError
from slam_py.ros.node import SlamToolboxNode, spin_until_shutdown


@pytest.fixture
def context():
    """Give an rclpy context of its own, shut down afterwards; restore the slam_py logger."""
    level = logging.getLogger('slam_py').level
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    yield ctx
    ctx.try_shutdown()
    logging.getLogger('slam_py').setLevel(level)


@pytest.mark.parametrize('debug', [False, True])
def test_debug_logging_reaches_the_core_loggers(context, debug):
    """debug_logging lets the core's debug records through to the ROS logger."""
    node = SlamToolboxNode('sync', context=context, parameter_overrides=[
        Parameter('debug_logging', value=debug)])
    try:
        assert logging.getLogger('slam_py.core.mapper').isEnabledFor(logging.DEBUG) is debug
        assert node.get_logger().is_enabled_for(rclpy.logging.LoggingSeverity.DEBUG) is debug
    finally:
        node.get_logger().set_level(rclpy.logging.LoggingSeverity.UNSET)  # rcutils keeps it
        node.destroy_node()


def failing_node(error):
    """Return a node whose first timer callback raises error."""
    node = rclpy.create_node('failing')

    def fail():
        raise error

    node.create_timer(0.01, fail)
    return node


def test_a_runtime_error_is_not_a_refusal_to_start(capsys):
    """A ValueError raised while spinning propagates; it is not 'refusing to start' (2)."""
    with pytest.raises(ValueError, match='while running'):
        spin_until_shutdown(lambda: failing_node(ValueError('while running')), [])
    assert 'refusing to start' not in capsys.readouterr().err
    assert not rclpy.ok()  # shut down all the same


def test_a_bad_parameter_refuses_to_start(capsys):
    """An error while the node is made ends with its message and status 2."""
    def bad():
        raise ParameterError("'resolution' = -1.0: must be > 0")

    assert spin_until_shutdown(bad, []) == 2
    assert "refusing to start: 'resolution'" in capsys.readouterr().err
    assert not rclpy.ok()
