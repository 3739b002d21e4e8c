"""
The occupancy grid, with slam_toolbox's (Karto's) semantics.

Each cell counts the beams that passed through it and the beams that ended in it. A cell is
unknown (-1) until it has more than min_pass_through passes; then it is occupied (100) when
hits / passes exceeds occupancy_threshold, else free (0). The grid grows with the map; it
is updated incrementally per accepted scan. After a loop closure only the scans that moved
are traced again: each is taken out at the pose it was traced at and put in at its new one
(the counts are integers, so this is exact); a scan that moved less than half a cell at the
end of its longest beam stays where it was traced. A map of thousands of nodes so costs what
the loop moved, not what the map holds, as Cartographer's submaps keep it (Hess et al. 2016)
without giving up Karto's one grid.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from slam_py.core.kernels import (occupancy_values, trace_rays, trace_rays_parallel,
                                  world_extent, world_rays)
from slam_py.core.scan import ScanPoints

GROW_MARGIN_M = 5.0  # the grid grows by at least this much on a side that needs it
PARALLEL_BYTES = 64 * 1024 * 1024  # a parallel rebuild's per-thread grids stay below this
# A rebuild traces this many scans at a time: their rays in world coordinates and as cells
# take about 50 bytes a ray, 300 MB for 10,000 541-beam scans held at once.
REBUILD_BATCH = 1000
REBUILD_SHARE = 0.5  # when more than this share of the scans moved, rebuild the grid whole


def karto_round(values):
    """Round half up, as Karto's math::Round (numpy rounds half to even)."""
    return np.floor(np.asarray(values) + 0.5).astype(np.int64)


@dataclass(frozen=True)
class GridMap:
    """A finished map: int8 cells (-1/0/100), row 0 at the bottom, and where it lies."""

    data: np.ndarray
    resolution: float
    origin: np.ndarray  # world position of the lower-left corner of cell (0, 0)


class OccupancyGrid:
    """Pass and hit counts over a growing grid; see the module docstring."""

    def __init__(self, resolution: float = 0.05, min_pass_through: int = 2,
                 occupancy_threshold: float = 0.1) -> None:
        self.resolution = resolution
        self.min_pass_through = min_pass_through
        self.occupancy_threshold = occupancy_threshold
        self.clear()

    @classmethod
    def from_params(cls, params) -> OccupancyGrid:
        """Build the grid from SlamParams."""
        return cls(params.resolution, params.min_pass_through, params.occupancy_threshold)

    def clear(self) -> None:
        """Forget every scan."""
        self.origin = np.zeros(2)  # world position of cell (0, 0)'s centre
        self.pass_count = np.zeros((0, 0), dtype=np.int32)
        self.hit_count = np.zeros((0, 0), dtype=np.int32)

    def _rays(self, poses, scans):
        """
        Return per-scan origins and all ray ends in world coordinates, and is_hit.

        The scans' points are joined once and moved by one kernel (kernels.world_rays),
        without the GIL.
        """
        local, scan_origins, starts, hit_counts = _joined(scans)
        origins, ends, is_hit = world_rays(np.asarray(poses, dtype=float).reshape(-1, 3),
                                           scan_origins, local, starts, hit_counts)
        return origins, ends, is_hit, starts

    def _ensure_covers(self, low_xy: np.ndarray, high_xy: np.ndarray) -> None:
        """Grow the grid (keeping its counts) so it covers a world rectangle."""
        res = self.resolution
        height, width = self.pass_count.shape
        if height == 0:
            margin = GROW_MARGIN_M
            self.origin = karto_round((low_xy - margin) / res) * res
            shape = karto_round((high_xy - low_xy + 2 * margin) / res) + 1
            self.pass_count = np.zeros((shape[1], shape[0]), dtype=np.int32)
            self.hit_count = np.zeros_like(self.pass_count)
            return
        low = karto_round((low_xy - self.origin) / res)
        high = karto_round((high_xy - self.origin) / res)
        grow = int(math.ceil(GROW_MARGIN_M / res))
        pad_lo = [grow if low[i] < 0 else 0 for i in range(2)]
        pad_lo = [max(p, -int(low[i])) for i, p in enumerate(pad_lo)]
        pad_hi = [max(grow, int(high[i]) - (width, height)[i] + 1)
                  if high[i] >= (width, height)[i] else 0 for i in range(2)]
        if any(pad_lo) or any(pad_hi):
            pads = ((pad_lo[1], pad_hi[1]), (pad_lo[0], pad_hi[0]))
            self.pass_count = np.pad(self.pass_count, pads)
            self.hit_count = np.pad(self.hit_count, pads)
            self.origin = self.origin - np.array(pad_lo) * res

    def _cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the rows and columns of world points: karto_round, in one temporary."""
        cells = xy - self.origin
        cells /= self.resolution
        cells += 0.5
        np.floor(cells, out=cells)
        cells = cells.astype(np.int64)
        return cells[:, 1], cells[:, 0]

    def _prepared_rays(self, poses, scans):
        """Grow the grid over the scans' rays; return them as cells for trace_rays."""
        origins, ends, is_hit, starts = self._rays(poses, scans)
        self._ensure_covers(*_extent(origins, ends))
        origin_cells = self._cells(origins)
        end_cells = self._cells(ends)
        return (*origin_cells, starts, *end_cells, is_hit)

    def add_scan(self, pose: np.ndarray, scan: ScanPoints, *, step: int = 1) -> None:
        """Add one scan's rays at its pose (the incremental update); step=-1 takes it out."""
        rays = self._prepared_rays([pose], [scan])  # first: it may replace the arrays
        trace_rays(self.pass_count, self.hit_count, *rays, step)

    def rebuild(self, poses, scans, *, threads: int = 2) -> None:
        """
        Clear and add all scans at (corrected) poses, in parallel over scan groups.

        The scans go REBUILD_BATCH at a time, so that only one batch's rays are held (all
        of them at once were the peak of a 10,000-node map's memory); the grid's extent is
        found first, from every batch, and allocated once, as one batch of all the scans
        would make it.
        """
        self.clear()
        if len(scans) == 0:
            return
        poses = np.asarray(poses, dtype=float).reshape(-1, 3)
        batches = [slice(lo, lo + REBUILD_BATCH) for lo in range(0, len(scans), REBUILD_BATCH)]
        extents = []
        for batch in batches:
            local, scan_origins, starts, _ = _joined(scans[batch])
            extents.append(world_extent(poses[batch], scan_origins, local, starts))
            del local  # one batch's points at a time
        self._ensure_covers(np.min([low for low, _ in extents], axis=0),
                            np.max([high for _, high in extents], axis=0))
        height, width = self.pass_count.shape
        # each thread but the first counts into grids of its own: only while they stay small
        chunks = max(1, min(threads, len(scans), PARALLEL_BYTES // max(8 * height * width, 1)))
        spare = np.zeros((2, chunks - 1, height, width), dtype=np.int32)
        for batch in batches:
            rays = self._prepared_rays(poses[batch], scans[batch])
            if self.pass_count.shape != (height, width):  # the spares would be misplaced
                msg = 'the grid grew during a rebuild: world_extent missed some rays'
                raise RuntimeError(msg)
            if chunks == 1:
                trace_rays(self.pass_count, self.hit_count, *rays, 1)
            else:
                trace_rays_parallel(self.pass_count, self.hit_count, spare[0], spare[1], *rays)
            del rays  # one batch's rays at a time
        for k in range(chunks - 1):
            self.pass_count += spare[0, k]
            self.hit_count += spare[1, k]

    def to_map(self) -> GridMap:
        """Return the map as int8 cells (-1 unknown, 0 free, 100 occupied)."""
        data = occupancy_values(self.pass_count, self.hit_count, self.min_pass_through,
                                self.occupancy_threshold)
        corner = self.origin - 0.5 * self.resolution
        return GridMap(data, self.resolution, corner)


def _joined(scans) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return scans' ray ends joined (hits then free ends, scan by scan), base frame."""
    hit_counts = np.array([len(scan.hits) for scan in scans], dtype=np.int64)
    counts = hit_counts + np.array([len(scan.free_ends) for scan in scans], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    pieces = [piece for scan in scans for piece in (scan.hits, scan.free_ends)]
    local = np.concatenate(pieces).astype(float, copy=False).reshape(-1, 2)
    scan_origins = np.array([scan.origin for scan in scans], dtype=float).reshape(-1, 2)
    return np.ascontiguousarray(local), scan_origins, starts, hit_counts


def _extent(origins: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the lower and upper world corner of rays' origins and ends."""
    low, high = origins.min(axis=0), origins.max(axis=0)
    if len(ends):
        low, high = np.minimum(low, ends.min(axis=0)), np.maximum(high, ends.max(axis=0))
    return low, high


class MapBuilder:
    """
    Keep a grid up to date from snapshots of the graph, off the scan-processing path.

    A snapshot is (generation, poses, scans); the generation changes whenever poses move
    (a loop closure). New scans are traced in; after a move, the scans that moved by more
    than half a cell are traced again at their new poses (the module docstring), or the grid
    is rebuilt whole when most of them moved.
    """

    def __init__(self, grid: OccupancyGrid) -> None:
        self.grid = grid
        self._generation: int | None = None
        self._poses = np.zeros((0, 3))  # where each traced scan was traced
        self._reach = np.zeros(0)  # each traced scan's longest ray, m
        self.retraced = 0  # scans traced again after moves (for the benchmarks)
        self.rebuilds = 0

    def update(self, generation: int, poses, scans) -> GridMap:
        """Bring the grid up to the snapshot and return the map."""
        poses = np.asarray(poses, dtype=float).reshape(-1, 3)
        traced = len(self._poses)
        if len(scans) < traced:
            traced = 0  # a different graph (cleared, restored): start again
            self._poses, self._reach = np.zeros((0, 3)), np.zeros(0)
        if generation != self._generation and traced:
            moved = self._moved(poses[:traced])
            if len(moved) > REBUILD_SHARE * traced:
                self.grid.rebuild(poses[:traced], scans[:traced])
                self.rebuilds += 1
            else:
                for i in moved:
                    self.grid.add_scan(self._poses[i], scans[i], step=-1)
                    self.grid.add_scan(poses[i], scans[i])
                self.retraced += len(moved)
            self._poses[:traced] = poses[:traced]
        if traced == 0 and len(scans):
            self.grid.rebuild(poses, scans)
        else:
            for pose, scan in zip(poses[traced:], scans[traced:]):
                self.grid.add_scan(pose, scan)
        reach = [_reach(scan) for scan in scans[len(self._reach):]]
        self._reach = np.concatenate([self._reach, reach])
        self._poses = np.vstack([self._poses, poses[traced:]])
        self._generation = generation
        return self.grid.to_map()

    def _moved(self, poses: np.ndarray) -> np.ndarray:
        """Return the traced scans whose ray ends moved more than half a cell."""
        step = poses - self._poses
        turn = np.abs(np.arctan2(np.sin(step[:, 2]), np.cos(step[:, 2])))
        shift = np.hypot(step[:, 0], step[:, 1]) + turn * self._reach
        return np.nonzero(shift > 0.5 * self.grid.resolution)[0]


def _reach(scan: ScanPoints) -> float:
    """Return the longest ray of a scan from the base frame's origin, m."""
    ends = [p for p in (scan.hits, scan.free_ends) if len(p)]
    if not ends:
        return 0.0
    return float(np.hypot(*np.vstack(ends).T).max())
