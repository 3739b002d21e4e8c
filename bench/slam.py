"""
Full SLAM: slam_py's Mapper against yag-slam, a Karto-style graph SLAM.

yag-slam runs slam_toolbox's own matcher (karto-scanmatcher); both run on synthetic loops
with ground truth and on real recordings with odometry.

Both get the same scans (the scan filter's choice at slam_toolbox's defaults) and
slam_toolbox's default parameters; slam_py runs a second time without its scan refinement
(system "lattice": use_scan_refinement false, Karto's lattice result). Printed per run:
per-scan time (median, p95), loop closures accepted, trajectory error against ground truth
where there is one, and the wall time against the recording's duration. A second table
compares slam_py's loop search by branch and bound against the exhaustive search, and its
two loop solvers.

Run: make bench   (or .venv/bin/python bench/slam.py after pip install -r
bench/requirements.txt)
"""

from __future__ import annotations

import argparse
from pathlib import Path
import time

from machine import machine_line
import numpy as np
from slam_py.core.mapper import Mapper
from slam_py.core.scan import LaserMount
from slam_py.core.se2 import compose
from slam_py.core.warmup import warm_up_kernels
from slam_py.fileio.logs import LaserRecord, read_log
from slam_py.params import SlamParams
from slam_py.sim.metrics import ate_rmse
from slam_py.sim.scenarios import geometry_of, SEQUENCES

DATASETS = Path(__file__).resolve().parent.parent.parent / 'shared' / 'datasets'
REAL = {
    'mit-csail (CARMEN)': 'mit-csail/mit-csail.clf',
    'Malaga one loop (MRPT)': 'mrpt_malaga/sena_one_loop.laser2d.txt',
    'Duke loop5 (DP-SLAM)': 'dpslam_duke/loop5.log',
}


def synthetic_records(seq) -> tuple[list[LaserRecord], np.ndarray]:
    """Return a simulated run as records, and its ground truth poses."""
    geometry = geometry_of(seq.model)
    records = [LaserRecord(float(t), r, geometry, LaserMount(), o)
               for t, r, o in zip(seq.stamps, seq.ranges, seq.odom_poses)]
    return records, seq.true_poses


def run_slam_py(records, params, **options):
    """Run slam_py's Mapper; return per-scan seconds, indices taken, mapper, wall seconds."""
    mapper = Mapper(params, **options)
    seconds, taken = [], []
    start = time.perf_counter()
    for i, rec in enumerate(records):
        began = time.perf_counter()
        result = mapper.process_ranges(rec.ranges, rec.geometry, rec.odom_pose, rec.stamp,
                                       mount=rec.mount)
        if result.accepted:
            seconds.append(time.perf_counter() - began)
            taken.append(i)
    mapper.settle()  # the last small loop solves' estimate, as the replay reads it
    return np.array(seconds), taken, mapper, time.perf_counter() - start


def karto_matcher_config(params, *, loop: bool = False) -> dict:
    """Return the Scan2DMatcherCpp settings (Karto's C++ matcher, as yag-slam runs it)."""
    config = {'distance_variance_penalty': params.distance_variance,
              'angle_variance_penalty': params.angle_variance,
              'minimum_distance_penalty': params.minimum_distance_penalty,
              'minimum_angle_penalty': params.minimum_angle_penalty,
              'coarse_search_angle_offset': params.coarse_search_angle_offset,
              'coarse_angle_resolution': params.coarse_angle_resolution,
              'fine_search_angle_resolution': params.fine_search_angle_offset,
              'use_response_expansion': params.use_response_expansion,
              'range_threshold': params.max_laser_range}
    if loop:
        return dict(config, search_size=params.loop_search_space_dimension,
                    resolution=params.loop_search_space_resolution,
                    smear_deviation=params.loop_search_space_smear_deviation)
    return dict(config, search_size=params.correlation_search_space_dimension,
                resolution=params.correlation_search_space_resolution,
                smear_deviation=params.correlation_search_space_smear_deviation)


def yag_scan(rec, params, sensor_pose):
    """Return a record's scan as yag-slam's LocalizedRangeScan at sensor_pose (x, y, yaw)."""
    from yag_slam.models import LocalizedRangeScan
    g = rec.geometry
    ranges = np.where(np.isfinite(rec.ranges), rec.ranges, g.range_max + 1.0)
    angle_max = g.angle_min + g.angle_increment * (len(ranges) - 1)
    return LocalizedRangeScan(ranges.tolist(), g.angle_min, angle_max, g.angle_increment,
                              g.range_min, g.range_max,
                              min(params.max_laser_range, g.range_max), *sensor_pose)


def run_yag_slam(records, params, taken):
    """
    Run yag-slam on the scans slam_py took.

    :returns: per-scan seconds, loops closed, poses (N, 3), wall seconds, and the loop
        edges as (from node, to node, measurement) with nodes numbered as taken.
    """
    from yag_slam.graph_slam import GraphSlam
    from yag_slam.scan_matching import Scan2DMatcherCpp

    slam = GraphSlam(Scan2DMatcherCpp(karto_matcher_config(params)),
                     Scan2DMatcherCpp(karto_matcher_config(params, loop=True), loop=True),
                     scan_buffer_len=params.scan_buffer_size,
                     loop_search_dist=params.loop_search_maximum_distance,
                     loop_search_min_chain_size=params.loop_match_minimum_chain_size,
                     min_response_coarse=params.loop_match_minimum_response_coarse,
                     min_response_fine=params.loop_match_minimum_response_fine)
    seconds, loops, scans, edges = [], 0, [], []
    start = time.perf_counter()
    for i in taken:
        rec = records[i]
        sensor = compose(rec.odom_pose, np.array([rec.mount.x, rec.mount.y, rec.mount.yaw]))
        scan = yag_scan(rec, params, sensor)
        began = time.perf_counter()
        _, closed = slam.process_scan(scan)
        seconds.append(time.perf_counter() - began)
        loops += bool(closed)
        scans.append(scan)
        if closed:  # the loop edge is the last one linked (GraphSlam.try_to_close_loop)
            edge = slam.graph.edges[-1]
            mean = edge.info.mean  # target seen from source
            edges.append((edge.source.obj.num, edge.target.obj.num,
                          (mean.x, mean.y, mean.euler[-1])))
    wall = time.perf_counter() - start
    poses = np.array([[s.corrected_pose.x, s.corrected_pose.y, s.corrected_pose.euler[-1]]
                      for s in scans])
    return np.array(seconds[1:]), loops, poses, wall, edges


def _row(name, label, seconds, n, loops, ate, wall, duration):
    rtf = f'{duration / wall:6.1f}x' if duration else '    - '
    ate_text = f'{ate:7.3f}' if ate is not None else '      -'
    return (f'| {name:34s} | {label:9s} | {n:5d} | {np.median(seconds) * 1e3:9.2f} | '
            f'{np.percentile(seconds, 95) * 1e3:7.2f} | {loops:5d} | {ate_text} | {rtf} |')


def main() -> None:
    """Run every sequence with both systems and print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--no-yag', action='store_true', help='skip the yag-slam runs')
    parser.add_argument('--datasets', type=Path, default=DATASETS,
                        help='folder of the real recordings (default: ../shared/datasets)')
    args = parser.parse_args()
    params = SlamParams()
    runs = []
    for name, make in SEQUENCES.items():
        records, truth = synthetic_records(make(0))
        runs.append((f'synthetic {name}', records, truth))
    skipped = []
    for name, rel in REAL.items():
        if (args.datasets / rel).exists():
            runs.append((name, list(read_log(args.datasets / rel)), None))
        else:
            skipped.append(f'# SKIPPED row {name!r}: {args.datasets / rel} not found '
                           '(pass --datasets DIR)')
    print(machine_line(__file__))
    print('# slam_toolbox default parameters; both systems get the scans the filter takes; '
          'per-scan time of accepted scans; speed = recording duration / wall time')
    print('\n'.join(skipped) if skipped else '# every real-recording row is present')
    print(f'# kernels warmed up first ({warm_up_kernels(params):.2f} s: numba loads each kernel '
          'once per process, so the first scans and search of a run would time that instead)')
    header = (f"| {'run':34s} | {'system':9s} | {'scans':>5s} | {'median ms':>9s} | "
              f"{'p95 ms':>7s} | {'loops':>5s} | {'ATE m':>7s} | {'speed':>7s} |")
    print(header)
    print('|' + '|'.join('-' * len(c) for c in header.split('|')[1:-1]) + '|')
    search_rows = []
    for name, records, truth in runs:
        duration = 0.0 if 'Duke' in name else (
            records[-1].stamp - records[0].stamp)
        seconds, taken, mapper, wall = run_slam_py(records, params)
        ate = ate_rmse(mapper.poses(), truth[taken]) if truth is not None else None
        print(_row(name, 'slam_py', seconds, len(taken), mapper.stats['loop_closures'], ate,
                   wall, duration))
        # the same without the scan refinement: Karto's lattice result (use_scan_refinement)
        l_seconds, l_taken, lattice, l_wall = run_slam_py(
            records, params.replace(use_scan_refinement=False))
        l_ate = ate_rmse(lattice.poses(), truth[l_taken]) if truth is not None else None
        print(_row(name, 'lattice', l_seconds, len(l_taken), lattice.stats['loop_closures'],
                   l_ate, l_wall, duration))
        if not args.no_yag:
            y_seconds, y_loops, y_poses, y_wall, _ = run_yag_slam(records, params, taken)
            y_ate = ate_rmse(y_poses, truth[taken]) if truth is not None else None
            print(_row(name, 'yag-slam', y_seconds, len(taken), y_loops, y_ate, y_wall,
                       duration))
        brute = run_slam_py(records, params, branch_and_bound=False)[2]
        batch = run_slam_py(records, params, solver='batch')[2]
        search_rows.append((name, mapper, brute, batch, truth, taken))
    print()
    # scored poses: coarse poses a loop search scores, all searches of the run summed; the
    # exhaustive pass scores every lattice pose, branch and bound every node sum at any
    # level of its tree (MatchResult.scored_poses); x = exhaustive / B&B
    print(f"| {'run':34s} | loop searches | B&B median / p95 / max ms "
          '| exhaustive median / p95 / max ms | time x (median) | time x (total) '
          '| B&B scored poses | exhaustive scored poses | poses x '
          '| same verdicts | ATE iSAM2 | ATE batch | loop solve iSAM2 ms | batch ms |')
    print('|' + '-' * 36 + '|---------------|---------------------------'
          '|----------------------------------|-----------------|----------------'
          '|------------------|-------------------------|---------'
          '|---------------|-----------|-----------|---------------------|----------|')
    for name, mapper, brute, batch, truth, taken in search_rows:
        bnb_ms = [r.search_ms for r in mapper.loop_records]
        ex_ms = [r.search_ms for r in brute.loop_records]
        same = [(r.node_id, r.chain, r.accepted) for r in mapper.loop_records] == [
            (r.node_id, r.chain, r.accepted) for r in brute.loop_records]
        ate_i = ate_rmse(mapper.poses(), truth[taken]) if truth is not None else None
        ate_b = ate_rmse(batch.poses(), truth[taken]) if truth is not None else None
        solve_i = _median_ms(mapper.timing['loop_search'], mapper)
        solve_b = _median_ms(batch.timing['loop_search'], batch)
        bnb_poses = sum(r.scored_poses for r in mapper.loop_records)
        ex_poses = sum(r.scored_poses for r in brute.loop_records)
        time_x = _ratio(np.median(ex_ms) if ex_ms else 0.0,
                        np.median(bnb_ms) if bnb_ms else 0.0)
        total_x = _ratio(sum(ex_ms), sum(bnb_ms))
        print(f'| {name:34s} | {len(bnb_ms):13d} | {_spread(bnb_ms):25s} | '
              f'{_spread(ex_ms):32s} | {time_x:15s} | {total_x:14s} | '
              f'{bnb_poses:16d} | {ex_poses:23d} | '
              f'{_ratio(ex_poses, bnb_poses):7s} | {str(same):13s} | {_fmt(ate_i):9s} | '
              f'{_fmt(ate_b):9s} | {solve_i:19s} | {solve_b:8s} |')
    print()
    print(f"| {'run':34s} | slam_py median ms per quarter of the run | nodes |")
    print('|' + '-' * 36 + '|------------------------------------------|-------|')
    for name, mapper, *_ in search_rows:
        print(f'| {name:34s} | {_quarters(mapper):40s} | {len(mapper.nodes):5d} |')


def _quarters(mapper) -> str:
    """Median per-scan ms in each quarter of the run: flat means cost does not grow."""
    t = np.array(mapper.timing['process']) * 1e3
    q = max(len(t) // 4, 1)
    return ' / '.join(f'{np.median(t[k * q:(k + 1) * q]):.2f}' for k in range(4))


def _spread(values) -> str:
    """Median / p95 / max of a list of ms, or '-'."""
    if not values:
        return '-'
    spread = (np.median(values), np.percentile(values, 95), np.max(values))
    return ' / '.join(f'{v:.2f}' for v in spread)


def _ratio(num, den) -> str:
    return f'{num / den:.1f}x' if den else '-'


def _fmt(value) -> str:
    return f'{value:.3f}' if value is not None else '-'


def _median_ms(loop_seconds, mapper) -> str:
    """Median time of the loop-search steps that closed a loop (search plus solve)."""
    closing = [s for s, n in zip(loop_seconds, range(1, len(mapper.nodes)))
               if any(r.node_id == n and r.accepted for r in mapper.loop_records)]
    return f'{np.median(closing) * 1e3:.1f}' if closing else '-'


if __name__ == '__main__':
    main()
