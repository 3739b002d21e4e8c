"""Scans: points through the mount, invalid beams counted, bad scans rejected with reasons."""

import math

import numpy as np
import pytest
from slam_py.core import scan as sc
from slam_py.core.scan import LaserMount, scan_to_points, ScanGeometry, ScanRejected

GEO = ScanGeometry(angle_min=-math.pi / 2, angle_increment=math.pi / 2, range_min=0.1,
                   range_max=10.0, angle_max=math.pi / 2)


def test_points_in_base_frame_through_mount():
    """A mounted laser's beams land where its pose says."""
    mount = LaserMount(x=0.2, y=-0.1, yaw=math.pi / 2)
    points = scan_to_points([1.0, 2.0, 3.0], GEO, mount=mount).hits
    # Beam angles -90, 0, +90 deg in the laser frame are 0, 90, 180 deg in the base frame.
    np.testing.assert_allclose(points, [[1.2, -0.1], [0.2, 1.9], [-2.8, -0.1]], atol=1e-12)


def test_upside_down_and_reversed_lidars():
    """Rolled by pi, the sweep mirrors; a negative increment walks the beams backwards."""
    upside = scan_to_points([1.0, 2.0, 3.0], GEO, mount=LaserMount(upside_down=True)).hits
    np.testing.assert_allclose(upside, [[0.0, 1.0], [2.0, 0.0], [0.0, -3.0]], atol=1e-12)
    reversed_geo = ScanGeometry(math.pi / 2, -math.pi / 2, 0.1, 10.0, -math.pi / 2)
    backwards = scan_to_points([3.0, 2.0, 1.0], reversed_geo).hits
    np.testing.assert_allclose(backwards, [[0.0, 3.0], [2.0, 0.0], [0.0, -1.0]], atol=1e-12)


def test_invalid_beams_are_counted_by_reason():
    """NaN, inf, zero, negative, too short and no-return beams are skipped and counted."""
    geo = ScanGeometry(0.0, 0.1, 0.1, 10.0)
    ranges = [np.nan, np.inf, -np.inf, 0.0, -1.0, 0.05, 10.0, 12.0, 5.0, 5.0]
    result = scan_to_points(ranges, geo)
    assert len(result.hits) == 2
    assert result.invalid == {sc.BEAM_NAN: 1, sc.BEAM_INF: 2, sc.BEAM_NONPOSITIVE: 2,
                              sc.BEAM_TOO_SHORT: 1, sc.BEAM_NO_RETURN: 2}
    assert result.n_invalid == 8 and result.n_beams == 10


def test_min_laser_range_and_beyond_max_laser_range():
    """Beams under min_laser_range are invalid; beyond max_laser_range they only clear space."""
    geo = ScanGeometry(0.0, 0.1, 0.05, 30.0)
    result = scan_to_points([0.2, 1.0, 25.0], geo, min_laser_range=0.5, max_laser_range=20.0)
    assert result.invalid == {sc.BEAM_TOO_SHORT: 1}
    assert len(result.hits) == 1
    np.testing.assert_allclose(np.hypot(*result.free_ends[0]), 20.0)


@pytest.mark.parametrize('geometry, ranges, reason', [
    (ScanGeometry(0.0, 0.0, 0.1, 10.0), [1.0, 1.0], sc.REJECT_BAD_INCREMENT),
    (ScanGeometry(0.0, math.nan, 0.1, 10.0), [1.0, 1.0], sc.REJECT_BAD_INCREMENT),
    (ScanGeometry(0.0, 0.1, 0.1, 10.0, angle_max=1.0), [1.0] * 5, sc.REJECT_BEAM_COUNT),
    (ScanGeometry(0.0, 0.1, 0.1, 10.0), [np.nan, np.inf, 0.0], sc.REJECT_NO_VALID_BEAM),
    (ScanGeometry(0.0, 0.1, 5.0, 1.0), [1.0], sc.REJECT_BAD_LIMITS),
    (ScanGeometry(math.nan, 0.1, 0.1, 10.0), [1.0] * 3, sc.REJECT_BAD_ANGLES),
    (ScanGeometry(0.0, 0.1, 0.1, 10.0, angle_max=math.inf), [1.0] * 3, sc.REJECT_BAD_ANGLES),
])
def test_rejected_scans_carry_their_reason(geometry, ranges, reason):
    """Unusable scans raise ScanRejected naming why."""
    with pytest.raises(ScanRejected) as err:
        scan_to_points(ranges, geometry)
    assert err.value.reason == reason and reason in str(err.value)


@pytest.mark.parametrize('mount', [LaserMount(math.nan, 0.0, 0.0), LaserMount(0.0, 0.0, math.inf)])
def test_a_laser_mount_that_is_not_finite_is_rejected(mount):
    """A NaN or inf mount would put every point nowhere: the scan is rejected, named."""
    with pytest.raises(ScanRejected, match='laser mount') as err:
        scan_to_points([1.0] * 3, ScanGeometry(0.0, 0.1, 0.1, 10.0), mount=mount)
    assert err.value.reason == sc.REJECT_BAD_MOUNT


def test_off_by_one_beam_count_is_tolerated():
    """Drivers that count angle_max one beam past the last are accepted."""
    geo = ScanGeometry(0.0, 0.1, 0.1, 10.0, angle_max=1.0)
    assert len(scan_to_points([1.0] * 10, geo).hits) == 10
    assert len(scan_to_points([1.0] * 11, geo).hits) == 11
