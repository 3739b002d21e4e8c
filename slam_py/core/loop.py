"""
Loop-closure candidates, their matching gates, and the record every candidate leaves.

Karto's semantics (Mapper::TryCloseLoop): candidate chains are runs of consecutive older
scans within loop_search_maximum_distance of the current scan, excluding the scans linked
to it through the graph nearby (its own recent past), at least
loop_match_minimum_chain_size long. Each is matched coarsely over the loop window (exact
branch and bound here, Hess et al. 2016), gated by loop_match_minimum_response_coarse and
loop_match_maximum_variance_coarse (squared, as slam_toolbox passes it), then finely with
the sequential matcher, gated by loop_match_minimum_response_fine. Every candidate leaves a
LoopRecord saying which gate stopped it, so a user can see why a loop was not closed.

Karto's gates measure how well a scan fits a chain, not whether it fits only there; in
buildings (identical rooms, corridors, periodic doors) a scan fits several places equally
well, and one wrong loop edge folds the map. With loop_verification (a slam_py extension,
on by default) more gates follow, and a back-end check in the Mapper:

- ambiguity: the coarse search's runner-up, the best pose distinct from the optimum
  (matcher.runner_up), scoring at least loop_match_ambiguity_ratio of the best means the
  match is not unique (the second peak of a periodic structure, the ridge of a corridor);
  this is the uniqueness test of place recognition, applied to the correlation surface;
  with loop_match_peak_response it compares the two peaks' heights, each read by Karto's
  fine pass on the search's own grid, and the coarse response gate reads the best's height
  too (matcher._peak: the lattice's sample of a peak depends on its phase);
- a loop edge too uncertain along an axis: Karto's loop edge takes the pose and
  covariance of the fine match (the scan alone over the sequential window), and that
  covariance is the response-weighted spread of the coarse pass's poses within 0.1 of
  the best response, divided by the response. Along a corridor's axis the near-best poses
  cover the window and the response is weak, so the edge's own standard deviation there
  reached 0.30 to 0.315 m on real logs (docs/results.md): the loop closes with its value
  along the axis wherever the poses tied for the best response averaged, even where the
  wide view made the coarse match unique. Past loop_match_maximum_deviation_fine along the
  weakest axis (of Karto's covariance, also with scan_refinement_covariance 'hessian') the
  loop is refused. The covariance "degenerate along one axis" test of place recognition,
  on the match that becomes the edge;
- graph consistency: the correction the loop applies to its scan must be one that drift
  could have built up along the graph between the two scans (a chi-like bound that grows
  with the shortest graph path, graph_path_at_least): odometry and scan matching cannot
  explain a jump of metres between two rooms a few metres of travel apart. This plays the
  role of the Mahalanobis test against the graph's own uncertainty (Olson 2009, Latif et
  al. 2013) with a drift model instead of the over-confident matcher covariances;
- the window check: the search only sees the loop window, so where that drift model allows
  more than half the window (a long graph path), the true place may lie outside it, and the
  best alias inside (a door, a pillar along a corridor) then looks unique. Such a loop is
  matched again as a wide view (the scan with its recent past) over a window twice as wide,
  and must land where it matched and be unique there (loop_match_window_check); a wide view
  that fits below the coarse response gate says nothing and does not count. The
  multi-metre false edges along the MIT infinite corridor were of this kind;
- pair agreement: the loop edge joins the scan to one node of the chain (Karto links the
  closest), and its measurement is that node's graph pose to the matched pose; a node the
  graph holds at a wrong pose (a sequential match that turned one scan by the width of the
  search window, its neighbours right) would pass its error into the edge. So the scan is
  matched against that node's scan alone, and the edge goes to the closest node that agrees
  with the chain's match to within the distinct distance and angle; none agreeing, the
  loop is refused (pair_disagrees). A pairwise check of each edge, as PCM checks pairs of
  loops (Mangelson et al. 2018), on the pair the edge is actually about;
- back-end pruning: after each loop solve, a loop edge that the optimised graph still
  contradicts (residual above loop_prune_residual_*) is switched off and the graph solved
  again, worst first, as switchable constraints or DCS would turn it off (Sunderhauf and
  Protzel 2012, Agarwal et al. 2013), and reported.
"""

from __future__ import annotations

from collections import defaultdict, deque
from dataclasses import dataclass
import heapq
import math

import numpy as np

REJECT_COARSE_RESPONSE = 'coarse_response'
REJECT_COARSE_VARIANCE = 'coarse_variance'
REJECT_FINE_RESPONSE = 'fine_response'
REJECT_FINE_VARIANCE = 'fine_variance'
REJECT_TOO_FAR = 'link_distance'
REJECT_AMBIGUOUS = 'ambiguous'
REJECT_INCONSISTENT = 'graph_consistency'
REJECT_PAIR = 'pair_disagrees'
REJECT_BEYOND_WINDOW = 'beyond_window'


@dataclass(frozen=True)
class LoopRecord:
    """One evaluated loop candidate: inputs, responses, thresholds and the verdict."""

    stamp: float
    node_id: int
    chain: tuple[int, ...]
    coarse_response: float
    coarse_variance: tuple[float, float]
    fine_response: float | None
    min_coarse_response: float
    max_coarse_variance: float
    min_fine_response: float
    accepted: bool
    rejected_by: str | None
    pose: tuple[float, float, float] | None
    search_ms: float
    # loop verification (None when the gate did not run)
    runner_up: float | None = None
    max_ambiguity_ratio: float | None = None
    correction: tuple[float, float] | None = None  # (m, rad) the loop would move its scan
    allowed_correction: tuple[float, float] | None = None  # at the path length found
    path_length: float | None = None  # graph path between the scans, m (a lower bound)
    # with loop_match_peak_response: the heights of the best's and the runner-up's peaks
    # (matcher._peak), which the coarse response gate and the ambiguity test read instead of
    # coarse_response and runner_up; None when off (runner_up_peak: or no runner-up)
    coarse_peak: float | None = None
    runner_up_peak: float | None = None
    # the wide view (an ambiguous scan matched with its recent past), None when not tried;
    # with loop_match_peak_response, its peaks' heights
    wide_response: float | None = None
    wide_runner_up: float | None = None
    # coarse poses the loop search scored (MatchResult.scored_poses), as search_ms times it
    scored_poses: int = 0
    # the fine match's positional standard deviation along its weakest axis (m) and the
    # limit (loop_match_maximum_deviation_fine), with loop verification
    fine_deviation: float | None = None
    max_fine_deviation: float | None = None
    # the window check (loop_match_window_check), None when it did not run: the wider wide
    # view's response and runner-up (their peaks, with loop_match_peak_response), and how
    # far its pose lies from the match (m, rad)
    wider_response: float | None = None
    wider_runner_up: float | None = None
    wider_offset: tuple[float, float] | None = None
    # a loop the wide view made unique, with loop_match_local_map_pose record or fuse: the
    # scan alone's fine match from the wide view's pose, the local map's and the two fused
    # (None if it fitted nowhere near); pose is the fused one with fuse, else the scan's
    scan_pose: tuple[float, float, float] | None = None
    local_map_pose: tuple[float, float, float] | None = None
    fused_pose: tuple[float, float, float] | None = None

    def as_dict(self) -> dict:
        """Return the record as plain JSON-ready values."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def weakest_deviation(covariance: np.ndarray) -> float:
    """Return the positional standard deviation (m) along a covariance's weakest axis, or inf."""
    block = np.asarray(covariance, dtype=float)[:2, :2]
    if not np.all(np.isfinite(block)):
        return math.inf
    return math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (block + block.T))[1]), 0.0))


def gate_coarse(response: float, covariance: np.ndarray, min_response: float,
                max_variance: float) -> str | None:
    """Return the coarse gate that rejects a loop match, or None (Karto's conditions)."""
    if not response > min_response:
        return REJECT_COARSE_RESPONSE
    if not (covariance[0, 0] < max_variance and covariance[1, 1] < max_variance):
        return REJECT_COARSE_VARIANCE
    return None


class SpatialIndex:
    """
    A hash grid of node positions for radius queries that stay cheap as the map grows.

    The positions are one array by node id, so a solve that moves thousands of nodes
    re-indexes them with one array store (move_many) and only the nodes that change cell
    touch the hash grid: the loop closer does that under the node's mapper lock.
    """

    def __init__(self, cell: float) -> None:
        self.cell = max(cell, 1e-3)
        self._cells: dict[tuple[int, int], list[int]] = defaultdict(list)
        self._xy = np.zeros((0, 2))  # by node id; rows of ids never added are unused
        self._keys: dict[int, tuple[int, int]] = {}  # each node's cell

    def _key(self, xy) -> tuple[int, int]:
        return int(math.floor(xy[0] / self.cell)), int(math.floor(xy[1] / self.cell))

    def _hold(self, node_id: int) -> None:
        """Grow the position array (doubling) to hold node_id."""
        if node_id >= len(self._xy):
            grown = np.zeros((max(2 * len(self._xy), node_id + 1, 64), 2))
            grown[:len(self._xy)] = self._xy
            self._xy = grown

    def add(self, node_id: int, xy: np.ndarray) -> None:
        """Index one node at a position."""
        self._hold(node_id)
        self._xy[node_id] = xy
        self._keys[node_id] = self._key(xy)
        self._cells[self._keys[node_id]].append(node_id)

    def move(self, node_id: int, xy: np.ndarray) -> None:
        """Re-index one node at a new position."""
        old = self._keys[node_id]
        new = self._key(xy)
        if old != new:
            self._cells[old].remove(node_id)
            self._cells[new].append(node_id)
            self._keys[node_id] = new
        self._xy[node_id] = xy

    def move_many(self, node_ids: np.ndarray, xy: np.ndarray, old_xy: np.ndarray) -> None:
        """Re-index nodes (ascending) from old_xy to xy (N, 2), as move() one by one."""
        node_ids = np.asarray(node_ids, dtype=np.int64)
        new_keys = np.floor(np.asarray(xy) / self.cell).astype(np.int64)
        old_keys = np.floor(np.asarray(old_xy) / self.cell).astype(np.int64)
        changed = np.nonzero((new_keys != old_keys).any(axis=1))[0]
        for node_id, kx, ky in zip(node_ids[changed].tolist(), new_keys[changed, 0].tolist(),
                                   new_keys[changed, 1].tolist()):
            self._cells[self._keys[node_id]].remove(node_id)
            self._cells[(kx, ky)].append(node_id)
            self._keys[node_id] = (kx, ky)
        self._xy[node_ids] = xy

    def rebuild(self, positions: np.ndarray) -> None:
        """Re-index every node at new positions (after an optimisation)."""
        self._cells.clear()
        self._xy = np.zeros((0, 2))
        self._keys.clear()
        for node_id, xy in enumerate(positions):
            self.add(node_id, xy)

    def within(self, xy: np.ndarray, radius: float) -> list[int]:
        """Return the ids of the nodes within radius of xy, sorted."""
        kx, ky = self._key(xy)
        reach = int(math.ceil(radius / self.cell))
        limit = radius * radius + 1e-6  # Karto's KT_TOLERANCE on squared distances
        near = []
        for ix in range(kx - reach, kx + reach + 1):
            for iy in range(ky - reach, ky + reach + 1):
                near.extend(self._cells.get((ix, iy), ()))
        if not near:
            return []
        ids = np.array(near, dtype=np.int64)
        d = self._xy[ids] - np.asarray(xy, dtype=float)[:2]
        return np.sort(ids[d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] < limit]).tolist()


def consistency_limit(path_length: float, params) -> tuple[float, float]:
    """Return the largest loop correction (m, rad) drift over a graph path can explain."""
    return (params.loop_consistency_distance + params.loop_consistency_drift * path_length,
            params.loop_consistency_angle + params.loop_consistency_angle_drift * path_length)


def beyond_window_path(params) -> float:
    """Return the graph path (m) over which drift may exceed half the loop window."""
    return path_needed((0.5 * params.loop_search_space_dimension, 0.0), params)


def path_needed(correction: tuple[float, float], params) -> float:
    """Return the shortest graph path (m) over which a correction (m, rad) is plausible."""
    need = 0.0
    for value, base, rate in ((correction[0], params.loop_consistency_distance,
                               params.loop_consistency_drift),
                              (correction[1], params.loop_consistency_angle,
                               params.loop_consistency_angle_drift)):
        if value > base:
            need = max(need, (value - base) / rate if rate > 0 else math.inf)
    return need


def graph_path_at_least(start: int, goal: int, adjacency: dict[int, set[int]],
                        positions: np.ndarray, limit: float) -> float:
    """
    Return the shortest path length (m) from start to goal through the graph's edges.

    A* over the edges, each as long as the distance between its nodes, guided by the
    straight line to the goal (admissible and consistent: no path is shorter than it); the
    search stops once every open path is longer than limit and returns that bound instead,
    so its cost depends on the neighbourhood within limit, not on the size of the graph,
    and a direct path is found without searching the area around it. A goal that cannot be
    reached gives inf.
    """
    if start == goal:
        return 0.0
    gx, gy = float(positions[goal][0]), float(positions[goal][1])

    def to_goal(node: int) -> float:
        return math.hypot(float(positions[node][0]) - gx, float(positions[node][1]) - gy)

    best = {start: 0.0}
    heap = [(to_goal(start), 0.0, start)]
    while heap:
        f, d, node = heapq.heappop(heap)
        if node == goal:
            return d
        if f > limit:
            return f  # every open path is longer than the limit: a lower bound
        if d > best.get(node, math.inf):
            continue
        for other in adjacency.get(node, ()):
            step = positions[other] - positions[node]
            nd = d + math.hypot(step[0], step[1])
            if nd < best.get(other, math.inf):
                best[other] = nd
                heapq.heappush(heap, (nd + to_goal(other), nd, other))
    return math.inf


def near_linked(start: int, adjacency: dict[int, set[int]], positions: np.ndarray,
                radius: float) -> set[int]:
    """Return the nodes reachable from start through edges while within radius (Karto)."""
    origin = positions[start]
    seen = {start}
    queue = deque([start])
    while queue:
        node = queue.popleft()
        for other in adjacency.get(node, ()):
            if other not in seen and np.hypot(*(positions[other] - origin)) <= radius:
                seen.add(other)
                queue.append(other)
    return seen


def _long_enough(run: list[int], positions: np.ndarray, min_size: int,
                 min_length: float) -> bool:
    """Return whether a run has min_size nodes, or covers min_length metres of path."""
    if len(run) >= min_size:
        return True
    if min_length <= 0.0 or len(run) < 2:
        return False
    steps = np.diff(positions[run], axis=0)
    return float(np.hypot(steps[:, 0], steps[:, 1]).sum()) >= min_length


def candidate_chains(current: int, index: SpatialIndex, adjacency: dict[int, set[int]],
                     positions: np.ndarray, radius: float, min_size: int,
                     min_length: float = 0.0) -> list[list[int]]:
    """
    Return Karto's loop-closure candidate chains for the current node, oldest first.

    As Karto walks the nodes in order: a node within radius joins the run, a node linked to
    the current one nearby clears it, and a node out of the radius ends it, keeping it as a
    candidate when it is long enough: min_size nodes (Karto), or, beyond Karto, min_length
    metres of path, so a robot that covers more than minimum_travel_distance between nodes
    still gets candidates (slam_toolbox misses its loops).
    """
    linked = near_linked(current, adjacency, positions, radius)
    chains, run, previous = [], [], None
    for node_id in index.within(positions[current], radius):
        if node_id >= current:
            continue
        if previous is not None and node_id != previous + 1:
            # a node out of the radius ends the run: long enough, it is a candidate
            if _long_enough(run, positions, min_size, min_length):
                chains.append(run)
            run = []
        if node_id in linked:
            run = []  # a run touching the current node's own past is not a candidate
        else:
            run.append(node_id)
        previous = node_id
    if _long_enough(run, positions, min_size, min_length):
        chains.append(run)
    return chains


def near_chains(current: int, adjacency: dict[int, set[int]], positions: np.ndarray,
                radius: float, min_size: int) -> list[list[int]]:
    """
    Return Karto's near chains of a node (Mapper::FindNearChains), for links.

    Around each node linked to the current one within radius, grow the run of consecutive
    ids staying within radius; a run that reaches the current node is its own past and
    is dropped, as are runs shorter than min_size.
    """
    origin = positions[current]
    n = len(positions)

    def close(i: int) -> bool:
        return float(np.hypot(*(positions[i] - origin))) ** 2 < radius * radius + 1e-6

    processed: set[int] = set()
    chains = []
    for seed in sorted(near_linked(current, adjacency, positions, radius) - {current}):
        if seed in processed:
            continue
        processed.add(seed)
        lo = seed
        while lo - 1 >= 0 and close(lo - 1):
            lo -= 1
        hi = seed
        while hi + 1 < n and close(hi + 1):
            hi += 1
        processed.update(range(lo, hi + 1))
        if hi < current and hi - lo + 1 >= min_size:
            chains.append(list(range(lo, hi + 1)))
    return chains
