"""
The GTSAM pose graph: the only module that imports gtsam.

A Pose2 node per accepted scan, the first fixed by a prior (it defines the map frame), and
BetweenFactorPose2 edges for sequential matches, links to near chains and loop closures,
each weighted by its match covariance rotated into the frame of the edge's first pose (as
Karto's LinkInfo does). Between loop closures the graph grows incrementally in iSAM2
(Kaess et al. 2012), which costs microseconds per node; a loop closure is solved either by
iSAM2 with extra relinearisation steps or by a batch Levenberg-Marquardt solve of the whole
graph (bench/slam.py compares them). Loop edges can carry a robust kernel
(ceres_loss_function: HuberLoss, CauchyLoss), and an accepted edge can be switched off
again (remove_edge): its factor leaves iSAM2 and the batch graph, which is how the Mapper's
back-end drops a loop closure that the rest of the graph contradicts.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from slam_py.core.se2 import pose_difference, relative

EDGE_SEQUENTIAL = 'sequential'
EDGE_LINK = 'link'
EDGE_LOOP = 'loop'

_PRIOR_SIGMAS = np.array([1e-4, 1e-4, 1e-5])
_ROBUST = {'huber': lambda: gtsam.noiseModel.mEstimator.Huber.Create(1.345),
           'cauchy': lambda: gtsam.noiseModel.mEstimator.Cauchy.Create(0.1)}
SOLVERS = ('isam2', 'batch')
# iSAM2 looks for variables to relinearise once per RELINEARIZE_SKIP nodes folded in (each
# look relinearises, and re-eliminates, what moved past the threshold: on a graph of 10,000
# nodes that cost more than the update itself), on the fold that brings the node count past
# a multiple of it: a schedule of the graph's content, not of how the nodes were batched
# into updates, so the inline Mapper and the background loop closer solve alike.
RELINEARIZE_SKIP = 10
# A loop solve whose new loop edges disagree with the current estimate by less than this
# (m, rad: iSAM2's relinearisation threshold, so such a loop alone moves no variable past
# it) is one plain iSAM2 update: a revisit confirming what the graph holds, where forced
# relinearisation (the bulk of a solve on a large graph) buys nothing that the regular
# RELINEARIZE_SKIP turn does not (2 cm had the demo close 36 loops instead of 40). A larger
# one relinearises until an update relinearises nothing (converged), at most the solve's
# iterations.
SMALL_LOOP_RESIDUAL = (0.01, 0.01)


def _edge_arrays(edges: list[Edge]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the edges' (a, b, measurement) as arrays, for _disagreement."""
    return (np.array([e.a for e in edges], dtype=np.int64),
            np.array([e.b for e in edges], dtype=np.int64),
            np.array([e.measurement for e in edges], dtype=float).reshape(-1, 3))


def _disagreement(arrays: tuple, poses: np.ndarray) -> np.ndarray:
    """Return how far poses disagree with edges given as _edge_arrays: (K, 2)."""
    a, b, measured = arrays
    if not len(a):
        return np.zeros((0, 2))
    return pose_difference(measured, relative(poses[a], poses[b]))


@dataclass(frozen=True, eq=False)
class Edge:
    """A constraint: pose of node b seen from node a, its covariance (in a's frame), kind."""

    a: int
    b: int
    measurement: np.ndarray
    covariance: np.ndarray
    kind: str


def _pose(p) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def _array(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def covariance_in_frame(covariance: np.ndarray, heading: float) -> np.ndarray:
    """Rotate a map-frame (x, y, theta) covariance into a frame with the given heading."""
    c, s = np.cos(heading), np.sin(heading)
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return rot @ covariance @ rot.T


def _noise(covariance: np.ndarray, robust: str | None):
    # Keep the information finite and the matrix symmetric positive definite.
    cov = 0.5 * (covariance + covariance.T) + np.eye(3) * 1e-9
    model = gtsam.noiseModel.Gaussian.Covariance(cov)
    if robust is not None:
        model = gtsam.noiseModel.Robust.Create(_ROBUST[robust](), model)
    return model


class PoseGraph:
    """
    Nodes and edges of the SLAM graph with their optimised poses.

    :param robust_kernel: 'huber', 'cauchy' or None, applied to loop edges.
    :param solver: 'isam2' or 'batch': how loop closures are solved.
    """

    def __init__(self, robust_kernel: str | None = None, solver: str = 'isam2') -> None:
        if solver not in SOLVERS:
            msg = f'solver must be one of {SOLVERS}, not {solver!r}'
            raise ValueError(msg)
        self.robust_kernel = robust_kernel
        self.solver = solver
        self.edges: list[Edge] = []  # the active edges, in the order they were added
        self.removed: list[Edge] = []  # edges switched off by remove_edge
        self._initial = gtsam.Values()
        self._isam = self._new_isam()
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self._n_nodes = 0
        self._folded = 0  # nodes folded into iSAM2
        self._prior = None
        self._factors: dict[int, gtsam.NonlinearFactor] = {}  # id(edge) -> its factor
        self._isam_slot: dict[int, int] = {}  # id(edge) -> its factor index in iSAM2
        self._pending_edges: list[tuple[int, Edge]] = []  # (slot in pending graph, edge)
        self._loops: list[Edge] = []  # the active loop edges, in the order they were added
        self._loop_arrays: tuple | None = None  # their (a, b, measurement), made on demand
        self.solve_stats = {'small': 0, 'iterated': 0, 'iterations': 0}  # iSAM2 loop solves

    @staticmethod
    def _new_isam() -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.01)
        params.relinearizeSkip = 1 << 30  # never on iSAM2's own count: fold() decides
        return gtsam.ISAM2(params)

    def __len__(self) -> int:
        return self._n_nodes

    def add_node(self, node_id: int, pose: np.ndarray) -> None:
        """Add a node with its initial pose; the first node gets the prior that fixes it."""
        if node_id != self._n_nodes:
            msg = f'nodes are added in order: expected {self._n_nodes}, got {node_id}'
            raise ValueError(msg)
        self._pending_values.insert(node_id, _pose(pose))
        self._initial.insert(node_id, _pose(pose))
        if node_id == 0:
            prior = gtsam.PriorFactorPose2(0, _pose(pose),
                                           gtsam.noiseModel.Diagonal.Sigmas(_PRIOR_SIGMAS))
            self._pending_graph.add(prior)
            self._prior = prior
        self._n_nodes += 1

    def add_edge(self, a: int, b: int, pose_a: np.ndarray, pose_b: np.ndarray,
                 covariance: np.ndarray, kind: str) -> Edge:
        """
        Constrain node b to lie at pose_b when node a is at pose_a (both map frame).

        :param covariance: the match covariance of pose_b in the map frame (Karto).
        """
        measurement = relative(pose_a, pose_b)
        local = covariance_in_frame(np.asarray(covariance, dtype=float), pose_a[2])
        return self.add_measured_edge(a, b, measurement, local, kind)

    def add_measured_edge(self, a: int, b: int, measurement: np.ndarray,
                          covariance: np.ndarray, kind: str) -> Edge:
        """Add an edge whose measurement and covariance are already in node a's frame."""
        edge = Edge(a, b, np.asarray(measurement, float), np.asarray(covariance, float), kind)
        robust = self.robust_kernel if kind == EDGE_LOOP else None
        factor = gtsam.BetweenFactorPose2(a, b, _pose(edge.measurement),
                                          _noise(edge.covariance, robust))
        self._pending_edges.append((self._pending_graph.size(), edge))
        self._pending_graph.add(factor)
        self._factors[id(edge)] = factor
        self.edges.append(edge)
        if kind == EDGE_LOOP:
            self._loops.append(edge)
            self._loop_arrays = None
        return edge

    def remove_edge(self, edge: Edge) -> None:
        """Switch an edge off: its factor leaves iSAM2 and the graph (optimize() re-solves)."""
        self.update()
        self.edges.remove(edge)
        if edge.kind == EDGE_LOOP:
            self._loops.remove(edge)
            self._loop_arrays = None
        self.removed.append(edge)
        del self._factors[id(edge)]
        self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(),
                          [self._isam_slot.pop(id(edge))], force_relinearize=True)

    def loop_edges(self) -> list[Edge]:
        """Return the active loop edges in the order they were added (kept, not searched)."""
        return list(self._loops)

    def loop_residuals(self, poses: np.ndarray) -> np.ndarray:
        """Return residuals() of loop_edges() at poses, from arrays kept between calls."""
        if self._loop_arrays is None:
            self._loop_arrays = _edge_arrays(self._loops)
        return _disagreement(self._loop_arrays, poses)

    @staticmethod
    def residuals(edges: list[Edge], poses: np.ndarray) -> np.ndarray:
        """Return how far poses disagree with each edge: (K, 2) of [translation m, rad]."""
        return _disagreement(_edge_arrays(edges), poses)

    def update(self, *, relinearize: bool = False) -> None:
        """
        Fold the pending nodes and edges into iSAM2 (cheap; no estimate is read).

        :param relinearize: relinearise what moved past the threshold now, whatever the
            fold's turn (RELINEARIZE_SKIP); the large loop solves do.
        """
        self.fold(self.take_pending(), relinearize=relinearize)

    def take_pending(self) -> tuple:
        """
        Hand over the pending nodes and edges, for a fold outside the caller's lock.

        The background loop closer takes them under the Mapper's lock (a consistent set: no
        node without its edges) and folds them into iSAM2 outside it (solve_taken), while
        new nodes and edges gather in fresh pending containers.
        """
        taken = (self._pending_graph, self._pending_values, self._pending_edges,
                 self._n_nodes)
        self._pending_edges = []
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        return taken

    def fold(self, taken: tuple, *, relinearize: bool = False) -> None:
        """Fold what take_pending handed over into iSAM2 (a node with its edges)."""
        graph, values, edges, n_nodes = taken
        turn = n_nodes // RELINEARIZE_SKIP > self._folded // RELINEARIZE_SKIP
        self._folded = max(self._folded, n_nodes)
        if graph.size() or values.size():
            slots = self._isam.update(
                graph, values, force_relinearize=relinearize or turn).getNewFactorsIndices()
            for position, edge in edges:
                self._isam_slot[id(edge)] = int(slots[position])

    def solve_taken(self, taken: tuple, *, iterations: int = 3) -> np.ndarray:
        """
        Fold what take_pending handed over, solve, and return those nodes' poses (M, 3).

        iSAM2 only (the loop closer's solve outside the Mapper's lock): nodes added since
        take_pending are not in this solve; they stay pending.
        """
        return self._poses_of(self._solve(taken, iterations), taken[3])

    def _solve(self, taken: tuple, iterations: int) -> gtsam.Values:
        """
        Fold taken into iSAM2 and solve as far as its new loop edges need (iSAM2 only).

        A small correction (every new loop edge within SMALL_LOOP_RESIDUAL of the current
        estimate) is one plain update; otherwise (a large loop, or a solve without a new
        loop edge: an edge switched off) relinearise on every update until one relinearises
        no variable, at most `iterations` updates past the fold.
        """
        if self._small_correction(taken):
            self.fold(taken)
            self.solve_stats['small'] += 1
        else:
            self.fold(taken, relinearize=True)
            self.solve_stats['iterated'] += 1
            for _ in range(iterations):
                self.solve_stats['iterations'] += 1
                if not self._isam.update(force_relinearize=True).getVariablesRelinearized():
                    break
        return self._isam.calculateEstimate()

    def _small_correction(self, taken: tuple) -> bool:
        """Return whether taken has loop edges and all agree with the current estimate."""
        values, edges = taken[1], taken[2]
        loops = [edge for _, edge in edges if edge.kind == EDGE_LOOP]
        if not loops:
            return False

        def current(key: int) -> np.ndarray:
            if values.exists(key):
                return _array(values.atPose2(key))
            return _array(self._isam.calculateEstimatePose2(key))

        a = np.array([current(e.a) for e in loops])
        b = np.array([current(e.b) for e in loops])
        measured = np.array([e.measurement for e in loops])
        residual = pose_difference(measured, relative(a, b))
        return bool((residual <= np.array(SMALL_LOOP_RESIDUAL)).all())

    def move_pending(self, poses: dict[int, np.ndarray]) -> None:
        """Set new initial guesses for nodes that are still pending (not in iSAM2 yet)."""
        for node_id, pose in poses.items():
            if self._pending_values.exists(node_id):
                self._pending_values.update(node_id, _pose(pose))
            self._initial.update(node_id, _pose(pose))

    def optimize(self, *, iterations: int = 3) -> np.ndarray:
        """Solve the graph (after a loop closure) and return every node's pose (N, 3)."""
        if self.solver == 'batch':
            estimate = self._batch()
        else:
            estimate = self._solve(self.take_pending(), iterations)
        return self._poses_of(estimate, self._n_nodes)

    def _batch(self) -> gtsam.Values:
        """Levenberg-Marquardt over the whole graph, then restart iSAM2 from its solution."""
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self._pending_edges = []
        graph = gtsam.NonlinearFactorGraph()  # the prior, then every active edge in order
        graph.add(self._prior)
        for edge in self.edges:
            graph.add(self._factors[id(edge)])
        guess = self._initial
        if self._isam.size():
            guess = self._isam.calculateEstimate()
            for key in range(guess.size(), self._n_nodes):
                guess.insert(key, self._initial.atPose2(key))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(50)
        estimate = gtsam.LevenbergMarquardtOptimizer(graph, guess, params).optimize()
        self._isam = self._new_isam()
        self._folded = self._n_nodes
        slots = self._isam.update(graph, estimate).getNewFactorsIndices()
        self._isam_slot = {id(edge): int(slots[k + 1]) for k, edge in enumerate(self.edges)}
        return estimate

    @staticmethod
    def _poses_of(estimate: gtsam.Values, n_nodes: int) -> np.ndarray:
        if estimate.size() == n_nodes:  # keys 0..n-1, in order: read them at once
            return np.asarray(gtsam.utilities.extractPose2(estimate)).reshape(-1, 3)
        return np.array([_array(estimate.atPose2(k)) for k in range(n_nodes)])

    def set_initial(self, node_id: int, pose: np.ndarray) -> None:
        """Record a better initial guess for a node (used by batch solves)."""
        self._initial.update(node_id, _pose(pose))
