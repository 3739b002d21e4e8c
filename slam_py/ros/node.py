"""
The slam_toolbox-compatible node: async_slam_toolbox_node and sync_slam_toolbox_node.

Threads: rclpy callbacks only store messages (scans into the queue, transforms into the
TF buffer); one worker thread runs the Mapper on queued scans; a timer publishes map -> odom;
a map thread, woken every map_update_interval, builds the map from a snapshot taken under a
short lock and publishes it, so a large map never stalls scan processing. The numba kernels
release the GIL.
"""

from __future__ import annotations

from collections import Counter, deque
import json
import logging
from pathlib import Path
import sys
import threading
import time

from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import MapMetaData, OccupancyGrid
from nav_msgs.srv import GetMap
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy, HistoryPolicy, qos_profile_sensor_data, QoSProfile, ReliabilityPolicy)
from sensor_msgs.msg import LaserScan
from slam_py.core.grid import MapBuilder, OccupancyGrid as CoreGrid
from slam_py.core.mapper import Mapper
from slam_py.core.scan import LaserMount
from slam_py.core.se2 import z_down
from slam_py.core.tf_buffer import TfBuffer
from slam_py.fileio.outputs import write_map
from slam_py.fileio.posegraph import GraphFileError, read_pose_graph, write_pose_graph
from slam_py.params import DEFAULT_NODE_NAME, ParameterError
from slam_py.ros import conversions as conv
from slam_py.ros.parameters import declare_slam_parameters, RosLogHandler
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import MarkerArray

PROCESSING_MODES = ('async', 'sync')
TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
TF_STATIC_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL,
                           history=HistoryPolicy.KEEP_LAST)
MAP_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
SYNC_QUEUE_LIMIT = 10000  # a bound on memory if processing falls far behind
QUEUE_REPORTS = (100, 1000, 5000)  # sync queue lengths that are reported
WARN_PERIOD_S = 5.0


def _npz(stem: str) -> Path:
    """Return a pose-graph path: the stem with .npz added unless it has it."""
    return Path(stem if stem.endswith('.npz') else stem + '.npz')


class SlamToolboxNode(Node):
    """
    The node, named slam_toolbox by default so slam_toolbox's YAML files apply unchanged.

    :param processing: 'async' (newest scan, drop the rest) or 'sync' (every scan in order).
    """

    def __init__(self, processing: str = 'async', **kwargs) -> None:
        if processing not in PROCESSING_MODES:
            msg = f'processing must be one of {PROCESSING_MODES}, not {processing!r}'
            raise ValueError(msg)
        super().__init__(kwargs.pop('node_name', DEFAULT_NODE_NAME), **kwargs)
        self.processing = processing
        self._log_handler = RosLogHandler(self)
        logging.getLogger('slam_py').addHandler(self._log_handler)
        logging.getLogger('slam_py').setLevel(logging.INFO)
        try:
            self.params = declare_slam_parameters(self)
        except ParameterError:
            self._detach_log_handler()
            raise
        p = self.params
        if p.debug_logging:  # the ROS logger and the core's Python loggers it forwards
            self.get_logger().set_level(rclpy.logging.LoggingSeverity.DEBUG)
            logging.getLogger('slam_py').setLevel(logging.DEBUG)
        self.stats: Counter = Counter()
        self.tf_buffer = TfBuffer(p.odom_frame, p.base_frame, p.tf_buffer_duration)
        self.mapper = Mapper(p)
        self._mapper_lock = threading.Lock()
        self._map_builder = MapBuilder(CoreGrid.from_params(p))
        self._map_lock = threading.Lock()
        self._map_msg: OccupancyGrid | None = None
        self._grid_map = None
        self._published_snapshot = None
        self._queue: deque = deque(maxlen=1 if processing == 'async' else SYNC_QUEUE_LIMIT)
        self._wake = threading.Condition()
        self._running = True
        self._paused = False
        self._last_scan_stamp: float | None = None
        self._newest_scan_stamp = float('-inf')
        self._last_warn: dict[str, float] = {}
        self._map_due = threading.Event()
        self._make_interfaces()
        self._load_start_map()
        self._worker = threading.Thread(target=self._work, name='slam_py_scans', daemon=True)
        self._worker.start()
        self._mapper_thread = threading.Thread(target=self._map_work, name='slam_py_map',
                                               daemon=True)
        self._mapper_thread.start()
        self.get_logger().info(
            f'slam_py {processing} node up: mode {p.mode}, scans from {p.scan_topic}, frames '
            f'{p.map_frame} -> {p.odom_frame} -> {p.base_frame}'
            + ('' if p.use_odometry else ' (no odometry: slam_py publishes odom -> base)'))

    # -- set-up ------------------------------------------------------------------------------

    def _make_interfaces(self) -> None:
        p = self.params
        inputs = MutuallyExclusiveCallbackGroup()
        self.create_subscription(LaserScan, p.scan_topic, self._on_scan, qos_profile_sensor_data,
                                 callback_group=inputs)
        self.create_subscription(TFMessage, '/tf', self._on_tf, TF_QOS, callback_group=inputs)
        self.create_subscription(TFMessage, '/tf_static', self._on_tf_static, TF_STATIC_QOS,
                                 callback_group=inputs)
        self.tf_pub = self.create_publisher(TFMessage, '/tf', TF_QOS)
        self.map_pub = self.create_publisher(OccupancyGrid, p.map_name, MAP_QOS)
        self.meta_pub = self.create_publisher(MapMetaData, p.map_name + '_metadata', MAP_QOS)
        self.pose_pub = self.create_publisher(PoseWithCovarianceStamped, 'pose', 10)
        self.graph_pub = self.create_publisher(MarkerArray, 'slam_toolbox/graph_visualization',
                                               1)
        self.loop_pub = self.create_publisher(String, 'slam_toolbox/loop_closure_diagnostics', 50)
        services = MutuallyExclusiveCallbackGroup()
        for name, kind, handler in (
                ('pause_new_measurements', SetBool, self._srv_pause),
                ('save_map', Trigger, self._srv_save_map),
                ('serialize_map', Trigger, self._srv_serialize),
                ('deserialize_map', Trigger, self._srv_deserialize),
                ('dynamic_map', GetMap, self._srv_dynamic_map),
                ('reset', Trigger, self._srv_reset),
                ('clear_queue', Trigger, self._srv_clear_queue)):
            self.create_service(kind, f'slam_toolbox/{name}', handler, callback_group=services)
        if p.transform_publish_period > 0:
            self.create_timer(p.transform_publish_period, self._publish_map_to_odom,
                              callback_group=MutuallyExclusiveCallbackGroup())
        self.create_timer(p.map_update_interval, self._map_due.set,
                          callback_group=MutuallyExclusiveCallbackGroup())

    def _load_start_map(self) -> None:
        """Continue a serialized map named by map_file_name, if any."""
        if not self.params.map_file_name:
            return
        path = _npz(self.params.map_file_name)
        try:
            self._restore(path)
            self.get_logger().info(f'continuing the map in {path}')
        except (GraphFileError, OSError) as err:
            self.get_logger().error(f'map_file_name: {err}; starting a new map')

    # -- callbacks: store only ---------------------------------------------------------------

    def _on_scan(self, msg: LaserScan) -> None:
        self.stats['scans_received'] += 1
        self._newest_scan_stamp = max(self._newest_scan_stamp,
                                      conv.stamp_to_seconds(msg.header.stamp))
        if self._paused:
            self.stats['scans_paused'] += 1
            return
        with self._wake:
            if len(self._queue) == self._queue.maxlen:
                self.stats['scans_dropped_busy'] += 1
            self._queue.append(msg)
            waiting = len(self._queue)
            self.stats['queue_peak'] = max(self.stats['queue_peak'], waiting)
            if self.processing == 'sync' and waiting in QUEUE_REPORTS:
                self.get_logger().warning(f'{waiting} scans queued behind processing')
            self._wake.notify()

    def _on_tf(self, msg: TFMessage) -> None:
        for t in msg.transforms:
            stamp = conv.stamp_to_seconds(t.header.stamp)
            if self.tf_buffer.add(stamp, t.header.frame_id, t.child_frame_id,
                                  conv.transform_pose2(t.transform)):
                self.get_logger().warning(
                    'time went backwards on /tf (a restarted recording?): TF buffer cleared')

    def _on_tf_static(self, msg: TFMessage) -> None:
        for t in msg.transforms:
            self.tf_buffer.add_static(t.header.frame_id, t.child_frame_id,
                                      conv.transform_pose2(t.transform),
                                      z_down(t.transform.rotation))

    # -- the worker: scans through the Mapper ------------------------------------------------

    def _work(self) -> None:
        while self._running:
            with self._wake:
                while self._running and not self._queue:
                    self._wake.wait(0.2)
                if not self._running:
                    return
                msg = self._queue.popleft()
            try:
                self._process(msg)
            except Exception as err:  # keep the node alive; a bad scan is counted
                self.stats['scans_failed'] += 1
                self.get_logger().error(f'scan processing failed: {err!r}')

    def _warn(self, key: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last_warn.get(key, -1e9) >= WARN_PERIOD_S:
            self._last_warn[key] = now
            self.get_logger().warning(text)

    def _wait_for(self, ready, stamp: float, timeout: float):
        """
        Poll ready() until it returns a value, or give up after timeout.

        The wait ends after timeout wall seconds, or as soon as the scan stream itself has
        moved more than timeout past the scan (the transform would be late anyway), so a
        queue of scans behind a gap in TF is dropped at once instead of one timeout each.
        """
        deadline = time.monotonic() + timeout
        while True:
            value = ready()
            if (value is not None or time.monotonic() >= deadline or not self._running
                    or self._newest_scan_stamp - stamp > timeout):
                return value
            time.sleep(0.005)

    def _process(self, msg: LaserScan) -> None:
        p = self.params
        stamp = conv.stamp_to_seconds(msg.header.stamp)
        if self._last_scan_stamp is not None and stamp < self._last_scan_stamp - 1e-6:
            self.get_logger().warning('time went backwards on the scans: filter clock restarted')
            with self._mapper_lock:
                self.mapper.filter.restart_clock(stamp)
        mount = self._wait_for(lambda: self.tf_buffer.mount(msg.header.frame_id), stamp,
                               p.transform_timeout)
        if mount is None:
            self.stats['scans_dropped_no_mount'] += 1
            self._warn('mount', f'dropping scans: no static transform {p.base_frame} -> '
                                f'{msg.header.frame_id} on /tf_static')
            return
        odom = None
        if p.use_odometry:
            self._wait_for(lambda: self._odometry_at(stamp), stamp, p.transform_timeout)
            lookup = self.tf_buffer.odom_at(stamp, p.transform_timeout)
            if lookup.pose is None:
                self.stats['scans_dropped_no_odometry'] += 1
                self._warn('odom', f'dropping scans: no {p.odom_frame} -> {p.base_frame} at '
                                   f'{stamp:.3f}: {lookup.reason} (gap {lookup.gap:.3f} s)')
                return
            odom = lookup.pose
        ranges, geometry = conv.scan_arrays(msg)
        (x, y, yaw), flipped = mount
        with self._mapper_lock:
            result = self.mapper.process_ranges(ranges, geometry, odom, stamp,
                                                mount=LaserMount(x, y, yaw, flipped))
        self._last_scan_stamp = stamp if self._last_scan_stamp is None else max(
            stamp, self._last_scan_stamp)
        self.stats['scans_processed'] += 1
        if not result.accepted:
            return
        self.stats['scans_accepted'] += 1
        ros_stamp = msg.header.stamp
        self.pose_pub.publish(conv.pose_message(
            result.pose, result.covariance, p.map_frame, ros_stamp,
            p.position_covariance_scale, p.yaw_covariance_scale))
        for record in result.loop_candidates:  # accepted and rejected, with the gate
            self.loop_pub.publish(String(data=json.dumps(record.as_dict())))
        if not p.use_odometry:
            self.tf_pub.publish(TFMessage(transforms=[conv.make_transform(
                p.odom_frame, p.base_frame, result.odom_pose, ros_stamp)]))

    def _odometry_at(self, stamp: float):
        """Return True once the TF buffer holds odometry at or after stamp, else None."""
        latest = self.tf_buffer.latest_stamp()
        return True if latest is not None and latest >= stamp else None

    # -- timers: TF and map ------------------------------------------------------------------

    def _publish_map_to_odom(self) -> None:
        if self._last_scan_stamp is None:
            return  # nothing before the first scan
        stamp = conv.seconds_to_stamp(self._last_scan_stamp + self.params.transform_timeout)
        self.tf_pub.publish(TFMessage(transforms=[conv.make_transform(
            self.params.map_frame, self.params.odom_frame, self.mapper.map_to_odom, stamp)]))

    def _map_work(self) -> None:
        """Build and publish the map whenever the map_update_interval timer says so."""
        while self._running:
            if self._map_due.wait(0.2):
                self._map_due.clear()
                try:
                    self.publish_map()
                except Exception as err:  # keep the node alive
                    self.get_logger().error(f'map update failed: {err!r}')

    def publish_map(self) -> OccupancyGrid | None:
        """Build the map from a snapshot (off the scan path) and publish it if it changed."""
        with self._mapper_lock:
            snapshot = self.mapper.map_snapshot()
            edges = [(e.a, e.b, e.kind) for e in self.mapper.graph.edges]
        key = (snapshot[0], len(snapshot[2]))
        if not snapshot[2] or key == self._published_snapshot:
            return self._map_msg
        with self._map_lock:
            grid_map = self._map_builder.update(*snapshot)
            stamp = self.get_clock().now().to_msg()
            msg, info = conv.map_messages(grid_map, self.params.map_frame, stamp)
            self._map_msg, self._grid_map = msg, grid_map
            self._published_snapshot = key
        self.map_pub.publish(msg)
        self.meta_pub.publish(info)
        self.graph_pub.publish(conv.graph_markers(snapshot[1], edges, self.params.map_frame,
                                                  stamp))
        return msg

    # -- services ----------------------------------------------------------------------------

    def _srv_pause(self, request, response):
        self._paused = bool(request.data)
        response.success = True
        response.message = 'paused' if self._paused else 'processing new measurements'
        return response

    def _srv_save_map(self, request, response):
        stem = Path(self.get_parameter('map_save_path').value)
        if self.publish_map() is None:
            response.success, response.message = False, 'no map yet'
            return response
        with self._map_lock:
            grid_map = self._grid_map  # the map publish_map just built or found current
        try:
            pgm, yaml_path = write_map(grid_map, stem.parent, stem.name)
        except OSError as err:
            response.success, response.message = False, f'cannot write {stem}: {err}'
            return response
        response.success, response.message = True, f'{pgm.resolve()} {yaml_path.resolve()}'
        return response

    def _srv_serialize(self, request, response):
        path = _npz(self.get_parameter('posegraph_path').value)
        try:
            with self._mapper_lock:
                record = self.mapper.pose_graph_file()
            written = write_pose_graph(path, record)
        except OSError as err:
            response.success, response.message = False, f'cannot write {path}: {err}'
            return response
        response.success, response.message = True, str(written.resolve())
        return response

    def _restore(self, path: Path) -> None:
        record = read_pose_graph(path)  # refuses a bad file before anything changes
        mapper = Mapper.from_pose_graph(record, self.params)
        self._replace_mapper(mapper)

    def _replace_mapper(self, mapper: Mapper) -> None:
        """Swap in another Mapper (reset, deserialize) and start the map over with it."""
        with self._mapper_lock, self._map_lock:
            self.mapper = mapper
            self._map_builder = MapBuilder(CoreGrid.from_params(self.params))
            self._published_snapshot = None
            self._map_msg = self._grid_map = None

    def _srv_deserialize(self, request, response):
        path = _npz(self.get_parameter('posegraph_path').value)
        try:
            self._restore(path)
        except (GraphFileError, OSError) as err:
            response.success, response.message = False, str(err)
            return response
        response.success, response.message = True, f'continuing the map in {path.resolve()}'
        return response

    def _srv_dynamic_map(self, request, response):
        msg = self.publish_map()
        if msg is not None:
            response.map = msg
        return response

    def _srv_reset(self, request, response):
        self._replace_mapper(Mapper(self.params))
        self.tf_buffer.clear()
        self._last_scan_stamp = None
        response.success, response.message = True, 'map cleared'
        return response

    def _srv_clear_queue(self, request, response):
        with self._wake:
            dropped = len(self._queue)
            self._queue.clear()
        response.success, response.message = True, f'{dropped} queued scans dropped'
        return response

    # -- shutdown ----------------------------------------------------------------------------

    def queue_length(self) -> int:
        """Return the number of scans waiting to be processed."""
        return len(self._queue)

    def _detach_log_handler(self) -> None:
        logging.getLogger('slam_py').removeHandler(self._log_handler)

    def destroy_node(self) -> None:
        if hasattr(self, 'stats'):
            line = 'slam_py stats: ' + json.dumps(dict(self.stats))
            if self.context.ok():
                self.get_logger().info(line)
            else:  # shut down by a signal: rosout is gone, stderr is not
                print(line, file=sys.stderr)
        self._running = False
        with self._wake:
            self._wake.notify_all()
        for thread in (getattr(self, '_worker', None), getattr(self, '_mapper_thread', None)):
            if thread is not None:
                thread.join(timeout=5.0)
        self._detach_log_handler()
        super().destroy_node()


def spin_until_shutdown(make_node, args: list[str] | None = None) -> int:
    """
    Run one node the rclpy way (Humble to Jazzy) until shut down; return the exit status.

    rclpy.init, spin, then destroy and try_shutdown whatever happened. A bad parameter while
    the node is made ends with its message and status 2; an error while it runs is not a
    refusal to start and propagates with its traceback. rclpy's MultiThreadedExecutor costs
    more than it gives here: callbacks only store messages, and scans and maps have threads
    of their own.
    """
    rclpy.init(args=args)
    node = None
    try:
        try:
            node = make_node()
        except (ParameterError, ValueError) as err:
            print(f'slam_py: refusing to start: {err}', file=sys.stderr)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def main(args: list[str] | None = None, processing: str = 'async') -> int:
    """Run the SLAM node until shut down; return the process exit status."""
    return spin_until_shutdown(lambda: SlamToolboxNode(processing), args)


def main_async(args: list[str] | None = None) -> None:
    """Entry point of async_slam_toolbox_node."""
    sys.exit(main(args, 'async'))


def main_sync(args: list[str] | None = None) -> None:
    """Entry point of sync_slam_toolbox_node."""
    sys.exit(main(args, 'sync'))
