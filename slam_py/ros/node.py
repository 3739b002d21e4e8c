"""The slam_toolbox-compatible node: async_slam_toolbox_node and sync_slam_toolbox_node."""

from __future__ import annotations

import logging
import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from slam_py.params import DEFAULT_NODE_NAME, ParameterError
from slam_py.ros.parameters import declare_slam_parameters, RosLogHandler

PROCESSING_MODES = ('async', 'sync')


class SlamToolboxNode(Node):
    """
    The node, named slam_toolbox by default so slam_toolbox's YAML files apply unchanged.

    :param processing: 'async' (newest scan, drop the rest) or 'sync' (every scan in order).
    """

    def __init__(self, processing: str = 'async', **kwargs) -> None:
        if processing not in PROCESSING_MODES:
            msg = f'processing must be one of {PROCESSING_MODES}, not {processing!r}'
            raise ValueError(msg)
        super().__init__(DEFAULT_NODE_NAME, **kwargs)
        self.processing = processing
        self._log_handler = RosLogHandler(self)
        logging.getLogger('slam_py').addHandler(self._log_handler)
        logging.getLogger('slam_py').setLevel(logging.INFO)
        try:
            self.params = declare_slam_parameters(self)
        except ParameterError:
            self._detach_log_handler()
            raise
        if self.params.debug_logging:
            self.get_logger().set_level(rclpy.logging.LoggingSeverity.DEBUG)
        self.get_logger().info(
            f'slam_py {processing} node up: mode {self.params.mode}, scans from '
            f'{self.params.scan_topic}, frames {self.params.map_frame} -> '
            f'{self.params.odom_frame} -> {self.params.base_frame}')

    def _detach_log_handler(self) -> None:
        logging.getLogger('slam_py').removeHandler(self._log_handler)

    def destroy_node(self) -> None:
        self._detach_log_handler()
        super().destroy_node()


def main(args: list[str] | None = None, processing: str = 'async') -> int:
    """Run the node until shut down; return the process exit status."""
    rclpy.init(args=args)
    node = None
    status = 0
    try:
        node = SlamToolboxNode(processing)
        rclpy.spin(node)
    except ParameterError as err:
        print(f'slam_py: refusing to start: {err}', file=sys.stderr)
        status = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status


def main_async(args: list[str] | None = None) -> None:
    """Entry point of async_slam_toolbox_node."""
    sys.exit(main(args, 'async'))


def main_sync(args: list[str] | None = None) -> None:
    """Entry point of sync_slam_toolbox_node."""
    sys.exit(main(args, 'sync'))
