"""Seconds <-> stamps: one conversion, rounding to the nanosecond and carrying into sec."""

from rosbags.highlevel import AnyReader
from slam_py.core.scan import LaserMount
from slam_py.core.stamps import sec_nanosec, to_nanoseconds, to_seconds
from slam_py.fileio.bags import BagReader, write_recording
from slam_py.fileio.logs import LaserRecord
from slam_py.ros.conversions import seconds_to_stamp, stamp_to_seconds
from slam_py.sim.lidar import SCAN_360
from slam_py.sim.scenarios import building_loop, geometry_of

# (seconds, the stamp it is): a fraction that rounds up to a whole second carries into sec
CASES = [(1.9999999998, (2, 0)), (2.0000000004, (2, 0)), (0.5, (0, 500000000)),
         (1282836370.25, (1282836370, 250000000)), (-0.25, (-1, 750000000))]


def test_seconds_to_stamp_rounds_and_carries():
    """Float seconds become the nearest (sec, nanosec), in the core and in the ROS layer."""
    for seconds, (sec, nanosec) in CASES:
        assert sec_nanosec(seconds) == (sec, nanosec), seconds
        assert to_nanoseconds(seconds) == sec * 1000000000 + nanosec, seconds
        msg = seconds_to_stamp(seconds)
        assert (msg.sec, msg.nanosec) == (sec, nanosec), seconds
        assert abs(stamp_to_seconds(msg) - to_seconds(sec, nanosec)) < 1e-12
        assert abs(to_seconds(sec, nanosec) - seconds) < 1e-6


def test_bag_header_stamps_match_the_bag_time(tmp_path):
    """A recording's header stamps are the instant of its bag time, fractions near 1 s too."""
    seq = building_loop(SCAN_360)
    stamps = [0.5, 1.9999999998, 3.9999999996, 5.0000000004]
    records = [LaserRecord(t, seq.ranges[i], geometry_of(SCAN_360), LaserMount(),
                           seq.odom_poses[i]) for i, t in enumerate(stamps)]
    write_recording(tmp_path / 'run', records)
    with AnyReader([tmp_path / 'run']) as reader:
        for connection, timestamp, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            for header in [msg.header] if hasattr(msg, 'header') else [
                    t.header for t in msg.transforms]:
                ns = header.stamp.sec * 1000000000 + header.stamp.nanosec
                assert ns == timestamp, (connection.topic, ns, timestamp)
    with BagReader(tmp_path / 'run') as reader:
        read = [r.stamp for r in reader.records()]
    assert [round(t, 6) for t in read] == [round(t, 6) for t in stamps]
