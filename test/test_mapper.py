"""The Mapper on synthetic runs with ground truth."""

import numpy as np
import pytest
from slam_py.core.mapper import Mapper
from slam_py.core.scan import REJECT_NO_VALID_BEAM
from slam_py.params import SlamParams
from slam_py.sim.lidar import SCAN_360
from slam_py.sim.metrics import ate_rmse
from slam_py.sim.scenarios import building_loop, geometry_of
from slam_py.sim.trajectory import simulate
from slam_py.sim.world import room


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
    # map -> odom composes with the last odometry pose into the last corrected pose.
    assert len(taken) == mapper.stats['accepted'] == len(mapper.nodes)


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
