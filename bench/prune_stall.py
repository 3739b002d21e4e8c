"""
The mapper lock held while the back-end switches off a false loop edge, as the map grows.

A street walk (sim.scenarios.street_walk) is mapped with the node's split (a background
Mapper, its LoopCloser stepped every 8 scans, iSAM2 in a child process) up to --nodes
nodes; then, --edges times, a false loop edge is forced between two nodes 30 apart
(sim.faults.force_false_loop: 1 m and 11 degrees off, weighted like the 30 sequential edges
between them), solved, and switched off by the back-end. Two ways, each on a map of its own:

- inline: the solve outside the lock, then Mapper.prune_loops under it (the offline
  replay's steps, and the node's loop closer's before the re-solve moved out of the lock);
- loop closer: LoopCloser.solve, which switches the edge off under the lock and re-solves
  outside it.

Per way: how many times the lock was taken, the longest hold and the total, over the
forced edges (median and max), and the wall time of each prune. A scan in the node waits
for as long as the lock is held.

Run: .venv/bin/python bench/prune_stall.py [--nodes N] [--edges K]
"""

from __future__ import annotations

import argparse
import threading
import time

from machine import machine_line
import numpy as np
from slam_py.core.loop_closer import LoopCloser
from slam_py.core.mapper import LoopJob, Mapper
from slam_py.params import make_params
from slam_py.sim.faults import force_false_loop
from slam_py.sim.scenarios import geometry_of, street_walk


class TimedLock:
    """A lock that records how long each hold lasted (s)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.holds: list[float] = []
        self._since = 0.0

    def __enter__(self):
        self._lock.acquire()
        self._since = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        self.holds.append(time.perf_counter() - self._since)
        self._lock.release()


def build(seq, params, nodes: int):
    """Map the walk with the node's split up to nodes; return mapper, lock, loop closer."""
    mapper = Mapper(params, background_loops=True, graph_process=True)
    lock = TimedLock()
    closer = LoopCloser(mapper, lock)
    geometry = geometry_of(seq.model)
    for i, (stamp, odom, ranges) in enumerate(zip(seq.stamps, seq.odom_poses, seq.ranges)):
        with lock:
            mapper.process_ranges(ranges, geometry, odom, stamp)
        if i % 8 == 0:
            closer.run_all()
        if len(mapper.nodes) >= nodes:
            break
    closer.run_all()
    return mapper, lock, closer


def prune(way: str, mapper, lock, closer) -> None:
    """Solve the forced edge and let the back-end switch it off, one way or the other."""
    newest = len(mapper.nodes) - 1
    with lock:
        taken = mapper.graph.take_pending()
    if way == 'loop closer':
        closer.solve(LoopJob(newest, mapper.params.loop_search_maximum_distance), taken)
        return
    moved = mapper.prepare_poses(mapper.graph.solve_taken(taken))
    with lock:
        mapper.apply_solved(moved)
        mapper.prune_loops(newest)


def main() -> None:
    """Run both ways and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--nodes', type=int, default=5000)
    parser.add_argument('--edges', type=int, default=3, help='false loop edges forced')
    args = parser.parse_args()
    print(machine_line(__file__))
    seq = street_walk(args.nodes + 100)
    params = make_params({})
    print(f'# street_walk to {args.nodes} nodes, slam_toolbox default parameters; '
          f'{args.edges} false loop edges forced one after the other, each switched off')
    print('| way | nodes | pruned | lock holds per prune | longest hold ms median / max '
          '| held ms per prune median / max | prune wall ms median / max |')
    print('|---|---|---|---|---|---|---|')
    for way in ('inline', 'loop closer'):
        mapper, lock, closer = build(seq, params, args.nodes)
        try:
            counts, longest, total, walls = [], [], [], []
            n = len(mapper.nodes)
            for k in range(args.edges):
                a = (k + 1) * n // (args.edges + 2)
                force_false_loop(mapper, a, a + 30)
                lock.holds.clear()
                began = time.perf_counter()
                prune(way, mapper, lock, closer)
                walls.append(time.perf_counter() - began)
                holds = np.array(lock.holds) * 1e3
                counts.append(len(holds))
                longest.append(holds.max())
                total.append(holds.sum())
            walls_ms = np.array(walls) * 1e3
            print(f'| {way} | {n} | {mapper.stats["loop_pruned"]} | '
                  f'{int(np.median(counts))} | {np.median(longest):.1f} / {max(longest):.1f} | '
                  f'{np.median(total):.1f} / {max(total):.1f} | '
                  f'{np.median(walls_ms):.0f} / {walls_ms.max():.0f} |', flush=True)
        finally:
            mapper.close()


if __name__ == '__main__':
    main()
