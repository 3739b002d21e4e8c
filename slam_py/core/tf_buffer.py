"""
A small TF buffer for what SLAM needs, since tf2_ros has no wheel.

It resolves transforms as tf2 does for a 2D robot: any chain of frames from odom_frame down
to base_frame, and from base_frame down to each laser frame, each link either static
(/tf_static) or dynamic (/tf, kept for the buffer duration and interpolated at the asked
time). Pure (no ROS): the node feeds it from /tf and /tf_static, the bag reader from
recordings.

It takes plain (stamp, parent, child, x, y, yaw) tuples, so it is tested without ROS. A
dynamic link at a stamp outside its buffered span by more than the tolerance has no pose.
Time going backwards on a link (a recording restarted) clears the dynamic buffer.

Bounded: only links on those chains keep a history (every other /tf link keeps its parent
and newest sample, so a chain found later starts with it); chains are at most MAX_CHAIN links
and at most MAX_FRAMES frames are remembered.

The interpolation rule, one for every dynamic link of the node (odom -> base_frame above
all) and for the offline replay's odometry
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
MAX_CHAIN = 32  # links from base_frame up to odom_frame, or from a laser up to base_frame
MAX_FRAMES = 10000  # frames whose parent on /tf is remembered


@dataclass(frozen=True)
class Lookup:
    """The result of an odometry lookup: a pose, or why there is none and the time gap."""

    pose: np.ndarray | None
    reason: str | None = None
    gap: float = 0.0


def odometry_at(stamps: np.ndarray, poses: Sequence[np.ndarray], stamp: float,
                tolerance: float, what: str = 'odometry') -> Lookup:
    """
    Return the odometry pose at a stamp by the module's rule, or why there is none.

    :param stamps: the odometry stamps (s), increasing, at least one.
    :param poses: the odometry pose [x, y, yaw] at each stamp.
    :param tolerance: how far (s) a scan may be from the nearest odometry (transform_timeout).
    :param what: the link's name, for the reasons.
    """
    first, last = stamps[0], stamps[-1]
    if stamp > last:
        if stamp - last <= tolerance:
            return Lookup(np.array(poses[-1], dtype=float))
        return Lookup(None, f'the newest {what} is older than the scan', stamp - last)
    if stamp < first:
        if first - stamp <= tolerance:
            return Lookup(np.array(poses[0], dtype=float))
        return Lookup(None, f'the scan is older than the buffered {what}', first - stamp)
    i = int(np.searchsorted(stamps, stamp))
    if stamps[i] == stamp:
        return Lookup(np.array(poses[i], dtype=float))
    t0, t1 = stamps[i - 1], stamps[i]
    if t1 - t0 > ODOMETRY_GAP and min(stamp - t0, t1 - stamp) > tolerance:
        return Lookup(None, f'the scan falls in a gap of {what}', t1 - t0)
    p0, p1 = np.asarray(poses[i - 1], dtype=float), np.asarray(poses[i], dtype=float)
    f = (stamp - t0) / (t1 - t0)
    pose = p0 + f * (p1 - p0)
    pose[2] = wrap_angle(p0[2] + f * wrap_angle(p1[2] - p0[2]))
    return Lookup(pose)


def _interpolate(samples: deque, stamp: float, tolerance: float, link: str) -> Lookup:
    """Return one dynamic link's pose at stamp from its (stamp, pose) samples (odometry_at)."""
    if not samples:
        return Lookup(None, f'no {link} transform yet')
    stamps = np.fromiter((s for s, _ in samples), float, len(samples))
    return odometry_at(stamps, [p for _, p in samples], stamp, tolerance, link)


class TfBuffer:
    """Resolve odom -> base_frame and base_frame -> laser through static and dynamic links."""

    def __init__(self, odom_frame: str, base_frame: str, duration: float) -> None:
        self.odom_frame = odom_frame.lstrip('/')
        self.base_frame = base_frame.lstrip('/')
        self.duration = duration
        self._static: dict[str, tuple[str, np.ndarray, bool]] = {}
        self._parent: dict[str, tuple[str, bool]] = {}  # /tf child -> (parent, upside down)
        self._history: dict[str, deque] = {}  # /tf child on a wanted chain -> samples
        self._newest: dict[str, tuple] = {}  # any other /tf child -> its newest sample
        self._lasers: set[str] = set()
        self._wanted: set[str] | None = None  # children whose history is kept; None: stale
        self._lock = threading.Lock()
        self.resets = 0

    # -- input -------------------------------------------------------------------------------

    def add_static(self, parent: str, child: str, pose, z_down: bool = False) -> None:
        """Record a static transform parent -> child."""
        with self._lock:
            self._static[child.lstrip('/')] = (parent.lstrip('/'), np.asarray(pose, float),
                                               z_down)
            self._wanted = None

    def add(self, stamp: float, parent: str, child: str, pose, z_down: bool = False) -> bool:
        """Record a dynamic transform; return True if time went backwards (buffer reset)."""
        parent, child = parent.lstrip('/'), child.lstrip('/')
        with self._lock:
            known = self._parent.get(child)
            if known is None or known[0] != parent or known[1] != z_down:
                if known is None and len(self._parent) >= MAX_FRAMES:
                    return False
                self._parent[child] = (parent, z_down)
                self._wanted = None
            if child not in self._wanted_children():
                self._newest[child] = (stamp, np.asarray(pose, float))
                return False
            samples = self._history.setdefault(child, deque())
            reset = bool(samples) and stamp < samples[-1][0] - 1e-9
            if reset:
                for history in self._history.values():
                    history.clear()
                self.resets += 1
            samples.append((stamp, np.asarray(pose, float)))
            while samples and samples[0][0] < stamp - self.duration:
                samples.popleft()
            return reset

    def clear(self) -> None:
        """Forget the dynamic transforms (the static tree and the frame tree stay)."""
        with self._lock:
            for history in self._history.values():
                history.clear()

    # -- the frame tree ----------------------------------------------------------------------

    def _up(self, frame: str) -> str | None:
        """Return frame's parent: on /tf if it has one there, else on /tf_static."""
        if frame in self._parent:
            return self._parent[frame][0]
        if frame in self._static:
            return self._static[frame][0]
        return None

    def _chain(self, child: str, ancestor: str) -> list[str] | None:
        """Return the frames from child up to (not including) ancestor, or None."""
        frames: list[str] = []
        while child != ancestor:
            if len(frames) >= MAX_CHAIN or child in frames:
                return None
            frames.append(child)
            child = self._up(child)
            if child is None:
                return None
        return frames

    def _walk(self, child: str, ancestor: str) -> list[str]:
        """Return the frames from child upwards as far as known, stopping at ancestor."""
        frames: list[str] = []
        while child is not None and child != ancestor and child not in frames \
                and len(frames) < MAX_CHAIN:
            frames.append(child)
            child = self._up(child)
        return frames

    def _wanted_children(self) -> set[str]:
        if self._wanted is None:
            wanted = set(self._walk(self.base_frame, self.odom_frame))
            for laser in self._lasers:
                wanted.update(self._walk(laser, self.base_frame))
            for child in wanted & self._newest.keys():  # joins a chain: keep its newest sample
                self._history.setdefault(child, deque()).append(self._newest.pop(child))
            self._wanted = wanted
        return self._wanted

    def _link(self, child: str, stamp: float | None, tolerance: float) -> Lookup:
        """Return the pose of child in its parent at stamp (the newest if stamp is None)."""
        if child in self._parent:
            samples = self._history.get(child, deque())
            link = f'{self._parent[child][0]} -> {child}'
            if stamp is None:
                return (Lookup(samples[-1][1].copy()) if samples
                        else Lookup(None, f'no {link} transform yet'))
            return _interpolate(samples, stamp, tolerance, link)
        return Lookup(self._static[child][1])

    def _resolve(self, child: str, ancestor: str, stamp: float | None,
                 tolerance: float) -> tuple[Lookup, bool]:
        """Return child's pose in ancestor at stamp and whether the chain turns it upside down."""
        frames = self._chain(child, ancestor)
        if frames is None:
            return Lookup(None, f'no chain of transforms from {ancestor} to {child}'), False
        pose, flipped = np.zeros(3), False
        for frame in frames:  # from child upwards: pose = link o pose
            link = self._link(frame, stamp, tolerance)
            if link.pose is None:
                return link, False
            pose = compose(link.pose, pose)
            flipped ^= (self._parent[frame][1] if frame in self._parent
                        else self._static[frame][2])
        return Lookup(pose), flipped

    # -- queries -----------------------------------------------------------------------------

    def has_frame(self, frame: str) -> bool:
        """Return whether a static transform names frame as its child."""
        with self._lock:
            return frame.lstrip('/') in self._static

    def pose_in(self, child: str, ancestor: str) -> np.ndarray | None:
        """Return child's pose in ancestor's frame through the static tree, or None."""
        child, ancestor = child.lstrip('/'), ancestor.lstrip('/')
        with self._lock:
            pose = np.zeros(3)
            seen = set()
            while child != ancestor:
                if child not in self._static or child in seen or len(seen) >= MAX_CHAIN:
                    return None
                seen.add(child)
                parent, link, _ = self._static[child]
                pose = compose(link, pose)
                child = parent
            return pose

    def mount(self, laser_frame: str, stamp: float | None = None,
              tolerance: float = 0.0) -> tuple[np.ndarray, bool] | None:
        """
        Return the laser frame's pose in base_frame and whether it is upside down.

        Through /tf_static and /tf links, the dynamic ones at stamp (their newest if None).
        """
        laser_frame = laser_frame.lstrip('/')
        if not laser_frame:
            return np.zeros(3), False
        with self._lock:
            if laser_frame not in self._lasers:
                self._lasers.add(laser_frame)
                self._wanted = None
            lookup, flipped = self._resolve(laser_frame, self.base_frame, stamp, tolerance)
            return None if lookup.pose is None else (lookup.pose, flipped)

    def latest_stamp(self) -> float | None:
        """Return the newest stamp at which the whole odom -> base_frame chain is known."""
        with self._lock:
            frames = self._chain(self.base_frame, self.odom_frame)
            if frames is None:
                return None
            newest = [self._history[f][-1][0] if self._history.get(f) else None
                      for f in frames if f in self._parent]
            if None in newest:
                return None
            return min(newest, default=float('inf'))

    def odom_at(self, stamp: float, tolerance: float) -> Lookup:
        """Return the odom -> base_frame pose at stamp, through whatever chain links them."""
        with self._lock:
            return self._resolve(self.base_frame, self.odom_frame, stamp, tolerance)[0]
