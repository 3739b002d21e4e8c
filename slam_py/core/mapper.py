"""
The Mapper: the complete SLAM behind the node, the offline replay, the benchmarks and tests.

Per scan (Karto's Mapper::Process, as slam_toolbox runs it):
1. the scan filter decides whether the scan becomes a node;
2. its pose is predicted from odometry (or, without odometry, from constant velocity);
3. it is matched against the running chain (correlative scan matching);
4. it is matched against near chains of older passes and linked to them;
5. the node and its edges join the GTSAM pose graph (iSAM2, incremental; folded in with
   the next loop solve, or FOLD_BATCH nodes at a time);
6. loop closures are searched among older chains nearby; each candidate leaves a record;
   an accepted one adds a loop edge, the graph is solved and the poses it moved are
   updated (a small solve's with the next large one, the UNREAD_SMALL_SOLVES-th small one
   in a row, or the next output: see settle).
The occupancy grid is built on request, off the scan path.
"""

from __future__ import annotations

from collections import Counter, defaultdict, deque
from dataclasses import dataclass, field, replace
import logging
import math
import time

import numpy as np

from slam_py.core.chain import ChainScan, RunningChain
from slam_py.core.filter import ScanFilter
from slam_py.core.grid import GridMap, MapBuilder, OccupancyGrid
from slam_py.core.kernels import facing_points_mask
from slam_py.core.loop import (
    beyond_window_path, candidate_chains, consistency_limit, gate_coarse, graph_path_at_least,
    LoopRecord, near_chains, path_needed, REJECT_AMBIGUOUS, REJECT_BEYOND_WINDOW,
    REJECT_FINE_RESPONSE, REJECT_FINE_VARIANCE, REJECT_INCONSISTENT, REJECT_PAIR,
    REJECT_TOO_FAR, SpatialIndex, weakest_deviation)
from slam_py.core.matcher import CorrelativeScanMatcher, MatcherConfig, MatchResult
from slam_py.core.scan import (
    convert_ranges, LaserMount, ScanGeometry, ScanPoints)
from slam_py.core.se2 import (compose, inverse, pose_difference, relative, transform_points,
                              wrap_angle)
from slam_py.fileio.posegraph import GraphFileError, PoseGraphFile
from slam_py.graph import EDGE_LINK, EDGE_LOOP, EDGE_SEQUENTIAL, PoseGraph
from slam_py.params import SlamParams

_LOG = logging.getLogger(__name__)

SKIP_NO_HITS = 'no_hits_within_max_laser_range'
SKIP_NOT_TRACKED = 'too_soon_to_track'
LINK_TOLERANCE = 1e-6
# A solve moves a node only if its pose changed by more than this (m, rad): a loop's iSAM2
# update nudges thousands of nodes by less, and each moved node costs (its Node, the index).
# 1 mm / 0.2 mrad (iSAM2's wildfire threshold leaves smaller changes unpropagated anyway)
# cost a fifth as much per solve at 10,000 nodes, but on bench/loops.py's MIT infinite
# corridor it changed which loops closed: one seed of four accepted a 7 m false edge along
# the corridor that the other settings did not. Kept at 0.1 mm until that is understood.
MOVE_TOLERANCE = (1e-4, 1e-4)
# A node joins iSAM2 with the next loop solve, or FOLD_BATCH nodes at a time where no loop
# closes (inline and in the background loop closer alike). Folded one by one, each update
# re-eliminated the top of the Bayes tree, which grows with the map (0.5 to 0.6 ms a node in
# bench/scale.py's first quarter, 1.5 to 1.9 in its last); nothing reads iSAM2 between solves (the
# nodes keep their matched poses), so one fold of many nodes does it once. The graph is the
# same; iSAM2's estimate differs by millimetres, as its linearisation points differ.
FOLD_BATCH = 50
# A small loop solve (graph.SMALL_LOOP_RESIDUAL: the loop confirms what the graph holds) is
# folded into iSAM2 without reading its estimate, which costs O(N) (about 9 ms at 10,000
# nodes, half of a small solve); the estimate is read with the next large solve, with every
# UNREAD_SMALL_SOLVES-th small one in a row, or when an output asks (Mapper.settle). Until
# then the nodes (and map_to_odom) keep the poses of the last read, as the node's scan thread
# matches against poses its background loop closer has not yet moved; the next loop is
# judged small or large (graph.SMALL_LOOP_RESIDUAL) against them, the poses it was matched
# from (against iSAM2's moved estimate the lag read as disagreement: 282 of 1132 solves were
# large on bench/scale.py's walk instead of 239). So an output read in the
# middle of an inline run changes what follows by fractions of a millimetre; the replay and
# the benches read at the end only. The node's background loop closer reads every solve.
UNREAD_SMALL_SOLVES = 8
WIDE_VIEW_POINTS = 3000  # at most this many points in a wide view's query (Mapper._wide_match)
# The window check's wide view searches this many times the loop window (each way): twice
# the window covers the drift of a graph path twice as long as the check's threshold.
WINDOW_CHECK_SCALE = 2.0


@dataclass(frozen=True)
class Node:
    """A processed scan: a node of the pose graph."""

    node_id: int
    stamp: float
    odom_pose: np.ndarray
    pose: np.ndarray
    scan: ScanPoints
    response: float
    covariance: np.ndarray
    barycenter: np.ndarray  # mean of the hits, base frame

    def moved(self, pose: np.ndarray) -> Node:
        """Return the node at another pose (dataclasses.replace, without its checks)."""
        node = object.__new__(Node)
        node.__dict__.update(self.__dict__)
        node.__dict__['pose'] = pose
        return node

    def reference_position(self, use_barycenter: bool) -> np.ndarray:
        """Return where the node is for distance tests: its barycentre or its position."""
        if use_barycenter:
            return transform_points(self.pose, self.barycenter[None, :])[0]
        return self.pose[:2]


@dataclass(frozen=True)
class ProcessResult:
    """What process() did with one scan."""

    accepted: bool
    reason: str | None
    node_id: int | None
    pose: np.ndarray | None
    map_to_odom: np.ndarray
    response: float = 0.0
    covariance: np.ndarray | None = None
    loop_closures: tuple[LoopRecord, ...] = field(default_factory=tuple)
    odom_pose: np.ndarray | None = None
    loop_candidates: tuple[LoopRecord, ...] = field(default_factory=tuple)  # all evaluated
    pruned_loops: tuple[dict, ...] = field(default_factory=tuple)  # switched off by the back-end


@dataclass(frozen=True)
class WideMatch:
    """The coarse loop match of a scan with its own recent past (Mapper._wide_match)."""

    pose: np.ndarray
    # the best and runner-up responses the uniqueness test compared: with
    # loop_match_peak_response their peaks' heights, else the lattice's (0: no runner-up)
    response: float
    runner_up: float
    unique: bool  # no distinct pose scores near the best
    query: np.ndarray  # the scan with its recent past, in the scan's frame, thinned
    reference: np.ndarray  # the chain's pass, extended both ways (map frame)
    # with loop_match_local_map_pose, a loop's two fine matches from the wide view's pose
    # (Mapper.loop_match): the scan alone's, the local map's and the two fused (None where
    # the local map fitted nowhere near, or none was run)
    scan_pose: np.ndarray | None = None
    local_map_pose: np.ndarray | None = None
    fused_pose: np.ndarray | None = None


def _floats(values) -> tuple[float, ...] | None:
    """Return an array's values as a tuple of floats for a LoopRecord, None for None."""
    return None if values is None else tuple(float(v) for v in values)


def thin_points(points: np.ndarray, cell: float) -> np.ndarray:
    """Keep the first point in each cell of a square grid (a voxel filter), in order."""
    if len(points) == 0:
        return points
    keys = np.floor(points / cell).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def _within(a: np.ndarray, b: np.ndarray, distinct: tuple[float, float]) -> bool:
    """Return whether two poses are not distinct (within distance and angle)."""
    moved, turned = pose_difference(a, b)
    return bool(moved <= distinct[0] and turned <= distinct[1])


@dataclass
class MovedNodes:
    """Nodes moved by a solve, prepared (Mapper.prepare_poses) and not applied yet."""

    ids: np.ndarray  # the nodes that move, ascending
    poses: np.ndarray  # their new poses
    positions: np.ndarray  # their new reference positions
    nodes: list[Node]  # nodes start to end - 1 as they are after the solve (moved or not)
    start: int  # the poses covered nodes from here
    end: int  # up to here (exclusive)
    last: np.ndarray | None  # the new pose of node end - 1
    replaced: list[Node] | None = None  # the nodes before the commit, freed with this object


@dataclass
class LoopJob:
    """One node's loop search between its phases (Mapper.loop_pick, loop_finish)."""

    node_id: int
    threshold: float
    chains: list[list[int]] | None = None  # candidates left; None: to be found
    after: int = -1  # candidates start past this node
    chain: list[int] = field(default_factory=list)  # the chain being matched
    poses: np.ndarray | None = None  # the chain's and the node's poses when picked
    solve_due: bool = False
    accepted: list[LoopRecord] = field(default_factory=list)
    pairs: dict = field(default_factory=dict)  # (node, pose) -> pair agreement, prematched
    # the window check: chains (by first node) whose match needs it, and its wide views,
    # matched outside the lock (loop_prematch) when the loop closer runs the job
    beyond: set = field(default_factory=set)
    wider: dict = field(default_factory=dict)


class _NeedsWiderView(Exception):
    """A background loop match must come back with the window check's wide view."""


def weighted_mean(means: list[np.ndarray], covariances: list[np.ndarray]) -> np.ndarray:
    """Karto's ComputeWeightedMean: information-weighted positions, circular mean heading."""
    inverses = [np.linalg.inv(c) for c in covariances]
    total = np.linalg.inv(sum(inverses))
    pose = sum(total @ w @ m for w, m in zip(inverses, means))
    angles = np.array([m[2] for m in means])
    pose[2] = np.arctan2(np.sin(angles).mean(), np.cos(angles).mean())
    return pose


def facing_reference(scans_world, viewpoint: np.ndarray) -> np.ndarray:
    """Stack the map-frame points of scans that face the viewpoint (FindValidPoints)."""
    parts = [w[facing_points_mask(w, viewpoint[0], viewpoint[1])] for w in scans_world]
    return np.vstack(parts) if parts else np.zeros((0, 2))


class Mapper:
    """
    2D graph SLAM on slam_toolbox's parameters; see the module docstring.

    :param params: the parameter contract's values.
    :param solver: 'isam2' or 'batch', how loop closures are solved (graph.py).
    :param branch_and_bound: search the loop window by branch and bound (exact) rather than
        exhaustively.
    :param background_loops: leave loop closing to a background loop closer
        (core/loop_closer.py): process() queues each node's loop search in loop_queue and
        does not fold the graph into iSAM2 (the loop closer does); off, process() closes
        loops inline, the same phases in a row (offline replay, benchmarks, tests).
    :param unread_small_solves: inline, read the estimate of at most every this many small
        loop solves in a row (UNREAD_SMALL_SOLVES; 1: read every solve). The background
        loop closer reads every solve (in the node's iSAM2 process, off the scan path).
    :param graph_process: run iSAM2 in a child process (graph.PoseGraph's in_process=False),
        so that a solve on the loop closer's thread does not stall the scan thread (GTSAM
        holds the GIL); the node does. close() ends the child. With background_loops the
        child (with do_loop_closing: otherwise the scan path folds the graph itself) runs at
        params.background_thread_niceness, as the loop closer's thread does.
    """

    def __init__(self, params: SlamParams = SlamParams(), *, solver: str = 'isam2',
                 branch_and_bound: bool = True, background_loops: bool = False,
                 graph_process: bool = False,
                 unread_small_solves: int = UNREAD_SMALL_SOLVES) -> None:
        if unread_small_solves < 1:
            msg = ('unread_small_solves must be at least 1 (1: read every solve), '
                   f'not {unread_small_solves}')
            raise ValueError(msg)
        self.params = params
        self.unread_small_solves = unread_small_solves
        self.branch_and_bound = branch_and_bound
        self.background_loops = background_loops
        self.loop_queue: deque[tuple[int, float]] = deque()  # (node, range threshold)
        self.filter = ScanFilter.from_params(params)
        self.chain = RunningChain(params.scan_buffer_size,
                                  params.scan_buffer_maximum_scan_distance)
        # In the node's split only the loop closer calls iSAM2, so its process yields too.
        self.graph = PoseGraph(params.loop_robust_kernel, solver, in_process=not graph_process,
                               process_niceness=params.background_thread_niceness
                               if background_loops and params.do_loop_closing else 0)
        self.map_builder = MapBuilder(OccupancyGrid.from_params(params))
        self.generation = 0  # changes whenever existing poses move (loop closures)
        self.index = SpatialIndex(max(params.loop_search_maximum_distance, 1.0))
        self.nodes: list[Node] = []
        self.adjacency: dict[int, set[int]] = defaultdict(set)
        self.loop_records: list[LoopRecord] = []
        self.pruned_loops: list[dict] = []  # loop edges the back-end switched off, why
        self.stats: Counter = Counter()
        # seconds per accepted scan, by stage: process (all), matching, near_chains,
        # graph_update, loop_search (with its solves), loop_solve (solves and pruning)
        self.timing: dict[str, list[float]] = defaultdict(list)
        self._solve_seconds = 0.0
        self._unread_solves = 0  # small inline loop solves whose estimate is unread
        self.map_to_odom = np.zeros(3)
        self._matchers: dict[tuple[str, float], CorrelativeScanMatcher] = {}
        self._tracked: list[tuple[float, np.ndarray]] = []  # odometry-free: recent matches
        self._positions = np.zeros((64, 2))  # reference positions, grown by doubling
        self._poses = np.zeros((64, 3))  # every node's pose, as the nodes hold it
        self._barycenters = np.zeros((64, 2))  # every node's barycentre, base frame
        self._anchor: np.ndarray | None = None  # restored map: where the next scan starts
        self._pair_memo: dict = {}  # pair agreements the loop closer prematched

    def close(self) -> None:
        """Let the graph's iSAM2 process go (graph_process); the Mapper is unusable after."""
        self.graph.close()

    # -- matchers ----------------------------------------------------------------------------

    def _matcher(self, kind: str, range_threshold: float) -> CorrelativeScanMatcher:
        """Return the sequential or loop matcher for a laser's range threshold."""
        key = (kind, range_threshold)
        if key not in self._matchers:
            make = MatcherConfig.sequential if kind == 'sequential' else MatcherConfig.loop
            self._matchers[key] = CorrelativeScanMatcher(make(self.params, range_threshold))
        return self._matchers[key]

    def _wide_matcher(self, range_threshold: float, scale: float = 1.0
                      ) -> CorrelativeScanMatcher:
        """
        Return the loop matcher for wide views (Mapper._wide_match), at twice its cell size.

        Karto's grid keeps the reference within the range threshold of the search centre,
        and a wide view reaches that far from every scan of its past; the coarser lattice
        keeps the larger grid's cost near a single scan's. Its pose only has to be right to
        a cell: the scan alone (and with loop_match_local_map_pose the local map,
        _local_map_match) is fine-matched from it. scale widens the search window (the
        window check).
        """
        key = ('wide', range_threshold, scale)
        if key not in self._matchers:
            p = self.params
            config = MatcherConfig.loop(p, range_threshold + self._wide_reach(scale))
            self._matchers[key] = CorrelativeScanMatcher(
                replace(config, resolution=2.0 * config.resolution,
                        search_size=scale * config.search_size))
        return self._matchers[key]

    def _wide_reach(self, scale: float = 1.0) -> float:
        """Return how far (m) a wide view's query reaches from its scan, plus the window."""
        p = self.params
        return p.loop_match_wide_view_distance + 0.5 * scale * p.loop_search_space_dimension

    def _reference(self, node_ids, viewpoint: np.ndarray) -> np.ndarray:
        """Return the map-frame hits of nodes that face the viewpoint."""
        return facing_reference((transform_points(self.nodes[i].pose, self.nodes[i].scan.hits)
                                 for i in node_ids), viewpoint)

    def _chain_reference(self, viewpoint: np.ndarray) -> np.ndarray:
        """Return the running chain's hits that face the viewpoint."""
        return facing_reference((s.hits_world for s in self.chain), viewpoint)

    # -- the scan path -----------------------------------------------------------------------

    def process_ranges(self, ranges, geometry: ScanGeometry, odom_pose: np.ndarray | None,
                       stamp: float, *, mount: LaserMount = LaserMount()) -> ProcessResult:
        """Convert raw ranges and process them; a rejected scan is counted with its reason."""
        scan, reason = convert_ranges(ranges, geometry, odom_pose, stamp, self.params,
                                      self.stats, mount=mount)
        if scan is None:
            _LOG.debug('scan at %.3f skipped: %s', stamp, reason)
            return self._skipped(reason)
        return self.process(scan, odom_pose, stamp,
                            range_threshold=min(self.params.max_laser_range, geometry.range_max))

    def process(self, scan: ScanPoints, odom_pose: np.ndarray | None, stamp: float, *,
                range_threshold: float | None = None) -> ProcessResult:
        """
        Process one converted scan taken at odom_pose (odom frame) at stamp (s).

        :param odom_pose: the odometry pose, or None to map without odometry: the pose is
            then predicted at constant velocity and tracked by scan matching, and the
            result's odom_pose is the odometry slam_py makes from it.
        :param range_threshold: the laser's usable range; defaults to max_laser_range.
        """
        threshold = range_threshold or self.params.max_laser_range
        started = time.perf_counter()
        matched = None
        if odom_pose is None:
            odom_pose, matched = self._track(scan, stamp, threshold)
            if odom_pose is None:
                self.stats[f'skipped_{SKIP_NOT_TRACKED}'] += 1
                return self._skipped(SKIP_NOT_TRACKED)
        odom_pose = np.asarray(odom_pose, dtype=float)
        tracked = odom_pose if matched is not None else None  # the odometry we made
        reason = self.filter.check(stamp, odom_pose)
        if reason is None and len(scan.hits) == 0:
            reason = SKIP_NO_HITS
        if reason is not None:
            self.stats[f'skipped_{reason}'] += 1
            return replace(self._skipped(reason), odom_pose=tracked)
        records_before = len(self.loop_records)
        pruned_before = len(self.pruned_loops)
        node, closures = self._add_node(scan, odom_pose, stamp, threshold, matched)
        self.timing['process'].append(time.perf_counter() - started)
        return ProcessResult(True, None, node.node_id, self.nodes[-1].pose.copy(),
                             self.map_to_odom.copy(), node.response, node.covariance,
                             tuple(closures), odom_pose,
                             tuple(self.loop_records[records_before:]),
                             tuple(self.pruned_loops[pruned_before:]))

    def _add_node(self, scan, odom_pose, stamp, threshold, matched: MatchResult | None):
        restarted = self._anchor is not None
        if restarted:
            # A restored map: the first new scan is taken to be at the anchor pose, and it
            # is tied to the saved scans near it, not to the last saved scan.
            self.map_to_odom = compose(self._anchor, inverse(odom_pose))
            self._anchor = None
        # 1. Predict: the last correction applied to the new odometry (Karto).
        predicted = compose(self.map_to_odom, odom_pose)
        # 2. Match against the running chain (Olson 2009 / Karto, see matcher.py).
        started = time.perf_counter()
        if matched is None and self.params.use_scan_matching and len(self.chain):
            matched = self._matcher('sequential', threshold).match(
                scan.hits, predicted, self._chain_reference(predicted[:2]), from_odometry=True)
            # directions the scan did not observe took the odometry's value (refine.py)
            self.stats['unobserved_from_odometry'] += matched.unobserved_from_odometry
        self.timing['matching'].append(time.perf_counter() - started)
        if matched is not None:
            pose, response, covariance = matched.pose, matched.response, matched.covariance
        else:
            pose, response, covariance = predicted, 1.0, np.diag([1e-4, 1e-4, 1e-5])
        node_id = len(self.nodes)
        barycenter = scan.hits.mean(axis=0)
        node = Node(node_id, stamp, odom_pose, pose, scan, response, covariance, barycenter)
        self.nodes.append(node)
        self._store_position(node_id)
        self.graph.add_node(node_id, pose)
        # 3. Edges: the previous node, the running chain, near chains (Karto's AddEdges).
        means, covariances = [pose], [covariance]
        if node_id > 0:
            if not restarted:
                self._link(node_id - 1, node_id, pose, covariance, EDGE_SEQUENTIAL)
            self._link_chain(self.chain.node_ids, node_id, pose, covariance, EDGE_SEQUENTIAL)
            started = time.perf_counter()
            for mean, cov in self._link_near_chains(node_id, threshold):
                means.append(mean)
                covariances.append(cov)
            self.timing['near_chains'].append(time.perf_counter() - started)
        if len(means) > 1:
            self.nodes[node_id] = replace(node, pose=weighted_mean(means, covariances))
            self.graph.set_initial(node_id, self.nodes[node_id].pose)
            self._store_position(node_id)
        started = time.perf_counter()
        # in the background the loop closer folds the graph; inline, loop solves do, or
        # a batch of FOLD_BATCH nodes
        if not self._deferred and self.graph.pending_nodes >= FOLD_BATCH:
            self.graph.update()
        self.timing['graph_update'].append(time.perf_counter() - started)
        self.chain.add(self._chain_scan(node_id))
        self.index.add(node_id, self._positions[node_id])
        node = self.nodes[node_id]
        # 4. Loop closure.
        closures = []
        self._solve_seconds = 0.0
        if self._deferred and node_id > 0:
            self.loop_queue.append((node_id, threshold))
        elif self.params.do_loop_closing and node_id > 0:
            started = time.perf_counter()
            closures = self._close_loops(node_id, threshold)
            self.timing['loop_search'].append(time.perf_counter() - started)
        self.timing['loop_solve'].append(self._solve_seconds)  # within loop_search
        self.map_to_odom = compose(self.nodes[-1].pose, inverse(odom_pose))
        self.stats['accepted'] += 1
        return node, closures

    def restart_clock(self, stamp: float) -> None:
        """
        Time went backwards (a recording restarted): measure from stamp, as the filter does.

        Without odometry the tracker also starts over from the last tracked pose, at rest
        (a velocity across the restart would be meaningless).
        """
        self.filter.restart_clock(stamp)
        if self.nodes:  # the last tracked pose, long ago: the next scan is tracked from it
            pose = self._tracked[-1][1] if self._tracked else self.nodes[-1].pose
            self._tracked = [(-math.inf, pose)]

    def _track(self, scan: ScanPoints, stamp: float, threshold: float):
        """Without odometry: predict at constant velocity, match, return the odometry pose."""
        if not self.nodes:
            return np.zeros(3), None
        last_stamp, last_pose = self._tracked[-1] if self._tracked else (
            self.nodes[-1].stamp, self.nodes[-1].pose)
        # at most 10 Hz (or minimum_time_interval); 1 us of slack: a 10 Hz laser's stamps
        # are 0.1 s apart only to rounding (before, every other one was skipped)
        if stamp - last_stamp < min(self.params.minimum_time_interval, 0.1) - 1e-6:
            return None, None
        predicted = last_pose
        if len(self._tracked) >= 2:
            (t0, p0), (t1, p1) = self._tracked[-2], self._tracked[-1]
            if t1 > t0:
                rate = relative(p0, p1) / (t1 - t0)
                predicted = compose(p1, rate * (stamp - t1))
        matched = self._matcher('sequential', threshold).match(
            scan.hits, predicted, self._chain_reference(predicted[:2]))
        self._tracked = (self._tracked + [(stamp, matched.pose)])[-2:]
        return compose(inverse(self.map_to_odom), matched.pose), matched

    def _link(self, a: int, b: int, pose_b: np.ndarray, covariance: np.ndarray, kind: str):
        """Add an edge a -> b once (Karto's LinkScans skips an existing edge)."""
        if b in self.adjacency[a]:
            return
        self.graph.add_edge(a, b, self.nodes[a].pose, pose_b, covariance, kind)
        self.adjacency[a].add(b)
        self.adjacency[b].add(a)

    def _distances(self, chain, node_id: int, pose: np.ndarray) -> list[tuple[int, float]]:
        """Return (chain node, distance) from a node placed at a pose, in chain order."""
        here = replace(self.nodes[node_id], pose=pose).reference_position(
            self.params.use_scan_barycenter)
        return [(c, float(np.hypot(*(self._position(c) - here)))) for c in chain]

    def _closest(self, chain, node_id: int, pose: np.ndarray) -> tuple[int, float]:
        """Return the chain node closest to a node at a pose (first of ties), its distance."""
        best, best_d = chain[0], np.inf
        for c, d in self._distances(chain, node_id, pose):
            if d < best_d:
                best, best_d = c, d
        return best, best_d

    def _link_chain(self, chain, node_id: int, pose, covariance, kind: str) -> bool:
        """Link the chain's closest node if within link_scan_maximum_distance (Karto)."""
        chain = [c for c in chain if c != node_id]
        if not chain:
            return False
        closest, distance = self._closest(chain, node_id, pose)
        if distance ** 2 < self.params.link_scan_maximum_distance ** 2 + LINK_TOLERANCE:
            self._link(closest, node_id, pose, covariance, kind)
            return True
        return False

    def _fits_as_link(self, match: MatchResult) -> bool:
        """Return whether a match fits well enough to link two scans (Karto's LinkNearChains)."""
        return match.response > self.params.link_match_minimum_response_fine - LINK_TOLERANCE

    def _link_near_chains(self, node_id: int, threshold: float):
        """Match near chains of older passes and link those that match (LinkNearChains)."""
        positions = self.positions()
        found = []
        for chain in near_chains(node_id, self.adjacency, positions,
                                 self.params.link_scan_maximum_distance,
                                 self.params.loop_match_minimum_chain_size):
            node = self.nodes[node_id]
            reference = self._reference(chain, node.pose[:2])
            result = self._matcher('sequential', threshold).match(
                node.scan.hits, node.pose, reference, penalize=False)
            if self._fits_as_link(result):
                if self._link_chain(chain, node_id, result.pose, result.covariance, EDGE_LINK):
                    found.append((result.pose, result.covariance))
        return found

    def _close_loops(self, node_id: int, threshold: float) -> list[LoopRecord]:
        """
        Try the candidate chains (Karto's TryCloseLoop); return the accepted records.

        As Karto's FindPossibleLoopClosure, the candidates after an accepted loop are found
        again, from the graph that now holds it, among the nodes past the closed chain: a
        pass already linked to the one just closed is the scan's own past now, not a new
        loop (and not another solve).
        """
        job = LoopJob(node_id, threshold)
        while (snapshot := self.loop_pick(job)) is not None:  # the loop closer's phases
            self.loop_finish(job, self.loop_match(*snapshot))  # in a row
            if job.solve_due:
                started = time.perf_counter()
                # after unread solves the loop was matched from poses iSAM2 has moved
                # since: judged small or large against those (graph.optimize)
                poses = self.graph.optimize(
                    read_small=self._unread_solves + 1 >= self.unread_small_solves,
                    poses=self._poses[:len(self.nodes)] if self._unread_solves else None)
                if poses is None:  # small: folded, its estimate left unread
                    self._unread_solves += 1
                    self.stats['loop_solves_unread'] += 1
                    job.solve_due = False
                else:
                    self._unread_solves = 0
                    self.apply_poses(poses)
                    self.loop_solved(job)
                self._solve_seconds += time.perf_counter() - started
        return job.accepted

    def settle(self) -> None:
        """
        Read the estimate that small inline loop solves left unread (UNREAD_SMALL_SOLVES).

        Then prune as after any solve (a loop edge switched off here is recorded at the
        newest node). poses, occupancy_map, loop_edges and pose_graph_file call it, so
        they hold every loop solved; the nodes, positions, map_to_odom and the
        ProcessResults before it may lag by the unread solves. A no-op when nothing is
        unread (always in the node, whose loop closer reads every solve).
        """
        if not self._unread_solves:
            return
        self._unread_solves = 0
        self.apply_poses(self.graph.estimate())
        self.loop_solved(LoopJob(len(self.nodes) - 1, 0.0))

    def _candidate_chains(self, node_id: int, after: int) -> list[list[int]]:
        """Return the candidate chains of a node that start past node `after`."""
        p = self.params
        # The chain may also qualify by the path its scans would cover at the filter's
        # spacing (10 x 0.5 m at the defaults): see loop.candidate_chains.
        chains = candidate_chains(node_id, self.index, self.adjacency, self.positions(),
                                  p.loop_search_maximum_distance,
                                  p.loop_match_minimum_chain_size,
                                  p.loop_match_minimum_chain_size * p.minimum_travel_distance)
        return [c for c in chains if c[0] > after]

    # The loop search in phases, for the background loop closer (core/loop_closer.py):
    # loop_pick and loop_finish under the Mapper's lock, loop_match (the expensive part)
    # outside it, while new scans keep joining the graph. _close_loops runs them in a row.

    def loop_pick(self, job: LoopJob) -> tuple | None:
        """
        Phase (a): take the job's next candidate chain; return what its match needs.

        Returns (hits, pose, reference, threshold, node, chain), copies the match may use
        outside the lock, or None once no candidate is left. Candidates are found when the
        job starts and again after each accepted loop, past the closed chain (see
        _close_loops).
        """
        if job.chains is None:
            job.chains = self._candidate_chains(job.node_id, after=job.after)
        if not job.chains:
            return None
        job.chain = job.chains.pop(0)
        node = self.nodes[job.node_id]
        job.poses = self._poses[job.chain + [job.node_id]].copy()
        reference = self._reference(job.chain, node.pose[:2])
        return (node.scan.hits, node.pose.copy(), reference, job.threshold, job.node_id,
                list(job.chain))

    def loop_match(self, hits: np.ndarray, pose: np.ndarray, reference: np.ndarray,
                   threshold: float, node_id: int, chain: list[int]) -> tuple:
        """
        Phase (b): match a scan against a chain; (coarse, fine, rejected, search_ms, wide).

        An ambiguous match is tried again as a wide view (_wide_match), which reads older
        nodes only: the loop closer is the only one that moves them.
        """
        p = self.params
        verify = p.loop_verification
        started = time.perf_counter()
        distinct = self._distinct
        coarse = self._matcher('loop', threshold).match(
            hits, pose, reference, penalize=False, refine=False,
            branch_and_bound=self.branch_and_bound, distinct=distinct if verify else None,
            peaks=self._peaks)
        search_ms = (time.perf_counter() - started) * 1e3
        rejected = gate_coarse(self._heights(coarse)[0], coarse.covariance,
                               p.loop_match_minimum_response_coarse,
                               p.loop_maximum_variance_coarse)
        wide = None
        if rejected is None and verify and self._ambiguous(coarse):
            rejected = REJECT_AMBIGUOUS
            if p.loop_match_wide_view:
                wide = self._wide_match(node_id, chain, threshold, distinct)
                if wide.unique:
                    rejected = None
        fine = None
        if rejected is None:
            start = coarse.pose if wide is None else wide.pose
            fine = self._matcher('sequential', threshold).match(
                hits, start, reference, penalize=False)
            if fine.response < p.loop_match_minimum_response_fine:
                rejected = REJECT_FINE_RESPONSE
            elif verify and not (weakest_deviation(fine.karto_covariance)
                                 <= p.loop_match_maximum_deviation_fine):
                rejected = REJECT_FINE_VARIANCE  # too uncertain along an axis
            elif wide is not None and not _within(
                    fine.pose, wide.pose, (p.loop_match_wide_view_slide, distinct[1])):
                rejected = REJECT_AMBIGUOUS  # the scan alone slid away from the wide match
            elif wide is not None and p.loop_match_local_map_pose != 'off':
                local = self._local_map_match(wide, threshold)
                # fused by their covariances, as Karto fuses a scan's matches against its
                # near chains: along the corridor the local map counts, across it both
                fused = None if local is None else weighted_mean(
                    [fine.pose, local.pose], [fine.covariance, local.covariance])
                wide = replace(wide, scan_pose=fine.pose, fused_pose=fused,
                               local_map_pose=None if local is None else local.pose)
                if fused is not None and p.loop_match_local_map_pose == 'fuse':
                    # the scan alone keeps its response (the gate) and its covariance
                    fine = replace(fine, pose=fused)
        return coarse, fine, rejected, search_ms, wide

    def _local_map_match(self, wide: WideMatch, threshold: float) -> MatchResult | None:
        """
        Return the fine match of the wide view's local map, or None if it fits nowhere near.

        The wide view was needed because the scan alone fits the chain in more than one
        place (a corridor, a periodic wall): from the wide view's pose its own fine match
        can still slide along the corridor to the nearest of them, by up to the distinct
        distance. The local map (the scan with its recent past, the wide view's query) is
        what fitted one place only; matched finely (the sequential matcher) against the
        wide view's extended reference, it pins the pose along the corridor, but carries
        the drift of its past where the scan alone is sharp, so loop_match fuses the two
        (loop_match_local_map_pose: fuse takes that as the loop's pose, record only records
        it, for bench/wide_view_pose.py; off does not run this).
        """
        key = ('local map', threshold)
        if key not in self._matchers:  # the reference reaches as far as the wide view's
            self._matchers[key] = CorrelativeScanMatcher(MatcherConfig.sequential(
                self.params, threshold + self._wide_reach()))
        local = self._matchers[key].match(wide.query, wide.pose, wide.reference,
                                          penalize=False)
        if local.response <= 0.0 or not _within(local.pose, wide.pose, self._distinct):
            return None
        return local

    @property
    def _distinct(self) -> tuple[float, float]:
        """Return how far (m, rad) a pose must be from a loop match to count as distinct."""
        return (self.params.loop_match_ambiguity_distance,
                self.params.loop_match_ambiguity_angle)

    def _window_view(self, node_id: int, chain: list[int], threshold: float) -> WideMatch:
        """Return the window check's wide view: _wide_match over twice the loop window."""
        return self._wide_match(node_id, chain, threshold, self._distinct, WINDOW_CHECK_SCALE)

    @property
    def _peaks(self) -> bool:
        """Whether the loop gates read each peak's height (loop_match_peak_response)."""
        return self.params.loop_verification and self.params.loop_match_peak_response

    def _heights(self, coarse: MatchResult) -> tuple[float, float]:
        """Return the best and runner-up responses the loop gates read (0.0: no runner-up)."""
        if self._peaks:
            return coarse.peak_response, coarse.runner_up_peak or 0.0
        return coarse.response, coarse.runner_up

    def _ambiguous(self, coarse: MatchResult) -> bool:
        """
        Return whether a loop search's runner-up scores too close to its best.

        With loop_match_peak_response the two peaks' heights are compared (matcher._peak:
        Karto's fine pass around each lattice pose; the runner-up's may reach the best's
        slope, which only makes a match read more ambiguous), not the coarse lattice's
        samples of them: the best sampled on the slope of its peak and the runner-up on the
        top of its own read as ambiguous when they are not, and the other way round. The
        runner-up is still the distinct pose of the best lattice sample, and only ever one
        within Karto's band of the best (matcher.runner_up): a distinct peak whose lattice
        samples all fall below those is not measured.
        """
        if self._peaks and coarse.runner_up_peak is None:
            return False  # no distinct pose within Karto's band
        best, second = self._heights(coarse)
        return second >= self.params.loop_match_ambiguity_ratio * best

    def loop_finish(self, job: LoopJob, match: tuple) -> LoopRecord | None:
        """
        Phase (c): judge and link the matched chain; record it; say if a solve is due.

        If the chain or the scan moved since loop_pick (not by the loop closer itself,
        which solves between a chain's phases, but by a restored or reset graph), the
        match is stale: the chain goes back to the front of the job and None is returned.
        So it does, marked, when the window check finds it needs a wide view that the loop
        closer did not match outside the lock (loop_prematch does, the next time).
        """
        node_id, chain = job.node_id, job.chain
        if not np.array_equal(self._poses[chain + [node_id]], job.poses):
            job.chains.insert(0, chain)
            job.pairs = {}
            return None
        self._pair_memo = job.pairs
        try:
            record = self._try_chain(node_id, chain, job.threshold, match,
                                     wider=job.wider.pop(chain[0], None))
            job.beyond.discard(chain[0])  # a later chain from the same node starts afresh
        except _NeedsWiderView:  # match it again, with the window check outside the lock
            job.beyond.add(chain[0])
            job.chains.insert(0, chain)
            return None
        finally:
            self._pair_memo, job.pairs = {}, {}
        self.loop_records.append(record)
        self.stats['loop_candidates'] += 1
        if not record.accepted:
            self.stats[f'loop_rejected_{record.rejected_by}'] += 1
            return record
        job.accepted.append(record)
        self.stats['loop_closures'] += 1
        job.solve_due, job.chains, job.after = True, None, chain[-1]
        # _link_loop moved the scan to its loop match (Karto); its edge is measured now, so
        # it waits at its old pose and moves with everything else when the solve is applied
        # (the same solve: the graph already holds the node): no reader sees it moved alone.
        self.nodes[node_id] = replace(self.nodes[node_id], pose=job.poses[-1])
        self.index.move(node_id, self._store_position(node_id))
        return record

    def loop_prematch(self, job: LoopJob, match: tuple) -> None:
        """
        Phase (b), continued: the pair checks _link_loop will ask for, outside the lock.

        The chain's nodes within link distance of the match, closest first, until one
        agrees (as _link_loop tries them); loop_finish's link then finds them done. And
        the window check's wide view, for a chain loop_finish marked as needing it.
        """
        fine, rejected, wide = match[1], match[2], match[4]
        if rejected is not None or not self.params.loop_verification:
            return
        if job.chain[0] in job.beyond:  # the window check asked for it (loop_finish)
            job.wider[job.chain[0]] = self._window_view(job.node_id, job.chain, job.threshold)
        limit = self.params.link_scan_maximum_distance ** 2 + LINK_TOLERANCE
        near = sorted((d, c) for c, d in self._distances(job.chain, job.node_id, fine.pose)
                      if d * d < limit)
        for _, candidate in near:
            agrees = self._pair_agrees(job.node_id, candidate, fine.pose, job.threshold,
                                       None if wide is None else wide.query)
            job.pairs[(candidate, tuple(fine.pose))] = agrees
            if agrees:
                return

    def _pair_check(self, node_id: int, other: int, pose: np.ndarray, threshold: float,
                    wide_query: np.ndarray | None = None) -> bool:
        """Return _pair_agrees, prematched outside the lock (loop_prematch) if it was."""
        known = self._pair_memo.get((other, tuple(pose)))
        if known is not None:
            return known
        return self._pair_agrees(node_id, other, pose, threshold, wide_query)

    def loop_solved(self, job: LoopJob, *, prune: bool = True) -> None:
        """
        After the solve the accepted loop called for (poses applied): prune, go on.

        :param prune: run prune_loops (with loop_verification); False where the caller
            pruned already (the background loop closer, which re-solves outside its lock).
        """
        job.solve_due = False
        if prune and self.params.loop_verification:
            self.prune_loops(job.node_id)
        newest = self.nodes[-1]
        self.map_to_odom = compose(newest.pose, inverse(newest.odom_pose))

    def apply_solved(self, moved: MovedNodes) -> None:
        """
        Apply a background solve of the first nodes (prepare_poses), and move the newer ones.

        The nodes added while the solve ran were matched against a chain in the old poses;
        they move rigidly with the newest solved node, as Cartographer's scans move with
        their submap when the background optimisation moves it.
        """
        solved, n = moved.end, len(self.nodes)
        newer = None
        if n > solved:
            correction = compose(moved.last, inverse(self._poses[solved - 1]))
            newer = compose(correction, self._poses[solved:n])
            self.graph.move_pending(dict(zip(range(solved, n), newer)))
        self._commit_poses(moved)
        if newer is not None:
            self._commit_poses(self.prepare_poses(newer, start=solved))

    @property
    def _deferred(self) -> bool:
        """Whether loop closing (and folding the graph into iSAM2) is left to a loop closer."""
        return self.background_loops and self.params.do_loop_closing

    def _try_chain(self, node_id: int, chain: list[int], threshold: float,
                   match: tuple | None = None, wider: WideMatch | None = None) -> LoopRecord:
        """
        Match one candidate chain through the gates and link it if it passes them all.

        :param match: loop_match's result for the chain, if it was matched already.
        :param wider: the window check's wide view, if it was matched already; without it,
            a background loop closer's match that needs it raises _NeedsWiderView before
            anything changes.
        """
        p = self.params
        verify = p.loop_verification
        node = self.nodes[node_id]
        if match is None:
            match = self.loop_match(node.scan.hits, node.pose,
                                    self._reference(chain, node.pose[:2]), threshold,
                                    node_id, chain)
        coarse, fine, rejected, search_ms, wide = match
        consistency = {}
        if rejected is None and verify:
            consistency = self._consistency(node_id, chain, fine.pose)
            if not consistency['consistent']:
                rejected = REJECT_INCONSISTENT
        wider_offset = None
        if rejected is None and verify and p.loop_match_window_check and consistency['beyond']:
            if wider is None:
                if self._deferred:
                    raise _NeedsWiderView
                wider = self._window_view(node_id, chain, threshold)
            wider_offset = tuple(float(v) for v in pose_difference(wider.pose, fine.pose))
            # A wide view fitting less than the coarse gate asks of a scan (its past reaches
            # beyond what the chain's pass saw) says nothing about where the place is: the
            # loop then stands on the other gates.
            weak = wider.response < p.loop_match_minimum_response_coarse
            if not weak and not (wider.unique
                                 and _within(wider.pose, fine.pose, self._distinct)):
                rejected = REJECT_BEYOND_WINDOW
        else:
            wider = None
        if rejected is None:
            rejected = self._link_loop(node_id, chain, fine, threshold, verify,
                                       None if wide is None else wide.query)
        return LoopRecord(
            stamp=node.stamp, node_id=node_id, chain=tuple(chain),
            coarse_response=float(coarse.response),
            coarse_variance=(float(coarse.covariance[0, 0]), float(coarse.covariance[1, 1])),
            fine_response=None if fine is None else float(fine.response),
            min_coarse_response=p.loop_match_minimum_response_coarse,
            max_coarse_variance=p.loop_maximum_variance_coarse,
            min_fine_response=p.loop_match_minimum_response_fine,
            accepted=rejected is None, rejected_by=rejected,
            pose=None if fine is None else _floats(fine.pose),
            search_ms=search_ms, scored_poses=int(coarse.scored_poses),
            runner_up=float(coarse.runner_up) if verify else None,
            fine_deviation=(weakest_deviation(fine.karto_covariance)
                            if verify and fine is not None else None),
            max_fine_deviation=p.loop_match_maximum_deviation_fine if verify else None,
            coarse_peak=coarse.peak_response,
            runner_up_peak=coarse.runner_up_peak,
            max_ambiguity_ratio=p.loop_match_ambiguity_ratio if verify else None,
            correction=consistency.get('correction'),
            allowed_correction=consistency.get('allowed'),
            path_length=consistency.get('path_length'),
            wide_response=None if wide is None else wide.response,
            wide_runner_up=None if wide is None else wide.runner_up,
            wider_response=None if wider is None else wider.response,
            wider_runner_up=None if wider is None else wider.runner_up,
            wider_offset=wider_offset,
            scan_pose=None if wide is None else _floats(wide.scan_pose),
            local_map_pose=None if wide is None else _floats(wide.local_map_pose),
            fused_pose=None if wide is None else _floats(wide.fused_pose))

    def _path_run(self, start: int, step: int, length: float, stop: int) -> list[int]:
        """
        Return the nodes from start along the trajectory (step -1: back, +1: on).

        The run follows sequential edges only, ends before node stop, and covers at most
        length metres of path beyond start.
        """
        run, travelled, node = [], 0.0, start
        while 0 <= node + step < stop and node + step in self.adjacency.get(node, ()):
            travelled += float(np.hypot(*(self._poses[node + step, :2] - self._poses[node, :2])))
            if travelled > length:
                break
            node += step
            run.append(node)
        return run

    def _own_past(self, node_id: int, length: float) -> list[int]:
        """Return the nodes before node_id, newest first, within length metres of path."""
        return self._path_run(node_id, -1, length, node_id)

    def _wide_match(self, node_id: int, chain: list[int], threshold: float,
                    distinct: tuple[float, float], scale: float = 1.0) -> WideMatch:
        """
        Match an ambiguous scan with its own recent past against the chain's pass.

        A scan in a corridor fits the chain anywhere along the corridor; its own recent
        past (the scans sequential matching placed just before it, consistent with it) saw
        further: a door, a corner, a step in the wall. Matched together, as one local map,
        they fit one place or still several (Olson 2009, place recognition by local
        matches; Cartographer matches against submaps for the same reason). The reference
        is the chain's pass extended both ways by more than the query reaches plus the
        search window, so that no shift of the query gains points merely by overlapping
        more of the reference. Only the coarse pass runs (_wide_matcher), on points thinned
        to one per cell (with loop_match_peak_response, and the fine passes that read the
        heights of its best and runner-up, on the wide grid). scale widens the search window
        (and the reference with it) for the window check.
        """
        p = self.params
        node = self.nodes[node_id]
        # The query's past stays newer than the chain: a short loop's own past would reach
        # back into the chain, and the chain's scans would then match themselves.
        past = [i for i in self._own_past(node_id, p.loop_match_wide_view_distance)
                if i > chain[-1]]
        parts = [node.scan.hits]
        for other in past:
            parts.append(transform_points(relative(node.pose, self.nodes[other].pose),
                                          self.nodes[other].scan.hits))
        reach = self._wide_reach(scale)
        stop = min(past) if past else node_id  # never the query's own scans
        pass_ids = (self._path_run(chain[0], -1, reach, stop)[::-1] + list(chain)
                    + self._path_run(chain[-1], 1, reach, stop))
        reference = self._reference(pass_ids, node.pose[:2])
        matcher = self._wide_matcher(threshold, scale)
        query = thin_points(np.vstack(parts), matcher.config.resolution)
        if len(query) > WIDE_VIEW_POINTS:  # an even share of every part of the local map
            query = query[np.linspace(0, len(query) - 1, WIDE_VIEW_POINTS).astype(int)]
        coarse = matcher.match(query, node.pose, reference, penalize=False, refine=False,
                               branch_and_bound=self.branch_and_bound, distinct=distinct,
                               peaks=self._peaks)
        # The composite reaches past what the chain's scans saw, so its response is lower
        # than a scan's and Karto's response gates do not apply to it: it only has to be
        # unique. The scan alone must then pass the fine gate at the pose it found.
        unique = bool(0.0 < coarse.response and not self._ambiguous(coarse))
        best, second = self._heights(coarse)  # the heights the test compared
        return WideMatch(coarse.pose, float(best), float(second), unique, query, reference)

    def _link_loop(self, node_id: int, chain: list[int], fine: MatchResult, threshold: float,
                   verify: bool, wide_query: np.ndarray | None = None) -> str | None:
        """
        Move the scan to its loop match and link it to the chain; return a refusal or None.

        Karto links the chain's closest node within link_scan_maximum_distance; with
        verification the node must also agree with the match on its own (loop module).
        """
        node = self.nodes[node_id]
        # Karto moves the scan to the loop match before linking the chain to it.
        self.nodes[node_id] = replace(node, pose=fine.pose)
        limit = self.params.link_scan_maximum_distance ** 2 + LINK_TOLERANCE
        near = [(d, c) for c, d in self._distances(chain, node_id, fine.pose) if d * d < limit]
        rejected = REJECT_TOO_FAR if not near else None
        for _, candidate in sorted(near):
            if not verify or self._pair_check(node_id, candidate, fine.pose, threshold,
                                              wide_query):
                self._link(candidate, node_id, fine.pose, fine.covariance, EDGE_LOOP)
                rejected = None
                break
            rejected = REJECT_PAIR
        if rejected is not None:
            self.nodes[node_id] = node
        self.index.move(node_id, self._store_position(node_id))
        return rejected

    def _pair_agrees(self, node_id: int, other: int, pose: np.ndarray, threshold: float,
                     wide_query: np.ndarray | None = None) -> bool:
        """
        Return whether the scan matched against one node's scan alone lands at pose.

        The pair is a link of the scan to one node, so it must fit as Karto's links to near
        chains must (link_match_minimum_response_fine): two scans that hardly overlap land
        anywhere near the pose they started from and confirm nothing. A loop the wide view
        made unique is checked with the wide view too (the scan alone slides along the
        corridor that made it ambiguous), on the loop lattice; its composite reaches past
        what one node saw, so no response gate applies to it (as to the wide view itself).
        """
        reference = self._reference([other], pose[:2])
        if wide_query is None:
            pair = self._matcher('sequential', threshold).match(
                self.nodes[node_id].scan.hits, pose, reference, penalize=False)
            if not self._fits_as_link(pair):
                return False
        else:
            pair = self._wide_matcher(threshold).match(
                wide_query, pose, reference, penalize=False, refine=False,
                branch_and_bound=self.branch_and_bound)
        return _within(pose, pair.pose, self._distinct)

    def _consistency(self, node_id: int, chain: list[int], pose: np.ndarray) -> dict:
        """
        Test a loop's correction of its scan against the drift the graph path allows.

        The loop would move the scan from its pose (sequential matching) to pose; drift
        builds up with the graph path between the scan and the chain's closest node, so
        the correction must stay within consistency_limit of that path's length. 'beyond'
        says whether the path is long enough for drift past half the loop window (the
        window check, with loop_match_window_check).
        """
        p = self.params
        correction = tuple(float(v) for v in pose_difference(self.nodes[node_id].pose, pose))
        closest, _ = self._closest(chain, node_id, pose)
        need = path_needed(correction, p)
        # no drift allowance (loop_consistency_drift 0): no path reaches past the window
        far = beyond_window_path(p) if p.loop_match_window_check else math.inf
        length = graph_path_at_least(node_id, closest, self.adjacency, self.positions(),
                                     need if math.isinf(far) else max(need, far))
        allowed = consistency_limit(min(length, 1e9), p)
        return {'consistent': length >= need, 'correction': correction,
                'allowed': tuple(float(a) for a in allowed), 'path_length': float(length),
                'beyond': bool(not math.isinf(far) and length >= far)}

    def prune_loops(self, node_id: int) -> None:
        """
        Switch off the loop edges the optimised graph contradicts, worst first, re-solving.

        A true loop agrees with the rest of the graph once it is solved; a false one that
        conflicts with other loops and links keeps a residual of decimetres or degrees.
        The background loop closer runs the same steps with each re-solve outside its
        lock (switch_off_worst_loop, then a solve as for a loop).
        """
        self.graph.update()  # every loop edge in iSAM2 (a no-op after a solve)
        while self.switch_off_worst_loop(node_id):
            self.apply_poses(self.graph.optimize())

    def switch_off_worst_loop(self, node_id: int) -> bool:
        """
        Switch off the loop edge the current poses contradict most, if one is past the limits.

        Bookkeeping only: the edge leaves the graph, the adjacency and the loop edges at
        once, and iSAM2 with the next solve (graph.switch_off). Returns whether one was.
        """
        loops = self.graph.loop_edges()
        if not loops:
            return False
        limits = np.array([self.params.loop_prune_residual_distance,
                           self.params.loop_prune_residual_angle])
        residuals = self.graph.loop_residuals(self._poses[:len(self.nodes)])
        scores = (residuals / limits).max(axis=1)
        if scores.max() <= 1.0:
            return False
        k = int(np.argmax(scores))
        worst, worst_residual = loops[k], residuals[k].tolist()
        self.graph.switch_off(worst)
        self.adjacency[worst.a].discard(worst.b)
        self.adjacency[worst.b].discard(worst.a)
        self.stats['loop_pruned'] += 1
        self.pruned_loops.append({'from': worst.a, 'to': worst.b, 'at_node': node_id,
                                  'residual': worst_residual})
        _LOG.info('loop edge %d -> %d switched off: residual %.3f m, %.3f rad',
                  worst.a, worst.b, *worst_residual)
        return True

    def apply_poses(self, poses: np.ndarray) -> None:
        """
        Move the nodes to their optimised poses; refresh the chain, index and map state.

        Only the nodes the solve moved are touched (iSAM2 updates the part of the graph a
        loop reaches), so a loop closure costs what it moved, not the size of the map.
        """
        self._commit_poses(self.prepare_poses(poses))

    def prepare_poses(self, poses: np.ndarray, start: int = 0) -> MovedNodes:
        """
        Do the work of moving nodes start, start + 1, ... to poses, changing nothing yet.

        Array work for all moved nodes at once (a loop moves thousands); the background
        loop closer runs it outside the lock, as only it moves existing nodes.
        """
        poses = np.asarray(poses, dtype=float).reshape(-1, 3)
        before = self._poses[start:start + len(poses)]
        turn = np.abs(wrap_angle(poses[:, 2] - before[:, 2]))  # a full turn is none
        rows = np.nonzero((np.abs(poses[:, :2] - before[:, :2]) > MOVE_TOLERANCE[0]).any(axis=1)
                          | (turn > MOVE_TOLERANCE[1]))[0]
        ids = rows + start
        moved = poses[rows]
        positions = self._reference_positions(ids, moved)
        # the whole range's nodes, moved or not: one slice assignment under the lock
        nodes = self.nodes[start:start + len(poses)]
        for k, pose in zip(rows.tolist(), moved):
            nodes[k] = nodes[k].moved(pose)
        return MovedNodes(ids, moved, positions, nodes, start, start + len(poses),
                          poses[-1].copy() if len(poses) else None)

    def _commit_poses(self, moved: MovedNodes) -> None:
        """Apply prepare_poses' work: nodes, caches, index, running chain, generation."""
        ids = moved.ids
        if len(ids):
            newest = len(self.nodes) - 1
            if self._tracked and ids[-1] == newest:
                # Odometry-free tracking follows the newest node, as the nodes after a solve
                # do (apply_solved): the scans tracked since keep their pose relative to it,
                # and their velocity. Restarting from the node instead predicts a robot that
                # stood still since then, and once it is further than the search window the
                # tracking falls behind for good (a loop solves while the robot drives on).
                correction = compose(moved.poses[-1], inverse(self._poses[newest]))
                self._tracked = [(t, compose(correction, p)) for t, p in self._tracked]
            self.index.move_many(ids, moved.positions, self._positions[ids])
            self._poses[ids] = moved.poses
            self._positions[ids] = moved.positions
            # The nodes replaced are freed with `moved`, after the caller's lock (freeing
            # thousands of them costs about as much as the assignment itself).
            moved.replaced = self.nodes[moved.start:moved.end]
            self.nodes[moved.start:moved.end] = moved.nodes
            in_chain = {}
            for i in self.chain.node_ids:
                k = int(np.searchsorted(ids, i))
                if k < len(ids) and ids[k] == i:
                    in_chain[i] = moved.poses[k]
            self.chain.replace_poses(in_chain, lambda i, _: self._chain_scan(i))
            self.generation += 1  # poses moved: the next map request retraces them

    # -- restoring a saved graph -----------------------------------------------------------

    @classmethod
    def from_pose_graph(cls, record: PoseGraphFile, params: SlamParams, *, source: str = '',
                        **options) -> Mapper:
        """
        Rebuild a Mapper from a saved pose graph (fileio.posegraph.PoseGraphFile).

        Mapping continues from the first node (map_start_at_dock) or from map_start_pose:
        the next scan is placed there and matched against the saved scans nearest to it.
        A graph GTSAM cannot solve raises GraphFileError, naming source (the file).
        """
        mapper = cls(params, **options)
        for i, stamp in enumerate(record.stamps):
            hits = record.hits[i]
            scan = ScanPoints(hits, record.free_ends[i], record.origins[i], Counter(), len(hits))
            pose = record.poses[i]
            mapper.nodes.append(Node(i, float(stamp), record.odom_poses[i], pose, scan, 1.0,
                                     np.eye(3) * 1e-4, hits.mean(axis=0)))
            mapper.graph.add_node(i, pose)
            mapper.index.add(i, mapper._store_position(i))
        for (a, b), kind, measurement, covariance in zip(
                record.edge_nodes, record.edge_kinds, record.edge_measurements,
                record.edge_covariances):
            mapper.graph.add_measured_edge(int(a), int(b), measurement, covariance, str(kind))
            mapper.adjacency[int(a)].add(int(b))
            mapper.adjacency[int(b)].add(int(a))
        try:
            mapper.graph.update()
        except (RuntimeError, ValueError) as err:  # GTSAM: a graph that cannot be solved
            mapper.close()
            msg = f"{source or 'the saved graph'}: cannot be solved: {err}"
            raise GraphFileError(msg) from err
        anchor = (mapper.nodes[0].pose if params.map_start_at_dock and mapper.nodes
                  else np.array(params.map_start_pose))
        mapper._anchor = anchor
        near = mapper.index.within(anchor[:2], params.scan_buffer_maximum_scan_distance)
        near = sorted(near, key=lambda i: np.hypot(*(mapper._positions[i] - anchor[:2])))
        for i in sorted(near[:params.scan_buffer_size]):
            mapper.chain.add(mapper._chain_scan(i))
        if not near and mapper.nodes:
            nearest = float(np.min(np.hypot(*(mapper._positions[:len(mapper.nodes)]
                                              - anchor[:2]).T)))
            _LOG.warning('%s: the start pose (%.3f, %.3f) is %.1f m from the nearest saved '
                         'scan: the next scan has none to match against and starts a map '
                         'apart (set map_start_pose, or map_start_at_dock)',
                         source or 'the saved graph', anchor[0], anchor[1], nearest)
        return mapper

    def pose_graph_file(self) -> PoseGraphFile:
        """Return the graph as the record a pose-graph file holds (fileio.posegraph)."""
        self.settle()
        nodes, edges = self.nodes, self.graph.edges
        return PoseGraphFile(
            self.stamps(), self.poses(), np.array([n.odom_pose for n in nodes]).reshape(-1, 3),
            np.array([n.scan.origin for n in nodes]).reshape(-1, 2),
            tuple(n.scan.hits for n in nodes), tuple(n.scan.free_ends for n in nodes),
            np.array([(e.a, e.b) for e in edges], dtype=np.int64).reshape(-1, 2),
            tuple(e.kind for e in edges), np.array([e.measurement for e in edges]).reshape(-1, 3),
            np.array([e.covariance for e in edges]).reshape(-1, 3, 3), self.params.as_dict())

    # -- queries -----------------------------------------------------------------------------

    def _store_position(self, node_id: int) -> np.ndarray:
        """Cache a node's reference position after its pose was set; return it."""
        if node_id >= len(self._positions):
            self._positions = np.vstack([self._positions, np.zeros_like(self._positions)])
            self._poses = np.vstack([self._poses, np.zeros_like(self._poses)])
            self._barycenters = np.vstack([self._barycenters,
                                           np.zeros_like(self._barycenters)])
        self._poses[node_id] = self.nodes[node_id].pose
        self._barycenters[node_id] = self.nodes[node_id].barycenter
        position = self.nodes[node_id].reference_position(self.params.use_scan_barycenter)
        self._positions[node_id] = position
        return position

    def _reference_positions(self, node_ids: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """Return nodes' reference positions at poses, as Node.reference_position (vectorised)."""
        if not self.params.use_scan_barycenter:
            return poses[:, :2].copy()
        bary = self._barycenters[node_ids]
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])  # transform_points' arithmetic
        return np.stack([poses[:, 0] + c * bary[:, 0] - s * bary[:, 1],
                         poses[:, 1] + s * bary[:, 0] + c * bary[:, 1]], axis=1)

    def _chain_scan(self, node_id: int) -> ChainScan:
        """Return a node as a running-chain entry, its hits in the map frame."""
        node = self.nodes[node_id]
        return ChainScan(node_id, node.pose, transform_points(node.pose, node.scan.hits))

    def _position(self, node_id: int) -> np.ndarray:
        return self._positions[node_id]

    def positions(self) -> np.ndarray:
        """Return every node's reference position (N, 2), a view of the cache."""
        return self._positions[:len(self.nodes)]

    def _skipped(self, reason: str) -> ProcessResult:
        return ProcessResult(False, reason, None, None, self.map_to_odom.copy())

    def poses(self) -> np.ndarray:
        """Return every node's corrected pose (N, 3), a copy."""
        self.settle()
        return self._poses[:len(self.nodes)].copy()

    def stamps(self) -> np.ndarray:
        """Return every node's stamp (N,)."""
        return np.array([n.stamp for n in self.nodes])

    def loop_edges(self) -> list[tuple[int, int]]:
        """Return the (from, to) node ids of every accepted loop edge."""
        self.settle()  # its prune may switch one off
        return [(e.a, e.b) for e in self.graph.loop_edges()]

    def map_snapshot(self) -> tuple[int, np.ndarray, list[ScanPoints]]:
        """
        Return (generation, poses, scans): what a map builder on another thread needs.

        The poses as they stand: inline, the last few small loop solves may be unread
        (UNREAD_SMALL_SOLVES), as a map the node builds may lack its loop closer's latest
        solve; occupancy_map reads them first.
        """
        nodes = list(self.nodes)
        return self.generation, self._poses[:len(nodes)].copy(), [n.scan for n in nodes]

    def occupancy_map(self) -> GridMap:
        """
        Return the occupancy grid of all nodes at their current poses.

        Built on request, off the scan path: new nodes are traced in incrementally; after
        poses moved (a loop closure) the grid is rebuilt.
        """
        self.settle()
        return self.map_builder.update(*self.map_snapshot())
