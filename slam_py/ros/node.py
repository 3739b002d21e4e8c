"""
The slam_toolbox-compatible node: async_slam_toolbox_node and sync_slam_toolbox_node.

A lifecycle node, as slam_toolbox's are on Jazzy (see SlamToolboxNode), serving
slam_toolbox's service types. Threads: rclpy callbacks only store messages (scans into the
queue, transforms into the TF buffer); one worker thread runs the Mapper on queued scans
(match against the running chain, add the node); a loop-closer thread runs each new node's
loop search and the solves of its loops in the background (core/loop_closer.py, as
Cartographer does), so a scan never waits for a loop match or a solve; a timer publishes
map -> odom; a map thread, woken every map_update_interval, builds the map from a snapshot
taken under a short lock and publishes it, so a large map never stalls scan processing. The
numba kernels release the GIL; GTSAM's calls hold it (an iSAM2 update of a large graph
stalls every other thread for its length), and each thread's Python holds it for the
interpreter's switch interval before another may take it. The scan thread takes it again
after every kernel, so the node shortens that interval (GIL_SWITCH_INTERVAL_S): a scan
waits less for the loop closer's Python.
"""

from __future__ import annotations

from collections import Counter, deque
import dataclasses
import json
import logging
import math
from pathlib import Path
import sys
import threading
import time

from geometry_msgs.msg import PoseWithCovarianceStamped
from lifecycle_msgs.msg import Transition
from nav_msgs.msg import MapMetaData, OccupancyGrid
from nav_msgs.srv import GetMap
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import LaserScan
from slam_py.core.grid import MapBuilder, OccupancyGrid as CoreGrid
from slam_py.core.localizer import start_pose
from slam_py.core.loop_closer import (LoopCloser, lower_thread_priority,
                                      thread_priority_unsupported)
from slam_py.core.mapper import Mapper
from slam_py.core.scan import LaserMount
from slam_py.core.se2 import z_down
from slam_py.core.tf_buffer import TfBuffer
from slam_py.core.warmup import warm_up_kernels
from slam_py.errors import debug_requested, run_guarded
from slam_py.fileio.outputs import write_map
from slam_py.fileio.posegraph import GraphFileError, read_pose_graph, write_pose_graph
from slam_py.gcpolicy import LongLivedFreezer
from slam_py.params import DEFAULT_NODE_NAME, ParameterError
from slam_py.ros import conversions as conv
from slam_py.ros.common import MAP_QOS, spin_until_shutdown, TF_QOS, TF_STATIC_QOS
from slam_py.ros.localization import DIAGNOSTICS_TOPIC, LocalizationSupport
from slam_py.ros.parameters import declare_slam_parameters, RosLogHandler
from slam_toolbox.srv import (
    Clear, ClearQueue, DeserializePoseGraph, LoopClosure, Pause, Reset, SaveMap,
    SerializePoseGraph, ToggleInteractive)
from std_msgs.msg import String
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import MarkerArray

PROCESSING_MODES = ('async', 'sync')
SYNC_QUEUE_LIMIT = 10000  # a bound on memory if processing falls far behind
QUEUE_REPORTS = (100, 1000, 5000)  # sync queue lengths that are reported
WARN_PERIOD_S = 5.0
ARRIVAL_POLL_S = 0.05  # a waiting scan re-checks at least this often (shutdown, deadlines)
GIL_SWITCH_INTERVAL_S = 0.0005  # Python's default, 0.005 s, on each of a scan's GIL waits
# Lifecycle transitions by label (lifecycle_msgs/Transition), for requests that name one.
TRANSITION_IDS = {
    'configure': Transition.TRANSITION_CONFIGURE, 'cleanup': Transition.TRANSITION_CLEANUP,
    'activate': Transition.TRANSITION_ACTIVATE, 'deactivate': Transition.TRANSITION_DEACTIVATE,
    'shutdown': Transition.TRANSITION_ACTIVE_SHUTDOWN}
TRANSITION_LABELS = {v: k for k, v in TRANSITION_IDS.items()}


def _npz(stem: str) -> Path:
    """Return a pose-graph path: the stem with .npz added unless it has it."""
    return Path(stem if stem.endswith('.npz') else stem + '.npz')


class SlamToolboxNode(LocalizationSupport, LifecycleNode):
    """
    The node, named slam_toolbox by default so slam_toolbox's YAML files apply unchanged.

    A lifecycle node as slam_toolbox's are on Jazzy: configure makes the mapper, the TF
    buffer, publishers, services and worker threads; activate starts scan processing and
    the map -> odom and map publications; deactivate stops them; cleanup frees the mapper;
    shutdown cleans up from any state. In mode localization (localization_slam_toolbox_node,
    or deserialize_map LOCALIZE_AT_POSE) the engine is a Localizer on the saved map
    (ros/localization.py). With ``autostart`` (a slam_py extension, default
    true) and without ``use_lifecycle_manager`` the node configures and activates itself
    at start, so ``ros2 run`` maps at once; a configure or activate request that finds it
    already there (slam_toolbox's launch files send both) is answered as done.

    :param processing: 'async' (newest scans, drop the rest) or 'sync' (every scan in order).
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
        self._configured = False
        self._active = False
        self._autostarted = False
        self._entities: list = []  # what configure made and cleanup destroys
        self._scan_sub = None
        self._running = False
        self._worker = self._mapper_thread = self._loop_thread = None
        self._loop_busy = self._scan_busy = False
        self._paused = False
        change_state = self._service_change_state
        self._answer_transition = change_state.callback
        change_state.callback = self._on_change_state
        self._localizing = p.mode == 'localization'
        if p.use_lifecycle_manager:
            self.get_logger().info(
                "use_lifecycle_manager: waiting unconfigured for Nav2's lifecycle manager. "
                'slam_py creates no bond (no bond package here): give the manager '
                'bond_timeout 0.0, or it gives up on this node')
        elif p.autostart:
            self._autostarted = True
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()
        else:
            self.get_logger().info(
                'autostart false: unconfigured until a lifecycle transition '
                f'(ros2 lifecycle set {self.get_fully_qualified_name()} configure)')

    # -- lifecycle ---------------------------------------------------------------------------

    @property
    def lifecycle_state(self) -> str:
        """Return the current lifecycle state's label: unconfigured, inactive, active..."""
        return self._state_machine.current_state[1]

    def _on_change_state(self, request, response):
        """
        Answer a change_state request, which rclpy would raise on if it is not available.

        A configure or activate that finds the node already past it because it started
        itself (autostart) is answered as done; any other unavailable transition is refused
        with a warning, and the node keeps running.
        """
        available = {t[0]: t for t in self._state_machine.available_transitions}
        by_label = {t[1]: t[0] for t in available.values()}
        label = request.transition.label
        wanted = by_label.get(label, TRANSITION_IDS.get(label)) if label else \
            request.transition.id
        if wanted in available:
            return self._answer_transition(request, response)
        state = self.lifecycle_state
        name = label or TRANSITION_LABELS.get(wanted, str(wanted))
        done = ((wanted == Transition.TRANSITION_CONFIGURE and state in ('inactive', 'active'))
                or (wanted == Transition.TRANSITION_ACTIVATE and state == 'active'))
        if done and self._autostarted:
            self.get_logger().info(f'{name}: already {state} (autostart); answered as done')
            response.success = True
        else:
            self.get_logger().warning(f'lifecycle transition {name} is not available from '
                                      f'state {state}; refused')
            response.success = False
        return response

    def on_configure(self, state) -> TransitionCallbackReturn:
        """Make the mapper, TF buffer, publishers, services and worker threads."""
        p = self.params
        self._warm_up(p)
        self.tf_buffer = TfBuffer(p.odom_frame, p.base_frame, p.tf_buffer_duration)
        self.mapper = None if self._localizing else Mapper(p, **self._mapping(p))
        self._initialpose_sub = None
        self._mapper_lock = threading.Lock()
        self._map_builder = MapBuilder(CoreGrid.from_params(p))
        self._map_lock = threading.Lock()
        self._map_msg: OccupancyGrid | None = None
        self._map_info = self._grid_map = None
        self._published_snapshot = self._built_snapshot = None
        self._queue: deque = deque(
            maxlen=p.scan_queue_size if self.processing == 'async' else SYNC_QUEUE_LIMIT)
        self._wake = threading.Condition()
        # Counts transforms and scans as they arrive: a scan waiting for its transforms
        # wakes on the message it waits for (_wait_for), not on a polling period.
        self._arrivals = threading.Condition()
        self._arrival_count = 0
        self._running = True
        self._last_scan_stamp: float | None = None
        self._newest_scan_stamp = float('-inf')
        self._last_warn: dict[str, float] = {}
        self._map_due = threading.Event()
        self._loops_due = threading.Event()
        self._retired: list = []  # mappers replaced by reset or deserialize, to be closed
        self.background_thread_ids: dict[str, int] = {}  # thread name -> its native id
        self._make_interfaces()
        self._freeze = LongLivedFreezer()  # the map's objects leave the full collections
        self._load_start_map()
        sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL_S))
        self._worker = threading.Thread(target=self._work, name='slam_py_scans', daemon=True)
        self._worker.start()
        self._mapper_thread = threading.Thread(target=self._map_work, name='slam_py_map',
                                               daemon=True)
        self._mapper_thread.start()
        self._loop_thread = threading.Thread(target=self._loop_work, name='slam_py_loops',
                                             daemon=True)
        self._loop_thread.start()
        self._configured = True
        self.get_logger().info(
            f'slam_py {self.processing} node configured: mode {p.mode}, scans from '
            f'{p.scan_topic}, frames {p.map_frame} -> {p.odom_frame} -> {p.base_frame}'
            + ('' if p.use_odometry else ' (no odometry: slam_py publishes odom -> base)'))
        return TransitionCallbackReturn.SUCCESS

    def _warm_up(self, params) -> None:
        """Load the numba kernels now, not on the first scans (core/warmup.py)."""
        try:
            seconds = warm_up_kernels(params)
        except Exception as err:  # the scans load them instead; never fail the configure
            self.get_logger().warning(f'kernel warm-up failed ({err!r}): the first scans '
                                      'load the kernels instead')
            return
        log = self.get_logger().info if seconds >= 1.0 else self.get_logger().debug
        log(f'numba kernels loaded in {seconds:.1f} s (compiled where none was cached)')

    def on_activate(self, state) -> TransitionCallbackReturn:
        """Start taking scans and publishing map -> odom and the map."""
        result = super().on_activate(state)
        self._scan_sub = self.create_subscription(
            LaserScan, self.params.scan_topic, self._on_scan, qos_profile_sensor_data,
            callback_group=self._inputs)
        self._active = True
        self._map_due.set()
        self.get_logger().info(f'slam_py {self.processing} node up (active)')
        return result

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        """Stop taking scans and publishing; the map is kept."""
        self._active = False
        if self._scan_sub is not None:
            self.destroy_subscription(self._scan_sub)
            self._scan_sub = None
        with self._wake:
            self._queue.clear()
        self.get_logger().info('deactivated: scans and map -> odom stopped, map kept')
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        """Free the mapper and everything configure made."""
        self._teardown()
        self.get_logger().info('cleaned up: unconfigured')
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        """Clean up from any state."""
        if self._active:
            self.on_deactivate(state)
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def _teardown(self) -> None:
        self._active = False
        self._stop_threads()
        for kind, entity in reversed(self._entities):
            getattr(self, f'destroy_{kind}')(entity)
        self._entities.clear()
        if self._configured:
            self._retired.append(self.mapper)
            self._close_retired()  # the threads are stopped: nothing solves any more
            self.mapper = None
            self._freeze.release()
            self._map_builder = self._map_msg = self._grid_map = None
        self._configured = False

    def _stop_threads(self) -> None:
        self._running = False
        if self._configured:
            with self._wake:
                self._wake.notify_all()
        for thread in (self._worker, self._mapper_thread, self._loop_thread):
            if thread is not None:
                thread.join(timeout=5.0)
        self._worker = self._mapper_thread = self._loop_thread = None

    # -- set-up ------------------------------------------------------------------------------

    def _keep(self, kind: str, entity):
        self._entities.append((kind, entity))
        return entity

    def _make_interfaces(self) -> None:
        p = self.params
        self._inputs = MutuallyExclusiveCallbackGroup()
        for topic, handler, qos in (('/tf', self._on_tf, TF_QOS),
                                    ('/tf_static', self._on_tf_static, TF_STATIC_QOS)):
            self._keep('subscription', self.create_subscription(
                TFMessage, topic, handler, qos, callback_group=self._inputs))

        def publisher(kind, topic, qos):
            return self._keep('lifecycle_publisher',
                              self.create_lifecycle_publisher(kind, topic, qos))

        self.tf_pub = publisher(TFMessage, '/tf', TF_QOS)
        self.map_pub = publisher(OccupancyGrid, p.map_name, MAP_QOS)
        self.meta_pub = publisher(MapMetaData, p.map_name + '_metadata', MAP_QOS)
        self.pose_pub = publisher(PoseWithCovarianceStamped, 'pose', 10)
        self.graph_pub = publisher(MarkerArray, 'slam_toolbox/graph_visualization', 1)
        self.loop_pub = publisher(String, 'slam_toolbox/loop_closure_diagnostics', 50)
        self.localization_pub = publisher(String, DIAGNOSTICS_TOPIC, 50)
        services = MutuallyExclusiveCallbackGroup()
        offered = [
            ('pause_new_measurements', Pause, self._srv_pause),
            ('serialize_map', SerializePoseGraph, self._srv_serialize),
            ('deserialize_map', DeserializePoseGraph, self._srv_deserialize),
            ('dynamic_map', GetMap, self._srv_dynamic_map),
            ('reset', Reset, self._srv_reset),
            ('toggle_interactive_mode', ToggleInteractive, self._srv_not_interactive)]
        if p.use_map_saver:
            offered.append(('save_map', SaveMap, self._srv_save_map))
        if p.enable_interactive_mode:
            offered += [('clear_changes', Clear, self._srv_not_interactive),
                        ('manual_loop_closure', LoopClosure, self._srv_not_interactive)]
        if self.processing == 'sync':
            offered.append(('clear_queue', ClearQueue, self._srv_clear_queue))
        if self._localizing:
            self._localization_interfaces()
        for name, kind, handler in offered:
            self._keep('service', self.create_service(
                kind, f'slam_toolbox/{name}', handler, callback_group=services))
        if p.transform_publish_period > 0:
            self._keep('timer', self.create_timer(
                p.transform_publish_period, self._publish_map_to_odom,
                callback_group=MutuallyExclusiveCallbackGroup()))
        self._keep('timer', self.create_timer(p.map_update_interval, self._map_due.set,
                                              callback_group=MutuallyExclusiveCallbackGroup()))

    def _load_start_map(self) -> None:
        """Continue, or localize on, the serialized map named by map_file_name, if any."""
        p = self.params
        if self._localizing and not p.map_file_name:
            self.get_logger().error('mode localization without map_file_name: no scan is '
                                    'processed until deserialize_map LOCALIZE_AT_POSE')
            return
        if not p.map_file_name:
            return
        path = _npz(p.map_file_name)
        try:
            if self._localizing:
                self._start_localization(path)
                return
            pose, messages = start_pose(p, localization=False)  # slam_toolbox's rule
            self._log_start(messages)
            self._restore(path, dataclasses.replace(
                p, map_start_at_dock=False, map_start_pose=tuple(float(v) for v in pose)))
            self.get_logger().info(f'continuing the map in {path}')
        except (GraphFileError, OSError) as err:
            self.get_logger().error(f'map_file_name: {err}; ' + (
                'no scan is processed until deserialize_map LOCALIZE_AT_POSE'
                if self._localizing else 'starting a new map'))

    # -- callbacks: store only ---------------------------------------------------------------

    def _on_scan(self, msg: LaserScan) -> None:
        self.stats['scans_received'] += 1
        self._newest_scan_stamp = max(self._newest_scan_stamp,
                                      conv.stamp_to_seconds(msg.header.stamp))
        self._arrived()  # a scan waiting for transforms may be too old now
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

    def _finite(self, t, topic: str) -> bool:
        """Return whether a transform holds only numbers; count and warn if not."""
        q = t.transform.rotation
        if all(math.isfinite(v) for v in (*conv.transform_pose2(t.transform), q.x, q.y, q.z,
                                          q.w)):
            return True
        self.stats['transforms_not_finite'] += 1
        self._warn('nan_tf', f'{topic}: ignoring transforms with NaN or infinite values '
                             f'({t.header.frame_id} -> {t.child_frame_id})')
        return False

    def _arrived(self) -> None:
        """Wake a scan waiting in _wait_for: a transform or a newer scan came in."""
        with self._arrivals:
            self._arrival_count += 1
            self._arrivals.notify_all()

    def _on_tf(self, msg: TFMessage) -> None:
        for t in msg.transforms:
            if not self._finite(t, '/tf'):
                continue
            stamp = conv.stamp_to_seconds(t.header.stamp)
            if self.tf_buffer.add(stamp, t.header.frame_id, t.child_frame_id,
                                  conv.transform_pose2(t.transform),
                                  z_down(t.transform.rotation)):
                self.get_logger().warning(
                    'time went backwards on /tf (a restarted recording?): TF buffer cleared')
        self._arrived()

    def _on_tf_static(self, msg: TFMessage) -> None:
        for t in msg.transforms:
            if not self._finite(t, '/tf_static'):
                continue
            self.tf_buffer.add_static(t.header.frame_id, t.child_frame_id,
                                      conv.transform_pose2(t.transform),
                                      z_down(t.transform.rotation))
        self._arrived()

    # -- the worker: scans through the Mapper ------------------------------------------------

    def _work(self) -> None:
        while self._running:
            with self._wake:
                while self._running and not self._queue:
                    self._wake.wait(0.2)
                if not self._running:
                    return
                self._scan_busy = True  # before the queue shrinks: idle() never misses it
                msg = self._queue.popleft()
            try:
                self._process(msg)
            except Exception as err:  # keep the node alive; a bad scan is counted
                self.stats['scans_failed'] += 1
                self.get_logger().error(f'scan processing failed: {err!r}')
            finally:
                self._scan_busy = False

    def _warn(self, key: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last_warn.get(key, -1e9) >= WARN_PERIOD_S:
            self._last_warn[key] = now
            self.get_logger().warning(text)

    def _wait_for(self, ready, stamp: float, timeout: float):
        """
        Call ready() until it returns a value, or give up after timeout.

        The wait ends after timeout wall seconds, or as soon as the scan stream itself has
        moved more than timeout past the scan (the transform would be late anyway), so a
        queue of scans behind a gap in TF is dropped at once instead of one timeout each.
        Between calls it sleeps until a transform or a scan arrives (at most ARRIVAL_POLL_S),
        so a scan whose odometry comes a moment after it waits that moment only.
        """
        deadline = time.monotonic() + timeout
        while True:
            with self._arrivals:
                seen = self._arrival_count
            value = ready()
            left = deadline - time.monotonic()
            if (value is not None or left <= 0.0 or not self._running
                    or self._newest_scan_stamp - stamp > timeout):
                return value
            with self._arrivals:
                self._arrivals.wait_for(lambda: self._arrival_count != seen,
                                        timeout=min(left, ARRIVAL_POLL_S))

    def _process(self, msg: LaserScan) -> None:
        p = self.params
        if self.mapper is None:  # localization without a map
            self.stats['scans_dropped_no_map'] += 1
            self._warn('map', 'dropping scans: localization has no map (map_file_name, or '
                              'deserialize_map LOCALIZE_AT_POSE)')
            return
        stamp = conv.stamp_to_seconds(msg.header.stamp)
        if self._last_scan_stamp is not None and stamp < self._last_scan_stamp - 1e-6:
            self.get_logger().warning('time went backwards on the scans: filter clock restarted')
            self.stats['clock_restarts'] += 1
            self._last_scan_stamp = stamp  # the new clock: later scans compare with it
            with self._mapper_lock:
                self.mapper.restart_clock(stamp)
        mount = self._wait_for(
            lambda: self.tf_buffer.mount(msg.header.frame_id, stamp, p.transform_timeout),
            stamp, p.transform_timeout)
        if mount is None:
            self.stats['scans_dropped_no_mount'] += 1
            self._warn('mount', f'dropping scans: no transform {p.base_frame} -> '
                                f'{msg.header.frame_id} (/tf_static or /tf) at {stamp:.3f}')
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
        if not p.use_odometry and result.odom_pose is not None:  # every tracked scan's
            self.tf_pub.publish(TFMessage(transforms=[conv.make_transform(
                p.odom_frame, p.base_frame, result.odom_pose, msg.header.stamp)]))
        if not result.accepted:
            return
        self.stats['scans_accepted'] += 1
        if p.transform_publish_on_scan and p.transform_publish_period > 0:
            self._publish_map_to_odom()  # not a period later: the timer's message, now
        self._loops_due.set()
        self._freeze(self.stats['scans_accepted'])  # nodes, or localized scans
        ros_stamp = msg.header.stamp
        self.pose_pub.publish(conv.pose_message(
            result.pose, result.covariance, p.map_frame, ros_stamp,
            p.position_covariance_scale, p.yaw_covariance_scale))
        self._publish_loops(result.loop_candidates, result.pruned_loops)  # inline ones
        self._report_localization(result)

    def _publish_loops(self, records, pruned_loops) -> None:
        """Publish loop candidates (accepted and rejected, with the gate) and pruned edges."""
        for record in records:
            self.loop_pub.publish(String(data=json.dumps(record.as_dict())))
        for pruned in pruned_loops:  # loop edges the back-end switched off
            self.loop_pub.publish(String(data=json.dumps({'pruned_loop_edge': pruned})))

    # -- the loop closer: loop searches and solves off the scan path -------------------------

    def _yield_to_scans(self) -> None:
        """Lower this background thread's priority (background_thread_niceness), note its id."""
        niceness = self.params.background_thread_niceness
        name = threading.current_thread().name
        if not lower_thread_priority(niceness) and niceness > 0:
            why = thread_priority_unsupported() or 'the system refused setpriority'
            self._warn(f'niceness {name}',
                       f'background_thread_niceness {niceness} not applied to {name}: {why}')
        self.background_thread_ids[name] = threading.get_native_id()

    def _loop_work(self) -> None:
        """Run the mapper's queued loop searches whenever the scan worker added nodes."""
        self._yield_to_scans()
        while self._running:
            self._close_retired()
            if not self._loops_due.wait(0.2):
                continue
            self._loops_due.clear()
            while self._running:
                mapper = self.mapper
                if not getattr(mapper, 'background_loops', False):
                    break  # localization: no loop closing
                self._loop_busy = True
                try:
                    outcome = LoopCloser(mapper, self._mapper_lock).step()
                except Exception as err:  # keep the node alive; the search is counted
                    self.stats['loop_searches_failed'] += 1
                    self.get_logger().error(f'loop closing failed: {err!r}')
                    continue
                finally:
                    self._loop_busy = False
                if outcome is None:
                    break
                self.stats['loop_searches'] += 1
                self.stats['loop_queue_peak'] = max(self.stats['loop_queue_peak'],
                                                    outcome.queued + 1)
                if mapper is self.mapper:  # not a map that reset or deserialize replaced
                    self._publish_loops(outcome.records, outcome.pruned_loops)

    def idle(self) -> bool:
        """Return whether every received scan and its loop search has been processed."""
        scans_done = self.queue_length() == 0 and not self._scan_busy
        return scans_done and self.loops_pending() == 0  # a done scan queued its search

    def loops_pending(self) -> int:
        """Return the number of loop searches queued or running in the background."""
        mapper = self.mapper if self._configured else None
        return len(getattr(mapper, 'loop_queue', ())) + int(self._loop_busy)

    def _odometry_at(self, stamp: float):
        """Return True once the TF buffer holds odometry at or after stamp, else None."""
        latest = self.tf_buffer.latest_stamp()
        return True if latest is not None and latest >= stamp else None

    # -- timers: TF and map ------------------------------------------------------------------

    def _publish_map_to_odom(self) -> None:
        if not self._active or self._last_scan_stamp is None:
            return  # nothing while inactive or before the first scan
        stamp = conv.seconds_to_stamp(self._last_scan_stamp + self.params.transform_timeout)
        self.tf_pub.publish(TFMessage(transforms=[conv.make_transform(
            self.params.map_frame, self.params.odom_frame, self.mapper.map_to_odom, stamp)]))

    def _map_work(self) -> None:
        """Build and publish the map whenever the map_update_interval timer says so."""
        self._yield_to_scans()
        while self._running:
            if self._map_due.wait(0.2):
                self._map_due.clear()
                if not self._active:
                    continue
                try:
                    self.publish_map()
                except Exception as err:  # keep the node alive
                    self.get_logger().error(f'map update failed: {err!r}')

    def publish_map(self) -> OccupancyGrid | None:
        """
        Return the current map, built from a snapshot (off the scan path) if it changed.

        While active, a map not published yet is published (with its metadata and the graph
        markers); an inactive node only builds it (dynamic_map, save_map).
        """
        if self.mapper is None:
            return None
        with self._mapper_lock:  # only copies under the lock (the edges are frozen)
            snapshot = self.mapper.map_snapshot()
            edges = list(self.mapper.graph.edges)
        edges = [(e.a, e.b, e.kind) for e in edges]
        if not snapshot[2]:
            return self._map_msg
        key = (snapshot[0], len(snapshot[2]))
        with self._map_lock:
            if key != self._built_snapshot:
                grid_map = self._map_builder.update(*snapshot)
                stamp = self.get_clock().now().to_msg()
                self._map_msg, self._map_info = conv.map_messages(
                    grid_map, self.params.map_frame, stamp)
                self._grid_map, self._built_snapshot = grid_map, key
            msg, info = self._map_msg, self._map_info
            publish = self._active and key != self._published_snapshot
            if publish:
                self._published_snapshot = key
        if publish:
            self.map_pub.publish(msg)
            self.meta_pub.publish(info)
            self.graph_pub.publish(conv.graph_markers(snapshot[1], edges, self.params.map_frame,
                                                      msg.header.stamp))
        return msg

    # -- services: slam_toolbox's types and semantics ----------------------------------------

    def _srv_pause(self, request, response):
        """Toggle whether new measurements are processed; status is the new paused state."""
        self._paused = not self._paused
        response.status = self._paused
        self.get_logger().info('new measurements paused' if self._paused
                               else 'processing new measurements')
        return response

    def _srv_save_map(self, request, response):
        """Write <name>.pgm and <name>.yaml (map_saver format); name empty: map_save_path."""
        stem = Path(request.name.data or self.get_parameter('map_save_path').value)
        if self.publish_map() is None:
            self.get_logger().warning(f'save_map {stem}: no map yet')
            response.result = SaveMap.Response.RESULT_NO_MAP_RECEIEVD
            return response
        with self._map_lock:
            grid_map = self._grid_map  # the map publish_map just built or found current
        try:
            pgm, yaml_path = write_map(grid_map, stem.parent, stem.name)
        except OSError as err:
            self.get_logger().error(f'save_map: cannot write {stem}: {err}')
            response.result = SaveMap.Response.RESULT_UNDEFINED_FAILURE
            return response
        self.get_logger().info(f'save_map: wrote {pgm.resolve()} and {yaml_path.resolve()}')
        response.result = SaveMap.Response.RESULT_SUCCESS
        return response

    def _srv_serialize(self, request, response):
        """Write the pose graph to <filename>.npz; filename empty: posegraph_path."""
        path = _npz(request.filename or self.get_parameter('posegraph_path').value)
        response.result = SerializePoseGraph.Response.RESULT_FAILED_TO_WRITE_FILE
        if self._localizing:
            self.get_logger().error('serialize_map is refused in localization mode')
            return response
        try:
            with self._mapper_lock:
                record = self.mapper.pose_graph_file()
            written = write_pose_graph(path, record)
        except (OSError, GraphFileError) as err:  # GraphFileError: a record not fit to save
            self.get_logger().error(f'serialize_map: cannot write {path}: {err}')
            return response
        self.get_logger().info(f'serialize_map: wrote {written.resolve()}')
        response.result = SerializePoseGraph.Response.RESULT_SUCCESS
        return response

    def _restore(self, path: Path, params) -> None:
        record = read_pose_graph(path)  # refuses a bad file before anything changes
        mapper = Mapper.from_pose_graph(record, params, source=str(path),
                                        **self._mapping(params))
        self._replace_mapper(mapper)

    @staticmethod
    def _mapping(params) -> dict:
        """
        Return the node's Mapper options.

        Loops close on a thread of their own, and iSAM2 solves in a process of its own
        (solver_process; GTSAM holds the GIL for a whole update): a scan waits for neither.
        """
        return {'background_loops': True, 'graph_process': params.solver_process}

    def _close_retired(self) -> None:
        """Close the mappers a reset or deserialize replaced: their iSAM2 processes end."""
        while self._retired:
            close = getattr(self._retired.pop(), 'close', None)  # a Localizer has none
            if close is not None:
                close()

    def _replace_mapper(self, mapper: Mapper) -> None:
        """Swap in another Mapper (reset, deserialize) and start the map over with it."""
        with self._wake:
            self._queue.clear()
        with self._mapper_lock, self._map_lock:
            if self.mapper is not None:
                self._retired.append(self.mapper)  # the loop thread may still be in its step
                self._loops_due.set()  # which closes it after that step
            self.mapper = mapper
            self._freeze.release()  # the old map's cycles may go at the next collection
            self._map_builder = MapBuilder(CoreGrid.from_params(self.params))
            self._published_snapshot = self._built_snapshot = None
            self._map_msg = self._map_info = self._grid_map = None

    def _srv_deserialize(self, request, response):
        """
        Continue the graph in <filename>.npz at its first node or at initial_pose.

        The response is empty (as slam_toolbox's): every outcome is logged. A bad file is
        refused and the running session untouched. LOCALIZE_AT_POSE localizes on the graph
        from initial_pose, switching a mapping node to localization; a localizing node
        refuses the other match types, as slam_toolbox's localization node does.
        """
        kind = request.match_type
        path = _npz(request.filename or self.get_parameter('posegraph_path').value)
        pose = request.initial_pose
        if kind == DeserializePoseGraph.Request.LOCALIZE_AT_POSE:
            try:
                self._start_localization(path, (float(pose.x), float(pose.y),
                                                float(pose.theta)))
            except (GraphFileError, OSError, ValueError) as err:
                self.get_logger().error(f'deserialize_map: {err}; the current session is kept')
            return response
        if self._localizing:
            self.get_logger().error(f'deserialize_map {path}: match_type {kind} requested in '
                                    'localization mode (only LOCALIZE_AT_POSE, 3); nothing '
                                    'loaded')
            return response
        if kind not in (DeserializePoseGraph.Request.START_AT_FIRST_NODE,
                        DeserializePoseGraph.Request.START_AT_GIVEN_POSE):
            self.get_logger().error(f'deserialize_map {path}: match_type {kind} is not '
                                    'START_AT_FIRST_NODE (1) or START_AT_GIVEN_POSE (2); '
                                    'nothing loaded')
            return response
        at_dock = kind == DeserializePoseGraph.Request.START_AT_FIRST_NODE
        params = dataclasses.replace(
            self.params, map_start_at_dock=at_dock, map_start_pose=(float(pose.x), float(pose.y),
                                                                    float(pose.theta)))
        try:
            self._restore(path, params)
        except (GraphFileError, OSError) as err:
            self.get_logger().error(f'deserialize_map: {err}; the current map is kept')
            return response
        where = ('its first node' if params.map_start_at_dock
                 else f'({pose.x:.3f}, {pose.y:.3f}, {pose.theta:.3f})')
        self.get_logger().info(f'deserialize_map: continuing {path.resolve()} at {where}')
        return response

    def _srv_dynamic_map(self, request, response):
        msg = self.publish_map()
        if msg is not None:
            response.map = msg
        return response

    def _srv_reset(self, request, response):
        """Start a new map; pause_new_measurements sets (does not toggle) the paused state."""
        if self._localizing:
            self.get_logger().error('reset is refused in localization mode (a mapping '
                                    'service): the saved map is kept')
            response.result = 255  # not RESULT_SUCCESS
            return response
        self._replace_mapper(Mapper(self.params, **self._mapping(self.params)))
        self.tf_buffer.clear()
        self._last_scan_stamp = None
        self._paused = bool(request.pause_new_measurements)
        self.get_logger().info('reset: map cleared' + (', new measurements paused'
                                                       if self._paused else ''))
        response.result = Reset.Response.RESULT_SUCCESS
        return response

    def _srv_clear_queue(self, request, response):
        with self._wake:
            dropped = len(self._queue)
            self._queue.clear()
        self.get_logger().info(f'clear_queue: {dropped} queued scans dropped')
        response.status = True
        return response

    def _srv_not_interactive(self, request, response):
        """Interactive editing (slam_toolbox's RViz plugin) is not implemented: say so."""
        self.get_logger().warning(
            'interactive mode (clear_changes, manual_loop_closure, toggle_interactive_mode) '
            'is not implemented in slam_py: nothing changed')
        return response

    # -- shutdown ----------------------------------------------------------------------------

    def queue_length(self) -> int:
        """Return the number of scans waiting to be processed."""
        return len(self._queue) if self._configured else 0

    def _detach_log_handler(self) -> None:
        logging.getLogger('slam_py').removeHandler(self._log_handler)

    def destroy_node(self) -> None:
        if hasattr(self, 'stats'):
            line = 'slam_py stats: ' + json.dumps(dict(self.stats))
            if self.context.ok():
                self.get_logger().info(line)
            else:  # shut down by a signal: rosout is gone, stderr is not
                print(line, file=sys.stderr)
        if getattr(self, '_worker', None) is not None or getattr(self, '_mapper_thread', None):
            self._active = False
            self._stop_threads()
        self._detach_log_handler()
        super().destroy_node()


def main(args: list[str] | None = None, processing: str = 'async') -> int:
    """Run the SLAM node until shut down; return the exit status (an error is one line)."""
    argv = sys.argv if args is None else args
    debug = debug_requested(argv) or 'debug_logging:=true' in argv
    return run_guarded(lambda: spin_until_shutdown(lambda: SlamToolboxNode(processing), args,
                                                   debug=debug), debug=debug)


def main_async(args: list[str] | None = None) -> None:
    """Entry point of async_slam_toolbox_node."""
    sys.exit(main(args, 'async'))


def main_sync(args: list[str] | None = None) -> None:
    """Entry point of sync_slam_toolbox_node."""
    sys.exit(main(args, 'sync'))
