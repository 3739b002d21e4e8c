"""
The parameter contract: slam_toolbox's parameters, one declaration each.

Every parameter of slam_toolbox's online_async YAML (and the few its node reads besides) is a
field of :class:`SlamParams` with its exact name, type, default, allowed range and a one-line
meaning. The YAML loader here and the rclpy declarations in ``slam_py.ros`` are both made from
these fields, so a slam_toolbox YAML file means the same thing to both. Pure Python: no rclpy.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import logging
import math
import os
import re
from typing import Any, Collection, Iterable, Mapping

from slam_py.errors import InputError, os_problem, shown
import yaml

_LOG = logging.getLogger(__name__)

# Groups, in the order the README and the config files list them.
NODE = 'node and TF'
FILTER = 'scan filter'
MATCHER = 'sequential matcher'
LOOP = 'loop closure'
MAP = 'map'
SOLVER = 'solver'
LIFELONG = 'lifelong'
EXTENSION = 'slam_py extensions'
GROUPS = (NODE, FILTER, MATCHER, LOOP, MAP, SOLVER, LIFELONG, EXTENSION)

DEFAULT_NODE_NAME = 'slam_toolbox'
MAX_PARAMETER_FILE_BYTES = 1 << 20  # 1 MiB
MAX_NESTING = 16  # levels of mappings under ros__parameters
MAX_PARAMETERS = 10000  # names under ros__parameters, once nested names are flattened

# ROS-level parameters every node has; accepted in a file without a warning.
ROS_STANDARD_KEYS = frozenset({'use_sim_time', 'start_type_description_service'})

_LOSS_TO_KERNEL = {'None': None, 'HuberLoss': 'huber', 'CauchyLoss': 'cauchy'}


class ParameterError(InputError):
    """A parameter file or value that slam_py refuses to start with."""


@dataclass(frozen=True)
class ParamSpec:
    """What one parameter is: name, default, allowed values and meaning."""

    name: str
    default: Any
    group: str
    doc: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None
    cpp_only: bool = False
    length: int | None = None
    runtime: bool = False  # may be changed while the node runs (ros2 param set)

    @property
    def kind(self) -> type:
        """Return the Python type of the value: bool, int, float, str or tuple (of floats)."""
        return type(self.default)

    def allowed(self) -> str:
        """Describe the allowed values, for error messages and descriptors."""
        if self.choices is not None:
            return 'one of ' + ', '.join(repr(c) for c in self.choices)
        if self.kind is tuple:
            return ('a list of numbers' if self.length is None
                    else f'a list of {self.length} numbers')
        if self.low is not None and self.high is not None:
            return f'[{self.low:g}, {self.high:g}]'
        if self.kind is bool:
            return 'true or false'
        if self.kind is str:
            return 'a string'
        return 'any ' + self.kind.__name__

    def coerce(self, value: Any) -> Any:
        """
        Return the value converted to this parameter's type, or raise ParameterError.

        Integers are accepted for floating-point parameters (YAML ``30`` for ``30.0``);
        nothing else is converted.
        """
        kind = self.kind
        if kind is bool:
            ok = isinstance(value, bool)
        elif kind is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif kind is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            value = float(value) if ok else value
        elif kind is str:
            ok = isinstance(value, str)
        else:
            ok = (isinstance(value, (list, tuple))
                  and (self.length is None or len(value) == self.length) and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in value))
            value = tuple(float(v) for v in value) if ok else value
        if not ok:
            msg = (f"parameter '{self.name}': value {shown(value)} has the wrong type;"
                   f' expected {self._type_name()}, allowed {self.allowed()}')
            raise ParameterError(msg)
        self._check_allowed(value)
        return value

    def _type_name(self) -> str:
        return {bool: 'bool', int: 'integer', float: 'double', str: 'string',
                tuple: 'double array'}[self.kind]

    def _check_allowed(self, value: Any) -> None:
        bad = False
        if self.choices is not None:
            bad = value not in self.choices
        elif self.low is not None and self.high is not None:
            bad = not (math.isfinite(value) and self.low <= value <= self.high)
        elif self.kind is tuple:
            bad = not all(math.isfinite(v) for v in value)
        if bad:
            msg = (f"parameter '{self.name}': value {shown(value)} is not allowed;"
                   f' allowed {self.allowed()}')
            raise ParameterError(msg)


def _param(default: Any, group: str, doc: str, low: float | None = None,
           high: float | None = None, *, choices: tuple[str, ...] | None = None,
           cpp_only: bool = False, length: int | None = None, runtime: bool = False) -> Any:
    """Declare one parameter as a dataclass field carrying its ParamSpec."""
    spec = {'default': default, 'group': group, 'doc': doc, 'low': low, 'high': high,
            'choices': choices, 'cpp_only': cpp_only, 'length': length, 'runtime': runtime}
    return field(default=default, metadata={'spec': spec})


_PI = 3.1416
_TWO_PI = 6.2832


@dataclass(frozen=True)
class SlamParams:
    """
    Validated parameter values; defaults are slam_toolbox's online_async YAML.

    Build it with :func:`make_params` or :func:`load_params`, which check types and ranges.
    """

    # -- node and TF -------------------------------------------------------------------------
    odom_frame: str = _param('odom', NODE, 'Frame of the odometry (odom -> base_frame on /tf)')
    map_frame: str = _param('map', NODE, 'Frame of the map; slam_py publishes map -> odom')
    base_frame: str = _param('base_footprint', NODE, 'Frame of the robot base')
    scan_topic: str = _param('/scan', NODE, 'LaserScan topic to subscribe to')
    scan_queue_size: int = _param(1, NODE, 'Async node: scans queued for processing (the '
                                  'newest kept, drops counted); the sync node queues all',
                                  1, 10000)
    map_name: str = _param('/map', NODE, 'OccupancyGrid topic; metadata on <map_name>_metadata')
    use_map_saver: bool = _param(True, NODE, 'Offer the save_map service (map_saver format)')
    mode: str = _param('mapping', NODE, 'mapping builds a map; localization uses a saved one',
                       choices=('mapping', 'localization'))
    debug_logging: bool = _param(False, NODE, 'Log at debug level')
    throttle_scans: int = _param(1, NODE, 'Use every Nth scan', 1, 1000)
    transform_publish_period: float = _param(
        0.02, NODE, 'Period of the map -> odom publication in s; 0 never publishes', 0.0, 100.0)
    map_update_interval: float = _param(
        5.0, NODE, 'Period of the occupancy-grid rebuild and publication in s', 0.001, 86400.0)
    min_laser_range: float = _param(
        0.0, NODE, 'Beams shorter than this (m) are ignored', 0.0, 1000.0)
    max_laser_range: float = _param(
        20.0, NODE, 'Beams are used up to this range in m (clipped to range_max)', 0.01, 1000.0)
    minimum_time_interval: float = _param(
        0.5, NODE, 'Minimum time between processed scans in s', 0.0, 3600.0)
    transform_timeout: float = _param(
        0.2, NODE, 'TF wait in s; map -> odom is stamped scan stamp + this', 0.0, 60.0)
    tf_buffer_duration: float = _param(
        30.0, NODE, 'Seconds of odometry TF history kept', 0.1, 1.0e6)
    stack_size_to_use: int = _param(
        40000000, NODE, 'Thread stack size of slam_toolbox (C++ only; no effect here)',
        0, 2**31 - 1, cpp_only=True)
    enable_interactive_mode: bool = _param(
        True, NODE, 'RViz plugin interactive markers (C++ only; no effect here)', cpp_only=True)
    position_covariance_scale: float = _param(
        1.0, NODE, 'Scale of the published pose position covariance', 0.0, 1.0e6)
    yaw_covariance_scale: float = _param(
        1.0, NODE, 'Scale of the published pose yaw covariance', 0.0, 1.0e6)
    map_file_name: str = _param('', NODE, 'Serialized map to continue from at start ("": none)')
    map_start_pose: tuple = _param(
        (0.0, 0.0, 0.0), NODE, 'Pose [x, y, theta] at which to start on map_file_name; wins '
        'over map_start_at_dock; another length logs an error and starts at the origin')
    map_start_at_dock: bool = _param(
        False, NODE, 'Start on map_file_name at its first node; map_start_pose wins (as in '
        'slam_toolbox, whose map_start_pose always counts as given); refused in localization')
    use_lifecycle_manager: bool = _param(
        False, NODE, "Leave the lifecycle transitions to Nav2's lifecycle manager (no bond here)")

    # -- scan filter and running chain ----------------------------------------------------------
    use_scan_matching: bool = _param(True, FILTER, 'Correct odometry by scan matching')
    use_scan_barycenter: bool = _param(
        True, FILTER, 'Measure travel between scan barycentres rather than poses')
    minimum_travel_distance: float = _param(
        0.5, FILTER, 'Travel in m after which a scan is processed', 0.0, 1000.0)
    minimum_travel_heading: float = _param(
        0.5, FILTER, 'Rotation in rad after which a scan is processed (honoured here)',
        0.0, _TWO_PI)
    scan_buffer_size: int = _param(
        10, FILTER, 'Scans in the running chain matched against', 1, 10000)
    scan_buffer_maximum_scan_distance: float = _param(
        10.0, FILTER, 'Largest distance in m between first and last scan of the chain',
        0.0, 1000.0)
    link_match_minimum_response_fine: float = _param(
        0.1, FILTER, 'Minimum response to link a scan to a near chain', 0.0, 1.0)
    link_scan_maximum_distance: float = _param(
        1.5, FILTER, 'Largest distance in m to a near chain that is linked', 0.0, 1000.0)

    # -- sequential matcher (Olson 2009 correlation grid, Karto's coarse-to-fine) -----------
    correlation_search_space_dimension: float = _param(
        0.5, MATCHER, 'Side in m of the sequential search window', 0.01, 100.0)
    correlation_search_space_resolution: float = _param(
        0.01, MATCHER, 'Fine x/y step in m; the coarse pass uses twice it', 0.001, 1.0)
    correlation_search_space_smear_deviation: float = _param(
        0.1, MATCHER, 'Gaussian smear of the lookup grid in m', 0.001, 10.0)
    coarse_search_angle_offset: float = _param(
        0.349, MATCHER, 'Half range in rad of the coarse angle search', 0.0, _PI)
    coarse_angle_resolution: float = _param(
        0.0349, MATCHER, 'Coarse angle step in rad', 0.0001, _PI)
    fine_search_angle_offset: float = _param(
        0.00349, MATCHER, 'Fine angle step in rad (over +-half a coarse step)', 0.0001, _PI)
    use_response_expansion: bool = _param(
        True, MATCHER, 'On a zero response widen the angle range (up to 3 times)')
    distance_variance_penalty: float = _param(
        0.5, MATCHER, 'Penalty on distance from odometry (squared, as slam_toolbox does)',
        0.0001, 1000.0)
    angle_variance_penalty: float = _param(
        1.0, MATCHER, 'Penalty on angle from odometry (squared, as slam_toolbox does)',
        0.0001, 1000.0)
    minimum_distance_penalty: float = _param(
        0.5, MATCHER, 'Floor of the distance penalty factor', 0.0, 1.0)
    minimum_angle_penalty: float = _param(
        0.9, MATCHER, 'Floor of the angle penalty factor', 0.0, 1.0)

    # -- loop closure ---------------------------------------------------------------------------
    do_loop_closing: bool = _param(True, LOOP, 'Search for loop closures')
    loop_search_maximum_distance: float = _param(
        3.0, LOOP, 'Candidates lie within this distance in m of the current pose', 0.0, 1000.0)
    loop_match_minimum_chain_size: int = _param(
        10, LOOP, 'Fewest scans in a candidate chain', 1, 10000)
    loop_match_minimum_response_coarse: float = _param(
        0.35, LOOP, 'Minimum coarse response of a loop match', 0.0, 1.0)
    loop_match_maximum_variance_coarse: float = _param(
        3.0, LOOP, 'Largest coarse variance of a loop match (squared, as slam_toolbox does)',
        0.0, 1000.0)
    loop_match_minimum_response_fine: float = _param(
        0.45, LOOP, 'Minimum fine response of a loop match', 0.0, 1.0)
    loop_search_space_dimension: float = _param(
        8.0, LOOP, 'Side in m of the loop search window', 0.1, 1000.0)
    loop_search_space_resolution: float = _param(
        0.05, LOOP, 'x/y step in m of the loop search', 0.001, 10.0)
    loop_search_space_smear_deviation: float = _param(
        0.03, LOOP, 'Gaussian smear of the loop lookup grid in m', 0.001, 10.0)

    # -- map --------------------------------------------------------------------------------------
    resolution: float = _param(0.05, MAP, 'Occupancy-grid cell size in m', 0.001, 10.0)
    min_pass_through: int = _param(
        2, MAP, 'A cell needs more beam passes than this to be decided', 0, 100000)
    occupancy_threshold: float = _param(
        0.1, MAP, 'Hit/pass ratio above which a cell is occupied', 0.0, 1.0)

    # -- solver (slam_toolbox's Ceres options; slam_py solves with GTSAM) --------------------
    solver_plugin: str = _param(
        'solver_plugins::CeresSolver', SOLVER, 'Solver plugin (C++ only; GTSAM is used here)',
        cpp_only=True)
    ceres_linear_solver: str = _param(
        'SPARSE_NORMAL_CHOLESKY', SOLVER, 'Ceres linear solver (C++ only)', cpp_only=True)
    ceres_preconditioner: str = _param(
        'SCHUR_JACOBI', SOLVER, 'Ceres preconditioner (C++ only)', cpp_only=True)
    ceres_trust_strategy: str = _param(
        'LEVENBERG_MARQUARDT', SOLVER, 'Ceres trust-region strategy (C++ only)', cpp_only=True)
    ceres_dogleg_type: str = _param(
        'TRADITIONAL_DOGLEG', SOLVER, 'Ceres dogleg type (C++ only)', cpp_only=True)
    ceres_loss_function: str = _param(
        'None', SOLVER, 'Robust loss on loop edges: a GTSAM Huber or Cauchy kernel',
        choices=tuple(_LOSS_TO_KERNEL))

    # -- lifelong (experimental in slam_toolbox) ------------------------------------------------
    lifelong_search_use_tree: bool = _param(
        False, LIFELONG, 'Search lifelong candidates with a tree')
    lifelong_minimum_score: float = _param(
        0.1, LIFELONG, 'Nodes scoring below this are removed', 0.0, 1.0)
    lifelong_iou_match: float = _param(
        0.85, LIFELONG, 'Scan overlap (IoU) above which scans are candidates', 0.0, 1.0)
    lifelong_node_removal_score: float = _param(
        0.04, LIFELONG, 'Score below which a node is removed', 0.0, 1.0)
    lifelong_overlap_score_scale: float = _param(
        0.06, LIFELONG, 'Weight of overlap in the node score', 0.0, 100.0)
    lifelong_constraint_multiplier: float = _param(
        0.08, LIFELONG, 'Weight of constraint count in the node score', 0.0, 100.0)
    lifelong_nearby_penalty: float = _param(
        0.001, LIFELONG, 'Penalty per nearby node in the node score', 0.0, 100.0)
    lifelong_candidates_scale: float = _param(
        0.03, LIFELONG, 'Weight of candidate count in the node score', 0.0, 100.0)

    # -- slam_py extensions (not in slam_toolbox) -------------------------------------------
    use_odometry: bool = _param(
        True, EXTENSION, 'Read odom -> base_frame; false: predict with constant velocity')
    autostart: bool = _param(
        True, EXTENSION, 'Configure and activate at start (unless use_lifecycle_manager); '
        'false: stay unconfigured like slam_toolbox until a lifecycle transition')
    map_save_path: str = _param(
        'map', EXTENSION, 'Path stem save_map writes (<stem>.pgm, <stem>.yaml); settable live',
        runtime=True)
    posegraph_path: str = _param(
        'posegraph', EXTENSION, 'Path stem serialize_map writes and deserialize_map reads '
        '(<stem>.npz); settable live', runtime=True)
    # Loop verification (core/loop.py): gates after Karto's, and a back-end that drops an
    # accepted loop edge the rest of the graph contradicts. On by default.
    loop_verification: bool = _param(
        True, EXTENSION, 'Verify loop closures beyond Karto (ambiguity, graph consistency, '
        'back-end pruning); false gives the gates of Karto alone')
    loop_match_ambiguity_ratio: float = _param(
        0.85, EXTENSION, 'A loop match is ambiguous when a distinct pose scores at least this '
        'fraction of the best coarse response (with loop_match_peak_response: their peaks)',
        0.5, 1.0)
    # Karto's coarse lattice steps wider than the loop grid's smear, so the best coarse
    # response depends on where the lattice happens to fall on the peak (matcher._peak).
    loop_match_peak_response: bool = _param(
        True, EXTENSION, 'With loop_verification: the coarse response gate and the ambiguity '
        "ratio read each peak's height (a fine pass on the loop grid around it) instead of "
        "the coarse lattice's sample of it; false: the lattice's values, as Karto")
    loop_match_wide_view: bool = _param(
        True, EXTENSION, 'An ambiguous loop match is tried again with the scan and its '
        'own recent past matched together; unique then, it goes on through the other gates')
    loop_match_wide_view_distance: float = _param(
        20.0, EXTENSION, 'How far back along its own path (m) the wide view of an ambiguous '
        'loop match reaches', 0.0, 1000.0)
    loop_match_wide_view_slide: float = _param(
        0.3, EXTENSION, 'How far (m) the scan alone, fine-matched from the pose of the wide '
        'view that made its loop unique, may land from that pose (with '
        'loop_match_ambiguity_angle); further, it slid to an alias: refused as ambiguous',
        0.0, 10.0)
    # A loop edge whose own covariance admits a false edge's error (core/loop.py).
    loop_match_maximum_deviation_fine: float = _param(
        0.28, EXTENSION, "With loop_verification: a loop whose fine match (the edge's pose and "
        "covariance, Karto's response covariance) has a positional standard deviation above "
        'this (m) along its weakest axis is refused (gate fine_variance); 100 switches it off',
        0.01, 100.0)
    # From the wide view's pose the scan alone can still slide along the corridor that made
    # it ambiguous; its local map cannot (bench/wide_view_pose.py, docs/results.md). Off by
    # default: no better over whole runs, and the local map's fine match costs tens of ms.
    loop_match_local_map_pose: str = _param(
        'off', EXTENSION, "A loop the wide view made unique: fuse takes the scan's and its "
        "local map's fine matches fused by their covariances as its pose; record keeps the "
        "scan alone's and records all three poses; off matches the scan alone only",
        choices=('off', 'record', 'fuse'))
    # A unique match inside the loop window proves nothing when the true place may lie
    # outside it: in a long corridor with doors, drift along it beyond the window's
    # half-width leaves only aliases inside, and the best of them looks unique.
    loop_match_window_check: bool = _param(
        True, EXTENSION, 'With loop_verification: a loop whose graph path allows more drift '
        '(loop_consistency_*) than half the loop window is matched again as a wide view over '
        'a window twice as wide; where that fits at least loop_match_minimum_response_coarse, '
        'it must land within loop_match_ambiguity_distance and _angle of the match and be '
        'unique there')
    loop_match_ambiguity_distance: float = _param(
        0.3, EXTENSION, 'Poses further than this (m) from the best loop match are distinct',
        0.01, 100.0)
    loop_match_ambiguity_angle: float = _param(
        0.0873, EXTENSION, 'Poses turned more than this (rad) from the best loop match are '
        'distinct', 0.001, 3.2)
    loop_consistency_distance: float = _param(
        0.25, EXTENSION, 'Largest correction (m) a loop may apply to its scan, plus the drift '
        'allowance below', 0.0, 1000.0)
    loop_consistency_drift: float = _param(
        0.05, EXTENSION, 'Drift allowance: m of loop correction per m of graph path between '
        'the two scans of the loop', 0.0, 10.0)
    loop_consistency_angle: float = _param(
        0.1, EXTENSION, 'Largest rotation (rad) a loop may apply to its scan, plus the drift '
        'allowance below', 0.0, 3.2)
    loop_consistency_angle_drift: float = _param(
        0.005, EXTENSION, 'Drift allowance: rad of loop rotation per m of graph path', 0.0, 1.0)
    loop_prune_residual_distance: float = _param(
        0.3, EXTENSION, 'After a loop solve, a loop edge still off by more than this (m) is '
        'switched off', 0.01, 1000.0)
    loop_prune_residual_angle: float = _param(
        0.0873, EXTENSION, 'After a loop solve, a loop edge still turned by more than this '
        '(rad) is switched off', 0.001, 3.2)
    # The node's pose graph solves in a child process (graph.IsamProcess): GTSAM holds the
    # GIL for a whole iSAM2 update, so a solve on the loop closer's thread stalled the scan
    # thread for its length (bench/scale.py's live part measures both).
    solver_process: bool = _param(
        True, EXTENSION, 'Solve the pose graph (iSAM2) in a process of its own, so that a '
        "solve never stalls the node's scan thread; false solves in the node's process")
    # slam_toolbox publishes map -> odom on its transform_publish_period timer only, so the
    # correction for a new scan waits up to a period (20 ms at the defaults) after the scan
    # is processed; this also publishes it at once (the timer still runs).
    transform_publish_on_scan: bool = _param(
        True, EXTENSION, 'Also publish map -> odom as soon as a scan is mapped, not only '
        'every transform_publish_period (which, at 0, still turns all publishing off)')
    # The node's loop closer and map builder run on threads of their own beside the scan
    # thread; on a robot's few cores their kernels took the scan thread's cores (bench/
    # scale.py --part background, 10,000 nodes on 2 cores: per-scan p95 26.8 and 27.8 ms at
    # niceness 0, 24.9 and 25.1 at 10). Linux with numba's GNU OpenMP only
    # (core/loop_closer.thread_priority_unsupported says why not elsewhere).
    background_thread_niceness: int = _param(
        10, EXTENSION, 'Niceness added to the loop-closing and map-building threads, their '
        "kernels' worker threads and the iSAM2 process, so the scan thread gets the cores "
        "first; 0 keeps them at the node's priority (Linux with numba's GNU OpenMP)", 0, 19)
    # Sub-cell scan matching (core/refine.py): every fine match, sequential and loop, is
    # refined past Karto's search lattice by point-to-line Gauss-Newton. On by default. The
    # edges keep Karto's response covariance by default: on the corrected real logs of
    # bench/loops.py it gave the better graphs than the fit's Hessian covariance (5 of 7).
    use_scan_refinement: bool = _param(
        True, EXTENSION, 'Refine every fine scan match past the search lattice (point-to-line '
        "Gauss-Newton within the coarse cell); false gives Karto's lattice pose exactly")
    scan_refinement_covariance: str = _param(
        'response', EXTENSION, 'Edge covariance of a refined match: hessian (residual variance '
        "times the inverse Gauss-Newton Hessian) or response (Karto's response surface)",
        choices=('hessian', 'response'))
    # A match centred on the odometry prediction (sequential matching, localization with
    # odometry) takes its value along the directions the scan cannot observe (a featureless
    # corridor's axis; refine.py, Zhang et al. 2016) instead of the lattice's, whose
    # correlation with the chain behind the scan peaks behind the truth.
    scan_refinement_unobserved_from_odometry: bool = _param(
        True, EXTENSION, 'With use_scan_refinement: a match centred on the odometry '
        'prediction (sequential, localization) takes its value along directions the scan '
        "cannot observe (a corridor's axis); false keeps the lattice's value there")

    # Localization (core/localizer.py): when matches stay poor the localizer declares itself
    # lost and searches the whole map (slam_toolbox waits for initialpose).
    localization_minimum_response: float = _param(
        0.7, EXTENSION, 'Localization: a match responding below this is poor; a recovery '
        "pose's fine match must reach it", 0.0, 1.0)
    localization_lost_scans: int = _param(
        3, EXTENSION, 'Localization: this many poor matches in a row declare the robot lost '
        'and start the map-wide search; 0 never (slam_toolbox: wait for initialpose)',
        0, 10000)
    # Tracking near a known pose with odometry needs no +-20 degrees: the localizer searches
    # a narrower angle range first and slam_toolbox's only when the narrow match is poor or
    # its near-best poses reach the range's ends (the whole range could change the match).
    localization_search_angle_offset: float = _param(
        0.1745, EXTENSION, 'Localization: half range in rad of the angle search tried first; '
        'a poor match or one whose near-best poses reach its ends is searched again over '
        'coarse_search_angle_offset; 0 or at least that: the whole range only (slam_toolbox)',
        0.0, _PI)

    # Karto's variances. slam_toolbox hands Karto the square of these YAML values, so the
    # "same" YAML means the same search; this is the only place the squaring happens.
    @property
    def distance_variance(self) -> float:
        """Karto's distance variance: distance_variance_penalty squared."""
        return _karto_variance(self.distance_variance_penalty)

    @property
    def angle_variance(self) -> float:
        """Karto's angle variance: angle_variance_penalty squared."""
        return _karto_variance(self.angle_variance_penalty)

    @property
    def loop_maximum_variance_coarse(self) -> float:
        """Karto's loop coarse variance gate: loop_match_maximum_variance_coarse squared."""
        return _karto_variance(self.loop_match_maximum_variance_coarse)

    @property
    def loop_robust_kernel(self) -> str | None:
        """GTSAM robust kernel for loop edges from ceres_loss_function: huber, cauchy or None."""
        return _LOSS_TO_KERNEL[self.ceres_loss_function]

    def replace(self, **changes: Any) -> SlamParams:
        """Return a copy with some values changed, validated like a file."""
        values = self.as_dict()
        values.update(changes)
        return make_params(values, noted=changes)

    def as_dict(self) -> dict[str, Any]:
        """Return every parameter's value by name."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def _karto_variance(yaml_penalty: float) -> float:
    return yaml_penalty * yaml_penalty


SPECS: tuple[ParamSpec, ...] = tuple(
    ParamSpec(name=f.name, **f.metadata['spec']) for f in dataclasses.fields(SlamParams))
SPEC_BY_NAME: dict[str, ParamSpec] = {s.name: s for s in SPECS}


def make_params(values: Mapping[str, Any], *, source: str = 'parameters',
                noted: Collection[str] | None = None) -> SlamParams:
    """
    Validate parameter values and return them as SlamParams.

    Unknown names give one warning naming them; slam_toolbox's C++-only options give one info
    line; the lifelong parameters, accepted and not used, give one warning naming them; a
    wrong type or a value out of range raises ParameterError naming the parameter, the value
    and the allowed range (every such problem at once).

    :param values: parameter name to value; names missing keep their defaults.
    :param source: what the values came from, for messages (a file name).
    :param noted: the names the three notes above may name (all when None): replace() notes
        only the values it changes, not every default it carries along.
    """
    named = values.keys() if noted is None else [k for k in values if k in noted]
    unknown = sorted(k for k in named if k not in SPEC_BY_NAME and k not in ROS_STANDARD_KEYS)
    if unknown:
        _LOG.warning('%s: unknown parameters ignored: %s', source, ', '.join(unknown))
    cpp_only = sorted(k for k in named if k in SPEC_BY_NAME and SPEC_BY_NAME[k].cpp_only)
    if cpp_only:
        _LOG.info('%s: slam_toolbox C++ options accepted with no effect in slam_py: %s',
                  source, ', '.join(cpp_only))
    lifelong = sorted(k for k in named if k in SPEC_BY_NAME and SPEC_BY_NAME[k].group == LIFELONG)
    if lifelong:
        _LOG.warning('%s: accepted and not used (lifelong mapping is not implemented in '
                     'slam_py): %s', source, ', '.join(lifelong))
    checked: dict[str, Any] = {}
    errors: list[str] = []
    for name, value in values.items():
        if name in SPEC_BY_NAME:
            try:
                checked[name] = SPEC_BY_NAME[name].coerce(value)
            except ParameterError as err:
                errors.append(str(err))
    params = SlamParams(**checked)
    errors.extend(_cross_check(params))
    if errors:
        msg = f'{source}: ' + '; '.join(errors)
        raise ParameterError(msg)
    return params


def _cross_check(params: SlamParams) -> Iterable[str]:
    """Yield problems that involve two parameters together."""
    if params.min_laser_range >= params.max_laser_range:
        yield (f"parameter 'min_laser_range': value {params.min_laser_range!r} must be below "
               f'max_laser_range ({params.max_laser_range!r})')
    for window in ('correlation_search_space', 'loop_search_space'):
        step = getattr(params, f'{window}_resolution')
        side = getattr(params, f'{window}_dimension')
        if step * 2 > side:
            yield (f"parameter '{window}_resolution': value {step!r} must be at most half of "
                   f'{window}_dimension ({side!r})')


def parse_parameter_document(document: Any, *, node_name: str = DEFAULT_NODE_NAME,
                             source: str = 'parameters') -> dict[str, Any]:
    """
    Extract a node's parameter values from a parsed ROS 2 parameter YAML document.

    Sections apply as rcl applies them: ``/**`` and other wildcards first, then the node's
    own name (``slam_toolbox``, ``/slam_toolbox`` or ``/ns/slam_toolbox``, also written as
    a namespace's mapping holding the node's); nested mappings under ``ros__parameters``
    become dotted names.

    :param document: the YAML document as loaded.
    :param node_name: the node's name or fully qualified name.
    :param source: what the document came from, for messages.
    """
    if not isinstance(document, dict) or not document:
        msg = f'{source}: not a ROS 2 parameter file (expected "<node>: ros__parameters: ...")'
        raise ParameterError(msg)
    fqn = node_name if node_name.startswith('/') else '/' + node_name
    matched: list[tuple[int, dict[str, Any]]] = []
    for key, section in _sections(document, source):
        if _node_pattern_matches(str(key), fqn):
            params = section['ros__parameters'] or {}
            if not isinstance(params, dict):
                msg = f'{source}: {key}.ros__parameters is not a mapping'
                raise ParameterError(msg)
            exact = '*' not in str(key)
            try:
                matched.append((int(exact), _flatten(params)))
            except ParameterError as err:
                msg = f'{source}: {err}'
                raise ParameterError(msg) from None
    if not matched:
        _LOG.warning('%s: no section applies to node %s (sections: %s)', source, fqn,
                     ', '.join(str(k) for k in document))
    values: dict[str, Any] = {}
    for _, params in sorted(matched, key=lambda item: item[0]):
        values.update(params)
    return values


def _sections(document: dict, source: str, prefix: str = '', depth: int = 0):
    """
    Yield (node name, section) for every section with ros__parameters.

    Namespaces may nest, as rcl reads them: ``ns: {slam_toolbox: {ros__parameters: ...}}``
    is the section ``ns/slam_toolbox``.
    """
    for key, section in document.items():
        name = f"{prefix.rstrip('/')}/{str(key).strip('/')}" if prefix else str(key)
        if isinstance(section, dict) and 'ros__parameters' in section:
            yield name, section
        elif (isinstance(section, dict) and section and depth < MAX_NESTING
              and all(isinstance(v, dict) for v in section.values())):
            yield from _sections(section, source, name, depth + 1)
        else:
            msg = f'{source}: section {shown(name)} has no ros__parameters mapping'
            raise ParameterError(msg)


def _node_pattern_matches(pattern: str, fqn: str) -> bool:
    """Match a parameter-file section key against a node's fully qualified name."""
    pattern = pattern if pattern.startswith('/') else '/' + pattern
    regex = re.escape(pattern).replace(r'\*\*', '.*').replace(r'\*', '[^/]*')
    if re.fullmatch(regex, fqn):
        return True
    # A bare node name applies to that node in any namespace, as ROS users expect.
    return '/' not in pattern[1:] and '*' not in pattern and fqn.rsplit('/', 1)[-1] == pattern[1:]


def _flatten(params: Mapping[str, Any], prefix: str = '', depth: int = 0) -> dict[str, Any]:
    """Return nested mappings as dotted names; refuse self-containing or exploding ones."""
    where = shown(prefix[:-1]) if prefix else 'ros__parameters'
    if depth > MAX_NESTING:  # a YAML alias can make a mapping that contains itself
        msg = f'parameters nested more than {MAX_NESTING} levels deep under {where}'
        raise ParameterError(msg)
    flat: dict[str, Any] = {}
    for key, value in params.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            flat.update(_flatten(value, name + '.', depth + 1))
        else:
            flat[name] = value
        if len(flat) > MAX_PARAMETERS:  # YAML aliases can multiply the entries
            msg = f'more than {MAX_PARAMETERS} parameters under {where}'
            raise ParameterError(msg)
    return flat


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, reading 1e-2 and 1e308 as numbers as rcl does (YAML 1.2)."""


_Loader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r'^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$'),
    list('-+0123456789'))


def yaml_value(text: str) -> Any:
    """Return one value written as in a parameter file (1e-2 is a number), or the text."""
    try:
        return yaml.load(text, Loader=_Loader)  # a SafeLoader: no Python objects
    except yaml.YAMLError:
        return text


def read_parameter_document(path: str | os.PathLike[str]) -> Any:
    """
    Read and parse a parameter YAML file, or raise ParameterError saying why it cannot be.

    The file must be UTF-8 text of at most MAX_PARAMETER_FILE_BYTES (slam_toolbox's files
    are a few kB; a larger one is not a parameter file, and parsing it would take long).
    """
    source = os.fspath(path)
    try:
        with open(path, 'rb') as stream:
            data = stream.read(MAX_PARAMETER_FILE_BYTES + 1)
    except IsADirectoryError:
        msg = f'{source}: is a folder, not a parameter file'
        raise ParameterError(msg) from None
    except OSError as err:
        msg = f'{source}: cannot read the parameter file: {os_problem(err)}'
        raise ParameterError(msg) from None
    if len(data) > MAX_PARAMETER_FILE_BYTES:
        msg = (f'{source}: larger than {MAX_PARAMETER_FILE_BYTES // 1024} kB, too large for '
               'a parameter file')
        raise ParameterError(msg)
    try:
        text = data.decode('utf-8')
    except UnicodeDecodeError as err:
        line = data[:err.start].count(b'\n') + 1
        msg = (f'{source}: not a text parameter file (byte 0x{data[err.start]:02x} on line '
               f'{line} is not UTF-8)')
        raise ParameterError(msg) from None
    if '\x00' in text:
        msg = f'{source}: not a text parameter file (it holds NUL bytes)'
        raise ParameterError(msg)
    try:
        return yaml.load(text, Loader=_Loader)  # a SafeLoader: no Python objects
    except yaml.YAMLError as err:
        mark = getattr(err, 'problem_mark', None)
        where = f' on line {mark.line + 1}' if mark is not None else ''
        problem = getattr(err, 'problem', None) or str(err).splitlines()[0]
        msg = f'{source}: not valid YAML{where}: {problem}'
        raise ParameterError(msg) from None
    except RecursionError:
        msg = f'{source}: YAML nested too deeply'
        raise ParameterError(msg) from None


def load_parameter_file(path: str | os.PathLike[str], *,
                        node_name: str = DEFAULT_NODE_NAME) -> dict[str, Any]:
    """Read a ROS 2 parameter YAML file (slam_toolbox's own files unchanged) into values."""
    return parse_parameter_document(read_parameter_document(path), node_name=node_name,
                                    source=os.fspath(path))


def load_params(path: str | os.PathLike[str] | None = None, *,
                node_name: str = DEFAULT_NODE_NAME,
                overrides: Mapping[str, Any] | None = None) -> SlamParams:
    """
    Load, validate and return parameters from a YAML file plus explicit overrides.

    :param path: a ROS 2 parameter file, or None for the defaults.
    :param node_name: which node's section to read.
    :param overrides: values that win over the file's.
    """
    values = load_parameter_file(path, node_name=node_name) if path is not None else {}
    values.update(overrides or {})
    return make_params(values, source=os.fspath(path) if path is not None else 'parameters')


def specs_by_group() -> dict[str, list[ParamSpec]]:
    """Return the parameter declarations grouped, in GROUPS order."""
    grouped: dict[str, list[ParamSpec]] = {g: [] for g in GROUPS}
    for spec in SPECS:
        grouped[spec.group].append(spec)
    return grouped
