"""
Laser scans: ranges to points in the base frame, with every invalid beam counted.

A beam is invalid when its range is NaN, +-inf, zero or negative, below the sensor's
range_min (or min_laser_range), or at or beyond range_max (no return). A valid beam beyond
max_laser_range is not a hit: like Karto's occupancy grid, it only clears free space up to
max_laser_range. A scan with no valid beam, a zero or non-finite angle_increment, or a beam
count that disagrees with its angles is rejected with its reason.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
import math

import numpy as np

# Reasons a whole scan is rejected (ScanRejected.reason), as counted in reports.
REJECT_BAD_INCREMENT = 'bad_angle_increment'
REJECT_BEAM_COUNT = 'beam_count_mismatch'
REJECT_NO_VALID_BEAM = 'no_valid_beam'
REJECT_BAD_LIMITS = 'bad_range_limits'
REJECT_BAD_ANGLES = 'bad_angle_limits'
REJECT_BAD_MOUNT = 'laser_mount_not_finite'

# Reasons a single beam is invalid, as counted in ScanPoints.invalid.
BEAM_NAN = 'nan'
BEAM_INF = 'inf'
BEAM_NONPOSITIVE = 'nonpositive'
BEAM_TOO_SHORT = 'below_range_min'
BEAM_NO_RETURN = 'at_or_beyond_range_max'
# in the order of kernels.scan_points' counts
BEAM_REASONS = (BEAM_NAN, BEAM_INF, BEAM_NONPOSITIVE, BEAM_TOO_SHORT, BEAM_NO_RETURN)


class ScanRejected(ValueError):
    """A scan that cannot be used at all; ``reason`` is one of the REJECT_* names."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f'{reason}: {detail}')
        self.reason = reason


@dataclass(frozen=True)
class LaserMount:
    """Pose of the laser in the base frame; upside_down for a lidar mounted rolled by pi."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    upside_down: bool = False


@dataclass(frozen=True)
class ScanGeometry:
    """The LaserScan fields that say where each beam points and what its limits are."""

    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    angle_max: float | None = None

    def beam_angles(self, n_beams: int) -> np.ndarray:
        """Return the angle of each beam in the laser frame."""
        return self.angle_min + self.angle_increment * np.arange(n_beams)

    def check(self, n_beams: int) -> None:
        """Raise ScanRejected if the geometry cannot describe n_beams beams."""
        inc = self.angle_increment
        if not math.isfinite(inc) or inc == 0.0:
            raise ScanRejected(REJECT_BAD_INCREMENT, f'angle_increment is {inc!r}')
        if not math.isfinite(self.angle_min) or (self.angle_max is not None
                                                 and not math.isfinite(self.angle_max)):
            raise ScanRejected(REJECT_BAD_ANGLES,
                               f'angle_min {self.angle_min!r}, angle_max {self.angle_max!r}')
        if not (math.isfinite(self.range_max) and self.range_max > 0.0
                and math.isfinite(self.range_min) and self.range_min < self.range_max):
            raise ScanRejected(REJECT_BAD_LIMITS,
                               f'range_min {self.range_min!r}, range_max {self.range_max!r}')
        if self.angle_max is not None:
            expected = (self.angle_max - self.angle_min) / inc + 1.0
            # Drivers differ by one on whether angle_max is the last beam or one past it.
            if not math.isfinite(expected) or abs(expected - n_beams) > 1.0 + 1e-6:
                raise ScanRejected(
                    REJECT_BEAM_COUNT,
                    f'{n_beams} ranges but angle_min {self.angle_min:.6g}, angle_max '
                    f'{self.angle_max:.6g}, angle_increment {inc:.6g} give {expected:.1f}')


@dataclass(frozen=True)
class ScanPoints:
    """
    One scan converted for SLAM.

    :param hits: (N, 2) endpoints of the valid beams within max_laser_range, base frame,
        in beam order.
    :param free_ends: (M, 2) points at max_laser_range along valid beams that reach beyond
        it; they clear free space and mark nothing occupied.
    :param origin: (2,) laser position in the base frame (where rays start).
    :param invalid: invalid beams by reason.
    :param n_beams: beams in the message.
    """

    hits: np.ndarray
    free_ends: np.ndarray
    origin: np.ndarray
    invalid: Counter = field(default_factory=Counter)
    n_beams: int = 0

    @property
    def n_invalid(self) -> int:
        """Return the number of invalid beams."""
        return sum(self.invalid.values())


def scan_to_points(ranges, geometry: ScanGeometry, *, mount: LaserMount = LaserMount(),
                   min_laser_range: float = 0.0, max_laser_range: float = 20.0) -> ScanPoints:
    """
    Convert one scan's ranges into base-frame points, or raise ScanRejected.

    :param ranges: the ranges in m, one per beam.
    :param geometry: the beam angles and the sensor's limits.
    :param mount: the laser's pose in the base frame.
    :param min_laser_range: beams shorter than this are invalid (slam_toolbox parameter).
    :param max_laser_range: beams beyond this only clear free space (slam_toolbox parameter).
    """
    # Imported here: the ROS helpers (play, sim_publisher) use this module's types without
    # loading numba (test_imports).
    from slam_py.core.kernels import scan_points
    ranges = np.asarray(ranges, dtype=np.float64).ravel()
    geometry.check(ranges.size)
    if not all(math.isfinite(v) for v in (mount.x, mount.y, mount.yaw)):
        raise ScanRejected(REJECT_BAD_MOUNT,
                           f'laser mount x {mount.x!r}, y {mount.y!r}, yaw {mount.yaw!r}')
    use_range = min(max_laser_range, geometry.range_max)
    angles = geometry.beam_angles(ranges.size)
    if mount.upside_down:
        angles = -angles  # rolled by pi: the beam sweep is mirrored in the base frame
    angles = angles + mount.yaw
    counts, hits, free_ends = scan_points(
        ranges, np.cos(angles), np.sin(angles), float(max(geometry.range_min, min_laser_range)),
        float(geometry.range_max), float(use_range), float(mount.x), float(mount.y))
    invalid = +Counter(dict(zip(BEAM_REASONS, counts.tolist())))  # zero counts dropped
    if len(hits) + len(free_ends) == 0:
        raise ScanRejected(REJECT_NO_VALID_BEAM,
                           f'none of {ranges.size} beams is valid ({dict(invalid)})')
    return ScanPoints(hits=hits, free_ends=free_ends, origin=np.array([mount.x, mount.y]),
                      invalid=invalid, n_beams=int(ranges.size))


SKIP_NOT_FINITE = 'stamp_or_odometry_not_finite'  # NaN or inf would poison the filter


def convert_ranges(ranges, geometry: ScanGeometry, odom_pose, stamp: float, params,
                   stats: Counter, *, mount: LaserMount = LaserMount()
                   ) -> tuple[ScanPoints | None, str | None]:
    """
    Convert one message's ranges for the Mapper or the Localizer, counting what happened.

    Returns (scan, None), or (None, reason) for a scan to skip: a stamp or odometry that is
    not finite (counted as skipped_<reason>), or a scan scan_to_points rejects (counted as
    rejected_<reason>). Every scan is counted in stats['scans'], its invalid beams in
    stats['invalid_beams'].
    """
    if odom_pose is not None and np.shape(odom_pose) != (3,):
        msg = f'odom_pose must be (x, y, theta), not of shape {np.shape(odom_pose)}'
        raise ValueError(msg)
    stats['scans'] += 1
    if not np.isfinite(stamp) or (odom_pose is not None and not np.all(np.isfinite(odom_pose))):
        stats[f'skipped_{SKIP_NOT_FINITE}'] += 1
        return None, SKIP_NOT_FINITE
    try:
        scan = scan_to_points(ranges, geometry, mount=mount,
                              min_laser_range=params.min_laser_range,
                              max_laser_range=params.max_laser_range)
    except ScanRejected as err:
        stats[f'rejected_{err.reason}'] += 1
        return None, err.reason
    stats['invalid_beams'] += scan.n_invalid
    return scan, None
