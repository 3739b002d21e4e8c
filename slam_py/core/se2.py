"""SE(2) poses as numpy arrays [x, y, theta]: compose, inverse, relative, wrap, quaternions."""

from __future__ import annotations

import numpy as np


def wrap_angle(angle):
    """Wrap angles (scalar or array) into [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def rotation(theta: float) -> np.ndarray:
    """Return the 2x2 rotation matrix of an angle."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return a * b: pose b expressed in a's frame, moved to a's parent frame (broadcasts)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def inverse(a: np.ndarray) -> np.ndarray:
    """Return the inverse pose (broadcasts)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return inverse(a) * b: pose b seen from pose a."""
    return compose(inverse(a), b)


def pose_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return how far pose b is from pose a: (..., 2) of [distance m, |angle| rad] (broadcasts)."""
    step = relative(a, b)
    return np.stack([np.hypot(step[..., 0], step[..., 1]), np.abs(step[..., 2])], axis=-1)


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Move (N, 2) points from a pose's frame into its parent frame."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    out = np.empty_like(points, dtype=float)
    out[:, 0] = pose[0] + c * points[:, 0] - s * points[:, 1]
    out[:, 1] = pose[1] + s * points[:, 0] + c * points[:, 1]
    return out


def quaternion_of(yaw: float, upside_down: bool = False) -> tuple[float, float, float, float]:
    """Return (x, y, z, w) of a yaw about z, rolled by pi about x when upside down."""
    c, s = float(np.cos(yaw / 2)), float(np.sin(yaw / 2))
    return (c, s, 0.0, 0.0) if upside_down else (0.0, 0.0, s, c)


def yaw_of(q) -> float:
    """Return the yaw of a quaternion (any object with x, y, z, w)."""
    return float(np.arctan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)))


def z_down(q) -> bool:
    """Return whether a quaternion turns the z axis downwards (an upside-down mount)."""
    return bool(1.0 - 2.0 * (q.x * q.x + q.y * q.y) < 0.0)
