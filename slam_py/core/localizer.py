"""
Localization on a saved map: slam_toolbox's localization mode, and recovery when lost.

The saved pose graph (fileio.posegraph.PoseGraphFile) is read once and never changed: its
scans, at their saved poses, are the map. Per scan, as slam_toolbox's localization does:

1. the scan filter decides whether the scan is processed (the same filter as mapping);
2. its pose is predicted from odometry through the current map -> odom correction;
3. it is matched (the correlative scan matcher, Olson 2009 / Karto) against the saved scans
   nearest the prediction. The localizer's own well-matched scans are kept in a rolling
   buffer of scan_buffer_size (Karto's running chain; slam_toolbox drops localization scans
   from its graph as they leave it, so the saved graph never grows) and join the reference
   only off the saved map: matched against its own recent scans, an estimate that went
   wrong would agree with itself (a kidnapped robot matches its own wrong scans well);
4. map -> odom becomes the matched pose composed with the inverse odometry.

Beyond slam_toolbox, which needs someone to publish initialpose once it is lost: when the
match response stays below localization_minimum_response for localization_lost_scans
scans in a row, the localizer declares itself lost. On each following scan it goes on
matching near its estimate (as slam_toolbox would) and searches the whole map, every
position and heading, by the exact branch and bound of the loop search (Hess et al. 2016).
A pose is taken only when it wins clearly over the whole map: its coarse response passes
loop_match_minimum_response_coarse; the search's runner-up (the best pose 1 m or 20
degrees away, matcher.runner_up_pose), refined like the winner, leaves at least
RECOVERY_MISFIT_RATIO times as much of the scan unexplained (the uniqueness test of place
recognition, on the correlation surface; a ratio of responses near 1 cannot tell a
0.99 match from its 0.96 twin); and the winner's fine response passes
localization_minimum_response. The window is always the whole map: a pose that wins a
smaller window around the dead-reckoned pose may have a twin outside it (the 180-degree
twin of a symmetric hall), so only the whole map can say that a pose wins clearly. Each
loss and recovery is an event record.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field, replace
import logging
import math
import time

import numpy as np

from slam_py.core.chain import ChainScan, RunningChain
from slam_py.core.filter import ScanFilter
from slam_py.core.grid import GridMap, MapBuilder, OccupancyGrid
from slam_py.core.loop import SpatialIndex
from slam_py.core.mapper import facing_reference, SKIP_NO_HITS
from slam_py.core.matcher import CorrelativeScanMatcher, MatcherConfig, MatchResult
from slam_py.core.scan import convert_ranges, LaserMount, ScanGeometry, ScanPoints
from slam_py.core.se2 import compose, inverse, transform_points

_LOG = logging.getLogger(__name__)

TRACKING = 'tracking'
LOST = 'lost'
EVENT_LOST = 'lost'
EVENT_RECOVERED = 'recovered'
EVENT_INITIAL_POSE = 'initial_pose'
REFERENCE_NODES = 8  # saved scans nearest the prediction that make the reference
REFERENCE_RADIUS = 4.0  # m: how far those scans may be
RECOVERY_POINTS = 200  # hits used by the coarse recovery search (every k-th beam)
# The recovery search's runner-up is the best pose this far (m) or this turned (rad) from
# its optimum; closer poses are the same peak, widened by the smear.
RECOVERY_DISTINCT = (1.0, 0.35)
# A recovery pose wins clearly when its refined runner-up leaves at least this many times
# as much of the scan unexplained (1 - response) as it does itself, a misfit below the floor
# counting as the floor: noise and the lattice leave about 1 % unexplained at the true pose,
# so smaller differences are no evidence (the twins of a bare hall differ by 0.3 %).
RECOVERY_MISFIT_RATIO = 2.0
RECOVERY_MISFIT_FLOOR = 0.01


def start_pose(params, *, localization: bool) -> tuple[np.ndarray, list[tuple[int, str]]]:
    """
    Return where a session on map_file_name starts, and what to log about it (level, text).

    slam_toolbox's rule (Jazzy): map_start_pose is declared with a default, so it always
    counts as given and wins over map_start_at_dock; a value that is not [x, y, theta]
    logs an error and starts at the origin. Starting at the dock is refused in
    localization. (deserialize_map START_AT_FIRST_NODE still starts a mapping session at
    the dock.)
    """
    messages = []
    pose = np.array(params.map_start_pose, dtype=float).reshape(-1)
    if pose.shape != (3,):
        messages.append((logging.ERROR, f'map_start_pose {list(params.map_start_pose)!r} is '
                                        'not [x, y, theta]: starting at the origin'))
        pose = np.zeros(3)
    if params.map_start_at_dock and localization:
        messages.append((logging.ERROR, 'map_start_at_dock: starting at the dock is not '
                                        'supported in localization; starting at '
                                        'map_start_pose'))
    elif params.map_start_at_dock:
        messages.append((logging.WARNING, 'map_start_pose wins over map_start_at_dock (as in '
                                          'slam_toolbox): starting at map_start_pose'))
    return pose, messages


@dataclass(frozen=True)
class LocalizationResult:
    """What process() did with one scan (the fields the node reads, as ProcessResult)."""

    accepted: bool
    reason: str | None
    pose: np.ndarray | None
    map_to_odom: np.ndarray
    response: float = 0.0
    covariance: np.ndarray | None = None
    odom_pose: np.ndarray | None = None
    state: str = TRACKING
    events: tuple[dict, ...] = field(default_factory=tuple)
    loop_candidates: tuple = field(default_factory=tuple)  # none: the graph is not changed
    pruned_loops: tuple = field(default_factory=tuple)


@dataclass(frozen=True)
class SavedEdge:
    """An edge of the saved graph, for the graph markers."""

    a: int
    b: int
    kind: str


@dataclass(frozen=True)
class SavedGraph:
    """The saved graph's edges, read-only (the node draws them as Mapper.graph's)."""

    edges: tuple[SavedEdge, ...]


class Localizer:
    """
    Localize scans on a saved map; see the module docstring.

    :param record: the saved pose graph (never changed).
    :param params: the parameter contract's values (mode localization).
    :param start: the pose [x, y, theta] of the first scan in the map frame; None: the
        start-pose rule (start_pose) on params.
    """

    def __init__(self, record, params, start: np.ndarray | None = None) -> None:
        if len(record) == 0:
            msg = 'the saved map has no scans to localize on'
            raise ValueError(msg)
        self.params = params
        self.record = record
        self.filter = ScanFilter.from_params(params)
        self.buffer = RunningChain(params.scan_buffer_size,
                                   params.scan_buffer_maximum_scan_distance)
        self.map_to_odom = np.zeros(3)
        self.pose: np.ndarray | None = None
        self.state = TRACKING
        self.poor = 0  # poor matches in a row
        self.events: list[dict] = []
        self.stats: Counter = Counter()
        self.timing: dict[str, list[float]] = defaultdict(list)
        self.trajectory: list[tuple[float, np.ndarray]] = []
        self.responses: list[tuple[float, float]] = []
        self.graph = SavedGraph(tuple(SavedEdge(int(a), int(b), str(k)) for (a, b), k in zip(
            record.edge_nodes, record.edge_kinds)))
        self._poses = np.array(record.poses, dtype=float)
        self._scans = [ScanPoints(h, f, o, Counter(), len(h)) for h, f, o in zip(
            record.hits, record.free_ends, record.origins)]
        self._world = [transform_points(p, h) for p, h in zip(self._poses, record.hits)]
        self._positions = np.array([w.mean(axis=0) for w in self._world])
        self._index = SpatialIndex(REFERENCE_RADIUS)
        for i, xy in enumerate(self._positions):
            self._index.add(i, xy)
        self._every_hit = np.vstack(self._world)  # the recovery search's reference
        self._extent = (self._every_hit.min(axis=0), self._every_hit.max(axis=0))
        self._matchers: dict[tuple, CorrelativeScanMatcher] = {}
        self._map_builder: MapBuilder | None = None
        self._pending: np.ndarray | None = None  # where the next scan is, map frame
        self._lost_since: float | None = None
        self._attempts = 0  # recovery searches since lost
        self._last_good: np.ndarray | None = None
        if start is None:
            start, messages = start_pose(params, localization=True)
            for level, text in messages:
                _LOG.log(level, '%s', text)
        self.set_pose(start)

    # -- requests ----------------------------------------------------------------------------

    def set_pose(self, pose, odom_pose: np.ndarray | None = None, stamp: float | None = None
                 ) -> dict:
        """
        Relocalize at a map-frame pose (initialpose, LOCALIZE_AT_POSE).

        With the odometry at the moment the pose holds, map -> odom is set at once; without
        it the next scan is taken to be at the pose. Either way the next scan is matched in
        the region of that pose; the buffer of the old estimate's scans is cleared.
        """
        pose = np.array(pose, dtype=float)
        if odom_pose is not None:
            self.map_to_odom = compose(pose, inverse(np.asarray(odom_pose, dtype=float)))
            self._pending = None
        else:
            self._pending = pose
        self.buffer = RunningChain(self.params.scan_buffer_size,
                                   self.params.scan_buffer_maximum_scan_distance)
        self.state, self.poor, self._lost_since, self._attempts = TRACKING, 0, None, 0
        event = {'event': EVENT_INITIAL_POSE, 'stamp': stamp,
                 'pose': [float(v) for v in pose]}
        self.events.append(event)
        return event

    def clear_buffer(self) -> int:
        """Drop the localizer's own scans (clear_localization_buffer); return how many."""
        count = len(self.buffer)
        self.buffer = RunningChain(self.params.scan_buffer_size,
                                   self.params.scan_buffer_maximum_scan_distance)
        return count

    # -- the scan path -----------------------------------------------------------------------

    def restart_clock(self, stamp: float) -> None:
        """Time went backwards (a recording restarted): the filter measures from stamp."""
        self.filter.restart_clock(stamp)

    def process_ranges(self, ranges, geometry: ScanGeometry, odom_pose: np.ndarray | None,
                       stamp: float, *, mount: LaserMount = LaserMount()) -> LocalizationResult:
        """Convert raw ranges and localize them (Mapper.process_ranges' contract)."""
        scan, reason = convert_ranges(ranges, geometry, odom_pose, stamp, self.params,
                                      self.stats, mount=mount)
        if scan is None:
            return self._skipped(reason)
        return self.process(scan, odom_pose, stamp,
                            range_threshold=min(self.params.max_laser_range, geometry.range_max))

    def process(self, scan: ScanPoints, odom_pose: np.ndarray | None, stamp: float, *,
                range_threshold: float | None = None) -> LocalizationResult:
        """
        Localize one converted scan taken at odom_pose (odom frame) at stamp (s).

        :param odom_pose: the odometry pose, or None without odometry: the last pose is
            then the prediction and the result's odom_pose is the pose itself (map -> odom
            stays the identity).
        """
        threshold = range_threshold or self.params.max_laser_range
        started = time.perf_counter()
        odometry_free = odom_pose is None
        if odometry_free:
            odom_pose = self._pending if self._pending is not None else (
                self.pose if self.pose is not None else np.zeros(3))
        odom_pose = np.asarray(odom_pose, dtype=float)
        reason = self.filter.check(stamp, odom_pose)
        if reason is not None:
            self.stats[f'skipped_{reason}'] += 1
            return self._skipped(reason)
        if len(scan.hits) == 0:
            self.stats[f'skipped_{SKIP_NO_HITS}'] += 1
            return self._skipped(SKIP_NO_HITS)
        if self._pending is not None:
            self.map_to_odom = compose(self._pending, inverse(odom_pose))
            self._pending = None
        predicted = compose(self.map_to_odom, odom_pose)
        events_before = len(self.events)
        if self.state == LOST:
            matched = self._recover(scan, predicted, stamp, threshold)
            if matched is None:  # not found: go on matching locally, as slam_toolbox would
                matched = self._matcher('sequential', threshold).match(
                    scan.hits, predicted, self._reference(predicted),
                    from_odometry=not odometry_free)
        else:
            matched = self._track(scan, predicted, stamp, threshold, not odometry_free)
        self.stats['unobserved_from_odometry'] += matched.unobserved_from_odometry
        pose, response, covariance = matched.pose, matched.response, matched.covariance
        if odometry_free:
            self.map_to_odom = np.zeros(3)
            odom_pose = pose.copy()
        else:
            self.map_to_odom = compose(pose, inverse(odom_pose))
        self.pose = pose
        if self.state == TRACKING and matched is not None and not self._poor(response):
            self._last_good = pose
            self.buffer.add(ChainScan(len(self.trajectory), pose,
                                      transform_points(pose, scan.hits)))
        self.stats['accepted'] += 1
        self.stats['buffer_peak'] = max(self.stats['buffer_peak'], len(self.buffer))
        self.trajectory.append((stamp, pose.copy()))
        self.responses.append((stamp, float(response)))
        self.timing['process'].append(time.perf_counter() - started)
        return LocalizationResult(True, None, pose.copy(), self.map_to_odom.copy(),
                                  float(response), covariance, odom_pose, self.state,
                                  tuple(self.events[events_before:]))

    def _poor(self, response: float) -> bool:
        return response < self.params.localization_minimum_response

    def _track(self, scan, predicted, stamp, threshold, from_odometry: bool) -> MatchResult:
        """Match near the prediction; count poor matches and declare the loss."""
        p = self.params
        reference = self._reference(predicted)
        matched = self._tracking_match(scan.hits, predicted, reference, threshold,
                                       from_odometry)
        if self._poor(matched.response):
            self.poor += 1
            self.stats['poor_matches'] += 1
            if 0 < p.localization_lost_scans <= self.poor:
                self.state, self._lost_since = LOST, stamp
                self.stats['lost'] += 1
                event = {'event': EVENT_LOST, 'stamp': float(stamp), 'poor_scans': self.poor,
                         'response': float(matched.response),
                         'min_response': p.localization_minimum_response,
                         'last_good_pose': None if self._last_good is None
                         else [float(v) for v in self._last_good]}
                self.events.append(event)
                _LOG.warning('localization lost at %.3f: %d matches in a row below %.2f; '
                             'searching the map', stamp, self.poor,
                             p.localization_minimum_response)
        else:
            self.poor = 0
        return matched

    def _tracking_match(self, hits, predicted, reference, threshold,
                        from_odometry: bool) -> MatchResult:
        """
        Match near the prediction: a narrow angle range first, slam_toolbox's when needed.

        Between two processed scans the odometry's heading errs by a fraction of a degree,
        so slam_toolbox's +-coarse_search_angle_offset (20 degrees) is mostly spent on
        headings that score far below the best. The narrow range
        (localization_search_angle_offset, 10 degrees: about half the work) is kept unless
        its match is poor or one of its coarse poses within 0.1 of the best (the poses of
        Karto's tie average and covariance) has its first or last heading: then the whole
        range could change the match, and it is searched as slam_toolbox does. A kept narrow
        match is the whole range's, pose, response and covariance, unless the whole range
        holds a separate peak beyond the narrow one scoring within 0.1 of the best.
        """
        narrow = self._matcher('narrow', threshold)
        if narrow is not None:
            matched = narrow.match(hits, predicted, reference, from_odometry=from_odometry)
            if not self._poor(matched.response) and not matched.on_angle_border:
                return matched
            self.stats['wide_searches'] += 1
        return self._matcher('sequential', threshold).match(hits, predicted, reference,
                                                            from_odometry=from_odometry)

    def _reference(self, pose: np.ndarray) -> np.ndarray:
        """
        Return the reference for a scan at a pose: saved scans nearest it, facing it.

        Off the saved map (no saved scan within REFERENCE_RADIUS) the nearest saved scans
        and the buffer's own scans make it, as Karto's running chain would.
        """
        xy = pose[:2]
        near = self._index.within(xy, REFERENCE_RADIUS)
        own: list[np.ndarray] = []
        if not near:
            near = self._index_nearest(xy)
            own = [s.hits_world for s in self.buffer]
        elif len(near) > REFERENCE_NODES:
            d = np.hypot(*(self._positions[near] - xy).T)
            near = [near[i] for i in np.argsort(d)[:REFERENCE_NODES]]
        return facing_reference([self._world[i] for i in near] + own, xy)

    def _index_nearest(self, xy: np.ndarray) -> list[int]:
        """Return the REFERENCE_NODES saved scans nearest a position, wherever they are."""
        d = np.hypot(*(self._positions - xy).T)
        return [int(i) for i in np.argsort(d)[:REFERENCE_NODES]]

    # -- recovery ----------------------------------------------------------------------------

    def whole_map(self, heading: float) -> tuple[np.ndarray, float]:
        """Return the recovery window over the whole map: (centre pose, side in m)."""
        low, high = self._extent
        # a side on the lattice (a multiple of two position steps): the centre is a position
        lattice = 4.0 * self.params.loop_search_space_resolution
        side = math.ceil((float(max(high - low)) + 1.0) / lattice) * lattice
        mid = (low + high) / 2.0
        return np.array([mid[0], mid[1], heading]), side

    def _recover(self, scan, predicted, stamp, threshold) -> MatchResult | None:
        """Search the whole map at every heading; return the clear winner's match or None."""
        p = self.params
        started = time.perf_counter()
        self.stats['recovery_attempts'] += 1
        self._attempts += 1
        step = max(1, int(math.ceil(len(scan.hits) / RECOVERY_POINTS)))
        coarse_hits = scan.hits[::step]
        distinct = (max(p.loop_match_ambiguity_distance, RECOVERY_DISTINCT[0]),
                    max(p.loop_match_ambiguity_angle, RECOVERY_DISTINCT[1]))
        centre, side = self.whole_map(float(predicted[2]))
        matcher = self._matcher('recovery', threshold, side)
        # the whole map at every heading: its exhaustive pass would not fit in memory
        coarse = matcher.match(coarse_hits, centre, self._every_hit, penalize=False,
                               refine=False, branch_and_bound=True, exhaustive_fallback=False,
                               distinct=distinct)
        found = {'coarse_response': float(coarse.response), 'runner_up': float(coarse.runner_up)}
        fine = None
        if coarse.response > p.loop_match_minimum_response_coarse:
            fine = self._refine(scan, coarse.pose, threshold)
            found['fine_response'] = float(fine.response)
            if coarse.runner_up_pose is not None:
                # The runner-up refined as the best was: it must leave clearly more of the
                # scan unexplained (RECOVERY_MISFIT_RATIO times the best's misfit).
                rival = self._refine(scan, coarse.runner_up_pose, threshold)
                found['rival_fine_response'] = float(rival.response)
                misfit = max(1.0 - fine.response, RECOVERY_MISFIT_FLOOR)
                if 1.0 - rival.response < RECOVERY_MISFIT_RATIO * misfit:
                    fine = None
        if fine is not None and not self._poor(fine.response):
            search_ms = (time.perf_counter() - started) * 1e3
            self.timing['recovery'].append(search_ms / 1e3)
            event = {'event': EVENT_RECOVERED, 'stamp': float(stamp),
                     'pose': [float(v) for v in fine.pose], 'response': float(fine.response),
                     'coarse_response': float(coarse.response),
                     'runner_up': float(coarse.runner_up),
                     'rival_fine_response': found.get('rival_fine_response'), 'window_m': side,
                     'lost_for_s': float(stamp - self._lost_since), 'search_ms': search_ms,
                     'attempts': self._attempts}
            self.events.append(event)
            _LOG.info('localization recovered at %.3f after %.1f s: (%.2f, %.2f, %.2f), '
                      'response %.2f, runner-up %.2f', stamp, event['lost_for_s'],
                      *fine.pose, fine.response, coarse.runner_up)
            self.state, self.poor, self._lost_since = TRACKING, 0, None
            self.stats['recovered'] += 1
            self._attempts = 0
            self.buffer = RunningChain(p.scan_buffer_size, p.scan_buffer_maximum_scan_distance)
            return fine
        self.timing['recovery_failed'].append(time.perf_counter() - started)
        _LOG.debug('recovery at %.3f found no clear pose: %s', stamp, found)
        return None

    def _refine(self, scan, pose: np.ndarray, threshold: float) -> MatchResult:
        """Match a scan finely (the sequential matcher, unpenalised) near a candidate pose."""
        return self._matcher('sequential', threshold).match(
            scan.hits, pose, self._reference(pose), penalize=False)

    def _matcher(self, kind: str, threshold: float, side: float = 0.0
                 ) -> CorrelativeScanMatcher | None:
        """
        Return the sequential matcher, the narrow one, or the recovery one of a window size.

        The narrow one (its angle range narrower) is None when it would be no narrower.
        """
        key = (kind, threshold, side)
        if key not in self._matchers:
            if kind == 'sequential':
                config = MatcherConfig.sequential(self.params, threshold)
            elif kind == 'narrow':
                config = _narrow(MatcherConfig.sequential(self.params, threshold), self.params)
                if config is None:
                    self._matchers[key] = None
                    return None
            else:
                # The loop window's grid with the sequential smear, every heading, no angle
                # expansion: the loop search's sharp smear (0.03 m on 0.05 m cells, 0.1 m
                # between positions) scores the true pose low unless it lies on the lattice.
                smear = self.params.correlation_search_space_smear_deviation
                config = replace(MatcherConfig.loop(self.params, threshold), search_size=side,
                                 smear_deviation=smear,
                                 coarse_search_angle_offset=math.pi,
                                 use_response_expansion=False)
            self._matchers[key] = CorrelativeScanMatcher(config)
        return self._matchers[key]

    # -- queries -----------------------------------------------------------------------------

    def _skipped(self, reason: str) -> LocalizationResult:
        return LocalizationResult(False, reason, None, self.map_to_odom.copy(),
                                  state=self.state)

    def stamps(self) -> np.ndarray:
        """Return the stamps of the localized scans (N,)."""
        return np.array([t for t, _ in self.trajectory])

    def poses(self) -> np.ndarray:
        """Return the map-frame poses of the localized scans (N, 3)."""
        return np.array([p for _, p in self.trajectory]).reshape(-1, 3)

    def saved_poses(self) -> np.ndarray:
        """Return the saved map's node poses (N, 3), unchanged."""
        return self._poses.copy()

    def map_snapshot(self) -> tuple[int, np.ndarray, list[ScanPoints]]:
        """Return (generation, poses, scans) of the saved map: it never changes."""
        return 0, self._poses, list(self._scans)

    def occupancy_map(self) -> GridMap:
        """Return the occupancy grid of the saved map."""
        if self._map_builder is None:
            self._map_builder = MapBuilder(OccupancyGrid.from_params(self.params))
        return self._map_builder.update(*self.map_snapshot())


def _narrow(config: MatcherConfig, params) -> MatcherConfig | None:
    """Return the narrow angle range's settings, or None if it is not narrower."""
    angle = params.localization_search_angle_offset
    if angle <= 0.0 or angle >= config.coarse_search_angle_offset:
        return None
    return replace(config, coarse_search_angle_offset=angle, report_angle_border=True)
