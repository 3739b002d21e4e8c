"""The node in localization: initialpose, its services, and LOCALIZE_AT_POSE on a mapping node."""

import json

from geometry_msgs.msg import Pose2D, PoseWithCovarianceStamped
import numpy as np
import pytest
from slam_py.core.localizer import Localizer
from slam_py.core.mapper import Mapper
from slam_py.fileio.posegraph import write_pose_graph
from slam_py.params import SlamParams
from slam_py.ros import conversions as conv
from slam_py.sim.lidar import SCAN_360
from slam_py.sim.scenarios import building_loop, geometry_of
from slam_toolbox.srv import DeserializePoseGraph, Reset, SerializePoseGraph
from std_msgs.msg import String
from std_srvs.srv import Empty
from test_node import publisher, Session, slam_node, truth_at, wait_until


@pytest.fixture(scope='module')
def saved_map(tmp_path_factory):
    """Map the building loop offline and serialize it; give the path."""
    seq = building_loop(SCAN_360)
    mapper = Mapper(SlamParams())
    geometry = geometry_of(seq.model)
    for i in range(len(seq.stamps)):
        mapper.process_ranges(seq.ranges[i], geometry, seq.odom_poses[i], seq.stamps[i])
    return write_pose_graph(tmp_path_factory.mktemp('map') / 'building.npz',
                            mapper.pose_graph_file())


def test_initialpose_moves_the_estimate_and_localization_continues(saved_map):
    """Started in the wrong corridor, the node is put right by initialpose and stays right."""
    before = saved_map.read_bytes()
    session = Session()
    try:
        poses = []
        session.listener.create_subscription(
            PoseWithCovarianceStamped, '/pose', poses.append, 50)
        initial = session.listener.create_publisher(PoseWithCovarianceStamped, '/initialpose', 1)
        # The robot starts at (1, 1, 0); the node is told (15, 8, pi/2), the east corridor,
        # and never searches by itself (localization_lost_scans 0, as slam_toolbox).
        slam = slam_node(session, mode='localization', map_file_name=str(saved_map),
                         map_start_pose=[15.0, 8.0, np.pi / 2], localization_lost_scans=0)
        assert isinstance(slam.mapper, Localizer)
        pub = publisher(session)
        assert wait_until(lambda: initial.get_subscription_count() > 0, 10.0)
        assert wait_until(lambda: len(poses) >= 4, 30.0)

        def error_of(msg):
            stamp = conv.stamp_to_seconds(msg.header.stamp)
            truth = truth_at(pub, stamp)
            return np.hypot(msg.pose.pose.position.x - truth[0],
                            msg.pose.pose.position.y - truth[1])

        assert min(error_of(m) for m in poses) > 1.0  # localized in the wrong place
        stamp, truth = pub.published[-1]
        msg = PoseWithCovarianceStamped()
        msg.header.frame_id = 'map'
        msg.header.stamp = conv.seconds_to_stamp(stamp)
        msg.pose.pose.position.x, msg.pose.pose.position.y = float(truth[0]), float(truth[1])
        msg.pose.pose.orientation = conv.quaternion(float(truth[2]))
        initial.publish(msg)
        assert wait_until(lambda: slam.stats['initial_poses'] == 1, 10.0)
        count = len(poses)
        assert wait_until(lambda: len(poses) >= count + 15, 60.0)
        after = [m for m in poses[count:]
                 if conv.stamp_to_seconds(m.header.stamp) > stamp + 0.5]
        assert len(after) >= 10
        assert max(error_of(m) for m in after) < 0.1  # moved there, and it continues
        assert slam.stats['scans_accepted'] >= count + 15
        # serialize_map is refused; clear_localization_buffer answers and clears
        refused = session.call(SerializePoseGraph, '/slam_toolbox/serialize_map',
                               SerializePoseGraph.Request(filename=str(saved_map)[:-4]))
        assert refused.result == SerializePoseGraph.Response.RESULT_FAILED_TO_WRITE_FILE
        assert session.call(Empty, '/slam_toolbox/clear_localization_buffer',
                            Empty.Request()) is not None
        names = dict(slam.get_service_names_and_types())
        assert names['/slam_toolbox/clear_localization_buffer'] == ['std_srvs/srv/Empty']
    finally:
        session.close()
    assert saved_map.read_bytes() == before  # the saved map is never written


def test_localize_at_pose_switches_a_mapping_node(saved_map, tmp_path):
    """deserialize_map LOCALIZE_AT_POSE: a mapping node localizes on the graph from the pose."""
    session = Session()
    try:
        events = []
        session.listener.create_subscription(
            String, '/slam_toolbox/localization_diagnostics',
            lambda msg: events.append(json.loads(msg.data)), 10)
        slam = slam_node(session, 'sync')
        assert isinstance(slam.mapper, Mapper)
        names = dict(slam.get_service_names_and_types())
        assert '/slam_toolbox/clear_localization_buffer' not in names  # mapping nodes: none
        request = DeserializePoseGraph.Request
        session.call(DeserializePoseGraph, '/slam_toolbox/deserialize_map', request(
            filename=str(saved_map)[:-4], match_type=request.LOCALIZE_AT_POSE,
            initial_pose=Pose2D(x=1.0, y=1.0, theta=0.0)))
        assert isinstance(slam.mapper, Localizer)
        np.testing.assert_allclose(slam.mapper.events[0]['pose'], [1.0, 1.0, 0.0])
        assert wait_until(lambda: '/slam_toolbox/clear_localization_buffer' in dict(
            slam.get_service_names_and_types()), 5.0)
        localizer = slam.mapper
        session.call(DeserializePoseGraph, '/slam_toolbox/deserialize_map', request(
            filename=str(saved_map)[:-4], match_type=request.START_AT_FIRST_NODE))
        assert slam.mapper is localizer  # localizing: only LOCALIZE_AT_POSE is taken
        reset = session.call(Reset, '/slam_toolbox/reset', Reset.Request())
        assert reset.result != Reset.Response.RESULT_SUCCESS and slam.mapper is localizer
        pub = publisher(session)
        assert wait_until(lambda: slam.stats['scans_accepted'] >= 5, 60.0)
        assert slam.stats['localization_lost'] == 0 and not events
        assert pub.published
    finally:
        session.close()
