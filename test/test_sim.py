"""Synthetic worlds, lidar and odometry: exact geometry and the error model."""

from types import SimpleNamespace

import numpy as np
import pytest
from slam_py.core.se2 import (
    compose, inverse, quaternion_of, relative, wrap_angle, yaw_of, z_down)
from slam_py.sim.lidar import cast, LidarModel
from slam_py.sim.metrics import ate_rmse
from slam_py.sim.trajectory import drift_odometry, OdometryError, waypoint_path
from slam_py.sim.world import identical_rooms, room


def test_ray_casting_is_exact():
    """In an empty 8 x 6 room, beams measure the distance to the walls."""
    model = LidarModel(4, 2 * np.pi, 0.1, 12.0, 0.0)  # beams at -180, -90, 0, 90 deg
    ranges = cast(room(8.0, 6.0, clutter=False), np.array([2.0, 1.5, 0.0]), model)
    np.testing.assert_allclose(ranges, [2.0, 1.5, 6.0, 4.5], atol=1e-12)


def test_range_limit_noise_and_dropouts():
    """Beyond range_max is inf; noise has the set spread; dropouts are NaN."""
    model = LidarModel(2000, 2 * np.pi, 0.1, 3.5, 0.02, dropout=0.1)
    ranges = cast(room(8.0, 6.0, clutter=False), np.array([4.0, 3.0, 0.0]),
                  model, np.random.default_rng(0))
    assert np.isinf(ranges).any() and np.isnan(ranges).mean() > 0.05
    exact = cast(room(8.0, 6.0, clutter=False), np.array([4.0, 3.0, 0.0]),
                 LidarModel(2000, 2 * np.pi, 0.1, 3.5, 0.0))
    both = np.isfinite(ranges) & np.isfinite(exact)
    assert 0.015 < np.std(ranges[both] - exact[both]) < 0.025


def test_se2_round_trip():
    """compose, inverse and relative are consistent; angles wrap."""
    a = np.array([1.0, -2.0, 3.0])
    b = np.array([0.5, 0.2, -2.5])
    np.testing.assert_allclose(relative(a, compose(a, b)), b, atol=1e-12)
    np.testing.assert_allclose(compose(a, inverse(a)), np.zeros(3), atol=1e-12)
    assert wrap_angle(3 * np.pi) == -np.pi


def test_quaternion_of_a_yaw_round_trips():
    """A yaw survives yaw -> quaternion -> yaw; the upside-down one points z down."""
    for yaw in np.linspace(-np.pi, np.pi, 13)[:-1]:
        for flipped in (False, True):
            q = SimpleNamespace(**dict(zip('xyzw', quaternion_of(yaw, flipped))))
            assert np.hypot(np.hypot(q.x, q.y), np.hypot(q.z, q.w)) == pytest.approx(1.0)
            assert wrap_angle(yaw_of(q) - yaw) == pytest.approx(0.0, abs=1e-12)
            assert z_down(q) is flipped


def test_path_turns_in_place_at_waypoints():
    """The path drives the legs and turns in place at the corners."""
    poses = waypoint_path([(0, 0), (2, 0), (2, 2)], step=0.5, turn_step=0.5)
    turning = poses[(poses[:, 0] == 2.0) & (poses[:, 1] == 0.0)]
    assert len(turning) >= 4 and np.isclose(poses[-1, 2], np.pi / 2)


def test_odometry_error_model():
    """Scale error stretches the path; heading bias bends it; no error reproduces truth."""
    truth = waypoint_path([(0, 0), (10, 0)], step=0.1)
    rng = np.random.default_rng(0)
    np.testing.assert_allclose(drift_odometry(truth, OdometryError(), rng), truth, atol=1e-9)
    scaled = drift_odometry(truth, OdometryError(scale=0.1), rng)
    assert np.isclose(scaled[-1, 0], 11.0)
    bent = drift_odometry(truth, OdometryError(heading_bias=0.01), rng)
    assert np.isclose(bent[-1, 2], 0.1, atol=1e-6) and bent[-1, 1] > 0.3
    assert ate_rmse(bent, truth) > 0.02


def test_identical_rooms_are_identical():
    """The aliasing world really repeats: both rooms give the same scan from the same spot."""
    world = identical_rooms()
    model = LidarModel(90, 2 * np.pi, 0.1, 2.5, 0.0)
    left = cast(world, np.array([2.0, 2.5, 0.0]), model)
    right = cast(world, np.array([14.0, 2.5, 0.0]), model)
    np.testing.assert_allclose(left, right, atol=1e-9)


def test_street_walk_culls_only_segments_out_of_reach():
    """In the town the lidar casts against nearby segments only, with the same ranges."""
    from slam_py.sim.scenarios import SCAN_541, street_walk
    from slam_py.sim.world import World
    seq = street_walk(60)
    assert len(seq.world.segments) > 256 and len(seq.stamps) >= 60
    steps = np.hypot(*np.diff(seq.true_poses[:, :2], axis=0).T)
    assert np.all(steps <= 0.55 + 1e-9)  # every scan past minimum_travel_distance or a turn
    for pose in seq.true_poses[::15]:
        culled = cast(seq.world, pose, SCAN_541)
        # the same world in sixteen parts of under 256 segments each: cast without culling
        halves = [World(part) for part in np.array_split(seq.world.segments, 16)]
        brute = np.min([cast(h, pose, SCAN_541) for h in halves], axis=0)
        np.testing.assert_array_equal(culled, brute)
        assert np.isfinite(culled).mean() > 0.5
