"""
The Mapper: scan filter -> sequential scan matching against the running chain -> nodes.

One object that the node, the offline replay, the benchmarks and the tests all drive:
process() takes one scan with its odometry pose and stamp and says whether it became a
node, where, and what the map -> odom correction is.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
import logging

import numpy as np

from slam_py.core.chain import ChainScan, RunningChain
from slam_py.core.filter import ScanFilter
from slam_py.core.grid import GridMap, OccupancyGrid
from slam_py.core.kernels import facing_points_mask
from slam_py.core.matcher import CorrelativeScanMatcher, MatcherConfig
from slam_py.core.scan import (
    LaserMount, scan_to_points, ScanGeometry, ScanPoints, ScanRejected)
from slam_py.core.se2 import compose, inverse, relative, transform_points
from slam_py.params import SlamParams

_LOG = logging.getLogger(__name__)

SKIP_NO_HITS = 'no_hits_within_max_laser_range'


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


class Mapper:
    """2D SLAM on slam_toolbox's parameters; see the module docstring."""

    def __init__(self, params: SlamParams = SlamParams()) -> None:
        self.params = params
        self.filter = ScanFilter.from_params(params)
        self.chain = RunningChain(params.scan_buffer_size,
                                  params.scan_buffer_maximum_scan_distance)
        self._matchers: dict[float, CorrelativeScanMatcher] = {}
        self.grid = OccupancyGrid.from_params(params)
        self._grid_nodes = 0  # nodes already traced into the grid at their current poses
        self.nodes: list[Node] = []
        self.stats: Counter = Counter()
        self.map_to_odom = np.zeros(3)

    def sequential_matcher(self, range_threshold: float) -> CorrelativeScanMatcher:
        """Return the sequential matcher for a laser's range threshold (one per laser)."""
        if range_threshold not in self._matchers:
            config = MatcherConfig.sequential(self.params, range_threshold)
            self._matchers[range_threshold] = CorrelativeScanMatcher(config)
        return self._matchers[range_threshold]

    def process_ranges(self, ranges, geometry: ScanGeometry, odom_pose: np.ndarray,
                       stamp: float, *, mount: LaserMount = LaserMount()) -> ProcessResult:
        """Convert raw ranges and process them; a rejected scan is counted with its reason."""
        self.stats['scans'] += 1
        try:
            scan = scan_to_points(ranges, geometry, mount=mount,
                                  min_laser_range=self.params.min_laser_range,
                                  max_laser_range=self.params.max_laser_range)
        except ScanRejected as err:
            self.stats[f'rejected_{err.reason}'] += 1
            _LOG.debug('scan at %.3f rejected: %s', stamp, err)
            return self._skipped(err.reason)
        self.stats['invalid_beams'] += scan.n_invalid
        return self.process(scan, odom_pose, stamp,
                            range_threshold=min(self.params.max_laser_range, geometry.range_max))

    def process(self, scan: ScanPoints, odom_pose: np.ndarray, stamp: float, *,
                range_threshold: float | None = None) -> ProcessResult:
        """
        Process one converted scan taken at odom_pose (odom frame) at stamp (s).

        :param range_threshold: the laser's usable range; defaults to max_laser_range.
        """
        odom_pose = np.asarray(odom_pose, dtype=float)
        reason = self.filter.check(stamp, odom_pose)
        if reason is not None:
            self.stats[f'skipped_{reason}'] += 1
            return self._skipped(reason)
        if len(scan.hits) == 0:
            self.stats[f'skipped_{SKIP_NO_HITS}'] += 1
            return self._skipped(SKIP_NO_HITS)
        # 1. Predict: the last node's correction applied to the new odometry (Karto).
        predicted = compose(self.map_to_odom, odom_pose)
        response, covariance = 1.0, np.diag([1e-4, 1e-4, 1e-4])
        # 2. Match against the running chain (Olson 2009 / Karto, see matcher.py).
        if self.params.use_scan_matching and len(self.chain):
            threshold = range_threshold or self.params.max_laser_range
            reference = self._chain_reference(predicted[:2])
            result = self.sequential_matcher(threshold).match(scan.hits, predicted, reference)
            pose, response, covariance = result.pose, result.response, result.covariance
        else:
            pose = predicted
        # 3. The node, the chain and the map.
        node = Node(len(self.nodes), stamp, odom_pose, pose, scan, response, covariance)
        self.nodes.append(node)
        self.chain.add(ChainScan(node.node_id, pose, transform_points(pose, scan.hits)))
        self.map_to_odom = compose(pose, inverse(odom_pose))
        self.stats['accepted'] += 1
        return ProcessResult(True, None, node.node_id, pose.copy(), self.map_to_odom.copy(),
                             response, covariance)

    def _chain_reference(self, viewpoint: np.ndarray) -> np.ndarray:
        """Return the chain's points that face the viewpoint (Karto's FindValidPoints)."""
        parts = [s.hits_world[facing_points_mask(s.hits_world, viewpoint[0], viewpoint[1])]
                 for s in self.chain]
        return np.vstack(parts) if parts else np.zeros((0, 2))

    def _skipped(self, reason: str) -> ProcessResult:
        return ProcessResult(False, reason, None, None, self.map_to_odom.copy())

    def poses(self) -> np.ndarray:
        """Return every node's corrected pose (N, 3)."""
        return np.array([n.pose for n in self.nodes]).reshape(-1, 3)

    def stamps(self) -> np.ndarray:
        """Return every node's stamp (N,)."""
        return np.array([n.stamp for n in self.nodes])

    def odometry_between(self, a: int, b: int) -> np.ndarray:
        """Return the odometry motion from node a to node b."""
        return relative(self.nodes[a].odom_pose, self.nodes[b].odom_pose)

    def occupancy_map(self) -> GridMap:
        """
        Return the occupancy grid of all nodes at their current poses.

        The grid is built off the scan-processing path: nodes added since the last call are
        traced in incrementally; after poses changed (a loop closure) it is rebuilt.
        """
        for node in self.nodes[self._grid_nodes:]:
            self.grid.add_scan(node.pose, node.scan)
        self._grid_nodes = len(self.nodes)
        return self.grid.to_map()

    def rebuild_map(self) -> GridMap:
        """Rebuild the occupancy grid from every node at its current pose."""
        self.grid.rebuild([n.pose for n in self.nodes], [n.scan for n in self.nodes])
        self._grid_nodes = len(self.nodes)
        return self.grid.to_map()
