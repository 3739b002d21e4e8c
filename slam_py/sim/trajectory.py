"""Robot paths through waypoints, odometry with scale error, heading bias and noise."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_py.core.se2 import compose, relative, wrap_angle
from slam_py.sim.lidar import cast, LidarModel
from slam_py.sim.world import World


def waypoint_path(waypoints, *, step: float = 0.1, turn_step: float = 0.1) -> np.ndarray:
    """
    Return poses (T, 3) driving straight between waypoints and turning in place at each.

    :param step: travel between poses along a leg, m.
    :param turn_step: rotation between poses while turning, rad.
    """
    pts = np.asarray(waypoints, dtype=float)
    heading = float(np.arctan2(*(pts[1] - pts[0])[::-1]))
    poses = [np.array([pts[0, 0], pts[0, 1], heading])]
    for a, b in zip(pts[:-1], pts[1:]):
        target = float(np.arctan2(b[1] - a[1], b[0] - a[0]))
        turn = float(wrap_angle(target - heading))
        for k in range(1, int(np.ceil(abs(turn) / turn_step)) + 1):
            frac = min(k * turn_step / abs(turn), 1.0)
            poses.append(np.array([a[0], a[1], wrap_angle(heading + frac * turn)]))
        heading = target
        length = float(np.hypot(*(b - a)))
        for k in range(1, int(np.ceil(length / step)) + 1):
            frac = min(k * step / length, 1.0)
            poses.append(np.array([*(a + frac * (b - a)), heading]))
    return np.array(poses)


@dataclass(frozen=True)
class OdometryError:
    """Odometry error model: scale error (fraction), heading bias (rad per m), noise."""

    scale: float = 0.0
    heading_bias: float = 0.0
    translation_noise: float = 0.0  # std of translation error per step, as a fraction
    rotation_noise: float = 0.0  # std of rotation error per step, rad
    rotation_noise_per_m: float = 0.0  # std of rotation error per metre of the step, rad
    turn_noise: float = 0.0  # std of rotation error as a fraction of the step's rotation


def drift_odometry(true_poses: np.ndarray, error: OdometryError,
                   rng: np.random.Generator) -> np.ndarray:
    """Integrate the true motion with the error model; returns odometry poses (T, 3)."""
    steps = relative(true_poses[:-1], true_poses[1:])
    dist = np.hypot(steps[:, 0], steps[:, 1])
    noisy = steps.copy()
    noisy[:, :2] *= (1.0 + error.scale) * (
        1.0 + error.translation_noise * rng.standard_normal((len(steps), 1)))
    noisy[:, 2] += error.heading_bias * dist + error.rotation_noise * rng.standard_normal(
        len(steps))
    if error.rotation_noise_per_m or error.turn_noise:
        # noise that grows with the step: with its length and with its rotation
        spread = error.rotation_noise_per_m * dist + error.turn_noise * np.abs(steps[:, 2])
        noisy[:, 2] += spread * rng.standard_normal(len(steps))
    odom = [true_poses[0]]
    for motion in noisy:
        odom.append(compose(odom[-1], motion))
    return np.array(odom)


@dataclass(frozen=True)
class SimSequence:
    """A simulated run: stamps (s), true and odometry poses (T, 3), ranges (T, beams)."""

    stamps: np.ndarray
    true_poses: np.ndarray
    odom_poses: np.ndarray
    ranges: np.ndarray
    model: LidarModel
    world: World


def simulate(world: World, waypoints, model: LidarModel, *,
             error: OdometryError = OdometryError(), step: float = 0.1,
             turn_step: float = 0.1, rate: float = 10.0, seed: int = 0) -> SimSequence:
    """Drive the waypoints, scan at every pose and integrate odometry with errors."""
    rng = np.random.default_rng(seed)
    truth = waypoint_path(waypoints, step=step, turn_step=turn_step)
    odom = drift_odometry(truth, error, rng)
    ranges = np.array([cast(world, pose, model, rng) for pose in truth])
    stamps = np.arange(len(truth)) / rate
    return SimSequence(stamps, truth, odom, ranges, model, world)
