# slam_py parameters for localization in a saved map (mode localization): a short running
# chain and short loop chains. Same keys and defaults as slam_toolbox's
# mapper_params_localization.yaml, so either package reads this file unchanged.
slam_toolbox:
  ros__parameters:

    # Solver. slam_toolbox's Ceres options: slam_py solves with GTSAM, maps
    # ceres_loss_function (None | HuberLoss | CauchyLoss) onto a robust kernel on loop
    # edges, and accepts the others without effect.
    solver_plugin: solver_plugins::CeresSolver
    ceres_linear_solver: SPARSE_NORMAL_CHOLESKY
    ceres_preconditioner: SCHUR_JACOBI
    ceres_trust_strategy: LEVENBERG_MARQUARDT
    ceres_dogleg_type: TRADITIONAL_DOGLEG
    ceres_loss_function: None

    # ROS: frames (REP 105: map -> odom -> base_frame -> laser) and topics
    odom_frame: odom
    map_frame: map
    base_frame: base_footprint
    scan_topic: /scan
    use_map_saver: true
    mode: localization  # or mapping

    # The saved map to localize on (a graph slam_py serialized: <map_file_name>.npz) and
    # where the robot is in it. As in slam_toolbox, map_start_pose always wins over
    # map_start_at_dock (it has a default, so it always counts as given); a value that is
    # not [x, y, theta] logs an error and starts at the origin. Starting at the dock is
    # refused in localization (an error; the robot starts at map_start_pose), so this file
    # leaves slam_toolbox's map_start_at_dock: true commented out. Relocalize at run time
    # with initialpose, or let slam_py find the robot (localization_lost_scans below).
    map_file_name: test_steve
    map_start_pose: [0.0, 0.0, 0.0]
    # map_start_at_dock: true

    debug_logging: false
    throttle_scans: 1                 # use every Nth scan
    transform_publish_period: 0.02    # s between map -> odom publications; 0 never publishes
    map_update_interval: 5.0          # s between occupancy-grid rebuilds
    resolution: 0.05                  # m per map cell
    min_laser_range: 0.0              # m; shorter beams are ignored
    max_laser_range: 20.0             # m; clipped to the scan's range_max
    minimum_time_interval: 0.5        # s between processed scans
    transform_timeout: 0.2            # s of TF wait; map -> odom is stamped scan stamp + this
    tf_buffer_duration: 30.           # s of odometry TF history
    stack_size_to_use: 40000000       # C++ only (large-map serialization stack)
    enable_interactive_mode: true     # C++ only (RViz plugin)

    # General: the scan filter, the running chain and links to near chains
    use_scan_matching: true
    use_scan_barycenter: true
    minimum_travel_distance: 0.5      # m
    minimum_travel_heading: 0.5       # rad; slam_py honours it (rotation in place maps)
    scan_buffer_size: 3
    scan_buffer_maximum_scan_distance: 10.0
    link_match_minimum_response_fine: 0.1
    link_scan_maximum_distance: 1.5
    loop_search_maximum_distance: 3.0
    do_loop_closing: true
    loop_match_minimum_chain_size: 3
    loop_match_maximum_variance_coarse: 3.0   # squared before use, as slam_toolbox does
    loop_match_minimum_response_coarse: 0.35
    loop_match_minimum_response_fine: 0.45

    # Correlation parameters: the sequential search window
    correlation_search_space_dimension: 0.5
    correlation_search_space_resolution: 0.01
    correlation_search_space_smear_deviation: 0.1

    # Correlation parameters: the loop-closure search window
    loop_search_space_dimension: 8.0
    loop_search_space_resolution: 0.05
    loop_search_space_smear_deviation: 0.03

    # Scan matcher: motion penalties (both squared before use, as slam_toolbox does) and
    # the coarse-to-fine angle search
    distance_variance_penalty: 0.5
    angle_variance_penalty: 1.0

    fine_search_angle_offset: 0.00349   # rad, the fine step
    coarse_search_angle_offset: 0.349   # rad, +- range of the coarse search
    coarse_angle_resolution: 0.0349     # rad, the coarse step
    minimum_angle_penalty: 0.9
    minimum_distance_penalty: 0.5
    use_response_expansion: true

    # Map: a cell needs more than min_pass_through passes; hit/pass above the threshold
    # is occupied
    min_pass_through: 2
    occupancy_threshold: 0.1

    # slam_py only: false maps without odometry (constant-velocity prediction, and slam_py
    # publishes odom -> base_frame itself)
    # use_odometry: true
    # slam_py only: a match responding below localization_minimum_response is poor;
    # localization_lost_scans poor matches in a row declare the robot lost and start a
    # search of the whole map (0: never, as slam_toolbox, which waits for initialpose)
    # localization_minimum_response: 0.7
    # localization_lost_scans: 3
    # slam_py only: tracking searches +-localization_search_angle_offset (rad) first and
    # coarse_search_angle_offset only when that match is poor or its near-best headings reach
    # the narrow range's ends (0: the whole range only, as slam_toolbox)
    # localization_search_angle_offset: 0.1745
