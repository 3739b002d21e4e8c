"""slam_toolbox's service types as built into .venv: fields, constants, defaults, type hashes."""

import importlib
from pathlib import Path

from conftest import ROOT
import pytest
import rclpy
from rosbags.typesys import get_types_from_msg, get_typestore, Stores

SRV_DIR = ROOT / 'interfaces' / 'slam_toolbox' / 'srv'

# slam_toolbox 2.8.3 (Jazzy), as ../shared/reference/slam_toolbox_interfaces.md lists it:
# type -> (request fields, request constants, response fields, response constants).
EXPECTED = {
    'AddSubmap': ({'filename': 'string'}, {}, {}, {}),
    'Clear': ({}, {}, {}, {}),
    'ClearQueue': ({}, {}, {'status': 'boolean'}, {}),
    'DeserializePoseGraph': (
        {'filename': 'string', 'match_type': 'int8', 'initial_pose': 'geometry_msgs/Pose2D'},
        {'UNSET': 0, 'START_AT_FIRST_NODE': 1, 'START_AT_GIVEN_POSE': 2, 'LOCALIZE_AT_POSE': 3},
        {}, {}),
    'LoopClosure': ({}, {}, {}, {}),
    'MergeMaps': ({}, {}, {}, {}),
    'Pause': ({}, {}, {'status': 'boolean'}, {}),
    'Reset': ({'pause_new_measurements': 'boolean'}, {}, {'result': 'uint8'},
              {'RESULT_SUCCESS': 0}),
    'SaveMap': ({'name': 'std_msgs/String'}, {}, {'result': 'uint8'},
                {'RESULT_SUCCESS': 0, 'RESULT_NO_MAP_RECEIEVD': 1,
                 'RESULT_UNDEFINED_FAILURE': 255}),
    'SerializePoseGraph': ({'filename': 'string'}, {}, {'result': 'uint8'},
                           {'RESULT_SUCCESS': 0, 'RESULT_FAILED_TO_WRITE_FILE': 255}),
    'ToggleInteractive': ({}, {}, {}, {}),
}


def service(name):
    return getattr(importlib.import_module('slam_toolbox.srv'), name)


def constants(cls):
    """Return the constants rosidl generated for a message class."""
    meta = type(cls)
    return dict(getattr(meta, f'_{meta.__name__}__constants'))


def test_every_definition_is_built():
    """The folder holds exactly the eleven types, and each one imports."""
    assert sorted(p.stem for p in SRV_DIR.glob('*.srv')) == sorted(EXPECTED)
    for name in EXPECTED:
        assert service(name).Request and service(name).Response


@pytest.mark.parametrize('name', sorted(EXPECTED))
def test_fields_and_constants(name):
    """Field names, types and order, and constants, are slam_toolbox's."""
    req_fields, req_consts, resp_fields, resp_consts = EXPECTED[name]
    srv = service(name)
    for cls, fields, consts in ((srv.Request, req_fields, req_consts),
                                (srv.Response, resp_fields, resp_consts)):
        got = cls.get_fields_and_field_types()
        assert list(got.items()) == list(fields.items())
        assert constants(cls) == consts


def test_reset_default_does_not_pause():
    """Reset's pause_new_measurements defaults to false (the hash does not cover defaults)."""
    assert service('Reset').Request().pause_new_measurements is False
    assert service('DeserializePoseGraph').Request().match_type == 0


def independent_hashes(name):
    """Hash the request and response with rosbags, from the same .srv text."""
    request, response = (SRV_DIR / f'{name}.srv').read_text().split('---\n')
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for part, text in (('Request', request), ('Response', response)):
        typename = f'slam_toolbox/srv/{name}_{part}'
        (definition,) = get_types_from_msg(text, typename).values()  # rosbags renames it
        types[typename] = definition
    store.register(types)
    return {part: store.hash_rihs01(f'slam_toolbox/srv/{name}_{part}')
            for part in ('Request', 'Response')}


def test_type_hashes_match_an_independent_computation():
    """The hashes rmw announces for the built types equal rosbags' from the definitions."""
    context = rclpy.context.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node('type_hash_probe', context=context)
        seen = 0
        for name in sorted(EXPECTED):
            expected = independent_hashes(name)
            for part in ('Request', 'Response'):
                topic = f'/type_hash_probe/{name.lower()}_{part.lower()}'
                node.create_publisher(getattr(service(name), part), topic, 1)
                (info,) = node.get_publishers_info_by_topic(topic)
                assert info.topic_type == f'slam_toolbox/srv/{name}_{part}'
                assert str(info.topic_type_hash) == expected[part], (name, part)
                seen += 1
        assert seen == 22
        node.destroy_node()
    finally:
        context.try_shutdown()


def test_interfaces_stay_out_of_a_colcon_workspace():
    """interfaces/ carries COLCON_IGNORE: on a robot slam_toolbox's own package serves."""
    assert (ROOT / 'interfaces' / 'COLCON_IGNORE').exists()
    assert Path(importlib.import_module('slam_toolbox').__file__).is_relative_to(
        Path(__import__('sys').prefix))
