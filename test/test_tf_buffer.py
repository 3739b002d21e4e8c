"""The TF buffer: interpolation, static chains, gaps and time going backwards."""

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from slam_py.core.scan import LaserMount
from slam_py.core.tf_buffer import ODOMETRY_GAP, TfBuffer
from slam_py.fileio.bags import BagReader, SKIP_NO_ODOMETRY, write_recording
from slam_py.fileio.logs import LaserRecord
from slam_py.ros.conversions import stamp_to_seconds, transform_pose2
from slam_py.sim.lidar import SCAN_360
from slam_py.sim.scenarios import building_loop, geometry_of


def buffer():
    tf = TfBuffer('odom', 'base_footprint', duration=10.0)
    tf.add_static('base_footprint', 'base_link', (0.0, 0.0, 0.0))
    tf.add_static('base_link', 'laser', (0.2, 0.0, np.pi), z_down=True)
    return tf


def test_interpolation_and_tolerance():
    """Poses between transforms are interpolated; beyond the tolerance there is none."""
    tf = buffer()
    tf.add(1.0, 'odom', 'base_footprint', (0.0, 0.0, 3.0))
    tf.add(2.0, 'odom', 'base_footprint', (1.0, 0.0, -3.0))
    pose = tf.odom_at(1.5, 0.1).pose
    np.testing.assert_allclose(pose[:2], [0.5, 0.0])
    assert abs(abs(pose[2]) - np.pi) < 1e-9  # the short way through +-pi
    assert tf.odom_at(2.05, 0.1).pose is not None
    late = tf.odom_at(2.5, 0.1)
    assert late.pose is None and late.gap == pytest.approx(0.5) and 'older' in late.reason


def test_odometry_through_a_static_ancestor_and_the_mount():
    """Odometry to base_link with base_footprint below it, and an upside-down laser."""
    tf = TfBuffer('odom', 'base_footprint', duration=10.0)
    tf.add_static('base_link', 'base_footprint', (0.0, 0.0, 0.0))
    tf.add_static('base_footprint', 'laser', (0.2, 0.1, 0.5), z_down=True)
    tf.add(1.0, '/odom', 'base_link', (2.0, 1.0, 0.0))
    np.testing.assert_allclose(tf.odom_at(1.0, 0.1).pose, [2.0, 1.0, 0.0])
    pose, flipped = tf.mount('laser')
    np.testing.assert_allclose(pose, [0.2, 0.1, 0.5])
    assert flipped is True and tf.mount('camera') is None
    assert tf.mount('base_footprint')[1] is False


def test_gap_and_backwards_time():
    """A scan inside a long odometry gap has no pose; time going back clears the buffer."""
    tf = buffer()
    tf.add(1.0, 'odom', 'base_footprint', (0.0, 0.0, 0.0))
    tf.add(5.0, 'odom', 'base_footprint', (4.0, 0.0, 0.0))
    gap = tf.odom_at(3.0, 0.2)
    assert gap.pose is None and 'gap' in gap.reason and gap.gap == pytest.approx(4.0)
    assert tf.add(0.5, 'odom', 'base_footprint', (0.0, 0.0, 0.0)) is True
    assert tf.resets == 1 and tf.latest_stamp() == 0.5


def test_old_transforms_expire():
    """Only tf_buffer_duration of history is kept."""
    tf = buffer()
    for t in range(30):
        tf.add(float(t), 'odom', 'base_footprint', (float(t), 0.0, 0.0))
    assert tf.odom_at(5.0, 0.1).pose is None and tf.odom_at(25.0, 0.1).pose is not None


def test_odometry_through_a_chain_of_dynamic_links():
    """base_link under base_footprint under odom, both on /tf, composed at the scan stamp."""
    tf = TfBuffer('odom', 'base_link', duration=10.0)
    for t in (1.0, 2.0):
        tf.add(t, 'odom', 'base_footprint', (t, 0.0, 0.0))
        tf.add(t, 'base_footprint', 'base_link', (0.0, 0.1 * t, 0.0))
    np.testing.assert_allclose(tf.odom_at(1.5, 0.1).pose, [1.5, 0.15, 0.0])
    assert tf.latest_stamp() == 2.0
    tf.add(3.0, 'odom', 'base_footprint', (3.0, 0.0, 0.0))
    assert tf.latest_stamp() == 2.0  # the whole chain is known only up to its slowest link
    late = tf.odom_at(2.8, 0.1)
    assert late.pose is None and 'base_footprint -> base_link' in late.reason


def test_odometry_through_a_static_intermediate():
    """A /tf link odom -> base_footprint, then base_footprint -> base_link on /tf_static."""
    tf = TfBuffer('odom', 'base_link', duration=10.0)
    tf.add_static('base_footprint', 'base_link', (0.5, 0.0, 0.0))
    tf.add(1.0, 'odom', 'base_footprint', (1.0, 0.0, np.pi / 2))
    np.testing.assert_allclose(tf.odom_at(1.0, 0.1).pose, [1.0, 0.5, np.pi / 2], atol=1e-12)


def test_laser_mount_only_on_tf():
    """A mount that only appears on /tf is found, at the scan stamp, upside down too."""
    tf = TfBuffer('odom', 'base_footprint', duration=10.0)
    assert tf.mount('laser', 1.0, 0.1) is None  # asking registers the laser frame
    tf.add(1.0, 'base_footprint', 'laser', (0.2, 0.0, 0.0), z_down=True)
    tf.add(2.0, 'base_footprint', 'laser', (0.4, 0.0, 0.0), z_down=True)
    pose, flipped = tf.mount('laser', 1.5, 0.1)
    np.testing.assert_allclose(pose, [0.3, 0.0, 0.0])
    assert flipped
    assert tf.mount('laser', 5.0, 0.1) is None  # beyond the tolerance, as for odometry


def test_chains_are_bounded():
    """Only links on a wanted chain keep a history; a cycle or an endless chain has no pose."""
    tf = TfBuffer('odom', 'base_footprint', duration=10.0)
    for t in range(50):
        tf.add(float(t), 'odom', f'wheel_{t % 5}', (0.0, 0.0, 0.0))
    assert not tf._history  # no wanted chain goes through the wheels
    tf.add(1.0, 'a', 'b', (0.0, 0.0, 0.0))
    tf.add(1.0, 'b', 'a', (0.0, 0.0, 0.0))
    tf.add(1.0, 'a', 'base_footprint', (0.0, 0.0, 0.0))
    lookup = tf.odom_at(1.0, 0.1)
    assert lookup.pose is None and 'no chain' in lookup.reason
    tf = TfBuffer('odom', 'f0', duration=10.0)
    for i in range(40):
        tf.add_static(f'f{i + 1}', f'f{i}', (0.0, 0.0, 0.0))
    tf.add_static('odom', 'f40', (0.0, 0.0, 0.0))
    assert tf.odom_at(0.0, 0.1).pose is None  # longer than MAX_CHAIN links


def sparse_odometry_recording(path):
    """Write 10 Hz scans whose odometry is dense, then every 0.4 s, then has gaps."""
    seq = building_loop(SCAN_360)
    with_odom = set(range(0, 20)) | set(range(20, 40, 4)) | set(range(56, 61)) | {
        72, 73, 80, 81, 82, 83}
    records = [LaserRecord(0.1 * i, seq.ranges[i], geometry_of(SCAN_360), LaserMount(),
                           seq.odom_poses[i] if i in with_odom else None) for i in range(84)]
    write_recording(path, records)
    return records


def test_node_and_replay_accept_the_same_scans(tmp_path):
    """One recording through the node's TF buffer and through the replay: the same scans."""
    records = sparse_odometry_recording(tmp_path / 'run')
    tolerance = 0.15
    # The node's path: /tf and /tf_static into a TfBuffer as SlamToolboxNode does, then
    # odom_at at each scan stamp once the odometry after it has arrived.
    tf = TfBuffer('odom', 'base_footprint', 30.0)
    scans = []
    with AnyReader([tmp_path / 'run']) as reader:
        for connection, _, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            if connection.topic == '/scan':
                scans.append(stamp_to_seconds(msg.header.stamp))
                continue
            for t in msg.transforms:
                pose = transform_pose2(t.transform)
                if connection.topic == '/tf_static':
                    tf.add_static(t.header.frame_id, t.child_frame_id, pose)
                else:
                    tf.add(stamp_to_seconds(t.header.stamp), t.header.frame_id,
                           t.child_frame_id, pose)
    node = {round(s, 6): tf.odom_at(s, tolerance).pose for s in scans}
    node = {s: pose for s, pose in node.items() if pose is not None}
    # The replay's path.
    with BagReader(tmp_path / 'run', tolerance=tolerance) as reader:
        replay = {round(r.stamp, 6): r.odom_pose for r in reader.records()}
        skipped = reader.skipped[SKIP_NO_ODOMETRY]
    assert sorted(node) == sorted(replay)
    for stamp, pose in node.items():
        np.testing.assert_allclose(replay[stamp], pose, atol=1e-9)
    # The recording exercises the rule: a scan between odometry 0.4 s apart is interpolated
    # however far from both; in a gap longer than ODOMETRY_GAP only scans within the
    # tolerance of either end get a pose.
    assert {2.2, 2.6} <= set(node)
    assert 2.0 > ODOMETRY_GAP and {3.7, 5.5} <= set(node) and not {3.8, 4.7, 5.4} & set(node)
    assert 1.2 > ODOMETRY_GAP and 6.1 in node and 7.1 in node and 6.6 not in node
    assert skipped == len(records) - len(node) > 20
