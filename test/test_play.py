"""slam_py play: a recording published on ROS topics with /clock."""

import os
from pathlib import Path
import subprocess
import sys

import rclpy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan
from slam_py.core.scan import LaserMount
from slam_py.fileio.bags import BagError, write_recording
from slam_py.fileio.logs import LaserRecord
from slam_py.ros.play import play
from slam_py.sim.lidar import SCAN_360
from slam_py.sim.scenarios import building_loop, geometry_of
from test_node import Session, wait_until


def write_thirty_scans(path):
    """Write 30 simulated scans (stamps from 100 s, 10 Hz) and their odometry as a bag."""
    seq = building_loop(SCAN_360)
    records = [LaserRecord(float(t) + 100.0, r, geometry_of(seq.model), LaserMount(), o)
               for t, r, o in zip(seq.stamps[:30], seq.ranges, seq.odom_poses)]
    write_recording(path, records)


def test_play_publishes_scans_and_clock(tmp_path):
    """Every scan arrives with its recorded stamp, and /clock follows the recording."""
    write_thirty_scans(tmp_path / 'run')
    session = Session()
    scans, clocks = [], []
    try:
        session.listener.create_subscription(LaserScan, '/scan', scans.append, 50)
        session.listener.create_subscription(Clock, '/clock', clocks.append, 50)
        player = session.add(rclpy.create_node('player', context=session.context))
        count = play(tmp_path / 'run', rate=10.0, node=player)
        assert count == 30 * 2 + 1  # scans and /tf, plus /tf_static once
        assert wait_until(lambda: len(scans) == 30, 10.0)
        assert scans[0].header.stamp.sec == 100 and len(scans[0].ranges) == 360
        assert clocks[-1].clock.sec >= 102
    finally:
        session.close()


def test_play_refuses_ros1_bags(tmp_path):
    """ROS 1 bags are named as the problem, not half played."""
    seq = building_loop(SCAN_360)
    write_recording(tmp_path / 'a.bag', [LaserRecord(1.0, seq.ranges[0], geometry_of(seq.model),
                                                     LaserMount(), seq.odom_poses[0])],
                    storage='ros1')
    session = Session()
    try:
        node = session.add(rclpy.create_node('player', context=session.context))
        try:
            play(tmp_path / 'a.bag', node=node)
        except BagError as err:
            assert 'ROS 1' in str(err)
        else:
            raise AssertionError('a ROS 1 bag was played')
    finally:
        session.close()


def test_slam_py_play_from_its_command_line(tmp_path):
    """`slam_py play` (the installed executable) publishes the scans and /clock it reads."""
    write_thirty_scans(tmp_path / 'run')
    session = Session()
    scans, clocks = [], []
    try:
        session.listener.create_subscription(LaserScan, '/scan', scans.append, 50)
        session.listener.create_subscription(Clock, '/clock', clocks.append, 50)
        env = dict(os.environ, ROS_DOMAIN_ID=str(session.domain))
        done = subprocess.run(
            [str(Path(sys.prefix) / 'bin' / 'slam_py'), 'play', str(tmp_path / 'run'),
             '--rate', '10', '--wait-for', '/scan', '--wait-for', '/clock', '--delay', '0.5'],
            env=env, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        assert f'{30 * 2 + 1} messages published' in done.stdout
        assert wait_until(lambda: len(scans) == 30, 10.0), len(scans)
        assert [s.header.stamp.sec for s in scans[:1]] == [100]
        assert len(scans[0].ranges) == 360
        assert clocks and clocks[-1].clock.sec >= 102
    finally:
        session.close()
