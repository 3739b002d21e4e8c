"""Localization on a saved map: a second run, the saved file, the buffer, a kidnapping."""

from dataclasses import replace
import logging

import numpy as np
import pytest
from slam_py.core.localizer import (
    EVENT_LOST, EVENT_RECOVERED, Localizer, LOST, start_pose, TRACKING)
from slam_py.core.mapper import Mapper
from slam_py.core.se2 import compose, inverse
from slam_py.fileio.posegraph import read_pose_graph, write_pose_graph
from slam_py.params import SlamParams
from slam_py.sim.lidar import SCAN_360
from slam_py.sim.scenarios import (
    building_loop, featureless_drive, geometry_of, kidnapped_run, second_run)
from slam_py.sim.trajectory import simulate
from slam_py.sim.world import box, World

LOCALIZATION = SlamParams().replace(mode='localization')


def map_run(seq, params=SlamParams()):
    """Map a whole run; return the mapper."""
    mapper = Mapper(params)
    geometry = geometry_of(seq.model)
    for i in range(len(seq.stamps)):
        mapper.process_ranges(seq.ranges[i], geometry, seq.odom_poses[i], seq.stamps[i])
    return mapper


def localize(localizer, seq, on_result=None):
    """Run a sequence through a localizer; return (index, result) of the processed scans."""
    geometry = geometry_of(seq.model)
    out = []
    for i in range(len(seq.stamps)):
        result = localizer.process_ranges(seq.ranges[i], geometry, seq.odom_poses[i],
                                          seq.stamps[i])
        if on_result is not None:
            on_result(localizer)
        if result.accepted:
            out.append((i, result))
    return out


@pytest.fixture(scope='module')
def saved_map(tmp_path_factory):
    """Map one drive around the building and serialize it; give the file's path."""
    mapper = map_run(building_loop(SCAN_360))
    return write_pose_graph(tmp_path_factory.mktemp('map') / 'building.npz',
                            mapper.pose_graph_file())


def test_a_second_run_is_localized_in_the_map_frame(saved_map):
    """A different drive, started at map_start_pose: ATE <= 0.05 m, no alignment."""
    before = saved_map.read_bytes()
    run = second_run(SCAN_360)
    params = LOCALIZATION.replace(map_start_pose=tuple(run.true_poses[0]), scan_buffer_size=3)
    localizer = Localizer(read_pose_graph(saved_map), params)
    sizes = []
    results = localize(localizer, run, lambda loc: sizes.append(len(loc.buffer)))
    errors = np.array([np.hypot(*(r.pose[:2] - run.true_poses[i][:2])) for i, r in results])
    odometry = np.array([np.hypot(*(run.odom_poses[i][:2] - run.true_poses[i][:2]))
                         for i, _ in results])
    assert len(results) > 100
    assert odometry.max() > 0.5  # the odometry alone drifts away
    assert np.sqrt((errors ** 2).mean()) <= 0.05  # in the map frame, not aligned
    assert errors.max() < 0.1
    assert all(r.state == TRACKING for _, r in results)
    assert max(sizes) == 3  # the rolling buffer fills, and never grows past its size
    assert saved_map.read_bytes() == before  # the saved map is never written
    np.testing.assert_array_equal(localizer.saved_poses(), read_pose_graph(saved_map).poses)
    # map -> odom carries the last odometry onto the last pose
    last_i, last = results[-1]
    assert np.allclose(last.map_to_odom, localizer.map_to_odom)


def test_a_kidnapped_robot_is_lost_and_recovers(saved_map):
    """Carried 3 m and turned 90 degrees unseen: lost, then recovered within 5 s of data."""
    run, k = kidnapped_run(SCAN_360)
    jump = run.true_poses[k] - run.true_poses[k - 1]
    assert np.hypot(*jump[:2]) == pytest.approx(3.0, abs=0.15)
    assert abs(jump[2]) == pytest.approx(np.pi / 2, abs=0.05)
    localizer = Localizer(read_pose_graph(saved_map), LOCALIZATION,
                          start=run.true_poses[0])
    results = localize(localizer, run)
    events = [e for _, r in results for e in r.events]
    kinds = [e['event'] for e in events]
    assert kinds[:2] == [EVENT_LOST, EVENT_RECOVERED]
    lost, recovered = events[0], events[1]
    kidnap = run.stamps[k]
    assert kidnap <= lost['stamp'] < recovered['stamp'] <= kidnap + 5.0
    for i, r in results:
        error = np.hypot(*(r.pose[:2] - run.true_poses[i][:2]))
        if i < k:
            assert error < 0.1 and r.state == TRACKING  # right before the kidnapping
        elif run.stamps[i] >= recovered['stamp']:
            assert error < 0.1 and r.state == TRACKING  # right again after recovering
    assert any(r.state == LOST for _, r in results)


def test_a_wrong_start_pose_is_found_again_after_a_few_scans(saved_map):
    """Started 3 m and 90 degrees off (a wrong --start-pose): lost, then found, then right."""
    run = second_run(SCAN_360)
    start = run.true_poses[0] + np.array([3.0, 0.0, np.pi / 2])
    localizer = Localizer(read_pose_graph(saved_map), LOCALIZATION, start=start)
    results = localize(localizer, run)
    recovered = [e for _, r in results for e in r.events if e['event'] == EVENT_RECOVERED]
    assert recovered and recovered[0]['stamp'] <= run.stamps[0] + 5.0
    after = [np.hypot(*(r.pose[:2] - run.true_poses[i][:2])) for i, r in results
             if run.stamps[i] >= recovered[0]['stamp']]
    assert len(after) > 50 and max(after) < 0.1


def test_without_lost_scans_it_never_searches(saved_map):
    """localization_lost_scans 0 is slam_toolbox's behaviour: it stays wrong, never lost."""
    run, k = kidnapped_run(SCAN_360)
    params = LOCALIZATION.replace(localization_lost_scans=0)
    localizer = Localizer(read_pose_graph(saved_map), params, start=run.true_poses[0])
    results = localize(localizer, run)
    assert not [e for _, r in results for e in r.events]
    i, last = results[-1]
    assert np.hypot(*(last.pose[:2] - run.true_poses[i][:2])) > 1.0


def test_a_scan_with_nan_odometry_is_skipped_and_counted(saved_map):
    """The Localizer converts scans as the Mapper does: NaN odometry is skipped, counted."""
    seq = second_run(SCAN_360)
    localizer = Localizer(read_pose_graph(saved_map), LOCALIZATION, start=seq.true_poses[0])
    geometry = geometry_of(seq.model)
    first = localizer.process_ranges(seq.ranges[0], geometry, seq.odom_poses[0], seq.stamps[0])
    bad = localizer.process_ranges(seq.ranges[5], geometry, np.array([np.nan, 0.0, 0.0]),
                                   seq.stamps[5])
    assert first.accepted and not bad.accepted
    assert bad.reason == 'stamp_or_odometry_not_finite'
    assert localizer.stats['skipped_stamp_or_odometry_not_finite'] == 1
    assert localizer.stats['scans'] == 2
    assert np.all(np.isfinite(localizer.map_to_odom))


def test_an_ambiguous_place_is_not_taken():
    """In a bare rectangular hall every pose has its twin turned 180 degrees: stay lost."""
    hall = World(box(4.0, 2.5, 8.0, 5.0), 'hall')
    seq = simulate(hall, [(2.0, 2.5), (6.0, 2.5)], SCAN_360, seed=3)
    mapper = map_run(seq)
    params = LOCALIZATION.replace(minimum_travel_distance=0.2, localization_lost_scans=1)
    localizer = Localizer(mapper.pose_graph_file(), params, start=np.array([2.0, 1.0, 2.0]))
    results = localize(localizer, seq)
    assert localizer.stats['lost'] == 1 and localizer.stats['recovery_attempts'] > 3
    assert localizer.stats['recovered'] == 0
    assert all(r.state == LOST for _, r in results[1:])


def test_initial_pose_with_and_without_odometry(saved_map):
    """set_pose with the odometry of its moment sets map -> odom; without, the next scan."""
    seq = building_loop(SCAN_360)
    geometry = geometry_of(seq.model)
    localizer = Localizer(read_pose_graph(saved_map), LOCALIZATION, start=np.zeros(3))
    i = 40
    localizer.set_pose(seq.true_poses[i], odom_pose=seq.odom_poses[i])
    result = localizer.process_ranges(seq.ranges[i], geometry, seq.odom_poses[i], seq.stamps[i])
    assert np.hypot(*(result.pose[:2] - seq.true_poses[i][:2])) < 0.05
    localizer.set_pose(seq.true_poses[i + 20])  # the next scan is there, whatever odometry says
    result = localizer.process_ranges(seq.ranges[i + 20], geometry, np.array([5.0, -3.0, 1.0]),
                                      seq.stamps[i + 20])
    assert np.hypot(*(result.pose[:2] - seq.true_poses[i + 20][:2])) < 0.05
    assert localizer.clear_buffer() == 1 and len(localizer.buffer) == 0


def test_the_start_pose_rule():
    """map_start_pose wins over the dock; a malformed pose starts at the origin, an error."""
    pose, messages = start_pose(SlamParams().replace(map_start_pose=[1.0, 2.0, 0.5],
                                                     map_start_at_dock=True),
                                localization=False)
    assert pose.tolist() == [1.0, 2.0, 0.5] and [lvl for lvl, _ in messages] == [
        logging.WARNING]
    pose, messages = start_pose(SlamParams().replace(map_start_pose=[1.0, 2.0]),
                                localization=False)
    assert pose.tolist() == [0.0, 0.0, 0.0]
    assert messages[0][0] == logging.ERROR and 'map_start_pose' in messages[0][1]
    _, messages = start_pose(SlamParams().replace(map_start_at_dock=True), localization=True)
    assert messages[0][0] == logging.ERROR and 'not supported in localization' in messages[0][1]
    pose, messages = start_pose(SlamParams(), localization=True)
    assert pose.tolist() == [0.0, 0.0, 0.0] and not messages


def odometry_turned(seq, index, angle):
    """Return seq with its odometry turned by angle about the pose at index, from there on."""
    odom = seq.odom_poses.copy()
    turn = compose(odom[index], compose(np.array([0.0, 0.0, angle]), inverse(odom[index])))
    odom[index:] = np.array([compose(turn, p) for p in odom[index:]])
    return replace(seq, odom_poses=odom)


def test_the_narrow_angle_search_gives_the_whole_ranges_matches(saved_map):
    """
    Tracking searches +-10 degrees first, +-20 (slam_toolbox's) only when it must.

    Bit for bit the whole range's poses, responses and covariances, also where an odometry
    heading error of 14 degrees (beyond the narrow range) sends a scan to the whole range.
    """
    run = second_run(SCAN_360)
    jump = 40
    seq = odometry_turned(replace(run, stamps=run.stamps[:70], true_poses=run.true_poses[:70],
                                  odom_poses=run.odom_poses[:70], ranges=run.ranges[:70]),
                          jump, np.radians(14.0))
    runs = {}
    for offset in (LOCALIZATION.localization_search_angle_offset, 0.0):
        localizer = Localizer(read_pose_graph(saved_map),
                              LOCALIZATION.replace(localization_search_angle_offset=offset),
                              start=run.true_poses[0])
        runs[offset] = (localize(localizer, seq), localizer)
    (narrow, narrow_localizer), (whole, whole_localizer) = runs.values()
    assert len(narrow) == len(whole) > 10
    for (i, a), (j, b) in zip(narrow, whole):
        assert i == j
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.covariance, b.covariance)
        assert a.response == b.response
        assert np.hypot(*(a.pose[:2] - seq.true_poses[i][:2])) < 0.1  # the jump is undone
    searched = narrow_localizer.stats['wide_searches']
    assert 1 <= searched < len(narrow) / 4  # the jump's scan, and few others
    assert whole_localizer.stats['wide_searches'] == 0  # the whole range only


def test_a_bare_corridor_takes_its_axis_from_odometry_only_with_odometry():
    """
    Localizing along a bare corridor: with odometry, the axis takes the odometry's value.

    Without odometry the prediction is the last pose, not a measurement, and the lattice's
    value stays (refine.py; the localizer passes from_odometry accordingly).
    """
    mapper = map_run(featureless_drive(seed=0))
    drive = featureless_drive(seed=1)
    with_odometry = Localizer(mapper.pose_graph_file(), LOCALIZATION, start=drive.true_poses[0])
    localize(with_odometry, drive)
    assert with_odometry.stats['unobserved_from_odometry'] >= 10
    # without odometry nothing moves the pose along the axis: take every scan
    every_scan = LOCALIZATION.replace(use_odometry=False, minimum_travel_distance=0.0,
                                      minimum_travel_heading=0.0)
    without = Localizer(mapper.pose_graph_file(), every_scan, start=drive.true_poses[0])
    geometry = geometry_of(drive.model)
    for i in range(len(drive.stamps)):
        without.process_ranges(drive.ranges[i], geometry, None, drive.stamps[i])
    assert without.stats['accepted'] >= 10
    assert without.stats['unobserved_from_odometry'] == 0
