"""
What every slam_py executable shares on ROS: TF and map QoS, and the spin helper.

Kept apart from the SLAM node so that the small executables (play, the synthetic publisher)
start without the SLAM core: nothing here imports numba or gtsam.
"""

from __future__ import annotations

import sys

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from slam_py.params import ParameterError

TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
TF_STATIC_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL,
                           history=HistoryPolicy.KEEP_LAST)
MAP_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def spin_until_shutdown(make_node, args: list[str] | None = None) -> int:
    """
    Run one node the rclpy way (Humble to Jazzy) until shut down; return the exit status.

    rclpy.init, spin, then destroy and try_shutdown whatever happened. A bad parameter while
    the node is made ends with its message and status 2; an error while it runs is not a
    refusal to start and propagates with its traceback. rclpy's MultiThreadedExecutor costs
    more than it gives here: callbacks only store messages, and scans and maps have threads
    of their own.
    """
    rclpy.init(args=args)
    node = None
    try:
        try:
            node = make_node()
        except (ParameterError, ValueError) as err:
            print(f'slam_py: refusing to start: {err}', file=sys.stderr)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
