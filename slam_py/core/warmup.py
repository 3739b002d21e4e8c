"""
Load the numba kernels before the first scan.

numba loads each compiled kernel from its cache on the kernel's first call: 0.05 to 0.5 s a
kernel, about a second in all, and minutes where it compiles them (the first start after an
install or an update). warm_up_kernels maps a short drive through a synthetic room with a
throwaway Mapper, runs its loop matchers once by branch and bound and builds its map whole
and scan by scan, so every kernel of the scan path, the loop closer and the map builder is
loaded (test_warmup checks that none is left). The node
calls it when it is configured, so its first scans do not wait for numba; the benchmarks
call it before they time anything.
"""

from __future__ import annotations

import math
import time

import numpy as np

from slam_py.core.grid import MapBuilder, OccupancyGrid
from slam_py.core.mapper import Mapper
from slam_py.core.scan import ScanGeometry

ROOM = (8.0, 6.0)  # m, the room's width (x) and depth (y); its corner is the origin
PILLAR = (5.0, 4.0, 0.3)  # m: a square pillar's centre and half side, so the scans differ
BEAMS = 360
GEOMETRY = ScanGeometry(angle_min=-math.pi, angle_increment=2.0 * math.pi / BEAMS,
                        range_min=0.1, range_max=20.0)
DRIVE = [(1.5 + 0.3 * k, 2.0 + 0.05 * k, 0.04 * k) for k in range(14)]  # x, y, heading


def room_ranges(pose) -> np.ndarray:
    """Return float32 ranges of a 360-beam scan at pose (x, y, heading) in the room."""
    x, y, heading = pose
    angles = heading + GEOMETRY.beam_angles(BEAMS)
    dx, dy = np.cos(angles), np.sin(angles)
    with np.errstate(divide='ignore', invalid='ignore'):
        to_x = np.where(dx > 0, (ROOM[0] - x) / dx, -x / dx)
        to_y = np.where(dy > 0, (ROOM[1] - y) / dy, -y / dy)
        ranges = np.minimum(np.where(dx != 0, to_x, np.inf), np.where(dy != 0, to_y, np.inf))
        cx, cy, half = PILLAR  # the pillar's four faces, each a slab test
        low_x, high_x = (cx - half - x) / dx, (cx + half - x) / dx
        low_y, high_y = (cy - half - y) / dy, (cy + half - y) / dy
        enter = np.maximum(np.minimum(low_x, high_x), np.minimum(low_y, high_y))
        leave = np.minimum(np.maximum(low_x, high_x), np.maximum(low_y, high_y))
    hit = np.isfinite(enter) & (enter > 0) & (enter <= leave)
    return np.where(hit, np.minimum(ranges, enter), ranges).astype(np.float32)


def warm_up_kernels(params) -> float:
    """Run every kernel once on a synthetic room (see the module docstring); return seconds."""
    began = time.perf_counter()
    mapper = Mapper(params)
    for k, pose in enumerate(DRIVE):
        mapper.process_ranges(room_ranges(pose), GEOMETRY, np.array(pose), 0.5 * k)
    if len(mapper.nodes) >= 2:
        node = mapper.nodes[-1]
        reference = mapper._reference([n.node_id for n in mapper.nodes[:-1]], node.pose[:2])
        threshold = min(params.max_laser_range, GEOMETRY.range_max)
        for matcher in (mapper._matcher('loop', threshold), mapper._wide_matcher(threshold)):
            matcher.match(node.scan.hits, node.pose, reference, penalize=False, refine=False,
                          branch_and_bound=True, distinct=(0.5, 0.2))
    mapper.occupancy_map()  # a whole rebuild, in parallel
    generation, poses, scans = mapper.map_snapshot()  # the node's map thread: one scan's
    builder = MapBuilder(OccupancyGrid.from_params(params))  # rebuild, then scans added
    builder.update(generation, poses[:1], scans[:1])
    builder.update(generation, poses, scans)
    mapper.close()
    return time.perf_counter() - began
