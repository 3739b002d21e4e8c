"""
The synthetic scan publisher: a simulated robot on ROS topics, with ground truth.

Publishes /scan (LaserScan), /tf odom -> base_footprint (drifting odometry), /tf_static
base_footprint -> laser, /clock (simulated time) and ground_truth (PoseStamped in the map
frame) from the synthetic worlds, at a configurable rate and time scale: the robot-free way
to test an integration. Parameters: lidar (360 | 270), rate_hz, speed (m/s), time_scale, drift,
seed, odom_gap (start and end of a stretch without odometry, s), publish_odom, loop
(repeat the run), mount_on_tf and child_base_frame (TF variants).
"""

from __future__ import annotations

import sys
import time

from geometry_msgs.msg import PoseStamped
import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan
from slam_py.ros import conversions as conv
from slam_py.ros.common import spin_until_shutdown, TF_QOS, TF_STATIC_QOS
from slam_py.sim.lidar import SCAN_270, SCAN_360
from slam_py.sim.scenarios import DRIFT, LOOP_WAYPOINTS
from slam_py.sim.trajectory import OdometryError, simulate
from slam_py.sim.world import loop_building
from std_msgs.msg import Header
from tf2_msgs.msg import TFMessage

LIDARS = {'360': SCAN_360, '270': SCAN_270}


class SyntheticScanPublisher(Node):
    """Publish a simulated run; see the module docstring."""

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop('node_name', 'synthetic_scan_publisher'), **kwargs)
        lidar = self.declare_parameter('lidar', '360').value
        rate = float(self.declare_parameter('rate_hz', 10.0).value)
        speed = float(self.declare_parameter('speed', 0.5).value)
        scale = float(self.declare_parameter('time_scale', 1.0).value)
        drift = bool(self.declare_parameter('drift', True).value)
        seed = int(self.declare_parameter('seed', 0).value)
        self.odom_gap = list(self.declare_parameter('odom_gap', [0.0, 0.0]).value)
        self.repeat = bool(self.declare_parameter('loop', False).value)
        self.publish_odom = bool(self.declare_parameter('publish_odom', True).value)
        self.laser_frame = self.declare_parameter('laser_frame', 'laser').value
        self.base_frame = self.declare_parameter('base_frame', 'base_footprint').value
        self.odom_frame = self.declare_parameter('odom_frame', 'odom').value
        # TF variants: the laser mount on /tf with every scan instead of once on /tf_static,
        # and a frame between base_frame and the laser, published on /tf (none: '').
        self.mount_on_tf = bool(self.declare_parameter('mount_on_tf', False).value)
        self.child_base = self.declare_parameter('child_base_frame', '').value
        if lidar not in LIDARS:
            msg = f"parameter 'lidar': {lidar!r} is not one of {sorted(LIDARS)}"
            raise ValueError(msg)
        self.model = LIDARS[lidar]
        error = DRIFT if drift else OdometryError()
        self.run = simulate(loop_building(), LOOP_WAYPOINTS, self.model, error=error,
                            step=speed / rate, turn_step=0.1, rate=rate, seed=seed)
        self.index = 0
        self.start = 1.0  # simulated time of the first scan (s)
        self.scan_pub = self.create_publisher(LaserScan, 'scan', 10)
        self.tf_pub = self.create_publisher(TFMessage, '/tf', TF_QOS)
        self.static_pub = self.create_publisher(TFMessage, '/tf_static', TF_STATIC_QOS)
        self.clock_pub = self.create_publisher(Clock, '/clock', 10)
        self.truth_pub = self.create_publisher(PoseStamped, 'ground_truth', 10)
        if not self.mount_on_tf:
            self.static_pub.publish(TFMessage(transforms=self._mount(
                conv.seconds_to_stamp(self.start))))
        self.published: list[tuple[float, np.ndarray]] = []  # (stamp, true pose)
        self.wall_times: dict[float, float] = {}  # stamp -> wall time it was published
        self.create_timer(1.0 / (rate * scale), self.step)

    def _mount(self, stamp) -> list:
        """Return base_frame -> laser, through child_base_frame if it is set."""
        if not self.child_base:
            return [conv.make_transform(self.base_frame, self.laser_frame, (0.0, 0.0, 0.0),
                                        stamp)]
        return [conv.make_transform(self.base_frame, self.child_base, (0.0, 0.0, 0.0), stamp),
                conv.make_transform(self.child_base, self.laser_frame, (0.0, 0.0, 0.0), stamp)]

    @property
    def done(self) -> bool:
        """Return whether the whole run has been published once."""
        return self.index >= len(self.run.stamps) and not self.repeat

    def step(self) -> None:
        """Publish the next scan with its clock, odometry and ground truth."""
        if self.index >= len(self.run.stamps):
            if not self.repeat:
                return
            self.index = 0
            self.start += float(self.run.stamps[-1]) + 1.0
        k = self.index
        self.index += 1
        t = self.start + float(self.run.stamps[k])
        stamp = conv.seconds_to_stamp(t)
        self.clock_pub.publish(Clock(clock=stamp))
        transforms = self._mount(stamp) if self.mount_on_tf else []
        if self.publish_odom and not (self.odom_gap[0] <= t - self.start < self.odom_gap[1]):
            transforms.append(conv.make_transform(
                self.odom_frame, self.base_frame, self.run.odom_poses[k], stamp))
        if transforms:
            self.tf_pub.publish(TFMessage(transforms=transforms))
        m = self.model
        ranges = np.where(np.isfinite(self.run.ranges[k]), self.run.ranges[k], np.inf)
        scan = LaserScan(header=Header(stamp=stamp, frame_id=self.laser_frame),
                         angle_min=m.angle_min, angle_max=m.angle_max,
                         angle_increment=m.angle_increment, range_min=m.range_min,
                         range_max=m.range_max)
        scan.ranges = ranges.astype(np.float32).tolist()
        self.scan_pub.publish(scan)
        self.wall_times[round(t, 6)] = time.monotonic()
        truth = PoseStamped(header=Header(stamp=stamp, frame_id='map'))
        pose = self.run.true_poses[k]
        truth.pose.position.x, truth.pose.position.y = float(pose[0]), float(pose[1])
        truth.pose.orientation = conv.quaternion(float(pose[2]))
        self.truth_pub.publish(truth)
        self.published.append((t, pose))


def main(args: list[str] | None = None) -> int:
    """Run the publisher until shut down."""
    return spin_until_shutdown(SyntheticScanPublisher, args)


if __name__ == '__main__':
    sys.exit(main())
