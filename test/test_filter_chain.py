"""The scan filter (heading honoured) and the running chain."""

import numpy as np
from slam_py.core.chain import ChainScan, RunningChain
from slam_py.core.filter import ScanFilter, SKIP_NOT_MOVED, SKIP_THROTTLED, SKIP_TOO_SOON


def test_first_scan_always_taken():
    """The first scan passes whatever the thresholds."""
    assert ScanFilter(10.0, 10.0, 3.0, 5).check(0.0, np.zeros(3)) is None


def test_rotation_in_place_passes_on_heading():
    """Turning by minimum_travel_heading without moving adds a scan (slam_toolbox does not)."""
    scan_filter = ScanFilter(0.5, 0.5, 0.5, 1)
    assert scan_filter.check(0.0, np.zeros(3)) is None
    assert scan_filter.check(1.0, np.array([0.0, 0.0, 0.3])) == SKIP_NOT_MOVED
    assert scan_filter.check(2.0, np.array([0.0, 0.0, 0.55])) is None
    assert scan_filter.check(3.0, np.array([0.01, 0.0, 0.6])) == SKIP_NOT_MOVED
    # Wrapping through +-pi counts the short way round.
    scan_filter = ScanFilter(0.0, 0.5, 0.5, 1)
    scan_filter.check(0.0, np.array([0.0, 0.0, 3.0]))
    assert scan_filter.check(1.0, np.array([0.0, 0.0, -3.0])) == SKIP_NOT_MOVED


def test_distance_and_time_thresholds():
    """Travel passes at minimum_travel_distance; scans sooner than the interval wait."""
    scan_filter = ScanFilter(0.5, 0.5, 0.5, 1)
    scan_filter.check(0.0, np.zeros(3))
    assert scan_filter.check(0.2, np.array([1.0, 0.0, 0.0])) == SKIP_TOO_SOON
    assert scan_filter.check(0.6, np.array([0.4, 0.0, 0.0])) == SKIP_NOT_MOVED
    assert scan_filter.check(0.7, np.array([0.5, 0.0, 0.0])) is None


def test_throttle_takes_every_nth():
    """throttle_scans 3 lets one scan in three through, the first included."""
    scan_filter = ScanFilter(0.0, 0.0, 0.0, 3)
    taken = [scan_filter.check(float(i), np.array([float(i), 0, 0])) for i in range(10)]
    assert [i for i, r in enumerate(taken) if r is None] == [0, 3, 6, 9]
    assert taken[1] == SKIP_THROTTLED


def _scan(i, x):
    return ChainScan(i, np.array([x, 0.0, 0.0]), np.zeros((1, 2)))


def test_chain_size_and_span():
    """The chain keeps scan_buffer_size scans spanning at most the buffer distance."""
    chain = RunningChain(size=3, max_distance=2.5)
    for i in range(5):
        chain.add(_scan(i, 0.1 * i))
    assert chain.node_ids == [2, 3, 4]
    chain.add(_scan(5, 2.85))  # 2.55 m from node 3 (dropped), 2.45 m from node 4 (kept)
    assert chain.node_ids == [4, 5]
    chain.add(_scan(6, 10.0))  # far from everything: only itself remains
    assert chain.node_ids == [6]
