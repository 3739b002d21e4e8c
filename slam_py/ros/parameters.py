"""Declare the parameter contract on an rclpy node, with descriptors, and read it back."""

from __future__ import annotations

import array
import logging
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

from slam_py.params import make_params, ParamSpec, SlamParams, SPECS

_ROS_TYPES = {
    bool: Parameter.Type.BOOL,
    int: Parameter.Type.INTEGER,
    float: Parameter.Type.DOUBLE,
    str: Parameter.Type.STRING,
    tuple: Parameter.Type.DOUBLE_ARRAY,
}


def descriptor_for(spec: ParamSpec) -> ParameterDescriptor:
    """Build the ROS descriptor (type, range, description) of one parameter."""
    descriptor = ParameterDescriptor(
        name=spec.name,
        type=_ROS_TYPES[spec.kind].value,
        description=spec.doc,
        additional_constraints=f'allowed {spec.allowed()}',
        read_only=not spec.runtime,
    )
    if spec.low is not None and spec.high is not None:
        if spec.kind is float:
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high))]
        elif spec.kind is int:
            descriptor.integer_range = [
                IntegerRange(from_value=int(spec.low), to_value=int(spec.high))]
    return descriptor


def _plain(value: Any) -> Any:
    """Turn rclpy's array values into lists, the way a YAML loader gives them."""
    return list(value) if isinstance(value, (array.array, tuple)) else value


def _ros_value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def declare_slam_parameters(node: Node) -> SlamParams:
    """
    Validate the node's parameter overrides, declare every parameter and return the values.

    The overrides (from ``--params-file`` and ``-p``) go through the same validation as a
    YAML file loaded offline: unknown names are warned about, a wrong type or range raises
    ParameterError naming the parameter. Each parameter is then declared read-only with
    its descriptor and the validated value.
    """
    # rclpy keeps the overrides parsed from the command line here (Humble to Jazzy); there is
    # no public accessor, and reading them first lets one validator serve files and ROS alike.
    overrides = getattr(node, '_parameter_overrides', {})
    values = {name: _plain(p.value) for name, p in overrides.items()}
    params = make_params(values, source=f'node {node.get_fully_qualified_name()}')
    for spec in SPECS:
        node.declare_parameter(spec.name, _ros_value(getattr(params, spec.name)),
                               descriptor_for(spec), ignore_override=True)
    return params


class RosLogHandler(logging.Handler):
    """Forward the core's Python log records to a node's ROS logger."""

    def __init__(self, node: Node) -> None:
        super().__init__()
        self._logger = node.get_logger()

    def emit(self, record: logging.LogRecord) -> None:
        message = self.format(record)
        if record.levelno >= logging.ERROR:
            self._logger.error(message)
        elif record.levelno >= logging.WARNING:
            self._logger.warning(message)
        elif record.levelno >= logging.INFO:
            self._logger.info(message)
        else:
            self._logger.debug(message)
