"""
The pose-graph file: a saved map as one typed record, and its .npz format.

PoseGraphFile is the record the Mapper gives (Mapper.pose_graph_file) and rebuilds itself
from (Mapper.from_pose_graph); this module is the only one that knows the file's keys.
The file (format slam_py.posegraph.v1) is an .npz of plain arrays, written atomically and
read with allow_pickle=False, so nothing is ever unpickled:

- format: the string 'slam_py.posegraph.v1'; params: the SlamParams it was mapped with (JSON)
- stamps (N,) s; poses (N, 3) corrected map-frame poses; odom_poses (N, 3)
- origins (N, 2): each scan's origin (the laser) in the base frame
- hits, free_ends (K, 2): every node's points in its base frame, node i's rows being
  hit_offsets[i]:hit_offsets[i + 1] (free_offsets for free_ends)
- edge_nodes (E, 2) node ids a, b; edge_kinds (E,) 'sequential', 'link' or 'loop';
  edge_measurements (E, 3) b seen from a; edge_covariances (E, 3, 3) in a's frame

A file is validated entirely before anything uses it: a bad one raises GraphFileError.
Besides shapes and finite numbers that means edge kinds that slam_py writes, and, for a
file read (from_arrays), poses and edges within MAX_POSITION of the origin (GTSAM cannot
solve poses of 1e12 m; UTM coordinates reach 1e7), scan points within MAX_REACH of
their base, and covariances that are symmetric and positive semi-definite, not zero (as the
graph takes them: graph._noise adds 1e-9 to the diagonal; GTSAM refuses the others only
when it solves).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import io
import json
import os
from pathlib import Path
import zipfile
import zlib

import numpy as np

from slam_py.errors import InputError
from slam_py.fileio.outputs import write_atomic

GRAPH_FORMAT = 'slam_py.posegraph.v1'
EDGE_KINDS = ('sequential', 'link', 'loop')  # graph.EDGE_SEQUENTIAL, EDGE_LINK, EDGE_LOOP
MAX_POSITION = 1e8  # m: poses further from the origin than this are not a map's
MAX_REACH = 1e4  # m: scan points further than this from their base are not a laser's
_KEYS = ('format', 'params', 'stamps', 'poses', 'odom_poses', 'origins', 'hit_offsets', 'hits',
         'free_offsets', 'free_ends', 'edge_nodes', 'edge_kinds', 'edge_measurements',
         'edge_covariances')


class GraphFileError(InputError):
    """A pose-graph file that is not one slam_py wrote, or is damaged."""


def _shape_ok(array: np.ndarray, shape: tuple) -> bool:
    """Return whether array has shape (None matches any length) and finite numbers."""
    return (array.ndim == len(shape)
            and all(want is None or got == want for got, want in zip(array.shape, shape))
            and np.issubdtype(array.dtype, np.number) and bool(np.all(np.isfinite(array))))


def _semi_definite(covariances: np.ndarray) -> bool:
    """
    Return whether every (3, 3) matrix is symmetric (to rounding), semi-definite and not 0.

    Karto's positional covariance is singular where the responses near the best lie on a
    line; the graph adds 1e-9 to the diagonal (graph._noise), so such a matrix is valid.
    """
    symmetric = 0.5 * (covariances + covariances.transpose(0, 2, 1))
    scale = np.abs(covariances).max(axis=(1, 2))
    if np.any(scale <= 0.0):
        return False
    if np.any(np.abs(covariances - symmetric).max(axis=(1, 2)) > 1e-6 * scale):
        return False
    # positive definite as the graph makes it (graph._noise): GTSAM takes nothing less
    return bool(np.all(np.linalg.eigvalsh(symmetric + 1e-9 * np.eye(3)).min(axis=1) > 0.0))


def _split(points: np.ndarray, offsets: np.ndarray, n: int, name: str) -> tuple:
    """Cut the stacked points into n per-node arrays at offsets, refusing bad offsets."""
    if (offsets.shape != (n + 1,) or not np.issubdtype(offsets.dtype, np.integer)
            or offsets[0] != 0 or offsets[-1] != len(points) or np.any(np.diff(offsets) < 0)):
        msg = f'{name}_offsets do not cut {len(points)} rows into {n} nodes'
        raise GraphFileError(msg)
    return tuple(points[offsets[i]:offsets[i + 1]] for i in range(n))


def _stack(parts) -> tuple[np.ndarray, np.ndarray]:
    """Return the per-node arrays stacked, with their offsets."""
    offsets = np.cumsum([0] + [len(p) for p in parts]).astype(np.int64)
    return (np.vstack(parts) if parts else np.zeros((0, 2))), offsets


@dataclass(frozen=True, eq=False)
class PoseGraphFile:
    """
    A saved pose graph: per node its stamp, poses and scan points; the edges; the params.

    Every field is checked on construction (GraphFileError), whoever builds the record.
    """

    stamps: np.ndarray  # (N,) s
    poses: np.ndarray  # (N, 3) corrected, map frame
    odom_poses: np.ndarray  # (N, 3) odometry at each node
    origins: np.ndarray  # (N, 2) scan origins (the laser) in the base frame
    hits: tuple[np.ndarray, ...]  # N arrays (K_i, 2): each node's hits, base frame
    free_ends: tuple[np.ndarray, ...]  # N arrays (M_i, 2): ends of free rays, base frame
    edge_nodes: np.ndarray  # (E, 2) node ids a, b
    edge_kinds: tuple[str, ...]  # (E,) 'sequential', 'link' or 'loop'
    edge_measurements: np.ndarray  # (E, 3) pose of b seen from a
    edge_covariances: np.ndarray  # (E, 3, 3) in a's frame
    params: dict = field(default_factory=dict)  # the SlamParams it was mapped with

    def __post_init__(self) -> None:
        try:  # params as the file holds them: JSON values (tuples become lists)
            object.__setattr__(self, 'params', json.loads(json.dumps(self.params, default=list)))
        except (TypeError, ValueError) as err:
            msg = f'params cannot be written as JSON: {err}'
            raise GraphFileError(msg) from err
        problem = self._problem()
        if problem is not None:
            raise GraphFileError(problem)

    def __len__(self) -> int:
        return len(self.stamps)

    def _implausible(self) -> str | None:
        """Return what no map slam_py saves holds (a damaged or forged file), or None."""
        for name, array, limit in (('poses', self.poses, MAX_POSITION),
                                   ('edge_measurements', self.edge_measurements, MAX_POSITION),
                                   ('origins', self.origins, MAX_REACH)):
            if len(array) and np.abs(array[:, :2]).max() > limit:
                return f'{name} reach {np.abs(array[:, :2]).max():.3g} m (at most {limit:g})'
        if any(len(p) and np.abs(p).max() > MAX_REACH for p in self.hits + self.free_ends):
            return f'scan points further than {MAX_REACH:g} m from their base'
        if len(self.edge_covariances) and not _semi_definite(self.edge_covariances):
            return 'edge_covariances that are not symmetric positive semi-definite and non-zero'
        return None

    def _problem(self) -> str | None:
        """Return what is wrong with the record, or None."""
        n, e = len(self.stamps), len(self.edge_nodes)
        arrays = {'stamps': (self.stamps, (n,)), 'poses': (self.poses, (n, 3)),
                  'odom_poses': (self.odom_poses, (n, 3)), 'origins': (self.origins, (n, 2)),
                  'edge_nodes': (self.edge_nodes, (e, 2)),
                  'edge_measurements': (self.edge_measurements, (e, 3)),
                  'edge_covariances': (self.edge_covariances, (e, 3, 3))}
        for name, (array, shape) in arrays.items():
            if not isinstance(array, np.ndarray) or not _shape_ok(array, shape):
                return f'{name} is not {shape} of finite numbers'
        if len(self.hits) != n or len(self.free_ends) != n:
            return f'{len(self.hits)} hit and {len(self.free_ends)} free-end sets for {n} nodes'
        if not all(_shape_ok(h, (None, 2)) and len(h) for h in self.hits):
            return 'a node has no hits, or hits that are not (K, 2) finite numbers'
        if not all(_shape_ok(f, (None, 2)) for f in self.free_ends):
            return 'free ends that are not (K, 2) finite numbers'
        if not np.issubdtype(self.edge_nodes.dtype, np.integer) or (
                e and (self.edge_nodes.min() < 0 or self.edge_nodes.max() >= n)):
            return f'edge_nodes name nodes outside 0..{n - 1}'
        if len(self.edge_kinds) != e or not all(isinstance(k, str) for k in self.edge_kinds):
            return f'{len(self.edge_kinds)} edge kinds for {e} edges'
        unknown = sorted(set(self.edge_kinds) - set(EDGE_KINDS))
        if unknown:
            return f'edge kinds {unknown[:3]} (known: {", ".join(EDGE_KINDS)})'
        if not isinstance(self.params, dict):
            return 'params is not a mapping'
        return None

    # -- the file ----------------------------------------------------------------------------

    def arrays(self) -> dict[str, np.ndarray]:
        """Return the record as the file's plain arrays."""
        hits, hit_offsets = _stack(self.hits)
        free_ends, free_offsets = _stack(self.free_ends)
        return {
            'format': np.array(GRAPH_FORMAT),
            'params': np.array(json.dumps(self.params, default=list)),
            'stamps': self.stamps, 'poses': self.poses, 'odom_poses': self.odom_poses,
            'origins': self.origins, 'hit_offsets': hit_offsets, 'hits': hits,
            'free_offsets': free_offsets, 'free_ends': free_ends,
            'edge_nodes': self.edge_nodes.astype(np.int64),
            'edge_kinds': np.array(self.edge_kinds, dtype='U16').reshape(-1),
            'edge_measurements': self.edge_measurements,
            'edge_covariances': self.edge_covariances,
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> PoseGraphFile:
        """Return the record of a file's arrays, refusing anything that is not a valid one."""
        if str(arrays.get('format', '')) != GRAPH_FORMAT:
            msg = f'not a {GRAPH_FORMAT} file'
            raise GraphFileError(msg)
        missing = [k for k in _KEYS if k not in arrays]
        if missing:
            msg = f'{GRAPH_FORMAT} file without {", ".join(missing)}'
            raise GraphFileError(msg)
        try:
            params = json.loads(str(arrays['params']))
        except ValueError as err:
            msg = f'params are not JSON: {err}'
            raise GraphFileError(msg) from err
        n = len(arrays['stamps'])
        record = cls(
            arrays['stamps'], arrays['poses'], arrays['odom_poses'], arrays['origins'],
            _split(arrays['hits'], arrays['hit_offsets'], n, 'hit'),
            _split(arrays['free_ends'], arrays['free_offsets'], n, 'free'),
            arrays['edge_nodes'], tuple(str(k) for k in arrays['edge_kinds']),
            arrays['edge_measurements'], arrays['edge_covariances'], params)
        problem = record._implausible()
        if problem is not None:
            raise GraphFileError(problem)
        return record

    def write(self, path: str | os.PathLike[str]) -> Path:
        """Write the record as an .npz of plain arrays, atomically; return the path."""
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **self.arrays())
        return write_atomic(path, buffer.getvalue())

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> PoseGraphFile:
        """Load a pose-graph file, refusing anything that is not a valid one."""
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, EOFError, zlib.error, zipfile.BadZipFile) as err:
            msg = f'{path}: not a readable pose-graph file: {err}'
            raise GraphFileError(msg) from err
        try:
            return cls.from_arrays(arrays)
        except GraphFileError as err:
            msg = f'{path}: {err}'
            raise GraphFileError(msg) from err


def read_pose_graph(path: str | os.PathLike[str]) -> PoseGraphFile:
    """Load a pose-graph file (PoseGraphFile.read)."""
    return PoseGraphFile.read(path)


def write_pose_graph(path: str | os.PathLike[str], record: PoseGraphFile) -> Path:
    """Write a pose-graph record (PoseGraphFile.write); return the path."""
    return record.write(path)
