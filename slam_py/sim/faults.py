"""Faults forced into a map, for the tests and benchmarks of the back-end."""

from __future__ import annotations

import numpy as np

from slam_py.graph import EDGE_LOOP, EDGE_SEQUENTIAL

# A claim 1 m and about 11 degrees away from where node a sees node b.
FALSE_LOOP_OFFSET = (1.0, 0.5, 0.2)


def force_false_loop(mapper, a: int, b: int) -> np.ndarray:
    """
    Add a false loop edge a -> b to a Mapper's graph and adjacency; return the poses before.

    The edge claims node b FALSE_LOOP_OFFSET from its pose, by a match as weak as the
    sequential edges between a and b together: the graph cannot bend to it, so the
    back-end (Mapper.prune_loops) must find it by its residual and switch it off.
    """
    poses = mapper.poses()
    sequential = np.mean([np.diag(e.covariance) for e in mapper.graph.edges
                          if e.kind == EDGE_SEQUENTIAL], axis=0)
    mapper.graph.add_edge(a, b, poses[a], poses[b] + np.array(FALSE_LOOP_OFFSET),
                          np.diag((b - a) * sequential), EDGE_LOOP)
    mapper.adjacency[a].add(b)
    mapper.adjacency[b].add(a)
    return poses
