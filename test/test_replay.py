"""Offline replay of recordings: bags in every format, outputs, bad input, interruption."""

import json

from conftest import ROOT
import numpy as np
import pytest
from slam_py.cli import main, run_replay
from slam_py.core.scan import LaserMount
from slam_py.fileio.bags import BagError, BagReader, SKIP_STAMP_ORDER, write_recording
from slam_py.fileio.logs import LaserRecord
from slam_py.fileio.outputs import write_atomic
from slam_py.fileio.posegraph import GraphFileError, read_pose_graph
from slam_py.params import SlamParams
from slam_py.replay import replay
from slam_py.sim.lidar import SCAN_360
from slam_py.sim.metrics import ate_rmse
from slam_py.sim.scenarios import building_loop, featureless_drive, geometry_of


@pytest.fixture(scope='module')
def loop_records():
    """Give the building loop as records, with its ground truth."""
    seq = building_loop(SCAN_360)
    geometry = geometry_of(seq.model)
    records = [LaserRecord(float(t), r, geometry, LaserMount(), o)
               for t, r, o in zip(seq.stamps, seq.ranges, seq.odom_poses)]
    return seq, records


def read_tum(path):
    rows = np.loadtxt(path)
    yaw = 2 * np.arctan2(rows[:, 6], rows[:, 7])
    return rows[:, 0], np.column_stack([rows[:, 1], rows[:, 2], yaw])


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3', 'ros1'])
def test_replay_of_each_format_matches_ground_truth(storage, loop_records, tmp_path):
    """A recording written with rosbags replays into files whose trajectory fits the truth."""
    seq, records = loop_records
    bag = tmp_path / ('run.bag' if storage == 'ros1' else 'run')
    assert write_recording(bag, records, storage=storage) == len(records)
    out = tmp_path / 'out'
    report = run_replay(bag, out, SlamParams(), progress=False)
    for name in ('map.pgm', 'map.yaml', 'map.png', 'trajectory.tum', 'posegraph.npz',
                 'report.json'):
        assert (out / name).stat().st_size > 0, name
    stamps, poses = read_tum(out / 'trajectory.tum')
    index = np.searchsorted(seq.stamps, stamps - 1e-6)
    np.testing.assert_allclose(seq.stamps[index], stamps, atol=1e-6)
    assert ate_rmse(poses, seq.true_poses[index]) < 0.05
    on_disk = json.loads((out / 'report.json').read_text())
    assert on_disk['scans_read'] == len(records) == report['scans_read']
    assert on_disk['loop_closures']['accepted'] >= 1
    closures = on_disk['loop_closures']
    assert closures['pruned'] == len(closures['pruned_edges']) == 0
    assert sum(closures['rejected_by'].values()) == closures['rejected']
    assert all(c['max_ambiguity_ratio'] is not None for c in closures['candidates'])
    assert on_disk['timing']['process_accepted_scan']['count'] == report['scans_accepted']
    assert (out / 'map.pgm').read_bytes().startswith(b'P5\n')
    assert (out / 'map.png').read_bytes().startswith(b'\x89PNG')
    yaml_text = (out / 'map.yaml').read_text()
    assert 'image: map.pgm' in yaml_text and 'resolution: 0.05' in yaml_text
    graph = read_pose_graph(out / 'posegraph.npz')
    np.testing.assert_allclose(graph.poses, poses, atol=1e-5)
    assert 'loop' in set(graph.edge_kinds)


def test_laser_mount_and_upside_down_survive_the_bag(tmp_path, loop_records):
    """The mounting written on /tf_static is read back, roll included."""
    _, records = loop_records
    mounted = [LaserRecord(r.stamp, r.ranges, r.geometry,
                           LaserMount(0.2, -0.1, 0.3, upside_down=True), r.odom_pose)
               for r in records[:5]]
    write_recording(tmp_path / 'b', mounted)
    with BagReader(tmp_path / 'b') as reader:
        mount = next(reader.records()).mount
    assert mount.upside_down and mount.x == pytest.approx(0.2) and mount.yaw == pytest.approx(0.3)


def test_bad_recordings_are_refused_with_the_reason(tmp_path, loop_records):
    """Corrupt files, missing topics and missing TF give errors naming the problem."""
    _, records = loop_records
    write_recording(tmp_path / 'ok', records[:20])
    with pytest.raises(BagError, match='no topic /laser'):
        BagReader(tmp_path / 'ok', scan_topic='/laser')
    with pytest.raises(BagError, match='nav_msgs/Odometry'):
        BagReader(tmp_path / 'ok', odom_topic='/odom')
    with pytest.raises(BagError, match='no odom -> base_link'):
        list(BagReader(tmp_path / 'ok', base_frame='base_link').records())
    no_tf = [LaserRecord(r.stamp, r.ranges, r.geometry, r.mount, None) for r in records[:5]]
    write_recording(tmp_path / 'no_tf', no_tf)
    with pytest.raises(BagError, match='odom -> base_footprint'):
        list(BagReader(tmp_path / 'no_tf').records())
    # ...but it replays without odometry.
    assert len(list(BagReader(tmp_path / 'no_tf', use_odometry=False).records())) == 5
    mcap = next((tmp_path / 'ok').glob('*.mcap'))
    data = mcap.read_bytes()
    mcap.write_bytes(data[:len(data) // 2])
    with pytest.raises(BagError, match='ok'):
        list(BagReader(tmp_path / 'ok').records())
    assert main(['replay', str(tmp_path / 'missing'), '--out', str(tmp_path / 'x'),
                 '--no-progress']) == 2


def test_bad_scans_and_stamps_are_skipped_and_counted(tmp_path, loop_records):
    """NaN, zero and short scans and repeated or backwards stamps are counted in the report."""
    _, records = loop_records
    bad = list(records[:40])
    bad[5] = LaserRecord(bad[5].stamp, np.full(360, np.nan), bad[5].geometry, bad[5].mount,
                         bad[5].odom_pose)
    bad[6] = LaserRecord(bad[6].stamp, np.zeros(360), bad[6].geometry, bad[6].mount,
                         bad[6].odom_pose)
    bad[7] = LaserRecord(bad[7].stamp, np.full(360, 0.01), bad[7].geometry, bad[7].mount,
                         bad[7].odom_pose)
    bad.insert(10, bad[9])  # repeated stamp
    bad.insert(12, LaserRecord(bad[3].stamp, *[getattr(bad[3], f) for f in
                                               ('ranges', 'geometry', 'mount', 'odom_pose')]))
    write_recording(tmp_path / 'bad', bad)
    report = run_replay(tmp_path / 'bad', tmp_path / 'out', SlamParams(), progress=False)
    skipped = report['scans_skipped']
    assert skipped['no_valid_beam'] == 3
    assert skipped[SKIP_STAMP_ORDER] == 2
    assert report['scans_read'] == len(bad)


def test_a_clock_restart_in_a_log_restarts_the_filter_with_a_warning(
        tmp_path, loop_records, caplog):
    """Stamps that start over mid-log (a text log's clock reset) map on, said and counted."""
    _, records = loop_records
    first, rest = records[:30], records[30:60]
    restarted = first + [LaserRecord(r.stamp - rest[0].stamp, r.ranges, r.geometry, r.mount,
                                     r.odom_pose) for r in rest]
    report = replay(restarted, tmp_path, progress=False)
    whole = replay(records[:60], tmp_path / 'whole', progress=False)
    assert report['clock_restarts'] == 1 and whole['clock_restarts'] == 0
    assert report['scans_accepted'] == whole['scans_accepted']
    assert report['recording_s'] == pytest.approx(
        whole['recording_s'] - (rest[0].stamp - first[-1].stamp))
    assert any('time went backwards' in r.getMessage() for r in caplog.records)
    # without odometry the tracker starts over too (it compares stamps with the last one)
    without = SlamParams(use_odometry=False)
    report, whole = (replay([LaserRecord(r.stamp, r.ranges, r.geometry, r.mount, None)
                             for r in run], tmp_path / name, progress=False, params=without)
                     for run, name in ((restarted, 'no_odom'), (records[:60], 'whole_no_odom')))
    assert report['clock_restarts'] == 1
    assert report['scans_accepted'] >= whole['scans_accepted'] >= 8


def test_the_report_counts_the_scans_moved_along_an_unobserved_axis(tmp_path):
    """A bare corridor: its sequential matches take the odometry along the axis, counted."""
    seq = featureless_drive()
    geometry = geometry_of(seq.model)
    records = [LaserRecord(float(t), r, geometry, LaserMount(), o)
               for t, r, o in zip(seq.stamps, seq.ranges, seq.odom_poses)]
    on = replay(records, tmp_path / 'on', progress=False)
    off = replay(records, tmp_path / 'off', progress=False,
                 params=SlamParams(scan_refinement_unobserved_from_odometry=False))
    assert on['scans_unobserved_from_odometry'] > 10
    assert off['scans_unobserved_from_odometry'] == 0


def test_interrupted_replay_still_writes(tmp_path, loop_records):
    """Ctrl-C during a replay leaves the map and trajectory of what was processed."""
    _, records = loop_records

    def interrupted():
        yield from records[:100]
        raise KeyboardInterrupt

    report = replay(interrupted(), tmp_path, progress=False)
    assert report['interrupted'] and report['scans_read'] == 100
    assert (tmp_path / 'map.pgm').exists() and (tmp_path / 'trajectory.tum').exists()


def test_pose_graph_files_are_validated(tmp_path):
    """A file that is not a slam_py pose graph is refused, nothing unpickled."""
    write_atomic(tmp_path / 'g.npz', b'not a zip')
    with pytest.raises(GraphFileError):
        read_pose_graph(tmp_path / 'g.npz')
    np.savez(tmp_path / 'other.npz', format=np.array('something else'))
    with pytest.raises(GraphFileError, match='slam_py.posegraph'):
        read_pose_graph(tmp_path / 'other.npz')


def test_handheld_ros1_bag_maps_without_odometry(tmp_path):
    """A real hand-held ROS 1 bag (no /tf at all) maps once odometry is off."""
    bag = ROOT / 'test' / 'data' / 'handheld-head.bag'  # its first 16 s, see the README there
    with pytest.raises(BagError, match='--no-odometry'):
        run_replay(bag, tmp_path / 'a', SlamParams(), progress=False)
    report = run_replay(bag, tmp_path / 'b', SlamParams().replace(use_odometry=False),
                        progress=False)
    assert report['scans_read'] == 161 and report['scans_accepted'] >= 5
    pgm = (tmp_path / 'b' / 'map.pgm').read_bytes()
    width, height = (int(v) for v in pgm.split(b'\n')[1].split())
    cells = np.frombuffer(pgm[-width * height:], np.uint8)
    assert (cells == 0).sum() > 300  # walls
