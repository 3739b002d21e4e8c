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
again (switch_off, remove_edge): it leaves the graph at once and its factor leaves iSAM2 with
the next fold (the background loop closer's solve, outside the Mapper's lock) and the batch
graph, which is how the Mapper's back-end drops a loop closure that the rest of the graph
contradicts.

GTSAM's Python bindings hold the GIL for the whole of an iSAM2 update, so a solve on a
background thread stalls every other thread of the process for its length (a 10,000-node
loop solve takes up to a quarter of a second). With `in_process=False` iSAM2 runs in a
child process of its own (IsamProcess): the calling thread waits on a pipe with the GIL
released, and the node's scan thread keeps matching. Both ends build the same factors
from the same numbers in the same order (_between, _prior_factor), so the two solve alike
to the last bit. Only numbers cross the pipe, in a framing of our own (_send, _receive:
a JSON header of names, dtypes and shapes, then the raw arrays); nothing is unpickled.
"""

from __future__ import annotations

from dataclasses import dataclass
import json
import os
import signal
import subprocess
import sys
import threading
import weakref

import gtsam
import numpy as np

from slam_py.core.se2 import compose, inverse, pose_difference, relative, wrap_angle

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
# iSAM2 relinearises a variable when its delta passes this in any component (x and y m,
# heading rad). A Pose2 between factor's error is affine in the translation increments at
# fixed headings: the relative translation R_a^T (t_b - t_a) is linear in them, and gtsam's
# retraction moves a translation by R v (test_graph checks both). A move in translation alone
# leaves the linear system of Gaussian edges exact but through the heading Jacobians, which
# hold the relative translation: its error is about the relative translation's change times
# the heading's increment (each end may move up to 0.14 m: a few mm at 0.01 rad). The
# heading keeps 0.01 rad (its error grows with the square of the increment, times the
# edge's length). A robust kernel's weight on loop edges (ceres_loss_function, none by
# default) is also taken at the linearisation point, and now stays there until the pose
# moves 0.1 m. At 0.01 m for the translation too, a large loop on a graph of 10,000 nodes,
# which moves most of it by centimetres and turns it by less than 0.01 rad, relinearised
# 5,000 to 7,000 variables (re-eliminating most of the Bayes tree): the bulk of
# bench/scale.py's slowest scans (docs/results.md).
RELINEARIZE_THRESHOLD = (0.1, 0.1, 0.01)
# A loop solve whose new loop edges disagree with the current estimate by less than this
# (m, rad: within iSAM2's relinearisation thresholds, so such a loop alone moves no
# variable past them) is one plain iSAM2 update: a revisit confirming what the graph
# holds, where forced relinearisation (the bulk of a solve on a large graph) buys nothing
# that the regular RELINEARIZE_SKIP turn does not (2 cm had the demo close 36 loops instead
# of 40). A larger one relinearises until an update relinearises nothing (converged), at
# most the solve's iterations.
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


def _between(a: int, b: int, measurement: np.ndarray, covariance: np.ndarray,
             robust: str | None) -> gtsam.BetweenFactorPose2:
    return gtsam.BetweenFactorPose2(a, b, _pose(measurement), _noise(covariance, robust))


def _prior_factor(pose: np.ndarray) -> gtsam.PriorFactorPose2:
    return gtsam.PriorFactorPose2(0, _pose(pose), gtsam.noiseModel.Diagonal.Sigmas(_PRIOR_SIGMAS))


def _new_isam() -> gtsam.ISAM2:
    params = gtsam.ISAM2Params()
    # by the key's Symbol character: a node id's is 0 (ids below 2**56); a key of another
    # character would find no threshold, and gtsam raises or worse on the update
    thresholds = gtsam.ISAM2ThresholdMap()
    thresholds.insert(('\x00', np.array(RELINEARIZE_THRESHOLD)))
    params.setRelinearizeThreshold(thresholds)
    params.relinearizeSkip = 1 << 30  # never on iSAM2's own count: fold() decides
    return gtsam.ISAM2(params)


@dataclass(frozen=True)
class _Fold:
    """What one iSAM2 update adds: the pending factors and nodes, and what they hold."""

    graph: gtsam.NonlinearFactorGraph  # the prior (if prior is set), then edges in order
    poses: dict[int, np.ndarray]  # the new nodes' initial poses (both ends make Values of them)
    edges: tuple[Edge, ...]
    prior: np.ndarray | None  # node 0's pose, when this fold holds node 0's prior
    robust_kernel: str | None
    removals: tuple[int, ...] = ()  # iSAM2 slots of the factors of edges switched off


class LocalIsam:
    """
    iSAM2 in this process (GTSAM holds the GIL while it works).

    The estimate is read as numbers, not as gtsam Values: iSAM2's estimate is its
    linearisation point retracted by its delta, and calculateEstimate builds a Values of
    every pose to say so (with its conversion to an array, about 6 ms at 5,000 nodes and
    most of a small loop solve there). Here the linearisation point is kept as an array
    and only the delta (one vector) is read per estimate: the point changes only for the
    keys an update marks (new, in new factors, relinearised), and those rows are read
    again, one key each, before the next estimate (_refresh). test_graph checks the
    result against calculateEstimate.
    """

    def __init__(self) -> None:
        self.isam = _new_isam()
        self._theta: np.ndarray | None = None  # linearisation point, keys 0..N-1; None: unread
        self._marked: set[int] = set()  # keys whose row of _theta may be out of date
        # None until the first estimate checks the numbers against calculateEstimate: they
        # rest on this gtsam's retraction (Expmap) and on its delta vector in key order
        self._as_numbers: bool | None = None

    def update(self, fold: _Fold | None = None, remove: tuple[int, ...] = (),
               relinearize: bool = False) -> tuple[list[int], int]:
        """Run one iSAM2 update; return the new factors' slots and variables relinearised."""
        graph = gtsam.NonlinearFactorGraph() if fold is None else fold.graph
        values = gtsam.Values()
        for key, pose in ({} if fold is None else fold.poses).items():
            values.insert(key, _pose(pose))
            self._marked.add(int(key))
        try:
            result = self.isam.update(graph, values, list(remove),
                                      force_relinearize=relinearize)
        except Exception:
            self._theta = None  # what the update changed is unknown: read it all next time
            raise
        if self._theta is not None:
            self._marked.update(result.getMarkedKeys())
        return [int(k) for k in result.getNewFactorsIndices()], \
            int(result.getVariablesRelinearized())

    def estimate(self) -> np.ndarray:
        """Return every folded node's pose, (N, 3) in key order (keys 0..N-1)."""
        if self._as_numbers is False:
            return _values_array(self.isam.calculateEstimate())
        delta = np.asarray(self.isam.getDelta().vector(), dtype=float).reshape(-1, 3)
        self._refresh(delta)
        poses = _retract(self._theta, delta)
        if self._as_numbers is None:
            want = _values_array(self.isam.calculateEstimate())
            self._as_numbers = bool((pose_difference(poses, want) < 1e-9).all())
            if not self._as_numbers:  # another gtsam build: its own estimate from now on
                return want
        return poses

    def _refresh(self, delta: np.ndarray) -> None:
        """Bring the linearisation point's array up to date with iSAM2's."""
        n = len(delta)
        marked = [k for k in self._marked if k < n]
        # read whole when that is cheaper: a key alone costs about 8 times a key of the whole
        if self._theta is None or len(marked) > n // 8:
            self._theta = _values_array(self.isam.getLinearizationPoint())
        else:
            if len(self._theta) < n:
                self._theta = np.concatenate([self._theta, np.zeros((n - len(self._theta), 3))])
            if marked:
                keys = np.array(sorted(marked), dtype=np.int64)
                # the point is the estimate with the key's delta taken back off
                self._theta[keys] = compose(self.estimate_of(keys),
                                            inverse(_expmap(delta[keys])))
        self._marked = {k for k in self._marked if k >= n}
        if len(self._theta) != n:
            msg = f'iSAM2 holds {n} keys, its linearisation point {len(self._theta)}'
            raise RuntimeError(msg)

    def estimate_of(self, keys: np.ndarray) -> np.ndarray:
        """Return the current estimate of the given nodes, (K, 3)."""
        return np.array([_array(self.isam.calculateEstimatePose2(int(k))) for k in keys],
                        dtype=float).reshape(-1, 3)

    def close(self) -> None:
        """Nothing to let go of in this process."""


def _expmap(xi: np.ndarray) -> np.ndarray:
    """Return gtsam's Pose2::Expmap of tangent vectors (K, 3) as poses (K, 3)."""
    vx, vy, w = xi[:, 0], xi[:, 1], xi[:, 2]
    small = np.abs(w) < 1e-10  # gtsam's own cut-off: the pose is the vector itself
    c, s = np.cos(w), np.sin(w)
    safe = np.where(small, 1.0, w)
    # (v_ortho - R v_ortho) / w with v_ortho = (-vy, vx), R the rotation by w
    x = (-vy + c * vy + s * vx) / safe
    y = (vx + s * vy - c * vx) / safe
    return np.column_stack([np.where(small, vx, x), np.where(small, vy, y), wrap_angle(w)])


def _retract(theta: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Return Pose2::retract of each linearisation point by its delta (gtsam: Expmap)."""
    poses = compose(theta, _expmap(delta))
    # headings in (-pi, pi], as gtsam's Rot2::theta() gives them (compose wraps to [-pi, pi))
    poses[:, 2] = np.arctan2(np.sin(poses[:, 2]), np.cos(poses[:, 2]))
    return poses


def _values_array(values: gtsam.Values) -> np.ndarray:
    if not values.size():
        return np.zeros((0, 3))
    return np.asarray(gtsam.utilities.extractPose2(values), dtype=float).reshape(-1, 3)


# -- iSAM2 in a process of its own ------------------------------------------------------------

_DTYPES = {'<f8': np.float64, '<i8': np.int64, '|b1': np.bool_}  # all the pipe carries
_HEADER_LIMIT = 1 << 20


def _send(stream, header: dict, arrays: dict[str, np.ndarray]) -> None:
    """Write one message: its header length, a JSON header, then each array's raw bytes."""
    chunks, described = [], []
    for name, array in arrays.items():
        array = np.ascontiguousarray(array)
        if array.dtype.str not in _DTYPES:
            msg = f'the iSAM2 pipe carries {sorted(_DTYPES)}, not {array.dtype.str} ({name})'
            raise TypeError(msg)
        described.append([name, array.dtype.str, list(array.shape)])
        chunks.append(array.tobytes())
    text = json.dumps({**header, 'arrays': described}).encode()
    stream.write(len(text).to_bytes(8, 'little') + text + b''.join(chunks))
    stream.flush()


def _read_exactly(stream, n: int) -> bytes | None:
    parts, left = [], n
    while left:
        part = stream.read(left)
        if not part:
            return None
        parts.append(part)
        left -= len(part)
    return b''.join(parts)


def _receive(stream) -> tuple[dict, dict[str, np.ndarray]] | None:
    """Read one message of _send; None at the end of the stream."""
    size = _read_exactly(stream, 8)
    if size is None:
        return None
    length = int.from_bytes(size, 'little')
    if length > _HEADER_LIMIT:
        msg = f'iSAM2 pipe header of {length} bytes (limit {_HEADER_LIMIT}): out of step'
        raise ValueError(msg)
    text = _read_exactly(stream, length)
    if text is None:
        return None
    header = json.loads(text)
    arrays = {}
    for name, dtype, shape in header.pop('arrays', []):
        kind = np.dtype(_DTYPES[dtype])
        raw = _read_exactly(stream, kind.itemsize * int(np.prod(shape, dtype=np.int64)))
        if raw is None:
            return None
        arrays[name] = np.frombuffer(raw, dtype=kind).reshape(shape).copy()  # writable
    return header, arrays


def _fold_arrays(fold: _Fold | None) -> tuple[dict, dict[str, np.ndarray]]:
    """Return a fold as numbers: node keys and poses, edges, node 0's prior if it holds it."""
    if fold is None:
        return {'robust': None}, {}
    edges = fold.edges
    keys = sorted(fold.poses)
    arrays = {
        'keys': np.array(keys, dtype=np.int64),
        'poses': np.array([fold.poses[k] for k in keys], dtype=float).reshape(-1, 3),
        'a': np.array([e.a for e in edges], dtype=np.int64),
        'b': np.array([e.b for e in edges], dtype=np.int64),
        'measurement': np.array([e.measurement for e in edges], dtype=float).reshape(-1, 3),
        'covariance': np.array([e.covariance for e in edges], dtype=float).reshape(-1, 3, 3),
        'loop': np.array([e.kind == EDGE_LOOP for e in edges], dtype=bool)}
    if fold.prior is not None:
        arrays['prior'] = np.asarray(fold.prior, dtype=float)
    return {'robust': fold.robust_kernel}, arrays


def _fold_of(header: dict, arrays: dict[str, np.ndarray]) -> _Fold | None:
    """Rebuild _fold_arrays' fold: the same factors, in the same order."""
    if 'keys' not in arrays:
        return None
    graph = gtsam.NonlinearFactorGraph()
    prior = arrays.get('prior')
    if prior is not None:
        graph.add(_prior_factor(prior))
    robust = header['robust']
    for a, b, measurement, covariance, loop in zip(
            arrays['a'].tolist(), arrays['b'].tolist(), arrays['measurement'],
            arrays['covariance'], arrays['loop'].tolist()):
        graph.add(_between(a, b, measurement, covariance, robust if loop else None))
    poses = dict(zip(arrays['keys'].tolist(), arrays['poses']))
    return _Fold(graph, poses, (), prior, robust)


def serve(read_fd: int, write_fd: int) -> None:
    """Answer IsamProcess's requests until its pipe closes (the child process's loop)."""
    # Ctrl-C reaches the whole process group: the parent decides when this one ends (it
    # closes the pipe), so a solve asked for during shutdown still gets its answer.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    isam = LocalIsam()
    with os.fdopen(read_fd, 'rb', buffering=0) as requests, \
            os.fdopen(write_fd, 'wb') as replies:
        while (message := _receive(requests)) is not None:
            header, arrays = message
            try:
                op = header['op']
                if op == 'update':
                    slots, relinearized = isam.update(
                        _fold_of(header, arrays), tuple(arrays['remove'].tolist()),
                        bool(header['relinearize']))
                    _send(replies, {'relinearized': relinearized},
                          {'slots': np.array(slots, dtype=np.int64)})
                elif op == 'estimate':
                    _send(replies, {}, {'poses': isam.estimate()})
                elif op == 'estimate_of':
                    _send(replies, {}, {'poses': isam.estimate_of(arrays['keys'])})
                else:
                    _send(replies, {'error': f'unknown request {op!r}'}, {})
            except Exception as err:  # the parent raises it; this process goes on
                _send(replies, {'error': repr(err)}, {})


class IsamProcess:
    """
    iSAM2 in a child process, with LocalIsam's methods (see the module docstring).

    The child is `python -c` on serve() over two pipes of its own (its stdout stays free
    for GTSAM's messages); it exits when this object is closed or collected, or when this
    process ends (its request pipe closes). One request at a time: a lock serialises them.
    """

    def __init__(self, niceness: int = 0) -> None:
        child_read, parent_write = os.pipe()
        parent_read, child_write = os.pipe()
        package_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = dict(os.environ)  # this slam_py, found last: an install's own paths come first
        env['PYTHONPATH'] = os.pathsep.join(
            [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p] + [package_root])
        code = f'from slam_py.graph import serve; serve({child_read}, {child_write})'
        if niceness > 0 and sys.platform.startswith('linux'):  # it solves for a background
            # loop closer: yield to the scans (a sandbox that forbids it changes nothing)
            code = f'import os\ntry:\n os.nice({int(niceness)})\nexcept OSError:\n pass\n{code}'
        try:
            self._child = subprocess.Popen([sys.executable, '-c', code], env=env,
                                           pass_fds=(child_read, child_write),
                                           stdin=subprocess.DEVNULL)
        except BaseException:
            os.close(parent_read)
            os.close(parent_write)
            raise
        finally:
            os.close(child_read)
            os.close(child_write)
        self._requests = os.fdopen(parent_write, 'wb')
        self._replies = os.fdopen(parent_read, 'rb', buffering=0)
        self._lock = threading.Lock()
        # Collected without close(): the pipes close at once, the child is reaped on a
        # thread of its own (a collection never waits for it).
        self._finalizer = weakref.finalize(self, IsamProcess._stop, self._child,
                                           self._requests, self._replies, False)

    @property
    def pid(self) -> int:
        """Return the child's process id (bench/scale.py reads its peak memory)."""
        return self._child.pid

    def _call(self, header: dict, arrays: dict) -> tuple[dict, dict]:
        with self._lock:
            if not self._finalizer.alive:
                msg = 'the iSAM2 process was closed'
                raise RuntimeError(msg)
            try:
                _send(self._requests, header, arrays)
                reply = _receive(self._replies)
            except (OSError, ValueError, KeyError) as err:
                reply = None
                cause = err
            else:
                cause = None
            if reply is None:  # the pipe is out of step or closed: no call may use it again
                self._finalizer()
        if reply is None:
            msg = f'the iSAM2 process (pid {self._child.pid}) is gone: exit code ' \
                  f'{self._child.poll()}'
            raise RuntimeError(msg) from cause
        if 'error' in reply[0]:
            msg = f'iSAM2 process: {reply[0]["error"]}'
            raise RuntimeError(msg)
        return reply

    def update(self, fold: _Fold | None = None, remove: tuple[int, ...] = (),
               relinearize: bool = False) -> tuple[list[int], int]:
        """Run one iSAM2 update; return the new factors' slots and variables relinearised."""
        header, arrays = _fold_arrays(fold)
        arrays['remove'] = np.array(remove, dtype=np.int64)
        reply, numbers = self._call({'op': 'update', 'relinearize': bool(relinearize),
                                     **header}, arrays)
        return numbers['slots'].tolist(), int(reply['relinearized'])

    def estimate(self) -> np.ndarray:
        """Return every folded node's pose, (N, 3) in key order (keys 0..N-1)."""
        return self._call({'op': 'estimate'}, {})[1]['poses']

    def estimate_of(self, keys: np.ndarray) -> np.ndarray:
        """Return the current estimate of the given nodes, (K, 3)."""
        keys = np.asarray(keys, dtype=np.int64)
        return self._call({'op': 'estimate_of'}, {'keys': keys})[1]['poses']

    def close(self) -> None:
        """End the child (it exits when its request pipe closes) and wait for it."""
        with self._lock:  # after the call in flight, if one is
            registered = self._finalizer.detach()
        if registered is not None:
            IsamProcess._stop(*registered[2][:3], True)

    @staticmethod
    def _stop(child: subprocess.Popen, requests, replies, wait: bool) -> None:
        for stream in (requests, replies):
            try:
                stream.close()
            except OSError:
                pass
        if wait:
            IsamProcess._reap(child)
        else:
            threading.Thread(target=IsamProcess._reap, args=(child,), daemon=True).start()

    @staticmethod
    def _reap(child: subprocess.Popen) -> None:
        try:
            child.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


class PoseGraph:
    """
    Nodes and edges of the SLAM graph with their optimised poses.

    :param robust_kernel: 'huber', 'cauchy' or None, applied to loop edges.
    :param solver: 'isam2' or 'batch': how loop closures are solved.
    :param in_process: run iSAM2 in this process; False runs it in a child process of its
        own (IsamProcess; iSAM2 solver only), so that its updates do not hold this
        process's GIL. close() ends the child.
    :param process_niceness: the child's niceness (os.nice), for a child that solves only
        for a background loop closer.
    """

    def __init__(self, robust_kernel: str | None = None, solver: str = 'isam2', *,
                 in_process: bool = True, process_niceness: int = 0) -> None:
        if solver not in SOLVERS:
            msg = f'solver must be one of {SOLVERS}, not {solver!r}'
            raise ValueError(msg)
        if solver == 'batch' and not in_process:
            msg = "the batch solver runs in this process: in_process=False needs 'isam2'"
            raise ValueError(msg)
        self.robust_kernel = robust_kernel
        self.solver = solver
        self.edges: list[Edge] = []  # the active edges, in the order they were added
        self.removed: list[Edge] = []  # edges switched off (switch_off, remove_edge)
        self._initial = gtsam.Values()
        # The child needs POSIX pipes handed down (pass_fds); elsewhere iSAM2 stays here.
        here = in_process or os.name != 'posix'
        self._isam: LocalIsam | IsamProcess = (LocalIsam() if here
                                               else IsamProcess(process_niceness))
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_removals: list[int] = []  # slots of edges switched off, not folded yet
        self._pending_poses: dict[int, np.ndarray] = {}  # new nodes' initial poses, by id
        self._n_nodes = 0
        self._folded = 0  # nodes folded into iSAM2
        self._prior = None
        self._prior_pose: np.ndarray | None = None  # node 0's, while it is still pending
        self._factors: dict[int, gtsam.NonlinearFactor] = {}  # id(edge) -> its factor
        self._isam_slot: dict[int, int] = {}  # id(edge) -> its factor index in iSAM2
        self._pending_edges: list[Edge] = []  # in the pending graph's order (after a prior)
        self._loops: list[Edge] = []  # the active loop edges, in the order they were added
        self._loop_arrays: tuple | None = None  # their (a, b, measurement), made on demand
        self.solve_stats = {'small': 0, 'iterated': 0, 'iterations': 0}  # iSAM2 loop solves

    def close(self) -> None:
        """Let iSAM2's child process go (in_process=False); the graph is unusable after."""
        self._isam.close()

    @property
    def isam_pid(self) -> int | None:
        """Return the iSAM2 child process's id, or None when iSAM2 runs in this process."""
        return getattr(self._isam, 'pid', None)

    def __len__(self) -> int:
        return self._n_nodes

    def add_node(self, node_id: int, pose: np.ndarray) -> None:
        """Add a node with its initial pose; the first node gets the prior that fixes it."""
        if node_id != self._n_nodes:
            msg = f'nodes are added in order: expected {self._n_nodes}, got {node_id}'
            raise ValueError(msg)
        self._pending_poses[node_id] = np.array(pose, dtype=float)
        self._initial.insert(node_id, _pose(pose))
        if node_id == 0:
            prior = _prior_factor(pose)
            self._pending_graph.add(prior)
            self._prior = prior
            self._prior_pose = np.array(pose, dtype=float)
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
        factor = _between(a, b, edge.measurement, edge.covariance, robust)
        self._pending_edges.append(edge)
        self._pending_graph.add(factor)
        self._factors[id(edge)] = factor
        self.edges.append(edge)
        if kind == EDGE_LOOP:
            self._loops.append(edge)
            self._loop_arrays = None
        return edge

    def remove_edge(self, edge: Edge) -> None:
        """Switch an edge off: its factor leaves the graph and, on the next fold, iSAM2."""
        self.update()  # the edge's factor is in iSAM2 then
        self.switch_off(edge)

    def switch_off(self, edge: Edge) -> None:
        """
        Switch a folded edge off: it leaves the graph now, and iSAM2 with the next fold.

        The background loop closer calls it under the Mapper's lock, then takes the removal
        with the pending nodes and edges (take_pending) and solves outside the lock, as
        for a loop; optimize() and update() fold it too.
        """
        slot = self._isam_slot.get(id(edge))
        if slot is None:
            msg = f'edge {edge.a} -> {edge.b} is not in iSAM2 yet: fold it first (update())'
            raise ValueError(msg)
        self.edges.remove(edge)
        if edge.kind == EDGE_LOOP:
            self._loops.remove(edge)
            self._loop_arrays = None
        self.removed.append(edge)
        del self._factors[id(edge)]
        del self._isam_slot[id(edge)]
        self._pending_removals.append(slot)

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
        taken = (_Fold(self._pending_graph, self._pending_poses, tuple(self._pending_edges),
                       self._prior_pose, self.robust_kernel, tuple(self._pending_removals)),
                 self._n_nodes)
        self._prior_pose = None
        self._pending_removals = []
        self._pending_poses = {}
        self._pending_edges = []
        self._pending_graph = gtsam.NonlinearFactorGraph()
        return taken

    def fold(self, taken: tuple, *, relinearize: bool = False) -> None:
        """Fold what take_pending handed over into iSAM2 (a node with its edges)."""
        fold, n_nodes = taken
        turn = n_nodes // RELINEARIZE_SKIP > self._folded // RELINEARIZE_SKIP
        self._folded = max(self._folded, n_nodes)
        if fold.graph.size() or fold.poses or fold.removals:
            slots, _ = self._isam.update(fold, remove=fold.removals,
                                         relinearize=relinearize or turn)
            first = 0 if fold.prior is None else 1  # the prior comes before the edges
            for position, edge in enumerate(fold.edges, start=first):
                self._isam_slot[id(edge)] = slots[position]

    def solve_taken(self, taken: tuple, *, iterations: int = 3) -> np.ndarray:
        """
        Fold what take_pending handed over, solve, and return those nodes' poses (M, 3).

        iSAM2 only (the loop closer's solve outside the Mapper's lock): nodes added since
        take_pending are not in this solve; they stay pending.
        """
        return self._poses_of(self._solve(taken, iterations), taken[1])

    def _solve(self, taken: tuple, iterations: int, read_small: bool = True,
               poses: np.ndarray | None = None) -> np.ndarray | None:
        """
        Fold taken into iSAM2 and solve as far as its new loop edges need (iSAM2 only).

        A small correction (every new loop edge within SMALL_LOOP_RESIDUAL of the current
        estimate) is one plain update, and with read_small False its estimate is left
        unread (None is returned); otherwise (a large loop, or a solve without a new
        loop edge: an edge switched off) relinearise on every update until one relinearises
        no variable, at most `iterations` updates past the fold.

        :param poses: judge small or large against these poses (every node's), not against
            iSAM2's estimate (see optimize).
        """
        if self._small_correction(taken, poses):
            self.fold(taken)
            self.solve_stats['small'] += 1
            if not read_small:
                return None
        else:
            self.fold(taken, relinearize=True)
            self.solve_stats['iterated'] += 1
            for _ in range(iterations):
                self.solve_stats['iterations'] += 1
                if not self._isam.update(relinearize=True)[1]:
                    break
        return self._isam.estimate()

    def _small_correction(self, taken: tuple, known: np.ndarray | None = None) -> bool:
        """
        Return whether taken has loop edges and all agree with the current estimate.

        :param known: every node's pose to judge against instead of iSAM2's estimate.
        """
        poses = taken[0].poses
        loops = [edge for edge in taken[0].edges if edge.kind == EDGE_LOOP]
        if not loops or taken[0].removals:  # an edge switched off moves what it held
            return False
        keys = np.array([e.a for e in loops] + [e.b for e in loops], dtype=np.int64)
        if known is not None:
            current = known[keys]
        else:  # iSAM2's estimate; a node still pending has its initial pose
            pending = np.array([int(k) in poses for k in keys], dtype=bool)
            current = np.zeros((len(keys), 3))
            if (~pending).any():
                current[~pending] = self._isam.estimate_of(keys[~pending])
            for row in np.nonzero(pending)[0].tolist():
                current[row] = poses[int(keys[row])]
        a, b = current[:len(loops)], current[len(loops):]
        measured = np.array([e.measurement for e in loops])
        residual = pose_difference(measured, relative(a, b))
        return bool((residual <= np.array(SMALL_LOOP_RESIDUAL)).all())

    def move_pending(self, poses: dict[int, np.ndarray]) -> None:
        """Set new initial guesses for nodes that are still pending (not in iSAM2 yet)."""
        for node_id, pose in poses.items():
            if node_id in self._pending_poses:
                self._pending_poses[node_id] = np.array(pose, dtype=float)
            self._initial.update(node_id, _pose(pose))

    def optimize(self, *, iterations: int = 3, read_small: bool = True,
                 poses: np.ndarray | None = None) -> np.ndarray | None:
        """
        Solve the graph (after a loop closure) and return every node's pose (N, 3).

        :param read_small: False: a small correction (see _solve) is folded into iSAM2
            and its estimate left unread (reading it is O(N)): None is returned, and
            estimate() reads it later. The batch solver always reads.
        :param poses: every node's pose as the caller holds it, to judge the new loop
            edges small or large against (their measurements were matched from these
            poses); None: against iSAM2's estimate. After solves left unread, the
            estimate has moved by what they moved, which is no disagreement of the loop.
        """
        if self.solver == 'batch':
            estimate = self._batch()
        else:
            estimate = self._solve(self.take_pending(), iterations, read_small, poses)
            if estimate is None:
                return None
        return self._poses_of(estimate, self._n_nodes)

    def estimate(self) -> np.ndarray:
        """Fold what is pending (one plain update) and return every node's pose (N, 3)."""
        self.update()
        return self._poses_of(self._isam.estimate(), self._n_nodes)

    @property
    def pending_nodes(self) -> int:
        """Return how many nodes wait to be folded into iSAM2."""
        return len(self._pending_poses)

    def _batch(self) -> np.ndarray:
        """Levenberg-Marquardt over the whole graph, then restart iSAM2 from its solution."""
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_edges = []
        self._pending_poses = {}
        self._prior_pose = None
        self._pending_removals = []  # the iSAM2 that holds them is replaced below
        graph = gtsam.NonlinearFactorGraph()  # the prior, then every active edge in order
        graph.add(self._prior)
        for edge in self.edges:
            graph.add(self._factors[id(edge)])
        guess = self._initial
        isam = self._isam.isam  # batch solves run in this process (LocalIsam)
        if isam.size():
            guess = isam.calculateEstimate()
            for key in range(guess.size(), self._n_nodes):
                guess.insert(key, self._initial.atPose2(key))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(50)
        estimate = gtsam.LevenbergMarquardtOptimizer(graph, guess, params).optimize()
        self._isam = LocalIsam()
        self._folded = self._n_nodes
        slots = self._isam.isam.update(graph, estimate).getNewFactorsIndices()
        self._isam_slot = {id(edge): int(slots[k + 1]) for k, edge in enumerate(self.edges)}
        return _values_array(estimate)

    @staticmethod
    def _poses_of(estimate: np.ndarray, n_nodes: int) -> np.ndarray:
        """Return the first n_nodes rows of an estimate of keys 0..N-1 (every one folded)."""
        if len(estimate) < n_nodes:
            msg = f'iSAM2 holds {len(estimate)} nodes, {n_nodes} asked for: fold them first'
            raise RuntimeError(msg)
        return estimate[:n_nodes]

    def set_initial(self, node_id: int, pose: np.ndarray) -> None:
        """Record a better initial guess for a node (used by batch solves)."""
        self._initial.update(node_id, _pose(pose))
