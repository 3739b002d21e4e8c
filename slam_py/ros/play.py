"""
Publish a rosbag2 recording on ROS topics with /clock, at recorded pace or faster.

ros2 bag play has no wheel here; this covers what replaying into a live node needs. The
recorded CDR bytes are published as they are (no conversion); /clock follows the
recording's time, so nodes run with use_sim_time true.
"""

from __future__ import annotations

import importlib
import logging
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosbags.highlevel import AnyReader
from rosgraph_msgs.msg import Clock
from slam_py.fileio.bags import BagError, TYPESTORE
from slam_py.ros.common import TF_QOS, TF_STATIC_QOS
from slam_py.ros.conversions import seconds_to_stamp

_LOG = logging.getLogger(__name__)


def message_class(msgtype: str):
    """Return the rclpy class of 'pkg/msg/Type', or None if it is not installed."""
    package, _, name = msgtype.rpartition('/')
    try:
        return getattr(importlib.import_module(package.replace('/', '.')), name)
    except (ImportError, AttributeError):
        return None


def _qos(topic: str):
    if topic == '/tf_static':
        return TF_STATIC_QOS
    if topic == '/tf':
        return TF_QOS
    return QoSProfile(depth=50)


def play(path, *, rate: float = 1.0, node: Node | None = None, delay: float = 0.5) -> int:
    """
    Publish every message of a rosbag2 recording; return how many were published.

    :param rate: playback speed relative to the recording (2.0: twice as fast).
    :param node: the node to publish from; by default one is made in a fresh context.
    :param delay: seconds for subscribers to connect before the first message.
    """
    owned = node is None
    if owned:
        rclpy.init()
        node = rclpy.create_node('slam_py_play')
    try:
        reader = AnyReader([path], default_typestore=TYPESTORE)
        reader.open()
    except Exception as err:
        msg = f'{path}: cannot open the recording: {err}'
        raise BagError(msg) from err
    if reader.is2 is False:
        reader.close()
        msg = f'{path}: play publishes rosbag2 recordings; convert ROS 1 bags first'
        raise BagError(msg)
    publishers = {}
    for connection in reader.connections:
        cls = message_class(connection.msgtype)
        if cls is None:
            _LOG.warning('%s: no Python type %s here; not published', connection.topic,
                         connection.msgtype)
            continue
        publishers[connection.id] = node.create_publisher(cls, connection.topic,
                                                          _qos(connection.topic))
    clock = node.create_publisher(Clock, '/clock', 10)
    time.sleep(delay)
    count = 0
    start_wall = time.monotonic()
    start_bag = None
    try:
        for connection, timestamp, raw in reader.messages():
            publisher = publishers.get(connection.id)
            if publisher is None:
                continue
            seconds = timestamp * 1e-9
            start_bag = seconds if start_bag is None else start_bag
            delay = (seconds - start_bag) / rate - (time.monotonic() - start_wall)
            if delay > 0:
                time.sleep(delay)
            clock.publish(Clock(clock=seconds_to_stamp(seconds)))
            publisher.publish(bytes(raw))
            count += 1
    finally:
        reader.close()
        if owned:
            node.destroy_node()
            rclpy.try_shutdown()
    return count
