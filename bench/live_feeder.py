"""
The live part's scan feeder for bench/scale.py: a ROS node that publishes the run's scans.

It imports ROS, which only the live part needs: scale.py imports it there. ScanFeeder runs in
the SLAM node's process (--feeder here) or, through feed_in_child, in a process of its own
(--feeder process, the default), as a robot's laser driver does.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import LaserScan
from slam_py.ros import conversions as conv
from slam_py.ros.common import TF_QOS, TF_STATIC_QOS
from slam_py.sim.lidar import LidarModel
from std_msgs.msg import Header
from tf2_msgs.msg import TFMessage


class ScanFeeder:
    """
    The live part's scan publisher, a ROS node of its own.

    It publishes each scan with its odometry and waits for the map -> odom carrying its
    stamp. It runs in the SLAM node's process (--feeder here: it shares that process's GIL and
    executor) or in a process of its own (--feeder process, the default, as a robot's laser
    driver is): feed_in_child.
    """

    START = 1.0  # the first scan's stamp, seconds

    def __init__(self, context, model, topic: str, map_frame: str, odom_frame: str,
                 base_frame: str, lead: float) -> None:
        self.model, self.lead = model, lead
        self.map_frame, self.odom_frame, self.base_frame = map_frame, odom_frame, base_frame
        self.node = rclpy.create_node('scale_feeder', context=context)
        self.arrived: dict[float, float] = {}
        self.wake = threading.Condition()
        self.node.create_subscription(TFMessage, '/tf', self._on_tf, TF_QOS)
        self.tf_pub = self.node.create_publisher(TFMessage, '/tf', TF_QOS)
        self.static_pub = self.node.create_publisher(TFMessage, '/tf_static', TF_STATIC_QOS)
        self.scan_pub = self.node.create_publisher(LaserScan, topic, 10)

    def _on_tf(self, msg) -> None:
        now = time.perf_counter()
        for t in msg.transforms:
            if t.header.frame_id == self.map_frame:
                with self.wake:
                    self.arrived.setdefault(
                        round(conv.stamp_to_seconds(t.header.stamp) - self.lead, 6), now)
                    self.wake.notify_all()

    def wait_for_node(self, timeout: float = 30.0) -> bool:
        """Wait until the SLAM node subscribes to the scans and /tf (DDS discovery)."""
        deadline = time.perf_counter() + timeout
        while time.perf_counter() < deadline:
            # /tf: the feeder's own subscription and the node's
            if self.scan_pub.get_subscription_count() and \
                    self.tf_pub.get_subscription_count() >= 2:
                return True
            time.sleep(0.05)
        return False

    def publish_static(self) -> None:
        """Publish the laser's mount at the base's origin (on /tf_static, latched)."""
        self.static_pub.publish(TFMessage(transforms=[conv.make_transform(
            self.base_frame, 'laser', (0.0, 0.0, 0.0), conv.seconds_to_stamp(self.START))]))

    def feed(self, stamp: float, odom, ranges) -> float | None:
        """Publish one scan and its odometry; return the latency (s), None after 2 s."""
        m = self.model
        t = round(self.START + float(stamp), 6)
        ros_stamp = conv.seconds_to_stamp(t)
        self.tf_pub.publish(TFMessage(transforms=[conv.make_transform(
            self.odom_frame, self.base_frame, odom, ros_stamp)]))
        scan = LaserScan(header=Header(stamp=ros_stamp, frame_id='laser'),
                         angle_min=m.angle_min, angle_max=m.angle_max,
                         angle_increment=m.angle_increment, range_min=m.range_min,
                         range_max=m.range_max)
        scan.ranges = np.where(np.isfinite(ranges), ranges, np.inf).astype(np.float32).tolist()
        sent = time.perf_counter()
        self.scan_pub.publish(scan)
        with self.wake:
            if not self.wake.wait_for(lambda: t in self.arrived, timeout=2.0):
                return None
            return self.arrived.pop(t) - sent


def feed_in_child(conn, data_path: str, settings: dict) -> None:
    """
    Run the feeder in a process of its own (multiprocessing, spawned): scans from data_path.

    Protocol over conn: 'ready' once its node is up, then it waits for 'go'; per scan it
    sends the latency (s) or None; it stops at the last scan or on 'stop', then sends 'done'.
    """
    data = np.load(data_path)
    context = rclpy.context.Context()
    rclpy.init(context=context)
    feeder = ScanFeeder(context, LidarModel(**settings.pop('model')), **settings)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(feeder.node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        feeder.publish_static()
        conn.send('ready' if feeder.wait_for_node() else 'no SLAM node subscribed in 30 s')
        if conn.recv() == 'go':
            for stamp, odom, ranges in zip(data['stamps'], data['odom_poses'], data['ranges']):
                if conn.poll() and conn.recv() == 'stop':
                    break
                conn.send(feeder.feed(stamp, odom, ranges))
        conn.send('done')
    finally:
        executor.shutdown(timeout_sec=2.0)
        spinner.join(timeout=10.0)
        feeder.node.destroy_node()
        context.try_shutdown()
