"""
Localization in the node: localization_slam_toolbox_node, and mode localization in any node.

A mixin of SlamToolboxNode: in localization the node's engine is a core Localizer on the
saved map instead of a Mapper (the same calls: process_ranges, map_to_odom, the map
snapshot), and it adds slam_toolbox's localization interfaces: the ``initialpose``
subscription (geometry_msgs/PoseWithCovarianceStamped, depth 1) and the
``slam_toolbox/clear_localization_buffer`` service (std_srvs/Empty). Every lost and
recovered event is logged and published as JSON on
``slam_toolbox/localization_diagnostics`` (std_msgs/String).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
import sys

from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.parameter import Parameter
from slam_py.core.localizer import EVENT_LOST, EVENT_RECOVERED, Localizer, start_pose
from slam_py.core.se2 import yaw_of
from slam_py.fileio.posegraph import read_pose_graph
from slam_py.ros import conversions as conv
from std_msgs.msg import String
from std_srvs.srv import Empty

DIAGNOSTICS_TOPIC = 'slam_toolbox/localization_diagnostics'


class LocalizationSupport:
    """What SlamToolboxNode does in localization; see the module docstring."""

    def _localization_interfaces(self) -> None:
        """Subscribe initialpose and offer clear_localization_buffer (once per configure)."""
        if getattr(self, '_initialpose_sub', None) is not None:
            return
        self._initialpose_sub = self._keep('subscription', self.create_subscription(
            PoseWithCovarianceStamped, 'initialpose', self._on_initialpose, 1,
            callback_group=self._inputs))
        self._keep('service', self.create_service(
            Empty, 'slam_toolbox/clear_localization_buffer', self._srv_clear_buffer,
            callback_group=self._inputs))

    def _log_start(self, messages) -> None:
        for level, text in messages:
            (self.get_logger().error if level >= logging.ERROR
             else self.get_logger().warning)(text)

    def _start_localization(self, path: Path, pose=None) -> None:
        """
        Localize on the graph in path from pose (None: the start-pose rule).

        A bad file raises GraphFileError or OSError before anything changes.
        """
        record = read_pose_graph(path)
        if pose is None:
            pose, messages = start_pose(self.params, localization=True)
            self._log_start(messages)
        localizer = Localizer(record, self.params, start=pose)
        self._replace_mapper(localizer)
        self._localizing = True
        self._localization_interfaces()
        self.get_logger().info(
            f'localizing on {path.resolve()} ({len(record)} scans) from '
            f'({pose[0]:.3f}, {pose[1]:.3f}, {pose[2]:.3f})')

    def _on_initialpose(self, msg: PoseWithCovarianceStamped) -> None:
        """
        Relocalize at the given pose: the next scan is matched in its region.

        The pose holds at the message's stamp: with odometry at that stamp in the TF buffer
        map -> odom is set at once, otherwise the next scan is taken to be there (as
        slam_toolbox, which ignores the stamp).
        """
        engine = self.mapper
        if not isinstance(engine, Localizer):
            self.get_logger().error('initialpose: not in localization mode; ignored')
            return
        frame = msg.header.frame_id.lstrip('/')
        if frame and frame != self.params.map_frame:
            self.get_logger().error(f'initialpose in frame {frame!r}, not '
                                    f'{self.params.map_frame!r}; ignored')
            return
        p = msg.pose.pose
        pose = (float(p.position.x), float(p.position.y), yaw_of(p.orientation))
        stamp = conv.stamp_to_seconds(msg.header.stamp)
        odom = None
        if stamp > 0.0 and self.params.use_odometry:
            odom = self.tf_buffer.odom_at(stamp, self.params.transform_timeout).pose
        with self._mapper_lock:
            engine.set_pose(pose, odom_pose=odom, stamp=stamp)
        self.stats['initial_poses'] += 1
        self.get_logger().info(f'initialpose: localizing at ({pose[0]:.3f}, {pose[1]:.3f}), '
                               f'theta {pose[2]:.3f}')

    def _srv_clear_buffer(self, request, response):
        """Drop the localization buffer (the localizer's own recent scans)."""
        engine = self.mapper
        if not isinstance(engine, Localizer):
            self.get_logger().error('clear_localization_buffer: not localizing')
            return response
        with self._mapper_lock:
            dropped = engine.clear_buffer()
        self.get_logger().info(f'clear_localization_buffer: {dropped} scans dropped')
        return response

    def _report_localization(self, result) -> None:
        """Log and publish the lost and recovered events of one processed scan."""
        for event in getattr(result, 'events', ()):
            if event['event'] == EVENT_LOST:
                self.stats['localization_lost'] += 1
            elif event['event'] == EVENT_RECOVERED:
                self.stats['localization_recovered'] += 1
            self.localization_pub.publish(String(data=json.dumps(event)))


def main_localization(args: list[str] | None = None) -> None:
    """Entry point of localization_slam_toolbox_node: an async node in mode localization."""
    from slam_py.ros.common import spin_until_shutdown
    from slam_py.ros.node import SlamToolboxNode
    forced = [Parameter('mode', value='localization')]
    sys.exit(spin_until_shutdown(
        lambda: SlamToolboxNode('async', parameter_overrides=forced), args))
