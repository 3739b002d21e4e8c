"""
A small TF buffer for what SLAM needs, since tf2_ros has no wheel.

It keeps the odometry chain odom -> base_frame over time and the static tree below base_frame.
Pure (no ROS): the node feeds it from /tf and /tf_static, the bag reader from recordings.

It takes plain (stamp, parent, child, x, y, yaw) tuples, so it is tested without ROS. Time
going backwards (a recording restarted) clears the dynamic buffer.

The odometry rule, one for the node (TfBuffer.odom_at) and the offline replay
(fileio.bags.OdometryTrack), so both accept the same scans from the same data
(odometry_at below):
- a scan between two odometry transforms gets the pose interpolated between them (linear
  in x and y, the short way round in yaw), unless they are more than ODOMETRY_GAP apart and
  the scan is more than the tolerance (transform_timeout) from both: a gap, no pose;
- a scan before the first or after the last transform gets that transform's pose if it is
  within the tolerance of it (no extrapolation), otherwise none.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import threading
from typing import Sequence

import numpy as np

from slam_py.core.se2 import compose, wrap_angle

ODOMETRY_GAP = 1.0  # s between odometry transforms beyond which the scan is not interpolated


@dataclass(frozen=True)
class Lookup:
    """The result of an odometry lookup: a pose, or why there is none and the time gap."""

    pose: np.ndarray | None
    reason: str | None = None
    gap: float = 0.0


def odometry_at(stamps: np.ndarray, poses: Sequence[np.ndarray], stamp: float,
                tolerance: float) -> Lookup:
    """
    Return the odometry pose at a stamp by the module's rule, or why there is none.

    :param stamps: the odometry stamps (s), increasing, at least one.
    :param poses: the odometry pose [x, y, yaw] at each stamp.
    :param tolerance: how far (s) a scan may be from the nearest odometry (transform_timeout).
    """
    first, last = stamps[0], stamps[-1]
    if stamp > last:
        if stamp - last <= tolerance:
            return Lookup(np.array(poses[-1], dtype=float))
        return Lookup(None, 'the newest odometry is older than the scan', stamp - last)
    if stamp < first:
        if first - stamp <= tolerance:
            return Lookup(np.array(poses[0], dtype=float))
        return Lookup(None, 'the scan is older than the buffered odometry', first - stamp)
    i = int(np.searchsorted(stamps, stamp))
    if stamps[i] == stamp:
        return Lookup(np.array(poses[i], dtype=float))
    t0, t1 = stamps[i - 1], stamps[i]
    if t1 - t0 > ODOMETRY_GAP and min(stamp - t0, t1 - stamp) > tolerance:
        return Lookup(None, 'the scan falls in a gap of the odometry', t1 - t0)
    p0, p1 = np.asarray(poses[i - 1], dtype=float), np.asarray(poses[i], dtype=float)
    f = (stamp - t0) / (t1 - t0)
    pose = p0 + f * (p1 - p0)
    pose[2] = wrap_angle(p0[2] + f * wrap_angle(p1[2] - p0[2]))
    return Lookup(pose)


class TfBuffer:
    """Buffer odom -> base_frame (direct, or through a static ancestor of base_frame)."""

    def __init__(self, odom_frame: str, base_frame: str, duration: float) -> None:
        self.odom_frame = odom_frame.lstrip('/')
        self.base_frame = base_frame.lstrip('/')
        self.duration = duration
        self._static: dict[str, tuple[str, np.ndarray, bool]] = {}
        self._odom: deque[tuple[float, np.ndarray]] = deque()
        self._lock = threading.Lock()
        self.resets = 0

    def add_static(self, parent: str, child: str, pose, z_down: bool = False) -> None:
        """Record a static transform parent -> child."""
        with self._lock:
            self._static[child.lstrip('/')] = (parent.lstrip('/'), np.asarray(pose, float),
                                               z_down)

    def add(self, stamp: float, parent: str, child: str, pose) -> bool:
        """Record a dynamic transform; return True if time went backwards (buffer reset)."""
        parent, child = parent.lstrip('/'), child.lstrip('/')
        if parent != self.odom_frame:
            return False
        with self._lock:
            below = self._pose_in(self.base_frame, child)
            if below is None:
                return False
            reset = bool(self._odom) and stamp < self._odom[-1][0] - 1e-9
            if reset:
                self._odom.clear()
                self.resets += 1
            self._odom.append((stamp, compose(np.asarray(pose, float), below)))
            while self._odom and self._odom[0][0] < stamp - self.duration:
                self._odom.popleft()
            return reset

    def clear(self) -> None:
        """Forget the dynamic transforms (the static tree stays)."""
        with self._lock:
            self._odom.clear()

    def has_frame(self, frame: str) -> bool:
        """Return whether a static transform names frame as its child."""
        with self._lock:
            return frame.lstrip('/') in self._static

    def pose_in(self, child: str, ancestor: str) -> np.ndarray | None:
        """Return child's pose in ancestor's frame through the static tree, or None."""
        with self._lock:
            return self._pose_in(child.lstrip('/'), ancestor.lstrip('/'))

    def _pose_in(self, child: str, ancestor: str) -> np.ndarray | None:
        pose = np.zeros(3)
        seen = set()
        while child != ancestor:
            if child not in self._static or child in seen:
                return None
            seen.add(child)
            parent, link, _ = self._static[child]
            pose = compose(link, pose)
            child = parent
        return pose

    def mount(self, laser_frame: str) -> tuple[np.ndarray, bool] | None:
        """Return the laser frame's pose in base_frame and whether it is upside down."""
        laser_frame = laser_frame.lstrip('/')
        with self._lock:
            pose = self._pose_in(laser_frame, self.base_frame) if laser_frame else np.zeros(3)
            if pose is None:
                return None
            flipped, child = False, laser_frame
            while child != self.base_frame and child in self._static:
                parent, _, z_down = self._static[child]
                flipped ^= z_down
                child = parent
            return pose, flipped

    def latest_stamp(self) -> float | None:
        """Return the stamp of the newest odometry transform."""
        with self._lock:
            return self._odom[-1][0] if self._odom else None

    def odom_at(self, stamp: float, tolerance: float) -> Lookup:
        """Return the odom -> base_frame pose at stamp by the module's odometry rule."""
        with self._lock:
            if not self._odom:
                return Lookup(None, f'no {self.odom_frame} -> {self.base_frame} transform yet')
            stamps = np.fromiter((s for s, _ in self._odom), float, len(self._odom))
            return odometry_at(stamps, [p for _, p in self._odom], stamp, tolerance)
