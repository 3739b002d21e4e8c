"""The TF buffer: interpolation, static chains, gaps and time going backwards."""

import numpy as np
import pytest
from slam_py.core.tf_buffer import TfBuffer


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
    np.testing.assert_allclose(pose, [0.2, 0.1, 0.5]) and flipped
    assert flipped and tf.mount('camera') is None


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
