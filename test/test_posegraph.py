"""Pose-graph files: what a saved map holds, and where continuing it starts."""

import numpy as np
import pytest
from slam_py.core.mapper import Mapper
from slam_py.fileio.outputs import read_pose_graph, write_pose_graph
from slam_py.params import SlamParams
from slam_py.sim.lidar import SCAN_360
from slam_py.sim.scenarios import building_loop, geometry_of


@pytest.fixture(scope='module')
def saved(tmp_path_factory):
    """Map the first part of the building loop and save it; give the run and the file."""
    seq = building_loop(SCAN_360)
    mapper = Mapper(SlamParams())
    geometry = geometry_of(seq.model)
    taken = [i for i in range(120) if mapper.process_ranges(
        seq.ranges[i], geometry, seq.odom_poses[i], seq.stamps[i]).accepted]
    path = write_pose_graph(tmp_path_factory.mktemp('graph') / 'g.npz', mapper)
    return seq, mapper, taken, path


@pytest.mark.parametrize('dock', [True, False])
def test_continuing_a_map_starts_at_the_dock_or_the_pose(saved, dock):
    """map_start_at_dock starts at the first node whatever map_start_pose says; else the pose."""
    seq, mapper, taken, path = saved
    k = len(taken) // 2
    start_pose = tuple(float(v) for v in mapper.poses()[k])
    params = SlamParams().replace(map_start_at_dock=dock, map_start_pose=start_pose)
    restored = Mapper.from_pose_graph(read_pose_graph(path), params)
    # The robot is really at the dock (dock) or at node k (not dock); odometry restarted.
    at = taken[0] if dock else taken[k]
    result = restored.process_ranges(seq.ranges[at], geometry_of(seq.model), np.zeros(3),
                                     seq.stamps[-1] + 1.0)
    expected = mapper.poses()[0 if dock else k]
    assert result.accepted
    assert np.hypot(*(result.pose[:2] - expected[:2])) < 0.05
