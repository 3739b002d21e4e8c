"""Conversions between ROS messages and the core's arrays (the core never sees a message)."""

from __future__ import annotations

import array
from typing import TYPE_CHECKING

from builtin_interfaces.msg import Time
from geometry_msgs.msg import (
    Point, Pose, PoseWithCovarianceStamped, Quaternion, TransformStamped)
from nav_msgs.msg import MapMetaData, OccupancyGrid
import numpy as np
from slam_py.core.scan import ScanGeometry
from slam_py.core.se2 import quaternion_of, yaw_of
from slam_py.core.stamps import sec_nanosec, to_seconds
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

if TYPE_CHECKING:  # the grid module loads the numba kernels; play and the publisher need none
    from slam_py.core.grid import GridMap


def stamp_to_seconds(stamp) -> float:
    """Return a builtin_interfaces/Time as float seconds."""
    return to_seconds(stamp.sec, stamp.nanosec)


def seconds_to_stamp(seconds: float) -> Time:
    """Return float seconds as builtin_interfaces/Time (core.stamps rounds and carries)."""
    sec, nanosec = sec_nanosec(seconds)
    return Time(sec=sec, nanosec=nanosec)


def quaternion(yaw: float) -> Quaternion:
    """Return the quaternion of a yaw."""
    x, y, z, w = quaternion_of(yaw)
    return Quaternion(x=x, y=y, z=z, w=w)


def transform_pose2(t) -> tuple[float, float, float]:
    """Return (x, y, yaw) of a geometry_msgs/Transform."""
    return t.translation.x, t.translation.y, yaw_of(t.rotation)


def scan_arrays(msg) -> tuple[np.ndarray, ScanGeometry]:
    """Return the ranges and geometry of a LaserScan."""
    ranges = np.frombuffer(np.asarray(msg.ranges, dtype=np.float32).tobytes(), np.float32)
    return ranges.astype(float), ScanGeometry(msg.angle_min, msg.angle_increment,
                                              msg.range_min, msg.range_max, msg.angle_max)


def make_transform(parent: str, child: str, pose, stamp: Time) -> TransformStamped:
    """Return a TransformStamped parent -> child for an (x, y, yaw) pose."""
    t = TransformStamped()
    t.header = Header(stamp=stamp, frame_id=parent)
    t.child_frame_id = child
    t.transform.translation.x = float(pose[0])
    t.transform.translation.y = float(pose[1])
    t.transform.rotation = quaternion(float(pose[2]))
    return t


def map_messages(grid_map: GridMap, frame: str,
                 stamp: Time) -> tuple[OccupancyGrid, MapMetaData]:
    """Return the OccupancyGrid and its MapMetaData."""
    height, width = grid_map.data.shape
    info = MapMetaData(map_load_time=stamp, resolution=float(grid_map.resolution),
                       width=width, height=height)
    info.origin = Pose(position=Point(x=float(grid_map.origin[0]),
                                      y=float(grid_map.origin[1]), z=0.0),
                       orientation=Quaternion(w=1.0))
    msg = OccupancyGrid(header=Header(stamp=stamp, frame_id=frame), info=info)
    msg.data = array.array('b', grid_map.data.tobytes())  # 30-60x faster than a list
    return msg, info


def pose_message(pose, covariance, frame: str, stamp: Time, position_scale: float,
                 yaw_scale: float) -> PoseWithCovarianceStamped:
    """Return a PoseWithCovarianceStamped of an (x, y, yaw) pose and its 3x3 covariance."""
    msg = PoseWithCovarianceStamped(header=Header(stamp=stamp, frame_id=frame))
    msg.pose.pose.position = Point(x=float(pose[0]), y=float(pose[1]), z=0.0)
    msg.pose.pose.orientation = quaternion(float(pose[2]))
    cov = np.zeros((6, 6))
    c = np.asarray(covariance if covariance is not None else np.eye(3) * 1e-4)
    cov[:2, :2] = c[:2, :2] * position_scale
    cov[5, 5] = c[2, 2] * yaw_scale
    cov[:2, 5] = c[:2, 2]
    cov[5, :2] = c[2, :2]
    msg.pose.covariance = cov.ravel().tolist()
    return msg


def graph_markers(poses: np.ndarray, edges, frame: str, stamp: Time) -> MarkerArray:
    """Return graph nodes (spheres) and edges (lines; loop edges in another colour)."""
    header = Header(stamp=stamp, frame_id=frame)
    nodes = Marker(header=header, ns='slam_toolbox', id=0, type=Marker.SPHERE_LIST,
                   action=Marker.ADD)
    nodes.scale.x = nodes.scale.y = nodes.scale.z = 0.1
    nodes.color = ColorRGBA(r=1.0, g=0.0, b=0.0, a=1.0)
    nodes.points = [Point(x=float(p[0]), y=float(p[1]), z=0.0) for p in poses]
    lines = Marker(header=header, ns='slam_toolbox_edges', id=1, type=Marker.LINE_LIST,
                   action=Marker.ADD)
    lines.scale.x = 0.02
    lines.color = ColorRGBA(r=0.0, g=0.0, b=1.0, a=1.0)
    loops = Marker(header=header, ns='slam_toolbox_loops', id=2, type=Marker.LINE_LIST,
                   action=Marker.ADD)
    loops.scale.x = 0.04
    loops.color = ColorRGBA(r=0.0, g=0.8, b=0.2, a=1.0)
    for a, b, kind in edges:
        target = loops if kind == 'loop' else lines
        target.points.extend([Point(x=float(poses[a][0]), y=float(poses[a][1])),
                              Point(x=float(poses[b][0]), y=float(poses[b][1]))])
    return MarkerArray(markers=[nodes, lines, loops])
