"""The parameter contract: names, defaults, ranges and the YAML loader."""

import logging

import pytest
from slam_py.params import (
    load_params, make_params, ParameterError, parse_parameter_document, SlamParams, SPEC_BY_NAME,
    SPECS)
import yaml

# slam_toolbox's online_async defaults, from its documentation (the contract).
SLAM_TOOLBOX_DEFAULTS = {
    'odom_frame': 'odom', 'map_frame': 'map', 'base_frame': 'base_footprint',
    'scan_topic': '/scan', 'scan_queue_size': 1, 'map_name': '/map', 'use_map_saver': True,
    'mode': 'mapping', 'debug_logging': False, 'throttle_scans': 1,
    'transform_publish_period': 0.02, 'map_update_interval': 5.0, 'resolution': 0.05,
    'min_laser_range': 0.0, 'max_laser_range': 20.0, 'minimum_time_interval': 0.5,
    'transform_timeout': 0.2, 'tf_buffer_duration': 30.0, 'stack_size_to_use': 40000000,
    'enable_interactive_mode': True, 'position_covariance_scale': 1.0,
    'yaw_covariance_scale': 1.0, 'map_file_name': '', 'map_start_pose': (0.0, 0.0, 0.0),
    'map_start_at_dock': False, 'use_lifecycle_manager': False,
    'solver_plugin': 'solver_plugins::CeresSolver',
    'ceres_linear_solver': 'SPARSE_NORMAL_CHOLESKY',
    'ceres_preconditioner': 'SCHUR_JACOBI', 'ceres_trust_strategy': 'LEVENBERG_MARQUARDT',
    'ceres_dogleg_type': 'TRADITIONAL_DOGLEG', 'ceres_loss_function': 'None',
    'use_scan_matching': True, 'use_scan_barycenter': True, 'minimum_travel_distance': 0.5,
    'minimum_travel_heading': 0.5, 'scan_buffer_size': 10,
    'scan_buffer_maximum_scan_distance': 10.0, 'link_match_minimum_response_fine': 0.1,
    'link_scan_maximum_distance': 1.5, 'correlation_search_space_dimension': 0.5,
    'correlation_search_space_resolution': 0.01, 'correlation_search_space_smear_deviation': 0.1,
    'coarse_search_angle_offset': 0.349, 'coarse_angle_resolution': 0.0349,
    'fine_search_angle_offset': 0.00349, 'use_response_expansion': True,
    'distance_variance_penalty': 0.5, 'angle_variance_penalty': 1.0,
    'minimum_distance_penalty': 0.5, 'minimum_angle_penalty': 0.9, 'do_loop_closing': True,
    'loop_search_maximum_distance': 3.0, 'loop_match_minimum_chain_size': 10,
    'loop_match_minimum_response_coarse': 0.35, 'loop_match_maximum_variance_coarse': 3.0,
    'loop_match_minimum_response_fine': 0.45, 'loop_search_space_dimension': 8.0,
    'loop_search_space_resolution': 0.05, 'loop_search_space_smear_deviation': 0.03,
    'min_pass_through': 2, 'occupancy_threshold': 0.1, 'lifelong_search_use_tree': False,
    'lifelong_minimum_score': 0.1, 'lifelong_iou_match': 0.85,
    'lifelong_node_removal_score': 0.04, 'lifelong_overlap_score_scale': 0.06,
    'lifelong_constraint_multiplier': 0.08, 'lifelong_nearby_penalty': 0.001,
    'lifelong_candidates_scale': 0.03,
}
SLAM_PY_EXTENSIONS = {'use_odometry': True, 'map_save_path': 'map',
                      'posegraph_path': 'posegraph', 'autostart': True,
                      'loop_verification': True, 'loop_match_ambiguity_ratio': 0.85,
                      'loop_match_ambiguity_distance': 0.3,
                      'loop_match_ambiguity_angle': 0.0873, 'loop_consistency_distance': 0.25,
                      'loop_consistency_drift': 0.05, 'loop_consistency_angle': 0.1,
                      'loop_consistency_angle_drift': 0.005,
                      'loop_prune_residual_distance': 0.3, 'loop_prune_residual_angle': 0.0873,
                      'loop_match_wide_view': True, 'loop_match_wide_view_distance': 20.0,
                      'loop_match_wide_view_slide': 0.3,
                      'loop_match_maximum_deviation_fine': 0.28,
                      'loop_match_window_check': True, 'loop_match_local_map_pose': 'off',
                      'loop_match_peak_response': True,
                      'localization_minimum_response': 0.7, 'localization_lost_scans': 3,
                      'localization_search_angle_offset': 0.1745,
                      'use_scan_refinement': True, 'scan_refinement_covariance': 'response',
                      'scan_refinement_unobserved_from_odometry': True,
                      'solver_process': True, 'transform_publish_on_scan': True,
                      'background_thread_niceness': 10}


def test_every_slam_toolbox_parameter_has_its_default():
    """Each slam_toolbox parameter exists with its exact name, type and default."""
    params = SlamParams()
    assert set(SPEC_BY_NAME) == set(SLAM_TOOLBOX_DEFAULTS) | set(SLAM_PY_EXTENSIONS)
    for name, default in {**SLAM_TOOLBOX_DEFAULTS, **SLAM_PY_EXTENSIONS}.items():
        assert getattr(params, name) == default, name
        assert type(getattr(params, name)) is type(default), name


def test_every_spec_has_meaning_and_valid_default():
    """Each declaration carries a meaning, a group and a default inside its own range."""
    for spec in SPECS:
        assert spec.doc and spec.group, spec.name
        assert spec.coerce(spec.default) == spec.default


def test_config_files_load(config_files):
    """Every shipped file loads; each differs from the defaults only where slam_toolbox's does."""
    expected_changes = {
        'mapper_params_online_async.yaml': {},
        'mapper_params_online_sync.yaml': {},
        'mapper_params_offline.yaml': {'map_update_interval': 10.0, 'tf_buffer_duration': 14400.0},
        'mapper_params_localization.yaml': {
            'mode': 'localization', 'scan_buffer_size': 3, 'loop_match_minimum_chain_size': 3,
            'map_file_name': 'test_steve'},
    }
    defaults = SlamParams().as_dict()
    for path in config_files:
        values = load_params(path).as_dict()
        changed = {k: v for k, v in values.items() if v != defaults[k]}
        assert changed == expected_changes[path.name], path.name


def test_config_files_name_known_parameters_only(config_files, caplog):
    """The shipped files produce no unknown-parameter warning."""
    with caplog.at_level(logging.WARNING, logger='slam_py'):
        for path in config_files:
            load_params(path)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def _write(tmp_path, text):
    path = tmp_path / 'params.yaml'
    path.write_text(text)
    return path


def test_wrong_type_stops_with_name_value_and_range(tmp_path):
    """A string where a number belongs names the parameter, the value and the range."""
    path = _write(tmp_path, 'slam_toolbox:\n  ros__parameters:\n    resolution: fine\n')
    with pytest.raises(ParameterError) as err:
        load_params(path)
    text = str(err.value)
    assert "'resolution'" in text and "'fine'" in text and '[0.001, 10]' in text
    assert str(path) in text


def test_out_of_range_stops_with_name_value_and_range(tmp_path):
    """An out-of-range value names the parameter, the value and the range."""
    path = _write(tmp_path, 'slam_toolbox:\n  ros__parameters:\n    minimum_angle_penalty: 1.5\n'
                            '    scan_buffer_size: 0\n')
    with pytest.raises(ParameterError) as err:
        load_params(path)
    text = str(err.value)
    assert "'minimum_angle_penalty': value 1.5" in text and '[0, 1]' in text
    assert "'scan_buffer_size': value 0" in text and '[1, 10000]' in text


def test_bool_is_not_a_number_and_choices_are_enforced():
    """Booleans are not integers, and string choices are checked."""
    with pytest.raises(ParameterError, match="'throttle_scans'"):
        make_params({'throttle_scans': True})
    with pytest.raises(ParameterError, match="'mode'.*'mapping', 'localization'"):
        make_params({'mode': 'lifelong'})
    with pytest.raises(ParameterError, match="'map_start_pose'"):
        make_params({'map_start_pose': ['x', 2.0, 0.0]})


def test_a_start_pose_of_another_length_is_accepted():
    """As slam_toolbox: not [x, y, theta] is no reason to refuse; the start rule logs it."""
    assert make_params({'map_start_pose': [1.0, 2.0]}).map_start_pose == (1.0, 2.0)


def test_integer_accepted_for_double():
    """YAML 30 for a double becomes 30.0, as users write it."""
    params = make_params({'tf_buffer_duration': 30, 'map_start_pose': [1, 2, 0.5]})
    assert params.tf_buffer_duration == 30.0 and isinstance(params.tf_buffer_duration, float)
    assert params.map_start_pose == (1.0, 2.0, 0.5)


def test_unknown_key_warns_with_its_name(tmp_path, caplog):
    """An unknown key gives a warning naming it and does not stop the start."""
    path = _write(tmp_path, 'slam_toolbox:\n  ros__parameters:\n    resolutoin: 0.1\n'
                            '    use_sim_time: true\n')
    with caplog.at_level(logging.WARNING, logger='slam_py'):
        params = load_params(path)
    assert params.resolution == 0.05
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and 'resolutoin' in warnings[0]
    assert 'use_sim_time' not in warnings[0]


def test_cpp_only_options_give_one_info_line(caplog):
    """slam_toolbox's C++-only options are accepted with a single info line."""
    with caplog.at_level(logging.INFO, logger='slam_py'):
        make_params({'stack_size_to_use': 1000, 'solver_plugin': 'x', 'ceres_linear_solver': 'y'})
    infos = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    assert len(infos) == 1
    names = ('stack_size_to_use', 'solver_plugin', 'ceres_linear_solver')
    assert all(k in infos[0] for k in names)


def test_lifelong_parameters_give_one_warning(caplog):
    """The lifelong parameters are accepted with one warning naming those given."""
    with caplog.at_level(logging.INFO, logger='slam_py'):
        params = make_params({'lifelong_iou_match': 0.5, 'lifelong_minimum_score': 0.2,
                              'resolution': 0.1})
    assert params.lifelong_iou_match == 0.5
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and 'not used' in warnings[0]
    assert 'lifelong_iou_match' in warnings[0] and 'lifelong_minimum_score' in warnings[0]
    caplog.clear()
    with caplog.at_level(logging.INFO, logger='slam_py'):
        make_params({'resolution': 0.1})
    assert not caplog.records
    # replace() carries every default along and notes only the values it changes
    with caplog.at_level(logging.INFO, logger='slam_py'):
        changed = params.replace(resolution=0.05)
    assert changed.lifelong_iou_match == 0.5 and not caplog.records
    with caplog.at_level(logging.INFO, logger='slam_py'):
        params.replace(lifelong_candidates_scale=0.05)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and warnings[0].endswith(': lifelong_candidates_scale')


def test_wildcard_and_node_sections_merge():
    """`/**` applies to every node and the node's own section wins over it."""
    document = yaml.safe_load(
        '/**:\n  ros__parameters:\n    resolution: 0.1\n    map_frame: world\n'
        'slam_toolbox:\n  ros__parameters:\n    resolution: 0.02\n'
        'other_node:\n  ros__parameters:\n    base_frame: nope\n')
    values = parse_parameter_document(document)
    assert values == {'resolution': 0.02, 'map_frame': 'world'}
    namespaced = parse_parameter_document(document, node_name='/robot1/slam_toolbox')
    assert namespaced['resolution'] == 0.02
    qualified = yaml.safe_load('/robot1/slam_toolbox:\n  ros__parameters:\n    resolution: 0.2\n')
    assert parse_parameter_document(qualified, node_name='/robot1/slam_toolbox') == {
        'resolution': 0.2}
    assert parse_parameter_document(qualified, node_name='/robot2/slam_toolbox') == {}


def test_namespaces_may_nest_as_rcl_reads_them():
    """`ns: {slam_toolbox: {ros__parameters: ...}}` is the section of /ns/slam_toolbox."""
    document = yaml.safe_load('robot1:\n  slam_toolbox:\n    ros__parameters:\n'
                              '      resolution: 0.2\n'
                              '/robot2/:\n  /slam_toolbox:\n    ros__parameters:\n'
                              '      resolution: 0.3\n')
    assert parse_parameter_document(document, node_name='/robot1/slam_toolbox') == {
        'resolution': 0.2}
    assert parse_parameter_document(document, node_name='/robot2/slam_toolbox') == {
        'resolution': 0.3}
    assert parse_parameter_document(document, node_name='/slam_toolbox') == {}
    with pytest.raises(ParameterError, match="section 'robot1/slam_toolbox' has no"):
        parse_parameter_document(yaml.safe_load('robot1:\n  slam_toolbox:\n    resolution: 1\n'))


def test_malformed_files_are_refused(tmp_path):
    """A file that is not a ROS parameter file, or not YAML, is refused with its name."""
    for text in ('just a string\n', 'slam_toolbox:\n  resolution: 0.1\n', 'a: [1, 2\n'):
        path = _write(tmp_path, text)
        with pytest.raises(ParameterError, match='params.yaml'):
            load_params(path)
    with pytest.raises(ParameterError, match='cannot read'):
        load_params(tmp_path / 'missing.yaml')


def test_variance_penalties_are_squared_once():
    """Karto's variances are the squares of the YAML penalties, as slam_toolbox passes them."""
    params = make_params({'distance_variance_penalty': 0.5, 'angle_variance_penalty': 2.0,
                          'loop_match_maximum_variance_coarse': 3.0})
    assert params.distance_variance == pytest.approx(0.25)
    assert params.angle_variance == pytest.approx(4.0)
    assert params.loop_maximum_variance_coarse == pytest.approx(9.0)


def test_ceres_loss_maps_to_robust_kernel():
    """ceres_loss_function selects the GTSAM kernel of loop edges."""
    assert SlamParams().loop_robust_kernel is None
    assert make_params({'ceres_loss_function': 'HuberLoss'}).loop_robust_kernel == 'huber'
    assert make_params({'ceres_loss_function': 'CauchyLoss'}).loop_robust_kernel == 'cauchy'


def test_cross_parameter_checks():
    """Contradictory pairs are refused with both names."""
    with pytest.raises(ParameterError, match='min_laser_range.*max_laser_range'):
        make_params({'min_laser_range': 5.0, 'max_laser_range': 4.0})


def test_replace_validates():
    """SlamParams.replace goes through the same validation."""
    assert SlamParams().replace(resolution=0.1).resolution == 0.1
    with pytest.raises(ParameterError, match="'resolution'"):
        SlamParams().replace(resolution=-1.0)
