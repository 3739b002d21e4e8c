"""
Reading recordings (rosbag2 sqlite3 and mcap, ROS 1 bags) and writing rosbag2 files.

Everything goes through rosbags; nothing of ROS is needed. Scans come from
sensor_msgs/LaserScan or MultiEchoLaserScan (first echo), odometry from odom -> base_frame
on /tf (interpolated at the scan stamp) or from a nav_msgs/Odometry topic, the laser mounting
from /tf_static. Problems with the file or its topics raise BagError naming them; a scan
whose odometry or stamp is unusable is skipped and counted by reason.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
import logging
import math
import os
from pathlib import Path
import shutil
import tempfile
from typing import Iterator

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import get_types_from_msg, get_typestore, Stores

from slam_py.core.scan import LaserMount, ScanGeometry
from slam_py.core.se2 import compose, quaternion_of, yaw_of, z_down
from slam_py.core.stamps import sec_nanosec, to_nanoseconds, to_seconds
from slam_py.core.tf_buffer import odometry_at, TfBuffer
from slam_py.errors import InputError, os_problem, OutputError
from slam_py.fileio.logs import LaserRecord

LASER_TYPES = ('sensor_msgs/msg/LaserScan', 'sensor_msgs/msg/MultiEchoLaserScan')
ODOM_TYPE = 'nav_msgs/msg/Odometry'
TF_TYPE = 'tf2_msgs/msg/TFMessage'
SKIP_NO_ODOMETRY = 'no_odometry_at_stamp'
SKIP_STAMP_ORDER = 'stamp_not_increasing'
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
_LOG = logging.getLogger(__name__)
# How each kind of recording file begins (a rosbag2 folder holds one of the first two).
FILE_MAGIC = {b'\x89MCAP0\r\n': 'mcap', b'SQLite format 3\x00': 'sqlite3',
              b'#ROSBAG V2.0': 'ROS 1'}


class BagError(InputError):
    """A recording that cannot be replayed: unreadable, or missing what is needed."""


def check_recording(path: Path) -> None:
    """Raise BagError saying in words why path cannot be a recording, if it cannot."""
    if not path.exists():
        raise BagError(path, 'no such file or folder')
    if path.is_dir():
        if not (path / 'metadata.yaml').is_file():
            raise BagError(path, 'a folder without metadata.yaml, so not a rosbag2 recording')
        return
    try:
        with open(path, 'rb') as stream:
            head = stream.read(16)
    except OSError as err:
        raise BagError(path, f'cannot read the recording: {os_problem(err)}') from None
    if not head:
        raise BagError(path, 'an empty file, not a recording')
    if not any(head.startswith(magic) for magic in FILE_MAGIC):
        raise BagError(path, 'not a recording: neither rosbag2 (mcap, sqlite3) nor a ROS 1 '
                       'bag (text laser logs are known by their suffix: .clf, .log, .txt, '
                       '.dat)')


def open_recording(path: str | os.PathLike[str]) -> AnyReader:
    """Open a recording with rosbags, or raise BagError naming it and the problem."""
    path = Path(path)
    check_recording(path)
    try:
        reader = AnyReader([path], default_typestore=TYPESTORE)
        reader.open()
    except Exception as err:  # rosbags raises several types for unreadable files
        raise BagError(path, 'cannot open the recording (damaged or cut short?): '
                       + reader_problem(err)) from err
    return reader


def reader_problem(err: Exception) -> str:
    """Return what rosbags said went wrong, or what kind of unreadable data it met."""
    if type(err).__module__.startswith('rosbags') and str(err):
        return str(err).splitlines()[0]
    return f'unreadable data ({type(err).__name__})'  # struct, overflow, decode errors


def _finite(*values) -> bool:
    return all(math.isfinite(v) for v in values)


def _stamp(header) -> float:
    return to_seconds(header.stamp.sec, header.stamp.nanosec)


def _pose2(transform) -> np.ndarray:
    return np.array([transform.translation.x, transform.translation.y,
                     yaw_of(transform.rotation)])


def _frame(name: str) -> str:
    return name.lstrip('/')


@dataclass
class OdometryTrack:
    """Odometry poses over time, looked up by the TF buffer's rule (core.tf_buffer)."""

    stamps: np.ndarray
    poses: np.ndarray

    def at(self, stamp: float, tolerance: float) -> np.ndarray | None:
        """Return the pose at stamp, or None, exactly as the node's TfBuffer.odom_at would."""
        if len(self.stamps) == 0:
            return None
        return odometry_at(self.stamps, self.poses, stamp, tolerance).pose


@dataclass(frozen=True)
class BagContents:
    """What a recording offers: its topics with types, and message counts."""

    topics: dict[str, str]
    counts: dict[str, int]


class BagReader:
    """
    One recording opened for replay.

    :param path: a rosbag2 folder or file (sqlite3, mcap) or a ROS 1 .bag.
    :param scan_topic: the laser topic.
    :param odom_topic: a nav_msgs/Odometry topic, or None to read odom -> base_frame on /tf.
    :param use_odometry: False replays without odometry (slam_py's odometry-free mode).
    """

    def __init__(self, path: str | os.PathLike[str], *, scan_topic: str = '/scan',
                 odom_topic: str | None = None, odom_frame: str = 'odom',
                 base_frame: str = 'base_footprint', use_odometry: bool = True,
                 tolerance: float = 0.2) -> None:
        self.path = Path(path)
        self.scan_topic = scan_topic
        self.odom_topic = odom_topic
        self.odom_frame = _frame(odom_frame)
        self.base_frame = _frame(base_frame)
        self.use_odometry = use_odometry
        self.tolerance = tolerance
        self.skipped: Counter = Counter()
        self.read: Counter = Counter()  # messages read, by topic
        self._read_to_end: set[str] = set()
        self.ignored_transforms = 0  # odometry samples with NaN or infinite values
        self._reader = open_recording(self.path)
        counts: Counter = Counter()
        for c in self._reader.connections:  # a ROS 1 topic may have several connections
            counts[c.topic] += c.msgcount
        self.contents = BagContents({c.topic: c.msgtype for c in self._reader.connections},
                                    dict(counts))
        self._check_topics()

    def close(self) -> None:
        """Close the recording."""
        self._reader.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_topics(self) -> None:
        topics = self.contents.topics
        listing = ', '.join(f'{t} ({m})' for t, m in sorted(topics.items())) or 'none'
        if self.scan_topic not in topics:
            msg = f'{self.path}: no topic {self.scan_topic}; the recording has: {listing}'
            raise BagError(msg)
        if topics[self.scan_topic] not in LASER_TYPES:
            msg = (f'{self.path}: {self.scan_topic} is {topics[self.scan_topic]}, not a '
                   'LaserScan or MultiEchoLaserScan')
            raise BagError(msg)
        if self.use_odometry and self.odom_topic is not None and \
                topics.get(self.odom_topic) != ODOM_TYPE:
            msg = f'{self.path}: no nav_msgs/Odometry topic {self.odom_topic}; it has: {listing}'
            raise BagError(msg)
        if self.use_odometry and self.odom_topic is None and '/tf' not in topics:
            msg = (f'{self.path}: no /tf topic, so no {self.odom_frame} -> {self.base_frame} '
                   'odometry; pass --odom-topic or replay without odometry (--no-odometry)')
            raise BagError(msg)

    def message_counts(self) -> dict[str, dict[str, int]]:
        """Return, per topic read to its end, the messages the recording lists and read."""
        return {topic: {'listed': self.contents.counts.get(topic, 0), 'read': self.read[topic]}
                for topic in sorted(self._read_to_end)}

    def _messages(self, topics):
        connections = [c for c in self._reader.connections if c.topic in topics]
        try:
            for connection, timestamp, raw in self._reader.messages(connections=connections):
                msg = self._reader.deserialize(raw, connection.msgtype)
                self.read[connection.topic] += 1
                yield connection, timestamp, msg
        except BagError:
            raise
        except Exception as err:
            done = ', '.join(f'{self.read[t]} of {self.contents.counts.get(t, 0)} {t}'
                             for t in sorted(topics))
            raise BagError(self.path, f'the recording is damaged after {done} messages: '
                           f'{reader_problem(err)}') from err
        self._read_to_end.update(topics)

    def _static_tree(self) -> TfBuffer:
        """Return a TF buffer holding the recording's /tf_static tree."""
        tree = TfBuffer(self.odom_frame, self.base_frame, math.inf)
        if '/tf_static' in self.contents.topics:
            for _, _, msg in self._messages({'/tf_static'}):
                for t in msg.transforms:
                    q = t.transform.rotation
                    if not _finite(*_pose2(t.transform), q.x, q.y, q.z, q.w):
                        raise BagError(self.path, f'/tf_static: the transform '
                                       f'{t.header.frame_id} -> {t.child_frame_id} holds NaN '
                                       'or infinite values')
                    tree.add_static(t.header.frame_id, t.child_frame_id, _pose2(t.transform),
                                    z_down(t.transform.rotation))
        return tree

    def _odometry(self, tree) -> OdometryTrack:
        """Collect odom -> base_frame over the whole recording."""
        stamps, poses = [], []
        if self.odom_topic is not None:
            for _, _, msg in self._messages({self.odom_topic}):
                p = msg.pose.pose
                pose = [p.position.x, p.position.y, yaw_of(p.orientation)]
                if not _finite(*pose):
                    self.ignored_transforms += 1
                    continue
                stamps.append(_stamp(msg.header))
                poses.append(pose)
        else:
            frames = Counter()
            for _, _, msg in self._messages({'/tf'}):
                for t in msg.transforms:
                    parent, child = _frame(t.header.frame_id), _frame(t.child_frame_id)
                    frames[f'{parent} -> {child}'] += 1
                    if parent != self.odom_frame:
                        continue
                    # odom -> base_frame, or odom -> a static ancestor of base_frame
                    below = tree.pose_in(self.base_frame, child)
                    if below is None:
                        continue
                    pose = compose(_pose2(t.transform), below)
                    if not _finite(*pose):
                        self.ignored_transforms += 1
                        continue
                    stamps.append(_stamp(t.header))
                    poses.append(pose)
            if not stamps:
                seen = ', '.join(sorted(frames)) or 'none'
                msg = (f'{self.path}: /tf has no {self.odom_frame} -> {self.base_frame} '
                       f'transform (it has: {seen}); set base_frame/odom_frame, pass '
                       '--odom-topic, or replay without odometry (--no-odometry)')
                raise BagError(msg)
        if self.ignored_transforms:
            _LOG.warning('%s: %s: %d odometry samples with NaN or infinite values ignored',
                         self.path, self.odom_topic or '/tf', self.ignored_transforms)
        order = np.argsort(stamps, kind='stable')
        return OdometryTrack(np.array(stamps)[order], np.array(poses).reshape(-1, 3)[order])

    def records(self) -> Iterator[LaserRecord]:
        """Yield the scans in stamp order with odometry and mounting; skips are counted."""
        tree = self._static_tree()
        track = self._odometry(tree) if self.use_odometry else None
        mounts: dict[str, LaserMount] = {}
        last_stamp = -math.inf
        for connection, _, msg in self._messages({self.scan_topic}):
            stamp = _stamp(msg.header)
            if stamp <= last_stamp:
                self.skipped[SKIP_STAMP_ORDER] += 1
                continue
            frame = _frame(msg.header.frame_id)
            if frame not in mounts:
                mounts[frame] = self._mount(frame, tree)
            odom = None
            if track is not None:
                odom = track.at(stamp, self.tolerance)
                if odom is None:
                    self.skipped[SKIP_NO_ODOMETRY] += 1
                    continue
            last_stamp = stamp
            yield LaserRecord(stamp, _ranges(msg, connection.msgtype), _geometry(msg),
                              mounts[frame], odom)

    def _mount(self, frame: str, tree: TfBuffer) -> LaserMount:
        """Return the laser's pose in base_frame, upside down when its z axis points down."""
        if frame == self.base_frame or not frame:
            return LaserMount()
        found = tree.mount(frame)
        if found is None and not self.use_odometry and not tree.has_frame(frame):
            # A hand-held scanner: no robot, no odometry, nothing says where the laser sits.
            _LOG.warning('%s: no transform places laser frame %r; without odometry it is '
                         'taken as the base frame', self.path, frame)
            return LaserMount()
        if found is None:
            msg = (f'{self.path}: no static transform from {self.base_frame} to the laser '
                   f'frame {frame!r} on /tf_static')
            raise BagError(msg)
        (x, y, yaw), flipped = found
        return LaserMount(float(x), float(y), float(yaw), upside_down=flipped)


def _geometry(msg) -> ScanGeometry:
    return ScanGeometry(float(msg.angle_min), float(msg.angle_increment), float(msg.range_min),
                        float(msg.range_max), float(msg.angle_max))


def _ranges(msg, msgtype: str) -> np.ndarray:
    if msgtype == 'sensor_msgs/msg/MultiEchoLaserScan':
        return np.array([e.echoes[0] if len(e.echoes) else np.nan for e in msg.ranges])
    return np.asarray(msg.ranges, dtype=float)


class _Messages:
    """Build the messages of one typestore (ROS 2 Jazzy or ROS 1 Noetic)."""

    def __init__(self, ros1: bool) -> None:
        self.ros1 = ros1
        self.store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)
        if TF_TYPE not in self.store.types:  # Noetic's store lacks tf2_msgs
            self.store.register(get_types_from_msg(
                'geometry_msgs/TransformStamped[] transforms', TF_TYPE))
        self.t = self.store.types

    def header(self, stamp: float, frame: str, seq: int = 0):
        sec, nanosec = sec_nanosec(stamp)
        stamp_msg = self.t['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec)
        if self.ros1:
            return self.t['std_msgs/msg/Header'](seq=seq, stamp=stamp_msg, frame_id=frame)
        return self.t['std_msgs/msg/Header'](stamp=stamp_msg, frame_id=frame)

    def transform(self, stamp, parent, child, pose, upside_down=False):
        qx, qy, qz, qw = quaternion_of(float(pose[2]), upside_down)
        t = self.t
        return t['geometry_msgs/msg/TransformStamped'](
            header=self.header(stamp, parent), child_frame_id=child,
            transform=t['geometry_msgs/msg/Transform'](
                translation=t['geometry_msgs/msg/Vector3'](x=float(pose[0]), y=float(pose[1]),
                                                           z=0.0),
                rotation=t['geometry_msgs/msg/Quaternion'](x=qx, y=qy, z=qz, w=qw)))

    def tf(self, transforms):
        return self.t[TF_TYPE](transforms=transforms)

    def scan(self, rec: LaserRecord, frame: str, seq: int):
        g = rec.geometry
        n = len(rec.ranges)
        angle_max = g.angle_min + g.angle_increment * (n - 1)
        return self.t['sensor_msgs/msg/LaserScan'](
            header=self.header(rec.stamp, frame, seq), angle_min=g.angle_min,
            angle_max=angle_max, angle_increment=g.angle_increment, time_increment=0.0,
            scan_time=0.0, range_min=g.range_min, range_max=g.range_max,
            ranges=np.asarray(rec.ranges, dtype=np.float32),
            intensities=np.zeros(0, dtype=np.float32))

    def serialize(self, msg, msgtype: str):
        if self.ros1:
            return self.store.serialize_ros1(msg, msgtype)
        return self.store.serialize_cdr(msg, msgtype)


def write_recording(path: str | os.PathLike[str], records, *, storage: str = 'mcap',
                    scan_topic: str = '/scan', laser_frame: str = 'laser',
                    base_frame: str = 'base_footprint', odom_frame: str = 'odom') -> int:
    """
    Write scans with their odometry and laser mounting as a recording; return the scan count.

    :param storage: 'mcap' or 'sqlite3' (rosbag2), or 'ros1' (a ROS 1 .bag).
    """
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin, Writer as Writer2

    ros1 = storage == 'ros1'
    make = _Messages(ros1)
    path = Path(path)
    if path.exists() or path.is_symlink():
        raise InputError(path, 'already exists; a new recording is written, never over one')
    try:  # written in a hidden folder beside it, then moved into place whole
        path.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=path.parent, prefix='.slam_py-writing-'))
    except (FileExistsError, NotADirectoryError):
        raise InputError(path, 'cannot be made: a file is in its path') from None
    except OSError as err:
        raise OutputError(path, f'cannot write: {os_problem(err)}') from err
    try:
        target = staging / path.name
        if ros1:
            writer = Writer1(target)
        else:
            plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
            writer = Writer2(target, version=9, storage_plugin=plugin)
        count = _write_records(writer, make, records, ros1, scan_topic, laser_frame,
                               base_frame, odom_frame)
        os.rename(target, path)
    except OSError as err:
        raise OutputError(path, f'cannot write: {os_problem(err)}') from err
    except Exception as err:  # rosbags' WriterError wraps a full disk, for one
        if not type(err).__module__.startswith('rosbags'):
            raise
        problem = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise OutputError(path, f'cannot write: {problem}') from err
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return count


def _write_records(writer, make: _Messages, records, ros1: bool, scan_topic: str,
                   laser_frame: str, base_frame: str, odom_frame: str) -> int:
    """Write the connections and every record; return the scan count."""
    count = 0
    with writer:
        laser_type = 'sensor_msgs/msg/LaserScan'
        scans = writer.add_connection(scan_topic, laser_type, typestore=make.store)
        tf = writer.add_connection('/tf', TF_TYPE, typestore=make.store)
        kwargs = {'latching': 1} if ros1 else {}
        static = writer.add_connection('/tf_static', TF_TYPE, typestore=make.store, **kwargs)
        for rec in records:
            stamp_ns = to_nanoseconds(rec.stamp)
            if count == 0:
                mount = rec.mount
                msg = make.tf([make.transform(rec.stamp, base_frame, laser_frame,
                                              (mount.x, mount.y, mount.yaw),
                                              mount.upside_down)])
                writer.write(static, stamp_ns, make.serialize(msg, TF_TYPE))
            if rec.odom_pose is not None:
                msg = make.tf([make.transform(rec.stamp, odom_frame, base_frame,
                                              rec.odom_pose)])
                writer.write(tf, stamp_ns, make.serialize(msg, TF_TYPE))
            writer.write(scans, stamp_ns,
                         make.serialize(make.scan(rec, laser_frame, count), laser_type))
            count += 1
    return count
