"""Pose-graph files: what a saved map holds, and where continuing it starts."""

import json
import logging

import numpy as np
import pytest
from slam_py.core.mapper import Mapper
from slam_py.fileio.posegraph import (
    GraphFileError, PoseGraphFile, read_pose_graph, write_pose_graph)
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
    path = write_pose_graph(tmp_path_factory.mktemp('graph') / 'g.npz',
                            mapper.pose_graph_file())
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


def v1_arrays_as_first_written(mapper):
    """Return the arrays of a pose-graph file as slam_py wrote them before PoseGraphFile."""
    nodes, edges = mapper.nodes, mapper.graph.edges
    hits = [n.scan.hits for n in nodes]
    frees = [n.scan.free_ends for n in nodes]
    return {
        'format': np.array('slam_py.posegraph.v1'),
        'params': np.array(json.dumps(mapper.params.as_dict(), default=list)),
        'stamps': np.array([n.stamp for n in nodes]), 'poses': mapper.poses(),
        'odom_poses': np.array([n.odom_pose for n in nodes]).reshape(-1, 3),
        'origins': np.array([n.scan.origin for n in nodes]).reshape(-1, 2),
        'hit_offsets': np.cumsum([0] + [len(h) for h in hits]), 'hits': np.vstack(hits),
        'free_offsets': np.cumsum([0] + [len(f) for f in frees]), 'free_ends': np.vstack(frees),
        'edge_nodes': np.array([(e.a, e.b) for e in edges], dtype=np.int64).reshape(-1, 2),
        'edge_kinds': np.array([e.kind for e in edges], dtype='U16'),
        'edge_measurements': np.array([e.measurement for e in edges]).reshape(-1, 3),
        'edge_covariances': np.array([e.covariance for e in edges]).reshape(-1, 3, 3)}


def assert_same_record(a, b):
    """Check two records field by field."""
    for name in ('stamps', 'poses', 'odom_poses', 'origins', 'edge_nodes', 'edge_measurements',
                 'edge_covariances'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert len(a.hits) == len(b.hits) and a.edge_kinds == b.edge_kinds and a.params == b.params
    for x, y in zip(a.hits + a.free_ends, b.hits + b.free_ends):
        np.testing.assert_array_equal(x, y)


def test_the_file_format_is_unchanged(saved, tmp_path):
    """A file as slam_py first wrote it loads; a written file has the same arrays."""
    _, mapper, _, path = saved
    old = tmp_path / 'old.npz'
    np.savez_compressed(old, **v1_arrays_as_first_written(mapper))
    assert_same_record(read_pose_graph(old), mapper.pose_graph_file())
    with np.load(path, allow_pickle=False) as new, np.load(old, allow_pickle=False) as first:
        assert sorted(new.files) == sorted(first.files)
        for key in first.files:
            assert new[key].dtype.kind == first[key].dtype.kind, key
            np.testing.assert_array_equal(new[key], first[key], err_msg=key)


def test_a_restored_mapper_gives_back_the_same_record(saved):
    """File -> record -> Mapper -> record is the identity."""
    _, _, _, path = saved
    record = read_pose_graph(path)
    assert len(record) > 10 and len(record.edge_kinds) >= len(record) - 1
    assert_same_record(Mapper.from_pose_graph(record, SlamParams()).pose_graph_file(), record)


@pytest.mark.parametrize('damage, message', [
    (lambda a: a.pop('free_ends'), 'without free_ends'),
    (lambda a: a.update(free_offsets=a['free_offsets'] + 1), 'free_offsets'),
    (lambda a: a.update(hit_offsets=a['hit_offsets'][::-1].copy()), 'hit_offsets'),
    (lambda a: a.update(hit_offsets=a['hit_offsets'][:-1]), 'hit_offsets'),
    (lambda a: a['edge_nodes'].__setitem__((0, 0), -1), 'edge_nodes'),
    (lambda a: a['poses'].__setitem__((1, 2), np.nan), 'poses'),
    (lambda a: a.update(edge_kinds=a['edge_kinds'][:-1]), 'edge kinds'),
    (lambda a: a.update(params=np.array('{not json')), 'params'),
    (lambda a: a.update(edge_kinds=np.array(['bogus'] * len(a['edge_kinds']))), 'bogus'),
    (lambda a: a['edge_covariances'].__setitem__(0, 0.0), 'semi-definite'),
    (lambda a: a['edge_covariances'].__setitem__(0, -np.eye(3)), 'semi-definite'),
    (lambda a: a['poses'].__setitem__((1, 0), 1e12), 'poses reach 1e\\+12 m'),
    (lambda a: a['hits'].__setitem__((0, 1), 1e7), 'scan points further'),
])
def test_a_damaged_file_is_refused(saved, tmp_path, damage, message):
    """Missing arrays, offsets that do not cut, bad node ids or numbers: GraphFileError."""
    _, mapper, _, _ = saved
    arrays = v1_arrays_as_first_written(mapper)
    damage(arrays)
    np.savez_compressed(tmp_path / 'bad.npz', **arrays)
    with pytest.raises(GraphFileError, match=message):
        read_pose_graph(tmp_path / 'bad.npz')


def test_maps_far_from_the_origin_and_singular_covariances_save_and_load(saved, tmp_path):
    """UTM-sized poses and odometry, and Karto's singular positional covariance, are valid."""
    *_, path = saved
    arrays = read_pose_graph(path).arrays()
    arrays['poses'][:, :2] += (4.5e5, 5.2e6)  # UTM easting, northing
    arrays['odom_poses'][:, 0] += 2e8  # odometry is never solved: any finite value
    singular = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.1]]) * 1e-4
    arrays['edge_covariances'][0] = singular  # responses on a diagonal line: rank 2
    record = PoseGraphFile.from_arrays(arrays)
    write_pose_graph(tmp_path / 'far.npz', record)
    back = read_pose_graph(tmp_path / 'far.npz')
    np.testing.assert_array_equal(back.poses, arrays['poses'])
    restored = Mapper.from_pose_graph(back, SlamParams())
    assert np.all(np.isfinite(restored.poses()))


def test_a_start_pose_far_from_every_saved_scan_is_warned_about(saved, caplog):
    """Continuing a map from a pose nowhere near it: said, naming the distance."""
    *_, path = saved
    params = SlamParams().replace(map_start_at_dock=False, map_start_pose=(500.0, 0.0, 0.0))
    with caplog.at_level(logging.WARNING, logger='slam_py'):
        Mapper.from_pose_graph(read_pose_graph(path), params, source='g.npz')
    assert any('g.npz: the start pose (500.000, 0.000) is' in r.getMessage()
               for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger='slam_py'):
        Mapper.from_pose_graph(read_pose_graph(path), SlamParams(), source='g.npz')
    assert not caplog.records  # at the dock: its own first scan is there


@pytest.mark.parametrize('damage', ['truncated', 'flipped bytes'])
def test_a_damaged_archive_is_refused(saved, tmp_path, damage):
    """A file cut short or with bytes flipped (zip's own errors): GraphFileError, named."""
    *_, path = saved
    data = bytearray(path.read_bytes())
    if damage == 'truncated':
        data = data[:len(data) // 2]
    else:
        at = len(data) // 3
        data[at:at + 2] = bytes(255 - b for b in data[at:at + 2])
    (tmp_path / 'bad.npz').write_bytes(bytes(data))
    with pytest.raises(GraphFileError, match='bad.npz: not a readable pose-graph file'):
        read_pose_graph(tmp_path / 'bad.npz')


def test_a_pickled_array_is_never_loaded(tmp_path):
    """An object array (which only unpickling could load) is refused."""
    np.savez(tmp_path / 'p.npz', format=np.array('slam_py.posegraph.v1'),
             params=np.array([{'a': 1}], dtype=object))
    with pytest.raises(GraphFileError, match='not a readable'):
        read_pose_graph(tmp_path / 'p.npz')
