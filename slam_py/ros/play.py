"""
Publish a rosbag2 recording on ROS topics with /clock, at recorded pace or faster.

ros2 bag play has no wheel here; this covers what replaying into a live node needs. The
recorded CDR bytes are published as they are (no conversion); /clock follows the
recording's time, so nodes run with use_sim_time true.
"""

from __future__ import annotations

import importlib
import logging
import struct
import time

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock
from slam_py.errors import OutputError
from slam_py.fileio.bags import BagError, open_recording, reader_problem
from slam_py.ros.common import TF_QOS, TF_STATIC_QOS
from slam_py.ros.conversions import seconds_to_stamp

_LOG = logging.getLogger(__name__)
ACK_TIMEOUT_S = 5.0  # how long the player waits for reliable subscribers at the end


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


def play(path, *, rate: float = 1.0, node: Node | None = None, delay: float = 0.5,
         wait_for: tuple[str, ...] = (), wait_timeout: float = 30.0) -> int:
    """
    Publish every message of a rosbag2 recording; return how many were published.

    :param rate: playback speed relative to the recording (2.0: twice as fast).
    :param node: the node to publish from; by default one is made in a fresh context.
    :param delay: seconds for subscribers to connect before the first message.
    :param wait_for: topics that must have a subscriber before the first message (each
        waited for up to wait_timeout, then the delay); a topic still without one is an
        error naming it (status 1).
    """
    reader = open_recording(path)  # before ROS starts: a bad file is refused at once
    if reader.is2 is False:
        reader.close()
        raise BagError(path, 'a ROS 1 bag; play publishes rosbag2 recordings (rosbags-convert '
                       'turns a ROS 1 bag into one)')
    owned = node is None
    try:
        if owned:
            rclpy.init()
            node = rclpy.create_node('slam_py_play')
        return _publish(reader, node, rate, delay, wait_for, wait_timeout)
    finally:
        reader.close()
        if owned:
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()


def _publish(reader, node: Node, rate: float, delay: float, wait_for=(),
             wait_timeout: float = 30.0) -> int:
    """Publish the recording's messages from node at rate; return how many."""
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
    by_topic = {p.topic_name: p for p in [*publishers.values(), clock]}
    for topic in wait_for:
        if topic not in by_topic:
            raise BagError(reader.paths[0], f'--wait-for {topic}: the recording has no such '
                           'topic (or /clock)')
        deadline = time.monotonic() + wait_timeout
        while by_topic[topic].get_subscription_count() == 0:
            if time.monotonic() >= deadline:
                raise OutputError(topic, f'no subscriber within {wait_timeout:g} s')
            time.sleep(0.05)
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
    except BagError:
        raise
    except Exception as err:  # rosbags' errors, and what damaged data makes it raise
        if not (type(err).__module__.startswith('rosbags')
                or isinstance(err, (ValueError, LookupError, ArithmeticError, struct.error))):
            raise
        raise BagError(reader.paths[0], f'the recording is damaged after {count} messages: '
                       f'{reader_problem(err)}') from err
    _wait_for_acks([*publishers.values(), clock], node)
    return count


def _wait_for_acks(publishers, node: Node, timeout: float = ACK_TIMEOUT_S) -> None:
    """
    Give reliable subscribers time to take what was sent before the player goes away.

    A process that exits right after publishing loses what its subscribers had not
    acknowledged yet; this waits up to timeout for all of it, and says on which topics it
    could not.
    """
    deadline = time.monotonic() + timeout
    late = []
    for publisher in publishers:
        left = max(0.0, deadline - time.monotonic())
        if not publisher.wait_for_all_acked(Duration(seconds=left)):
            late.append(publisher.topic_name)
    if late:
        node.get_logger().warning(f'not every message was acknowledged within {timeout:g} s '
                                  f'on {", ".join(sorted(set(late)))}; slow subscribers may '
                                  'have missed the last ones')
