"""An exact ray-casting lidar over segment worlds, with noise and dropouts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_py.sim.world import World


@dataclass(frozen=True)
class LidarModel:
    """Beams, field of view (rad, centred ahead), limits (m), noise (m) and dropout rate."""

    n_beams: int = 360
    fov: float = 2 * np.pi
    range_min: float = 0.1
    range_max: float = 12.0
    noise_std: float = 0.01
    dropout: float = 0.0

    @property
    def angle_min(self) -> float:
        """Return the first beam's angle in the laser frame."""
        return -self.fov / 2 if self.fov < 2 * np.pi else -np.pi

    @property
    def angle_increment(self) -> float:
        """Return the angle between beams."""
        if self.fov >= 2 * np.pi:
            return 2 * np.pi / self.n_beams
        return self.fov / (self.n_beams - 1)

    @property
    def angle_max(self) -> float:
        """Return the last beam's angle."""
        return self.angle_min + self.angle_increment * (self.n_beams - 1)


SCAN_360 = LidarModel(360, 2 * np.pi, 0.1, 12.0, 0.01)
SCAN_270 = LidarModel(1081, np.radians(270.0), 0.1, 30.0, 0.01)


def cast(world: World, pose: np.ndarray, model: LidarModel,
         rng: np.random.Generator | None = None) -> np.ndarray:
    """
    Return the ranges a lidar at pose [x, y, theta] measures; inf where nothing is hit.

    Each beam is intersected exactly with every segment; Gaussian noise is added to hits and
    a fraction model.dropout of beams returns NaN (a dropout).
    """
    angles = pose[2] + model.angle_min + model.angle_increment * np.arange(model.n_beams)
    d = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (n, 2)
    segments = world.segments
    if len(segments) > 256:  # a large world: only the segments within reach of the beams
        lo = np.minimum(segments[:, :2], segments[:, 2:])
        hi = np.maximum(segments[:, :2], segments[:, 2:])
        gap = np.maximum(np.maximum(lo - pose[:2], pose[:2] - hi), 0.0)
        segments = segments[np.hypot(gap[:, 0], gap[:, 1]) <= model.range_max]
    p = segments[:, :2]
    e = segments[:, 2:] - p  # (k, 2)
    w = p - pose[:2]  # (k, 2)
    denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # (n, k)
    with np.errstate(divide='ignore', invalid='ignore'):
        t = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / denom
        u = (w[None, :, 0] * d[:, None, 1] - w[None, :, 1] * d[:, None, 0]) / denom
    hit = (np.abs(denom) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    ranges = np.where(hit, t, np.inf).min(axis=1)
    if rng is not None:
        finite = np.isfinite(ranges)
        ranges[finite] += rng.normal(0.0, model.noise_std, finite.sum())
        if model.dropout > 0:
            ranges[rng.random(model.n_beams) < model.dropout] = np.nan
    ranges[(ranges > model.range_max)] = np.inf
    return ranges
