"""
The scan filter: which scans become graph nodes.

slam_toolbox takes a scan when enough time has passed and the robot has moved far enough,
and ignores minimum_travel_heading, so rotating in place adds nothing. Here a scan passes
when throttle_scans lets it through, minimum_time_interval has passed since the last taken
scan, and the odometry moved at least minimum_travel_distance OR turned at least
minimum_travel_heading. The first scan is always taken.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from slam_py.core.se2 import wrap_angle

SKIP_THROTTLED = 'throttled'
SKIP_TOO_SOON = 'too_soon'
SKIP_NOT_MOVED = 'not_moved'


@dataclass
class ScanFilter:
    """Decide per scan whether it is processed; see the module docstring."""

    minimum_time_interval: float = 0.5
    minimum_travel_distance: float = 0.5
    minimum_travel_heading: float = 0.5
    throttle_scans: int = 1

    def __post_init__(self) -> None:
        self._seen = 0
        self._last_stamp: float | None = None
        self._last_pose: np.ndarray | None = None

    @classmethod
    def from_params(cls, params) -> ScanFilter:
        """Build the filter from SlamParams."""
        return cls(params.minimum_time_interval, params.minimum_travel_distance,
                   params.minimum_travel_heading, params.throttle_scans)

    def check(self, stamp: float, odom_pose: np.ndarray) -> str | None:
        """Return None if the scan passes (and remember it), else the SKIP_* reason."""
        first = self._last_pose is None
        self._seen += 1
        if not first:
            if (self._seen - 1) % self.throttle_scans != 0:
                return SKIP_THROTTLED
            if stamp - self._last_stamp < self.minimum_time_interval:
                return SKIP_TOO_SOON
            if not self.moved_enough(odom_pose):
                return SKIP_NOT_MOVED
        self._last_stamp = stamp
        self._last_pose = np.array(odom_pose, dtype=float)
        return None

    def restart_clock(self, stamp: float) -> None:
        """Accept time going backwards (a recording restarted): measure from stamp."""
        if self._last_stamp is not None:
            self._last_stamp = min(self._last_stamp, stamp - self.minimum_time_interval)

    def moved_enough(self, odom_pose: np.ndarray) -> bool:
        """Return whether travel or rotation since the last taken scan reach a threshold."""
        if self._last_pose is None:
            return True
        dx, dy = odom_pose[0] - self._last_pose[0], odom_pose[1] - self._last_pose[1]
        turn = abs(float(wrap_angle(odom_pose[2] - self._last_pose[2])))
        return (math.hypot(dx, dy) >= self.minimum_travel_distance
                or turn >= self.minimum_travel_heading)
