"""
Cost as the map grows: a random walk through a synthetic town, 10,000+ nodes.

The run (slam_py.sim.scenarios.street_walk: a 6 x 6 street grid of blocks with varied
facades and poles, 541-beam 270-degree scans, drifting odometry, poses 0.5 m apart so nearly
every scan becomes a node, revisits everywhere) is generated in memory and mapped at
slam_toolbox's default parameters. Per quarter of the run the table gives the median, p95
and max milliseconds per accepted scan and per stage:

- matching: the sequential match against the running chain;
- near chains: matching and linking near chains of older passes (Karto's LinkNearChains);
- loop search: candidate chains and their loop matches, without the solves;
- optimisation: the iSAM2 update of every node plus the solves (and pruning) of its loops;
- map: building the occupancy grid, as the node does every map_update_interval of data
  time (off the scan path there, on a thread of its own; timed here apart from the scan);

then nodes, loop edges at the quarter's end, ATE over the whole run and peak RSS.

Run: .venv/bin/python bench/scale.py [--nodes N] [--seed S]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import resource
import time

import numpy as np
from slam_py.core.mapper import Mapper
from slam_py.graph import EDGE_LOOP
from slam_py.params import SlamParams
from slam_py.sim.metrics import ate_rmse
from slam_py.sim.scenarios import geometry_of, street_walk

STAGES = ('scan', 'matching', 'near chains', 'loop search', 'optimisation', 'map')


def peak_rss_mb() -> float:
    """Return this process's peak resident set size in MB (Linux reports kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def map_the_run(seq, params: SlamParams):
    """Map a simulated run; return the mapper, indices taken, per-stage seconds, map times."""
    mapper = Mapper(params)
    geometry = geometry_of(seq.model)
    taken, loops_at, map_seconds, map_at = [], [], [], []
    next_map = seq.stamps[0] + params.map_update_interval
    for i, (stamp, odom, ranges) in enumerate(zip(seq.stamps, seq.odom_poses, seq.ranges)):
        if mapper.process_ranges(ranges, geometry, odom, stamp).accepted:
            taken.append(i)
            loops_at.append(mapper.stats['loop_closures'])
        if stamp >= next_map and mapper.nodes:
            began = time.perf_counter()
            mapper.occupancy_map()
            map_seconds.append(time.perf_counter() - began)
            map_at.append(len(mapper.nodes))
            next_map = stamp + params.map_update_interval
    t = mapper.timing
    n = len(taken)
    stages = {
        'scan': np.array(t['process'][:n]),
        'matching': np.array(t['matching'][:n]),
        'near chains': np.concatenate([[0.0], t['near_chains']])[:n],
        'loop search': (np.array(t['loop_search'][:n - 1]) -
                        np.array(t['loop_solve'][1:n])) if n > 1 else np.zeros(0),
        'optimisation': np.array(t['graph_update'][:n]) + np.array(t['loop_solve'][:n]),
    }
    return mapper, taken, loops_at, stages, np.array(map_seconds), np.array(map_at)


def _stats(ms: np.ndarray) -> str:
    if len(ms) == 0:
        return '-'
    return f'{np.median(ms):.1f} / {np.percentile(ms, 95):.1f} / {ms.max():.0f}'


def main() -> None:
    """Map the town and print the per-quarter table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--nodes', type=int, default=10500, help='about this many nodes')
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args()
    print(f'# bench/scale.py  {datetime.date.today()}  {platform.node()}  '
          f'{platform.processor() or platform.machine()}  {os.cpu_count()} cores')
    began = time.perf_counter()
    seq = street_walk(args.nodes, seed=args.seed)
    print(f'# street_walk: {len(seq.stamps)} scans of {seq.model.n_beams} beams, '
          f'{len(seq.world.segments)} segments, simulated in '
          f'{time.perf_counter() - began:.0f} s; slam_toolbox default parameters')
    params = SlamParams()
    began = time.perf_counter()
    mapper, taken, loops_at, stages, map_s, map_at = map_the_run(seq, params)
    wall = time.perf_counter() - began
    truth = seq.true_poses[taken]
    ate = ate_rmse(mapper.poses(), truth)
    n = len(taken)
    header = ('| quarter | nodes | ' + ' | '.join(f'{s} ms median / p95 / max' for s in STAGES)
              + ' | loop edges |')
    print(header)
    print('|' + '|'.join('-' * len(c) for c in header.split('|')[1:-1]) + '|')
    bounds = [round(k * n / 4) for k in range(5)]
    for k in range(4):
        lo, hi = bounds[k], bounds[k + 1]
        cells = [_stats(stages[s][lo:hi] * 1e3) for s in STAGES[:-1]]
        in_quarter = (map_at > lo) & (map_at <= hi)
        cells.append(_stats(map_s[in_quarter] * 1e3))
        print(f'| {k + 1} | {hi:5d} | ' + ' | '.join(cells) + f' | {loops_at[hi - 1]} |')
    loop_edges = sum(e.kind == EDGE_LOOP for e in mapper.graph.edges)
    whole = stages['scan'] * 1e3
    print(f'| all | {n:5d} | {_stats(whole)} | ' + ' | '.join(
        _stats(stages[s] * 1e3) for s in STAGES[1:-1]) + f' | {_stats(map_s * 1e3)} | '
        f'{loop_edges} |')
    print(f'# ATE {ate:.3f} m; peak RSS {peak_rss_mb():.0f} MB; mapping wall {wall:.0f} s; '
          f'loop closures {mapper.stats["loop_closures"]}, pruned {mapper.stats["loop_pruned"]}')


if __name__ == '__main__':
    main()
