"""
Sequential scan matching: slam_py against karto-scanmatcher, the matcher slam_toolbox runs.

Both match the same synthetic sequences (sim.scenarios.SEQUENCES: drives around a ring
corridor and an office floor, and along a featureless corridor, with drifting odometry) at
slam_toolbox's default parameters, the same scans selected by the same scan
filter, each against its own running chain, with sequential matching only (no loop
closure). slam_py runs twice: with its scan refinement (core/refine.py, the default) and
with the lattice result alone (use_scan_refinement false: Karto's result, though along the
featureless corridor the two average different ties of a flat response). Printed per
sequence and matcher: per-scan time (median, p95; slam_py's runs --repeats times, refined
and lattice in turn, their times pooled, and the refined median over the lattice one with
the lowest and highest repeat's ratio), the trajectory error (RMSE after rigid alignment)
against the ground truth, and the relative error over 1 m of path (RMS translation and
rotation of the estimated motion against the true one).

Run: make bench   (or .venv/bin/python bench/matcher.py after pip install -r
bench/requirements.txt)
"""

from __future__ import annotations

import argparse
from collections import deque
import math
import time

from machine import machine_line
import numpy as np
from slam_py.core.filter import ScanFilter
from slam_py.core.mapper import Mapper
from slam_py.core.se2 import compose, inverse
from slam_py.core.warmup import warm_up_kernels
from slam_py.params import SlamParams
from slam_py.sim.metrics import ate_rmse, relative_error
from slam_py.sim.scenarios import geometry_of, SEQUENCES


def selected_scans(seq, params: SlamParams) -> list[int]:
    """Return the indices the scan filter takes (the same for both matchers)."""
    scan_filter = ScanFilter.from_params(params)
    return [i for i, (stamp, odom) in enumerate(zip(seq.stamps, seq.odom_poses))
            if scan_filter.check(stamp, odom) is None]


def run_slam_py(seq, params: SlamParams, indices: list[int]):
    """Match with slam_py's Mapper; return per-scan seconds and the corrected poses."""
    mapper = Mapper(params)
    geometry = geometry_of(seq.model)
    seconds, poses = [], []
    for i in range(len(seq.stamps)):
        start = time.perf_counter()
        result = mapper.process_ranges(seq.ranges[i], geometry, seq.odom_poses[i],
                                       seq.stamps[i])
        elapsed = time.perf_counter() - start
        if result.accepted:
            seconds.append(elapsed)
            poses.append(result.pose)
    assert len(poses) == len(indices), 'slam_py took different scans than the filter'
    return np.array(seconds[1:]), np.array(poses)


def run_karto(seq, params: SlamParams, indices: list[int]):
    """Match with karto-scanmatcher; return per-scan seconds and the corrected poses."""
    import karto_scanmatcher as karto

    model = seq.model
    threshold = min(params.max_laser_range, model.range_max)
    config = karto.ScanMatcherConfig()
    config.search_size = params.correlation_search_space_dimension
    config.resolution = params.correlation_search_space_resolution
    config.smear_deviation = params.correlation_search_space_smear_deviation
    config.range_threshold = threshold
    # karto-scanmatcher takes Karto's variances: slam_toolbox passes the squared YAML values.
    config.distance_variance_penalty = params.distance_variance
    config.angle_variance_penalty = params.angle_variance
    config.minimum_distance_penalty = params.minimum_distance_penalty
    config.minimum_angle_penalty = params.minimum_angle_penalty
    config.coarse_search_angle_offset = params.coarse_search_angle_offset
    config.coarse_angle_resolution = params.coarse_angle_resolution
    config.fine_search_angle_resolution = params.fine_search_angle_offset
    config.use_response_expansion = params.use_response_expansion
    wrapper = karto.Wrapper(config)
    laser = karto.LaserScanConfig(model.angle_min, model.angle_max, model.angle_increment,
                                  model.range_min, model.range_max, threshold, 'laser')
    chain: deque = deque()
    seconds, poses = [], []
    last_odom = last_pose = None
    for node, i in enumerate(indices):
        ranges = np.where(np.isfinite(seq.ranges[i]), seq.ranges[i], model.range_max + 1.0)
        odom = seq.odom_poses[i]
        predicted = odom if last_pose is None else compose(
            compose(last_pose, inverse(last_odom)), odom)
        start = time.perf_counter()
        scan = karto.LocalizedRangeScan(laser, ranges.tolist(), karto.Pose2(*odom),
                                        karto.Pose2(*predicted), node, float(seq.stamps[i]))
        if chain:
            best = wrapper.match_scan(scan, list(chain), True, True).best_pose
            scan.corrected_pose = best
            pose = np.array([best.x, best.y, best.yaw])
            seconds.append(time.perf_counter() - start)
        else:
            pose = predicted
        # Karto's running chain: at most scan_buffer_size, spanning the buffer distance.
        chain.append(scan)
        while len(chain) > params.scan_buffer_size:
            chain.popleft()
        while len(chain) > 1 and math.dist(
                (chain[0].corrected_pose.x, chain[0].corrected_pose.y), pose[:2]) > \
                params.scan_buffer_maximum_scan_distance:
            chain.popleft()
        last_odom, last_pose = odom, pose
        poses.append(pose)
    return np.array(seconds), np.array(poses)


def main() -> None:
    """Run every sequence with both matchers and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--seeds', type=int, default=1, help='runs per sequence (noise seeds)')
    parser.add_argument('--repeats', type=int, default=3,
                        help="slam_py's runs per sequence, refined and lattice in turn (the "
                             'times pool them; the poses are the same every time)')
    args = parser.parse_args()
    params = SlamParams().replace(do_loop_closing=False)
    warmed = warm_up_kernels(params)  # numba loads each kernel once, on its first call
    print(machine_line(__file__))
    print('# slam_toolbox default parameters; sequential matching only; per-scan time covers '
          f'scan conversion and matching; slam_py run {args.repeats} times, refined and '
          'lattice in turn; x lattice: the refined median per-scan time over the lattice '
          "one, pooled (the lowest and highest repeat's ratio); kernels warmed up first "
          f'({warmed:.1f} s)')
    header = (f"| {'sequence':26s} | {'matcher':18s} | {'scans':>5s} | {'median ms':>9s} | "
              f"{'p95 ms':>7s} | {'x lattice':>20s} | {'ATE m':>7s} | {'1 m err m':>9s} | "
              f"{'1 m err deg':>11s} | {'odom ATE m':>10s} |")
    print(header)
    print('|' + '|'.join('-' * (len(c)) for c in header.split('|')[1:-1]) + '|')
    lattice = params.replace(use_scan_refinement=False)
    for name, make in SEQUENCES.items():
        for seed in range(args.seeds):
            seq = make(seed)
            indices = selected_scans(seq, params)
            truth = seq.true_poses[indices]
            odom_error = ate_rmse(seq.odom_poses[indices], truth)
            times = {'slam_py refined': [], 'slam_py lattice': []}
            poses_of = {}
            for _ in range(max(args.repeats, 1)):
                for label, run_params in (('slam_py refined', params),
                                          ('slam_py lattice', lattice)):
                    seconds, poses = run_slam_py(seq, run_params, indices)
                    if label in poses_of:
                        assert np.array_equal(poses, poses_of[label]), 'a repeat mapped apart'
                    times[label].append(seconds)
                    poses_of[label] = poses
            seconds, poses = run_karto(seq, lattice, indices)
            times['karto-scanmatcher'] = [seconds]
            poses_of['karto-scanmatcher'] = poses
            ratios = [np.median(r) / np.median(q)
                      for r, q in zip(times['slam_py refined'], times['slam_py lattice'])]
            pooled = {label: np.concatenate(t) for label, t in times.items()}
            for label, poses in poses_of.items():
                moved, turned = relative_error(poses, truth)
                against = '-'
                if label == 'slam_py refined':
                    ratio = np.median(pooled[label]) / np.median(pooled['slam_py lattice'])
                    against = f'{ratio:.2f} ({min(ratios):.2f}-{max(ratios):.2f})'
                print(f'| {name:26s} | {label:18s} | {len(indices):5d} | '
                      f'{np.median(pooled[label]) * 1e3:9.2f} | '
                      f'{np.percentile(pooled[label], 95) * 1e3:7.2f} | {against:>20s} '
                      f'| {ate_rmse(poses, truth):7.4f} | {moved:9.4f} | '
                      f'{np.degrees(turned):11.4f} | {odom_error:10.3f} |')


if __name__ == '__main__':
    main()
