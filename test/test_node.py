"""Launch-free integration tests: the node and the synthetic publisher, in and across processes."""

from dataclasses import dataclass, field
import itertools
import json
import os
from pathlib import Path
import subprocess
import sys
import threading
import time

from conftest import CONFIG_DIR
from geometry_msgs.msg import Pose2D, PoseWithCovarianceStamped
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from nav_msgs.msg import MapMetaData, OccupancyGrid
from nav_msgs.srv import GetMap
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from slam_py.core.loop_closer import thread_priority_unsupported
from slam_py.core.mapper import Mapper
from slam_py.core.se2 import compose, relative
from slam_py.ros.common import MAP_QOS, TF_QOS
from slam_py.ros.conversions import transform_pose2
from slam_py.ros.node import SlamToolboxNode
from slam_py.ros.sim_publisher import SyntheticScanPublisher
from slam_toolbox.srv import (
    Clear, ClearQueue, DeserializePoseGraph, LoopClosure, Pause, Reset, SaveMap,
    SerializePoseGraph, ToggleInteractive)
from std_msgs.msg import String
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import MarkerArray

TIME_SCALE = 5.0  # simulated seconds per wall second
SYNC_EXE = Path(sys.prefix) / 'lib' / 'slam_py' / 'sync_slam_toolbox_node'
# Each session gets its own ROS domain, so nodes of one test never hear another's.
DOMAINS = itertools.count(int(os.environ.get('ROS_DOMAIN_ID', '0')) + 1)


@dataclass
class TfLog:
    """Every transform seen on /tf, by (parent, child)."""

    seen: dict = field(default_factory=dict)

    def __call__(self, msg):
        for t in msg.transforms:
            key = (t.header.frame_id, t.child_frame_id)
            stamp = t.header.stamp.sec + t.header.stamp.nanosec * 1e-9
            self.seen.setdefault(key, []).append((stamp, np.array(transform_pose2(t.transform))))


class Session:
    """A context with an executor spinning in a thread; nodes are added to it."""

    def __init__(self):
        self.domain = next(DOMAINS) % 100 + 1
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=self.domain)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes = []
        self.tf = TfLog()
        self.loop_records = []
        self.listener = self.add(rclpy.create_node('test_listener', context=self.context))
        self.listener.create_subscription(TFMessage, '/tf', self.tf, TF_QOS)
        self.listener.create_subscription(
            String, '/slam_toolbox/loop_closure_diagnostics',
            lambda msg: self.loop_records.append(json.loads(msg.data)), 50)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        # spun in steps, so that close() stops the spinning before it shuts the executor
        # down: executor.shutdown() under a running spin() can destroy a guard condition
        # the spin is triggering (InvalidHandle in this thread)
        while not self._stop.is_set() and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def call(self, service_type, name, request, timeout=10.0):
        client = self.listener.create_client(service_type, name)
        assert client.wait_for_service(timeout_sec=timeout), name
        future = client.call_async(request)
        deadline = time.monotonic() + timeout
        while not future.done():
            assert time.monotonic() < deadline, f'{name} did not answer'
            time.sleep(0.01)
        return future.result()

    def close(self):
        self._stop.set()
        self.executor.wake()
        self._thread.join(timeout=10.0)
        assert not self._thread.is_alive(), 'the spin thread did not stop'
        self.executor.shutdown(timeout_sec=2.0)
        for node in self.nodes:
            node.destroy_node()
        self.context.try_shutdown()


def wait_until(condition, timeout, step=0.05):
    """Poll until condition() is true; return whether it became true in time."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(step)
    return condition()


def publisher(session, **overrides):
    params = [Parameter('time_scale', value=TIME_SCALE)]
    params += [Parameter(k, value=v) for k, v in overrides.items()]
    return session.add(SyntheticScanPublisher(context=session.context,
                                              parameter_overrides=params))


def slam_node(session, processing='async', **overrides):
    params = [Parameter('map_update_interval', value=1.0)]
    params += [Parameter(k, value=v) for k, v in overrides.items()]
    return session.add(SlamToolboxNode(processing, context=session.context,
                                       parameter_overrides=params))


def run_to_end(session, pub, slam, timeout=90.0, stall=20.0, longest=180.0):
    """
    Wait for the publisher to finish and the node to work through what it received.

    A slow machine leaves the sync node a queue to drain after the publisher is done
    (hundreds of scans without odometry, where every scan is matched); it may take up to
    `longest` seconds as long as it keeps processing, and fails after `stall` seconds of
    no progress.
    """
    assert wait_until(lambda: pub.done, timeout), 'the publisher did not finish'
    began = time.monotonic()
    progress = (slam.stats['scans_processed'], slam.stats['loop_searches'])
    while not wait_until(slam.idle, stall):
        now = (slam.stats['scans_processed'], slam.stats['loop_searches'])
        assert now != progress, f'the node stopped making progress: {dict(slam.stats)}, ' \
                                f'{slam.queue_length()} scans queued'
        assert time.monotonic() - began < longest, \
            f'the node was still busy after {longest:.0f} s: {dict(slam.stats)}'
        progress = now
    time.sleep(0.5)


def truth_at(pub, stamp):
    stamps = np.array([t for t, _ in pub.published])
    return pub.published[int(np.argmin(np.abs(stamps - stamp)))][1]


def truth_in_map(pub, slam, stamp):
    """
    Return the true pose at stamp in the node's map frame.

    The map frame is where the node put its first node (node 0 never moves), and that is
    the first scan it mapped, not the first one published (those sent while the node
    started are not seen): the truth's motion from that scan on, from node 0's pose.
    """
    first = slam.mapper.nodes[0]
    return compose(first.pose, relative(truth_at(pub, first.stamp), truth_at(pub, stamp)))


def final_map_to_base(session, odom_key=('odom', 'base_footprint')):
    """Compose the last map -> odom with odom -> base at the same scan."""
    map_odom = session.tf.seen[('map', 'odom')][-1][1]
    odom_stamp, odom_base = session.tf.seen[odom_key][-1]
    return odom_stamp, compose(map_odom, odom_base)


@pytest.fixture(scope='module')
def loop_session():
    """One drive around the building with drifting odometry, both nodes in one process."""
    session = Session()
    pub = publisher(session)
    slam = slam_node(session, 'sync')
    run_to_end(session, pub, slam)
    yield session, pub, slam
    session.close()


def test_map_to_odom_is_published(loop_session):
    """The map -> odom transform appears on /tf, stamped ahead by transform_timeout."""
    session, pub, slam = loop_session
    transforms = session.tf.seen.get(('map', 'odom'))
    assert transforms and len(transforms) > 10
    last_scan = pub.published[-1][0]
    assert transforms[-1][0] == pytest.approx(last_scan + slam.params.transform_timeout,
                                              abs=0.5)


def test_map_to_base_matches_ground_truth_after_the_loop(loop_session):
    """After the loop, map -> odom -> base is within 0.1 m of the truth despite the drift."""
    session, pub, slam = loop_session
    stamp, pose = final_map_to_base(session)
    truth = truth_in_map(pub, slam, stamp)
    odom_error = np.hypot(*(session.tf.seen[('odom', 'base_footprint')][-1][1][:2] - truth[:2]))
    assert odom_error > 0.3  # the odometry really drifted
    assert np.hypot(*(pose[:2] - truth[:2])) < 0.1
    assert slam.stats['scans_accepted'] > 50


def test_every_loop_candidate_is_published(loop_session):
    """Each evaluated candidate arrives on the diagnostics topic with its verdict."""
    session, _, slam = loop_session
    assert wait_until(lambda: len(session.loop_records) == len(slam.mapper.loop_records), 5.0)
    assert any(r['accepted'] for r in session.loop_records)
    for record in session.loop_records:
        assert {'coarse_response', 'min_fine_response', 'rejected_by', 'chain',
                'runner_up', 'max_ambiguity_ratio', 'correction'} <= set(record)


def test_late_subscriber_receives_the_map(loop_session):
    """/map is transient-local: a subscriber joining after the run still gets it."""
    session, _, slam = loop_session
    got = []
    late = session.add(rclpy.create_node('late_map_subscriber', context=session.context))
    late.create_subscription(OccupancyGrid, '/map', got.append, MAP_QOS)
    meta = []
    late.create_subscription(MapMetaData, '/map_metadata', meta.append, MAP_QOS)
    assert wait_until(lambda: got and meta, 10.0)
    grid = got[-1]
    assert grid.info.resolution == pytest.approx(0.05) and grid.header.frame_id == 'map'
    assert meta[-1].width == grid.info.width and meta[-1].height == grid.info.height
    cells = np.array(grid.data)
    assert (cells == 100).sum() > 300 and (cells == 0).sum() > 3000


def test_serialize_reset_and_deserialize(loop_session, tmp_path):
    """serialize_map writes filename, reset honours pause, deserialize honours match_type."""
    session, _, slam = loop_session
    nodes = len(slam.mapper.nodes)
    saved = session.call(SerializePoseGraph, '/slam_toolbox/serialize_map',
                         SerializePoseGraph.Request(filename=str(tmp_path / 'graph')))
    assert saved.result == SerializePoseGraph.Response.RESULT_SUCCESS
    assert (tmp_path / 'graph.npz').stat().st_size > 0
    (tmp_path / 'a_file').write_text('not a folder')
    unwritable = session.call(SerializePoseGraph, '/slam_toolbox/serialize_map',
                              SerializePoseGraph.Request(filename=str(tmp_path / 'a_file' / 'g')))
    assert unwritable.result == SerializePoseGraph.Response.RESULT_FAILED_TO_WRITE_FILE
    reset = session.call(Reset, '/slam_toolbox/reset', Reset.Request(pause_new_measurements=True))
    assert reset.result == Reset.Response.RESULT_SUCCESS
    assert len(slam.mapper.nodes) == 0 and slam._paused  # set, not toggled
    assert slam.tf_buffer.latest_stamp() is None and not slam._queue  # cleared with the map
    empty = session.call(SaveMap, '/slam_toolbox/save_map',
                         SaveMap.Request(name=String(data=str(tmp_path / 'none'))))
    assert empty.result == SaveMap.Response.RESULT_NO_MAP_RECEIEVD
    assert not (tmp_path / 'none.pgm').exists()
    deserialize = DeserializePoseGraph.Request
    session.call(DeserializePoseGraph, '/slam_toolbox/deserialize_map', deserialize(
        filename=str(tmp_path / 'graph'), match_type=deserialize.UNSET))
    assert len(slam.mapper.nodes) == 0  # undefined: nothing loaded (LOCALIZE_AT_POSE:
    # test_localization_node.py)
    session.call(DeserializePoseGraph, '/slam_toolbox/deserialize_map', deserialize(
        filename=str(tmp_path / 'graph'), match_type=deserialize.START_AT_FIRST_NODE))
    assert len(slam.mapper.nodes) == nodes
    np.testing.assert_allclose(slam.mapper._anchor, slam.mapper.nodes[0].pose)
    session.call(DeserializePoseGraph, '/slam_toolbox/deserialize_map', deserialize(
        filename=str(tmp_path / 'graph'), match_type=deserialize.START_AT_GIVEN_POSE,
        initial_pose=Pose2D(x=1.5, y=-2.0, theta=0.25)))
    assert len(slam.mapper.nodes) == nodes
    np.testing.assert_allclose(slam.mapper._anchor, [1.5, -2.0, 0.25])
    (tmp_path / 'bad.npz').write_bytes(b'garbage')
    whole = (tmp_path / 'graph.npz').read_bytes()
    (tmp_path / 'cut.npz').write_bytes(whole[:len(whole) // 2])  # a copy cut short
    before = slam.mapper
    for bad in ('bad', 'cut'):
        for match_type in (deserialize.START_AT_FIRST_NODE, deserialize.START_AT_GIVEN_POSE):
            session.call(DeserializePoseGraph, '/slam_toolbox/deserialize_map', deserialize(
                filename=str(tmp_path / bad), match_type=match_type))
            assert slam.mapper is before  # the running session is untouched
    reset = session.call(Reset, '/slam_toolbox/reset', Reset.Request())
    assert not slam._paused and len(slam.mapper.nodes) == 0
    markers = []
    watcher = session.add(rclpy.create_node('graph_watcher', context=session.context))
    watcher.create_subscription(MarkerArray, '/slam_toolbox/graph_visualization',
                                markers.append, 1)
    session.call(DeserializePoseGraph, '/slam_toolbox/deserialize_map', deserialize(
        filename=str(tmp_path / 'graph'), match_type=deserialize.START_AT_FIRST_NODE))
    assert len(slam.mapper.nodes) == nodes
    # the restored map is published with its graph: a marker per node and edge kind
    assert wait_until(lambda: markers, 15.0)
    assert markers[-1].markers and all(m.header.frame_id == 'map' for m in markers[-1].markers)


def test_save_map_pause_and_the_other_services(loop_session, tmp_path):
    """save_map writes name; pause toggles and reports; clear_queue; dynamic_map; the rest."""
    session, pub, slam = loop_session
    stem = tmp_path / 'saved'
    result = session.call(SaveMap, '/slam_toolbox/save_map',
                          SaveMap.Request(name=String(data=str(stem))))
    assert result.result == SaveMap.Response.RESULT_SUCCESS
    assert stem.with_suffix('.pgm').stat().st_size > 0
    assert 'image: saved.pgm' in stem.with_suffix('.yaml').read_text()
    # an empty name: map_save_path (and posegraph_path for serialize_map), settable live
    slam.set_parameters([Parameter('map_save_path', value=str(tmp_path / 'live')),
                         Parameter('posegraph_path', value=str(tmp_path / 'live_graph'))])
    result = session.call(SaveMap, '/slam_toolbox/save_map', SaveMap.Request())
    assert result.result == SaveMap.Response.RESULT_SUCCESS
    assert (tmp_path / 'live.pgm').stat().st_size > 0
    saved = session.call(SerializePoseGraph, '/slam_toolbox/serialize_map',
                         SerializePoseGraph.Request())
    assert saved.result == SerializePoseGraph.Response.RESULT_SUCCESS
    assert (tmp_path / 'live_graph.npz').stat().st_size > 0
    (tmp_path / 'a_file').write_text('not a folder')
    result = session.call(SaveMap, '/slam_toolbox/save_map',
                          SaveMap.Request(name=String(data=str(tmp_path / 'a_file' / 'm'))))
    assert result.result == SaveMap.Response.RESULT_UNDEFINED_FAILURE
    grid = session.call(GetMap, '/slam_toolbox/dynamic_map', GetMap.Request()).map
    assert grid.info.width > 0 and len(grid.data) == grid.info.width * grid.info.height
    assert session.call(Pause, '/slam_toolbox/pause_new_measurements', Pause.Request()).status
    processed = slam.stats['scans_processed']
    pub.index = 0  # drive again while paused
    assert wait_until(lambda: slam.stats['scans_paused'] > 20, 20.0)
    assert slam.stats['scans_processed'] == processed
    assert session.call(ClearQueue, '/slam_toolbox/clear_queue', ClearQueue.Request()).status
    assert not session.call(Pause, '/slam_toolbox/pause_new_measurements',
                            Pause.Request()).status  # toggled back
    assert wait_until(lambda: slam.stats['scans_processed'] > processed, 20.0)
    for name, kind in (('toggle_interactive_mode', ToggleInteractive),
                       ('clear_changes', Clear), ('manual_loop_closure', LoopClosure)):
        assert session.call(kind, f'/slam_toolbox/{name}', kind.Request()) is not None
    names = dict(slam.get_service_names_and_types())
    assert names['/slam_toolbox/save_map'] == ['slam_toolbox/srv/SaveMap']
    assert names['/slam_toolbox/reset'] == ['slam_toolbox/srv/Reset']
    assert not any('std_srvs' in t for types in names.values() for t in types)


def test_scans_go_on_while_a_loop_match_runs(monkeypatch):
    """A loop match that takes seconds holds up the loop closer only, never the scans."""
    started, release = threading.Event(), threading.Event()
    original = Mapper.loop_match
    nodes = []  # the test's node: other sessions' nodes may still be mapping

    def slow_loop_match(self, *args):
        if nodes and self is nodes[0].mapper and not started.is_set():
            started.set()
            release.wait(30.0)
        return original(self, *args)

    monkeypatch.setattr(Mapper, 'loop_match', slow_loop_match)
    session = Session()
    try:
        pub = publisher(session, loop=True)
        slam = slam_node(session, 'sync')
        nodes.append(slam)
        assert wait_until(started.is_set, 90.0), 'no loop candidate was matched'
        accepted = slam.stats['scans_accepted']
        assert wait_until(lambda: slam.stats['scans_accepted'] >= accepted + 10, 30.0)
        assert not release.is_set() and slam.loops_pending() >= 1
        # the scans keep up meanwhile: the queue drains (a busy machine may hold a few
        # scans for a moment), while the loop match is still held
        assert wait_until(lambda: slam.queue_length() < 5, 10.0)
        assert not release.is_set() and slam.loops_pending() >= 1
        release.set()
        assert wait_until(lambda: slam.mapper.stats['loop_candidates'] > 0, 30.0)
        assert wait_until(lambda: session.loop_records, 10.0)  # published by the loop thread
        assert pub.index > 0
    finally:
        release.set()
        session.close()


def test_a_busy_async_node_keeps_the_newest_scan_and_counts_the_drops(monkeypatch):
    """scan_queue_size 1: while a scan is processed, newer ones replace the waiting one."""
    original = Mapper.process_ranges
    nodes, stamps = [], []

    lags = []  # how far each processed scan is behind the newest one received, s

    def slow_process_ranges(self, ranges, geometry, odom_pose, stamp, **options):
        if nodes and self is nodes[0].mapper:
            stamps.append(stamp)
            lags.append(nodes[0]._newest_scan_stamp - stamp)
            time.sleep(0.3)  # several scans arrive meanwhile (10 Hz times TIME_SCALE)
        return original(self, ranges, geometry, odom_pose, stamp, **options)

    monkeypatch.setattr(Mapper, 'process_ranges', slow_process_ranges)
    session = Session()
    try:
        publisher(session, loop=True)
        slam = slam_node(session, 'async', scan_queue_size=1)
        nodes.append(slam)
        assert wait_until(lambda: len(stamps) >= 6, 60.0)
        dropped = slam.stats['scans_dropped_busy']
        assert dropped > 0
        # what was processed is the newest at each turn: a scan or two behind the newest
        # received (a queue keeping the oldest would be a whole 0.3 s wait, 1.5 s of data,
        # behind), and the drops lie between them (each gap spans several scan periods)
        assert np.median(lags[1:6]) < 0.5
        gaps = np.diff(stamps[1:6])
        assert np.all(gaps > 0) and np.median(gaps) > 0.25
    finally:
        session.close()


def service_names(session, timeout=5.0):
    """Wait briefly for discovery; return the service names the graph shows."""
    time.sleep(0.5)
    return {name for name, _ in session.listener.get_service_names_and_types()}


def change_state(session, transition=0, label=''):
    request = ChangeState.Request(transition=Transition(id=transition, label=label))
    return session.call(ChangeState, '/slam_toolbox/change_state', request).success


def state_of(session):
    answer = session.call(GetState, '/slam_toolbox/get_state', GetState.Request())
    return answer.current_state.label


def map_to_odom_count(session):
    return len(session.tf.seen.get(('map', 'odom'), []))


def test_lifecycle_transitions_as_a_launch_file_drives_them():
    """Unconfigured until configure; map -> odom only while active; cleanup; shutdown."""
    session = Session()
    try:
        slam = slam_node(session, 'async', autostart=False)
        publisher(session, loop=True)
        assert state_of(session) == 'unconfigured'
        time.sleep(1.0)
        assert map_to_odom_count(session) == 0 and slam.stats['scans_received'] == 0
        assert change_state(session, Transition.TRANSITION_CONFIGURE)  # the launch file's event
        assert state_of(session) == 'inactive'
        assert '/slam_toolbox/serialize_map' in service_names(session)
        time.sleep(1.0)
        assert map_to_odom_count(session) == 0 and slam.stats['scans_received'] == 0
        assert change_state(session, Transition.TRANSITION_ACTIVATE)  # on reaching inactive
        assert state_of(session) == 'active'
        assert wait_until(lambda: map_to_odom_count(session) > 5, 30.0), 'no map -> odom'
        assert change_state(session, Transition.TRANSITION_DEACTIVATE)
        time.sleep(0.3)
        seen = map_to_odom_count(session)
        time.sleep(1.0)
        assert map_to_odom_count(session) == seen  # an inactive node publishes no map -> odom
        assert change_state(session, Transition.TRANSITION_CLEANUP)
        assert state_of(session) == 'unconfigured' and slam.mapper is None
        assert wait_until(lambda: '/slam_toolbox/serialize_map' not in service_names(session), 5)
        assert change_state(session, label='shutdown')
        assert state_of(session) == 'finalized'
    finally:
        session.close()


def test_autostart_answers_the_launch_files_events():
    """Autostarted, the node answers configure and activate as done; a wrong call is refused."""
    session = Session()
    try:
        slam_node(session, 'sync')
        assert state_of(session) == 'active'
        assert change_state(session, Transition.TRANSITION_CONFIGURE)
        assert change_state(session, Transition.TRANSITION_ACTIVATE)
        assert not change_state(session, Transition.TRANSITION_CLEANUP)  # not from active
        assert not change_state(session, label='no_such_transition')
        assert state_of(session) == 'active'
        names = service_names(session)
        assert '/slam_toolbox/clear_queue' in names and '/slam_toolbox/save_map' in names
    finally:
        session.close()
    session = Session()
    try:
        slam_node(session, 'async', use_lifecycle_manager=True, use_map_saver=False)
        assert state_of(session) == 'unconfigured'  # waits for Nav2's lifecycle manager
        assert change_state(session, Transition.TRANSITION_CONFIGURE)
        names = service_names(session)
        assert '/slam_toolbox/reset' in names
        assert '/slam_toolbox/save_map' not in names  # use_map_saver false
        assert '/slam_toolbox/clear_queue' not in names  # sync node only
        assert not change_state(session, Transition.TRANSITION_CONFIGURE)  # not autostarted
    finally:
        session.close()


def test_odometry_gap_is_counted_and_recovered():
    """Scans during a gap in odom TF are dropped and counted; mapping resumes after it."""
    session = Session()
    try:
        pub = publisher(session, odom_gap=[20.0, 26.0])
        slam = slam_node(session, 'sync')
        run_to_end(session, pub, slam)
        assert slam.stats['scans_dropped_no_odometry'] > 10
        gap_end = pub.start + 26.0
        assert any(stamp > gap_end for stamp in slam.mapper.stamps())
        stamp, pose = final_map_to_base(session)
        assert np.hypot(*(pose[:2] - truth_in_map(pub, slam, stamp)[:2])) < 0.2
    finally:
        session.close()


def test_map_to_odom_is_published_for_every_mapped_scan():
    """transform_publish_on_scan: each node's map -> odom goes out at once, not a period later."""
    session = Session()
    try:
        pub = publisher(session, drift=False)
        # a period longer than the run: the timer alone would publish once or twice
        slam = slam_node(session, 'sync', transform_publish_period=30.0)
        run_to_end(session, pub, slam)
        lead = slam.params.transform_timeout
        published = {round(t - lead, 6) for t, _ in session.tf.seen.get(('map', 'odom'), [])}
        nodes = [round(n.stamp, 6) for n in slam.mapper.nodes]
        assert len(nodes) > 5
        assert all(stamp in published for stamp in nodes)
    finally:
        session.close()


@pytest.mark.skipif(thread_priority_unsupported() is not None,
                    reason=f'no per-thread priority: {thread_priority_unsupported()}')
def test_loop_closing_and_map_building_threads_yield_to_the_scan_thread():
    """background_thread_niceness lowers the loop and map threads, not the scan thread."""
    session = Session()
    try:
        slam = slam_node(session, 'async', background_thread_niceness=6)
        deadline = time.monotonic() + 10.0
        while len(slam.background_thread_ids) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        own = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        assert set(slam.background_thread_ids) == {'slam_py_loops', 'slam_py_map'}
        for tid in slam.background_thread_ids.values():
            assert os.getpriority(os.PRIO_PROCESS, tid) == min(19, own + 6)
        assert os.getpriority(os.PRIO_PROCESS, slam._worker.native_id) == own
    finally:
        session.close()


def test_mapping_without_odometry_publishes_odom():
    """With use_odometry false the node publishes odom -> base itself (REP 105 holds)."""
    session = Session()
    try:
        pub = publisher(session, publish_odom=False, drift=False)
        slam = slam_node(session, 'sync', use_odometry=False)
        run_to_end(session, pub, slam)
        assert ('odom', 'base_footprint') in session.tf.seen
        # one per tracked scan, most of which do not become nodes
        assert len(session.tf.seen[('odom', 'base_footprint')]) > 2 * slam.stats['scans_accepted']
        stamp, pose = final_map_to_base(session)
        # Without odometry the map starts at the first mapped scan's pose, and odom -> base
        # follows every tracked scan, not only the nodes: the last is the robot's last pose.
        expected = truth_in_map(pub, slam, stamp)
        assert np.hypot(*(pose[:2] - expected[:2])) < 0.1  # 2 to 6 mm measured
    finally:
        session.close()


def test_two_processes_with_a_params_file(tmp_path):
    """The executable, started with --params-file, maps what another process publishes."""
    params = tmp_path / 'robot.yaml'
    params.write_text((CONFIG_DIR / 'mapper_params_online_sync.yaml').read_text()
                      .replace('map_frame: map', 'map_frame: world'))
    session = Session()
    env = dict(os.environ, ROS_DOMAIN_ID=str(session.domain))
    proc = subprocess.Popen([str(SYNC_EXE), '--ros-args', '--params-file', str(params)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        assert wait_until(lambda: session.listener.count_publishers('/map') > 0, 30.0)
        pub = publisher(session)
        assert wait_until(lambda: ('world', 'odom') in session.tf.seen, 60.0), 'no world -> odom'
        assert wait_until(lambda: len(session.tf.seen[('world', 'odom')]) > 20, 30.0)
        assert pub.index > 0 and ('map', 'odom') not in session.tf.seen
    finally:
        session.close()
        proc.terminate()
        output = proc.communicate(timeout=20)[0]
    assert 'slam_py sync node up' in output


def test_namespace_and_sim_time():
    """Relative names follow the namespace, and use_sim_time stamps the map in /clock time."""
    session = Session()
    try:
        pub = session.add(SyntheticScanPublisher(
            context=session.context, namespace='robot1',
            parameter_overrides=[Parameter('time_scale', value=TIME_SCALE)]))
        slam = session.add(SlamToolboxNode('async', context=session.context, namespace='robot1',
                                           parameter_overrides=[
                                               Parameter('scan_topic', value='scan'),
                                               Parameter('map_name', value='map'),
                                               Parameter('map_update_interval', value=1.0),
                                               Parameter('use_sim_time', value=True)]))
        maps, poses = [], []
        session.listener.create_subscription(OccupancyGrid, '/robot1/map', maps.append, MAP_QOS)
        session.listener.create_subscription(PoseWithCovarianceStamped, '/robot1/pose',
                                             poses.append, 10)
        assert wait_until(lambda: maps and poses, 60.0), 'nothing on /robot1/map and pose'
        assert wait_until(lambda: maps[-1].header.stamp.sec > 0, 20.0)
        assert maps[-1].header.stamp.sec < 10000  # simulated seconds, not wall time
        assert slam.stats['scans_accepted'] > 0 and pub.index > 0
    finally:
        session.close()


def test_tf_chain_and_a_mount_only_on_tf():
    """base_link under base_footprint under odom, and the laser mount only on /tf."""
    session = Session()
    try:
        pub = publisher(session, mount_on_tf=True, child_base_frame='base_link', drift=False)
        slam = slam_node(session, 'sync', base_frame='base_link')
        assert wait_until(lambda: slam.stats['scans_accepted'] > 15, 60.0), dict(slam.stats)
        assert wait_until(lambda: ('map', 'odom') in session.tf.seen, 5.0)
        assert slam.stats['scans_dropped_no_odometry'] <= 2, dict(slam.stats)
        assert slam.stats['scans_dropped_no_mount'] <= 2  # the first scan asks for its frame
        assert pub.index > 0
    finally:
        session.close()
