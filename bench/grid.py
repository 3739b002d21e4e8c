"""
Occupancy-grid rebuild: slam_py against Karto's OccupancyGrid (slam_toolbox's map builder).

A full rebuild from corrected poses is what follows a loop closure. Both build the grid of
the same 2000 scans of 1081 beams (270 deg, 30 m lidar, 20 m max_laser_range) at 0.05 m in
a 40 m ring building; printed: build time median and p95 over repeated runs, and the
occupied and free cell counts as a check that both built the same map.

Run: make bench   (or .venv/bin/python bench/grid.py after pip install -r
bench/requirements.txt)
"""

from __future__ import annotations

import argparse
import time

from machine import machine_line
import numpy as np
from slam_py.core.grid import OccupancyGrid
from slam_py.core.scan import scan_to_points
from slam_py.sim.lidar import cast, SCAN_270
from slam_py.sim.scenarios import geometry_of
from slam_py.sim.world import loop_building

RESOLUTION = 0.05
MAX_LASER_RANGE = 20.0


def ring_run(n_scans: int):
    """Return poses around a 40 m ring corridor and their simulated ranges."""
    world = loop_building(40.0, 3.0)
    t = np.linspace(0.0, 2 * np.pi, n_scans, endpoint=False)
    square = np.stack([np.cos(t), np.sin(t)], 1)
    square = square / np.abs(square).max(axis=1, keepdims=True)  # onto the ring's square
    xy = 20.0 + 18.5 * square
    poses = np.column_stack([xy, t + np.pi / 2])
    rng = np.random.default_rng(0)
    return poses, np.array([cast(world, p, SCAN_270, rng) for p in poses])


def time_runs(build, repeats: int) -> np.ndarray:
    """Call build() repeats times after one warm-up; return the seconds of each."""
    build()
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        build()
        seconds.append(time.perf_counter() - start)
    return np.array(seconds)


def main() -> None:
    """Build the grid with both and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--scans', type=int, default=2000)
    parser.add_argument('--repeats', type=int, default=5)
    args = parser.parse_args()
    poses, ranges = ring_run(args.scans)
    geometry = geometry_of(SCAN_270)
    scans = [scan_to_points(r, geometry, max_laser_range=MAX_LASER_RANGE) for r in ranges]

    grid = OccupancyGrid(RESOLUTION)
    ours = time_runs(lambda: grid.rebuild(poses, scans), args.repeats)
    ours_map = grid.to_map().data

    import karto_scanmatcher as karto
    laser = karto.LaserScanConfig(SCAN_270.angle_min, SCAN_270.angle_max,
                                  SCAN_270.angle_increment, SCAN_270.range_min,
                                  SCAN_270.range_max, MAX_LASER_RANGE, 'laser')
    finite = np.where(np.isfinite(ranges), ranges, SCAN_270.range_max + 1.0)
    karto_scans = [karto.LocalizedRangeScan(laser, r.tolist(), karto.Pose2(*p), karto.Pose2(*p),
                                            i, float(i)) for i, (p, r) in
                   enumerate(zip(poses, finite))]
    holder = {}

    def karto_build():
        holder['grid'] = karto.create_occupancy_grid(karto_scans, RESOLUTION, MAX_LASER_RANGE)

    theirs = time_runs(karto_build, args.repeats)
    # karto-scanmatcher renders the grid as an image: 0 occupied, 255 free, 200 unknown.
    image = np.array(holder['grid'].image)

    print(machine_line(__file__))
    print(f'# rebuild of {len(scans)} scans x {SCAN_270.n_beams} beams at {RESOLUTION} m, '
          f'{args.repeats} runs')
    print('| builder                 | median s | p95 s  | occupied | free     |')
    print('|-------------------------|----------|--------|----------|----------|')
    print(f'| slam_py OccupancyGrid   | {np.median(ours):8.3f} | {np.percentile(ours, 95):6.3f} '
          f'| {(ours_map == 100).sum():8d} | {(ours_map == 0).sum():8d} |')
    counts = f'{(image == 0).sum():8d} | {(image == 255).sum():8d}'
    print(f'| Karto OccupancyGrid     | {np.median(theirs):8.3f} | '
          f'{np.percentile(theirs, 95):6.3f} | {counts} |')


if __name__ == '__main__':
    main()
