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
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import OccupancyGrid
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from slam_py.core.se2 import compose, relative
from slam_py.ros.common import MAP_QOS, TF_QOS
from slam_py.ros.conversions import transform_pose2
from slam_py.ros.node import SlamToolboxNode
from slam_py.ros.sim_publisher import SyntheticScanPublisher
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger
from tf2_msgs.msg import TFMessage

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
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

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


def run_to_end(session, pub, slam, timeout=90.0):
    assert wait_until(lambda: pub.done, timeout), 'the publisher did not finish'
    assert wait_until(lambda: slam.queue_length() == 0, 20.0)
    time.sleep(0.5)


def truth_at(pub, stamp):
    stamps = np.array([t for t, _ in pub.published])
    return pub.published[int(np.argmin(np.abs(stamps - stamp)))][1]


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
    truth = truth_at(pub, stamp)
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
        assert {'coarse_response', 'min_fine_response', 'rejected_by', 'chain'} <= set(record)


def test_late_subscriber_receives_the_map(loop_session):
    """/map is transient-local: a subscriber joining after the run still gets it."""
    session, _, slam = loop_session
    got = []
    late = session.add(rclpy.create_node('late_map_subscriber', context=session.context))
    late.create_subscription(OccupancyGrid, '/map', got.append, MAP_QOS)
    assert wait_until(lambda: got, 10.0)
    grid = got[-1]
    assert grid.info.resolution == pytest.approx(0.05) and grid.header.frame_id == 'map'
    cells = np.array(grid.data)
    assert (cells == 100).sum() > 300 and (cells == 0).sum() > 3000


def test_serialize_reset_and_deserialize(loop_session, tmp_path):
    """The graph saved by serialize_map comes back after reset; a bad file is refused."""
    session, _, slam = loop_session
    nodes = len(slam.mapper.nodes)
    slam.set_parameters([Parameter('posegraph_path', value=str(tmp_path / 'graph'))])
    saved = session.call(Trigger, '/slam_toolbox/serialize_map', Trigger.Request())
    assert saved.success and (tmp_path / 'graph.npz').exists(), saved.message
    assert session.call(Trigger, '/slam_toolbox/reset', Trigger.Request()).success
    assert len(slam.mapper.nodes) == 0
    restored = session.call(Trigger, '/slam_toolbox/deserialize_map', Trigger.Request())
    assert restored.success, restored.message
    assert len(slam.mapper.nodes) == nodes
    (tmp_path / 'bad.npz').write_bytes(b'garbage')
    slam.set_parameters([Parameter('posegraph_path', value=str(tmp_path / 'bad'))])
    refused = session.call(Trigger, '/slam_toolbox/deserialize_map', Trigger.Request())
    assert not refused.success and 'bad.npz' in refused.message
    assert len(slam.mapper.nodes) == nodes  # the running session is untouched


def test_save_map_and_pause(loop_session, tmp_path):
    """save_map writes the map files; while paused, scans are not processed."""
    session, pub, slam = loop_session
    stem = tmp_path / 'saved'
    slam.set_parameters([Parameter('map_save_path', value=str(stem))])
    result = session.call(Trigger, '/slam_toolbox/save_map', Trigger.Request())
    assert result.success, result.message
    assert stem.with_suffix('.pgm').stat().st_size > 0
    assert 'image: saved.pgm' in stem.with_suffix('.yaml').read_text()
    assert session.call(SetBool, '/slam_toolbox/pause_new_measurements',
                        SetBool.Request(data=True)).success
    processed = slam.stats['scans_processed']
    pub.index = 0  # drive again while paused
    assert wait_until(lambda: slam.stats['scans_paused'] > 20, 20.0)
    assert slam.stats['scans_processed'] == processed
    session.call(SetBool, '/slam_toolbox/pause_new_measurements', SetBool.Request(data=False))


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
        assert np.hypot(*(pose[:2] - truth_at(pub, stamp)[:2])) < 0.2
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
        stamp, pose = final_map_to_base(session)
        # Without odometry the map starts at the first scan's pose.
        expected = relative(pub.published[0][1], truth_at(pub, stamp))
        assert np.hypot(*(pose[:2] - expected[:2])) < 0.1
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
