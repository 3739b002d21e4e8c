"""The occupancy grid: Karto's pass/hit semantics, growth, incremental equals rebuild."""

import numpy as np
import pytest
from slam_py.core import grid as grid_module
from slam_py.core.grid import MapBuilder, OccupancyGrid
from slam_py.core.scan import scan_to_points, ScanGeometry
from slam_py.sim.lidar import cast, LidarModel
from slam_py.sim.scenarios import geometry_of
from slam_py.sim.world import room


def one_beam_scan(length, range_max=10.0):
    return scan_to_points([length], ScanGeometry(0.0, 0.1, 0.05, range_max), max_laser_range=5.0)


def cell_value(grid_map, x, y):
    col = int((x - grid_map.origin[0]) / grid_map.resolution)
    row = int((y - grid_map.origin[1]) / grid_map.resolution)
    return grid_map.data[row, col]


def test_min_pass_through_and_threshold():
    """Decided after more than min_pass_through passes; a hit end counts twice (Karto)."""
    grid = OccupancyGrid(0.1, min_pass_through=2, occupancy_threshold=0.1)
    grid.add_scan(np.zeros(3), one_beam_scan(1.0))
    assert cell_value(grid.to_map(), 1.0, 0.0) == -1  # 2 passes, 1 hit
    grid.add_scan(np.zeros(3), one_beam_scan(1.0))
    grid_map = grid.to_map()
    assert cell_value(grid_map, 1.0, 0.0) == 100  # 4 passes, 2 hits
    assert cell_value(grid_map, 0.5, 0.0) == -1  # passed through twice
    grid.add_scan(np.zeros(3), one_beam_scan(1.0))
    grid_map = grid.to_map()
    assert cell_value(grid_map, 0.5, 0.0) == 0  # 3 passes, never hit
    assert cell_value(grid_map, 1.5, 0.0) == -1  # beyond the hit: never seen
    # A cell hit in few of its passes is free: the threshold is on hits / passes.
    strict = OccupancyGrid(0.1, min_pass_through=0, occupancy_threshold=0.6)
    strict.add_scan(np.zeros(3), one_beam_scan(1.0))
    assert cell_value(strict.to_map(), 1.0, 0.0) == 0  # 1 hit in 2 passes = 0.5


def test_beam_beyond_max_laser_range_only_clears():
    """A beam longer than max_laser_range clears up to it and marks nothing occupied."""
    grid = OccupancyGrid(0.1, min_pass_through=0, occupancy_threshold=0.1)
    grid.add_scan(np.zeros(3), one_beam_scan(8.0))
    grid_map = grid.to_map()
    assert cell_value(grid_map, 4.0, 0.0) == 0
    assert not (grid_map.data == 100).any()
    assert cell_value(grid_map, 6.0, 0.0) == -1


def test_grid_grows_and_incremental_equals_rebuild():
    """Scans far apart grow the grid; tracing one by one equals the parallel rebuild."""
    model = LidarModel(180, 2 * np.pi, 0.1, 12.0, 0.0)
    world = room(8.0, 6.0)
    far = room(8.0, 6.0).segments + np.array([30.0, 0.0, 30.0, 0.0])
    world = type(world)(np.vstack([world.segments, far]))
    poses = np.array([[2.0, 2.0, 0.0], [4.0, 3.0, 1.0], [32.0, 2.0, 0.5], [36.0, 4.0, -2.0]])
    scans = [scan_to_points(cast(world, p, model), geometry_of(model)) for p in poses]
    incremental = OccupancyGrid(0.05, min_pass_through=0)
    for pose, scan in zip(poses, scans):
        incremental.add_scan(pose, scan)
    rebuilt = OccupancyGrid(0.05, min_pass_through=0)
    rebuilt.rebuild(poses, scans)
    a, b = incremental.to_map(), rebuilt.to_map()
    # Same world cells whatever the growth history: compare where both grids lie.
    shift = np.round((b.origin - a.origin) / 0.05).astype(int)  # b's (0, 0) in a's cells
    lo = np.maximum(shift, 0)
    hi = np.minimum(shift + b.data.shape[::-1], a.data.shape[::-1])
    window_a = a.data[lo[1]:hi[1], lo[0]:hi[0]]
    window_b = b.data[lo[1] - shift[1]:hi[1] - shift[1], lo[0] - shift[0]:hi[0] - shift[0]]
    assert window_a.size > 0.8 * a.data.size
    np.testing.assert_array_equal(window_a, window_b)
    assert ((a.data != -1).sum()) == ((b.data != -1).sum())
    assert (b.data == 100).sum() > 100 and b.data.shape[1] * 0.05 > 38.0


@pytest.mark.parametrize('parallel_bytes', [0, grid_module.PARALLEL_BYTES])
def test_a_rebuild_in_batches_equals_one_of_every_scan(monkeypatch, parallel_bytes):
    """Batches of scans (the last one short), serial or parallel: the same grid and counts."""
    model = LidarModel(180, 2 * np.pi, 0.1, 12.0, 0.0)
    near = room(8.0, 6.0)
    far = room(8.0, 6.0).segments + np.array([20.0, -9.0, 20.0, -9.0])
    world = type(near)(np.vstack([near.segments, far]))
    # the second batch lies away from the first, below and to the right of it; beams
    # beyond 3 m end as free ends
    poses = np.array([[2.0, 2.0, 0.0], [4.0, 3.0, 1.0], [22.0, -7.0, -2.0], [26.0, -5.0, 2.5],
                      [5.0, 1.5, 0.3]])
    scans = [scan_to_points(cast(world, p, model), geometry_of(model), max_laser_range=3.0)
             for p in poses]
    assert all(len(scan.free_ends) > 0 for scan in scans)
    whole = OccupancyGrid(0.05, min_pass_through=0)
    whole.rebuild(poses, scans)
    monkeypatch.setattr(grid_module, 'REBUILD_BATCH', 2)
    monkeypatch.setattr(grid_module, 'PARALLEL_BYTES', parallel_bytes)
    batched = OccupancyGrid(0.05, min_pass_through=0)
    batched.rebuild(list(poses), scans)
    assert batched.pass_count.shape == whole.pass_count.shape
    np.testing.assert_array_equal(batched.origin, whole.origin)
    np.testing.assert_array_equal(batched.pass_count, whole.pass_count)
    np.testing.assert_array_equal(batched.hit_count, whole.hit_count)
    assert whole.hit_count.sum() > 100 and whole.pass_count.shape[1] * 0.05 > 25.0
    # the same as tracing them one by one, where the grid grows as it goes
    incremental = OccupancyGrid(0.05, min_pass_through=0)
    for pose, scan in zip(poses, scans):
        incremental.add_scan(pose, scan)
    low = np.maximum(incremental.origin, whole.origin)
    high = low + 20.0
    for got, want in zip(_world_counts(whole, low, high), _world_counts(incremental, low, high)):
        np.testing.assert_array_equal(got, want)


def test_walls_are_occupied_where_the_world_has_them():
    """A mapped room's walls are occupied cells and its inside is free."""
    model = LidarModel(360, 2 * np.pi, 0.1, 12.0, 0.0)
    world = room(8.0, 6.0, clutter=False)
    poses = np.array([[2.0, 2.0, 0.0], [6.0, 4.0, 0.0], [4.0, 3.0, 0.0]])
    grid = OccupancyGrid(0.05, min_pass_through=0)
    grid.rebuild(poses, [scan_to_points(cast(world, p, model), geometry_of(model))
                         for p in poses])
    grid_map = grid.to_map()
    assert cell_value(grid_map, 4.0, 3.0) == 0
    assert cell_value(grid_map, 4.0, 6.0 - 0.01) == 100 or cell_value(grid_map, 4.0, 6.01) == 100
    assert cell_value(grid_map, 8.0 + 0.01, 3.0) == 100 or cell_value(grid_map, 7.99, 3.0) == 100


def _world_counts(grid: OccupancyGrid, low, high):
    """Return the pass and hit counts over a world rectangle, whatever the grid's origin."""
    res = grid.resolution
    lo = np.round((np.asarray(low) - grid.origin) / res).astype(int)
    hi = np.round((np.asarray(high) - grid.origin) / res).astype(int)
    assert (lo >= 0).all() and (hi <= np.array(grid.pass_count.shape[::-1])).all()
    return (grid.pass_count[lo[1]:hi[1], lo[0]:hi[0]].copy(),
            grid.hit_count[lo[1]:hi[1], lo[0]:hi[0]].copy())


def _room_scans(poses):
    model = LidarModel(180, 2 * np.pi, 0.1, 12.0, 0.0)
    world = room(8.0, 6.0)
    return [scan_to_points(cast(world, p, model), geometry_of(model)) for p in poses]


def test_a_scan_taken_out_leaves_the_counts_as_before():
    """Tracing a scan with step -1 undoes tracing it: the counts are integers."""
    poses = np.array([[2.0, 2.0, 0.0], [5.0, 3.0, 1.0]])
    scans = _room_scans(poses)
    grid = OccupancyGrid(0.05, min_pass_through=0)
    grid.add_scan(poses[0], scans[0])
    before = _world_counts(grid, (-1.0, -1.0), (9.0, 7.0))
    grid.add_scan(poses[1], scans[1])
    assert (_world_counts(grid, (-1.0, -1.0), (9.0, 7.0))[0] != before[0]).any()
    grid.add_scan(poses[1], scans[1], step=-1)
    after = _world_counts(grid, (-1.0, -1.0), (9.0, 7.0))
    np.testing.assert_array_equal(after[0], before[0])
    np.testing.assert_array_equal(after[1], before[1])


def test_map_builder_retraces_only_the_scans_that_moved():
    """After a move the grid equals a rebuild at the new poses; tiny moves are not traced."""
    poses = np.array([[2.0, 2.0, 0.0], [5.0, 3.0, 1.0], [3.0, 4.0, -0.5], [6.0, 2.0, 2.0]])
    scans = _room_scans(poses)
    builder = MapBuilder(OccupancyGrid(0.05, min_pass_through=0))
    builder.update(0, poses, scans)
    moved = poses.copy()
    moved[1] += [0.3, -0.2, 0.1]  # far more than half a cell
    moved[2] += [0.001, 0.0, 0.0]  # less than half a cell, even at the longest ray
    builder.update(1, moved, scans)
    assert builder.retraced == 1 and builder.rebuilds == 0
    want = OccupancyGrid(0.05, min_pass_through=0)
    want.rebuild(np.vstack([moved[:2], poses[2:3], moved[3:]]), scans)
    for got, expected in zip(_world_counts(builder.grid, (-1.0, -1.0), (9.0, 7.0)),
                             _world_counts(want, (-1.0, -1.0), (9.0, 7.0))):
        np.testing.assert_array_equal(got, expected)
    # most scans moved: one rebuild instead of many retraces
    builder.update(2, moved + [0.2, 0.2, 0.0], scans)
    assert builder.rebuilds == 1 and builder.retraced == 1
    # new scans after a move are traced in as well
    builder.update(2, np.vstack([moved + [0.2, 0.2, 0.0], [[4.0, 3.0, 0.0]]]),
                   scans + _room_scans(np.array([[4.0, 3.0, 0.0]])))
    assert len(builder._poses) == 5
