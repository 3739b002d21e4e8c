"""The Mapper on synthetic runs with ground truth."""

import numpy as np
import pytest
from slam_py.core.mapper import Mapper
from slam_py.core.scan import LaserMount, REJECT_NO_VALID_BEAM
from slam_py.core.se2 import compose
from slam_py.params import SlamParams
from slam_py.sim.lidar import SCAN_360
from slam_py.sim.metrics import ate_rmse
from slam_py.sim.scenarios import building_loop, geometry_of
from slam_py.sim.trajectory import OdometryError, simulate
from slam_py.sim.world import identical_rooms, room

STRONG_DRIFT = OdometryError(scale=0.03, heading_bias=0.02, translation_noise=0.02,
                             rotation_noise=0.005)


def run(mapper, seq):
    """Feed a whole sequence; return the indices that became nodes."""
    geometry = geometry_of(seq.model)
    taken = []
    for i, (stamp, odom, ranges) in enumerate(zip(seq.stamps, seq.odom_poses, seq.ranges)):
        if mapper.process_ranges(ranges, geometry, odom, stamp).accepted:
            taken.append(i)
    return taken


@pytest.fixture(scope='module')
def loop_run():
    """Map the building loop with drifting odometry, sequential matching only."""
    seq = building_loop(SCAN_360)
    mapper = Mapper(SlamParams().replace(do_loop_closing=False))
    return seq, mapper, run(mapper, seq)


def test_sequential_matching_removes_most_odometry_drift(loop_run):
    """Matching against the running chain keeps the trajectory within centimetres."""
    seq, mapper, taken = loop_run
    odom_error = ate_rmse(seq.odom_poses[taken], seq.true_poses[taken])
    slam_error = ate_rmse(mapper.poses(), seq.true_poses[taken])
    assert odom_error > 0.5
    assert slam_error < 0.1
    assert len(taken) == mapper.stats['accepted'] == len(mapper.nodes)
    # map -> odom composes with the last odometry pose into the last corrected pose.
    last = compose(mapper.map_to_odom, seq.odom_poses[taken[-1]])
    np.testing.assert_allclose(last, mapper.poses()[-1], atol=1e-9)
    assert np.hypot(*(last[:2] - seq.true_poses[taken[-1], :2])) < 0.1


def test_map_shows_the_building(loop_run):
    """The occupancy grid of the run has walls and free corridor cells."""
    _, mapper, _ = loop_run
    grid_map = mapper.occupancy_map()
    assert (grid_map.data == 100).sum() > 500 and (grid_map.data == 0).sum() > 5000


def test_rotation_in_place_adds_nodes():
    """Turning on the spot makes nodes through minimum_travel_heading."""
    seq = simulate(room(), [(4.0, 3.0), (5.0, 3.0), (5.0, 4.0)], SCAN_360, step=1.0,
                   turn_step=0.05, rate=2.0)
    mapper = Mapper(SlamParams())
    taken = run(mapper, seq)
    turning = [i for i in taken if np.allclose(seq.true_poses[i, :2], (5.0, 3.0))]
    assert len(turning) >= 2
    np.testing.assert_allclose(mapper.poses()[:, 2], seq.true_poses[taken, 2], atol=0.02)


def test_rejected_scans_are_counted():
    """A scan with no valid beam is skipped and counted under its reason."""
    seq = building_loop(SCAN_360)
    mapper = Mapper(SlamParams())
    result = mapper.process_ranges(np.full(360, np.nan), geometry_of(SCAN_360),
                                   seq.odom_poses[0], 0.0)
    assert not result.accepted and result.reason == REJECT_NO_VALID_BEAM
    assert mapper.stats[f'rejected_{REJECT_NO_VALID_BEAM}'] == 1 and not mapper.nodes


@pytest.mark.parametrize('error, seed', [(STRONG_DRIFT, 0), (STRONG_DRIFT, 1)])
def test_loop_closure_undoes_metres_of_drift(error, seed):
    """With metres of odometry drift, closing the loop leaves at most 5 cm of error."""
    seq = building_loop(SCAN_360, error=error, seed=seed)
    mapper = Mapper(SlamParams())
    taken = run(mapper, seq)
    end_drift = np.hypot(*(seq.odom_poses[-1, :2] - seq.true_poses[-1, :2]))
    assert end_drift > 3.0
    assert mapper.stats['loop_closures'] >= 1
    assert ate_rmse(mapper.poses(), seq.true_poses[taken]) <= 0.05
    accepted = [r for r in mapper.loop_records if r.accepted]
    assert accepted and all(r.fine_response >= r.min_fine_response for r in accepted)
    assert mapper.loop_edges()


def test_identical_rooms_accept_no_false_loop():
    """Driving through two identical rooms closes loops only within each room."""
    world = identical_rooms()
    waypoints = [(1.0, 2.5), (5.0, 2.5), (5.0, 1.0), (1.0, 1.0), (1.0, 2.5), (17.0, 2.5),
                 (17.0, 1.0), (13.0, 1.0), (13.0, 2.5), (17.0, 2.5)]
    seq = simulate(world, waypoints, SCAN_360, error=OdometryError(0.02, 0.01, 0.02, 0.004),
                   seed=3)
    mapper = Mapper(SlamParams())
    taken = np.array(run(mapper, seq))
    truth = seq.true_poses[taken]
    accepted = [r for r in mapper.loop_records if r.accepted]
    assert accepted  # the test means something only when loops were closed
    for record in accepted:
        gaps = np.hypot(*(truth[list(record.chain), :2] - truth[record.node_id, :2]).T)
        assert gaps.min() < 3.0, f'loop {record.node_id} -> {record.chain} joins two rooms'
    assert ate_rmse(mapper.poses(), truth) < 0.05


def test_every_candidate_says_why_it_was_rejected():
    """Impossible gates reject every candidate and the record names the gate."""
    seq = building_loop(SCAN_360)
    for changes, gate in (({'loop_match_minimum_response_coarse': 1.0}, 'coarse_response'),
                          ({'loop_match_minimum_response_fine': 1.0}, 'fine_response')):
        mapper = Mapper(SlamParams().replace(**changes))
        geometry = geometry_of(seq.model)
        reported = []
        for stamp, odom, ranges in zip(seq.stamps, seq.odom_poses, seq.ranges):
            reported.extend(mapper.process_ranges(ranges, geometry, odom, stamp).loop_candidates)
        assert mapper.loop_records and mapper.stats['loop_closures'] == 0
        assert reported == mapper.loop_records  # each step reports the candidates it tried
        for record in mapper.loop_records:
            assert not record.accepted and record.rejected_by == gate
            assert record.min_coarse_response == mapper.params.loop_match_minimum_response_coarse
            assert record.max_coarse_variance == pytest.approx(9.0)
            assert record.as_dict()['chain'] == list(record.chain)


def test_mapping_without_odometry():
    """With no odometry at all, constant-velocity prediction and matching map the loop."""
    seq = building_loop(SCAN_360)
    mapper = Mapper(SlamParams())
    geometry = geometry_of(seq.model)
    taken, odometry = [], []
    for i, (stamp, ranges) in enumerate(zip(seq.stamps, seq.ranges)):
        result = mapper.process_ranges(ranges, geometry, None, stamp)
        if result.accepted:
            taken.append(i)
            odometry.append(result.odom_pose)
    assert len(taken) > 80
    assert ate_rmse(mapper.poses(), seq.true_poses[taken]) < 0.05
    # The odometry slam_py makes is smooth scan-matched dead reckoning.
    assert ate_rmse(np.array(odometry), seq.true_poses[taken]) < 0.5


def test_every_scan_is_mapped_or_counted_with_its_reason():
    """Without odometry, scans too soon to track are counted; so is a NaN laser mount."""
    seq = building_loop(SCAN_360)
    mapper = Mapper(SlamParams())
    geometry = geometry_of(seq.model)
    accepted = 0
    for i, ranges in enumerate(seq.ranges[:40]):
        mount = LaserMount(np.nan, 0.0, 0.0) if i == 20 else LaserMount()
        # 0.02 s apart: faster than minimum_time_interval, so tracking skips some
        result = mapper.process_ranges(ranges, geometry, None, 0.02 * i, mount=mount)
        accepted += result.accepted
        assert result.accepted or result.reason
    counted = sum(v for k, v in mapper.stats.items()
                  if k.startswith(('skipped_', 'rejected_')))
    assert mapper.stats['skipped_too_soon_to_track'] > 0
    assert mapper.stats['rejected_laser_mount_not_finite'] == 1
    assert accepted >= 2 and accepted + counted == 40
    assert all(np.all(np.isfinite(node.pose)) for node in mapper.nodes)
    assert mapper.occupancy_map() is not None


def test_a_10_hz_laser_without_odometry_tracks_every_scan():
    """Stamps 0.1 s apart (to rounding) are not too soon for the 10 Hz tracker."""
    seq = building_loop(SCAN_360)
    mapper = Mapper(SlamParams())
    geometry = geometry_of(seq.model)
    for i, ranges in enumerate(seq.ranges[:30]):
        mapper.process_ranges(ranges, geometry, None, 1234.567 + 0.1 * i)
    assert mapper.stats['skipped_too_soon_to_track'] == 0


def test_a_solve_moves_only_the_nodes_it_changed(loop_run):
    """Poses within MOVE_TOLERANCE, or a full turn apart, leave their node where it is."""
    from slam_py.core.mapper import MOVE_TOLERANCE
    _, mapper, _ = loop_run
    poses = mapper.poses()
    poses[0, 0] += 0.5 * MOVE_TOLERANCE[0]
    poses[1, 2] += 2 * np.pi  # the same heading
    poses[2, 1] += 2 * MOVE_TOLERANCE[0]
    poses[3, 2] -= 2 * MOVE_TOLERANCE[1]
    poses[4, 2] += 2 * np.pi + 2 * MOVE_TOLERANCE[1]
    moved = mapper.prepare_poses(poses)
    assert moved.ids.tolist() == [2, 3, 4]
    np.testing.assert_array_equal(moved.poses, poses[[2, 3, 4]])
    assert moved.end == len(poses)


def test_inline_nodes_join_isam2_in_batches(loop_run):
    """Without a loop solve, inline nodes are folded into iSAM2 FOLD_BATCH at a time."""
    from slam_py.core.mapper import FOLD_BATCH
    _, mapper, _ = loop_run
    assert len(mapper.nodes) > 2 * FOLD_BATCH
    assert mapper.graph.pending_nodes == len(mapper.nodes) % FOLD_BATCH


def test_small_loop_solves_left_unread_end_where_reading_every_solve_does():
    """
    Small inline loop solves whose estimate is left unread end where reading each one does.

    The drive's large loops are read at once; the small ones that confirm them are read
    with the next large or UNREAD_SMALL_SOLVES-th one, and by any output (settle): checked
    where a solve is still unread, and at the end.
    """
    from slam_py.core.se2 import pose_difference
    seq = building_loop(SCAN_360, error=STRONG_DRIFT, seed=0)
    geometry = geometry_of(seq.model)
    lazy, eager = Mapper(SlamParams()), Mapper(SlamParams(), unread_small_solves=1)
    settled = 0
    for stamp, odom, ranges in zip(seq.stamps, seq.odom_poses, seq.ranges):
        for mapper in (lazy, eager):
            mapper.process_ranges(ranges, geometry, odom, stamp)
        if lazy._unread_solves and not settled:  # the first unread solve: read it now
            lagging = pose_difference(lazy._poses[:len(lazy.nodes)], eager.poses()).max()
            lazy.settle()
            settled = lazy.stats['loop_solves_unread']
            assert not lazy._unread_solves
            assert lagging > 5e-3  # the unread solve moved nodes by millimetres
            assert pose_difference(lazy.poses(), eager.poses()).max() <= 2e-4
            assert pose_difference(lazy.map_to_odom, eager.map_to_odom).max() < 1e-3
    assert settled and lazy.stats['loop_solves_unread'] > settled  # more left unread later
    assert not eager.stats['loop_solves_unread']
    assert lazy.loop_edges() == eager.loop_edges() and lazy.stats['loop_closures'] >= 2
    assert pose_difference(lazy.poses(), eager.poses()).max() < 0.01
    # what the outputs saw is iSAM2's estimate, every solve read (within MOVE_TOLERANCE)
    assert pose_difference(lazy.poses(), lazy.graph.estimate()).max() <= 2e-4
    taken = [n.stamp for n in lazy.nodes]
    truth = seq.true_poses[np.searchsorted(seq.stamps, taken)]
    assert ate_rmse(lazy.poses(), truth) <= 0.05
    with pytest.raises(ValueError, match='unread_small_solves'):
        Mapper(SlamParams(), unread_small_solves=0)
