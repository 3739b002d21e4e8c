"""
Loop-closure quality: accepted loop edges, false ones, revisits left open, ATE.

Every run has ground truth:
- the corrected Radish logs in ../shared/datasets/ple_carmen_corrected/ (their poses are a
  particle filter's corrected trajectory, a few cm from the truth), driven with odometry made
  from those poses by a seeded error model (ODOMETRY_NOISE: scale error, heading bias per
  metre, translation noise proportional to the step, rotation noise growing with the step's
  length and turn); rows for logs that are absent are listed as skipped;
- the synthetic aliasing worlds of slam_py.sim.scenarios (identical rooms off a corridor, a
  corridor with periodic doors, a featureless corridor three laser ranges long, a warehouse
  of identical shelf rows) and the ring-corridor loop, all with strong odometry drift.

Systems, side by side on the same scans (the scan filter's choice) at slam_toolbox's default
parameters: slam_py (loop verification on, the default), slam_py with Karto's gates only
(loop_verification: false), slam_py without loop closing, slam_py with Karto's response
covariance on its refined matches (scan_refinement_covariance: response), slam_py without
the scan refinement (use_scan_refinement: false), and yag-slam (Karto-style, on
slam_toolbox's own matcher). A loop edge is false when its measurement differs from the true
relative pose of its two nodes by more than 0.3 m or 5 degrees; a revisit is a stretch of
nodes within 1 m of a place passed more than 10 m of path before, open when no loop edge
touches it. Counted in the final graph, after the back-end has switched edges off. A false
edge is also counted as disputed when the scans side with it against the reference
(sim.metrics.edge_disputed): the corrected logs are a particle filter's estimate, and a few
of their poses are off by the width of a false edge.

Run: make bench   (or .venv/bin/python bench/loops.py after pip install -r
bench/requirements.txt); --no-yag skips yag-slam, --only NAME runs the rows whose name
contains NAME, --seed-offset K draws other odometry noise for the corrected logs.
"""

from __future__ import annotations

import argparse
import datetime
import os
from pathlib import Path
import platform
import time

import numpy as np
from slam import DATASETS, run_slam_py, run_yag_slam, synthetic_records
from slam_py.fileio.logs import LaserRecord, read_log
from slam_py.params import SlamParams
from slam_py.sim.metrics import (ate_rmse, edge_disputed, edge_errors, false_edges, revisits,
                                 unclosed)
from slam_py.sim.scenarios import aliasing_runs, building_loop, STRONG_DRIFT
from slam_py.sim.trajectory import drift_odometry, OdometryError

PLE = 'ple_carmen_corrected'
ODOMETRY_NOISE = OdometryError(scale=0.02, heading_bias=0.005, translation_noise=0.05,
                               rotation_noise=0.002, rotation_noise_per_m=0.01,
                               turn_noise=0.05)


def noisy_log(path: Path, seed: int) -> tuple[list[LaserRecord], np.ndarray]:
    """Return a corrected log's scans with odometry made noisy, and the corrected poses."""
    records = [r for r in read_log(path) if r.odom_pose is not None]
    truth = np.array([r.odom_pose for r in records])
    odom = drift_odometry(truth, ODOMETRY_NOISE, np.random.default_rng(seed))
    stamps = np.array([r.stamp for r in records])
    if np.any(np.diff(stamps) <= 0):
        # some logs carry stamps rounded to 6 digits, equal for many scans: restamp them at
        # 1 s apart, so the scan filter's minimum_time_interval does not drop them all
        stamps = np.arange(len(records), dtype=float)
    noisy = [LaserRecord(float(t), r.ranges, r.geometry, r.mount, o)
             for t, r, o in zip(stamps, records, odom)]
    return noisy, truth


def runs(only: str | None, seed_offset: int = 0):
    """Yield (name, records, truth) for every run; print the rows skipped."""
    synthetic = {'ring corridor loop': building_loop(error=STRONG_DRIFT)}
    synthetic.update(aliasing_runs())
    for name, seq in synthetic.items():
        if only is None or only in name:
            records, truth = synthetic_records(seq)
            yield f'synthetic {name}', records, truth
    folder = DATASETS / PLE
    logs = sorted(folder.glob('*-corrected.log')) if folder.is_dir() else []
    if not logs:
        print(f'# skipped: every {PLE} row ({folder} is absent)')
    for seed, path in enumerate(logs):
        name = path.name.replace('-corrected.log', '')
        if only is None or only in name:
            records, truth = noisy_log(path, seed + seed_offset)
            yield f'{name} (corrected, noisy odom)', records, truth


def score(edges, measurements, poses, truth, hits) -> tuple[int, int, int, int, float]:
    """
    Return loop edges, false ones, disputed ones, revisits left open and ATE of one output.

    A false edge is disputed when the scans side with it against the reference
    (metrics.edge_disputed): the corrected logs carry glitches, and the edge may then be
    right where the reference is not.
    """
    errors = edge_errors(edges, measurements, truth)
    false = false_edges(errors)
    disputed = sum(edge_disputed(a, b, m, truth, hits)
                   for (a, b), m, f in zip(edges, measurements, false) if f)
    open_revisits = unclosed(revisits(truth), [b for _, b in edges])
    return (len(edges), int(false.sum()), disputed, open_revisits, ate_rmse(poses, truth))


def main() -> None:
    """Run every system on every run and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--no-yag', action='store_true', help='skip the yag-slam runs')
    parser.add_argument('--only', help='run only the rows whose name contains this')
    parser.add_argument('--seed-offset', type=int, default=0,
                        help="added to each corrected log's odometry-noise seed (its index)")
    args = parser.parse_args()
    print(f'# bench/loops.py  {datetime.date.today()}  {platform.node()}  '
          f'{platform.processor() or platform.machine()}  {os.cpu_count()} cores')
    print('# slam_toolbox default parameters; false edge: > 0.3 m or > 5 deg from the truth; '
          'disputed: false edges the scans side with against the reference; open: revisits '
          'without a loop edge; pruned: loop edges the back-end switched off')
    header = (f"| {'run':44s} | {'system':19s} | nodes | loop edges | false | disputed | "
              'pruned | open revisits | revisits |   ATE m | wall s |')
    print(header)
    print('|' + '|'.join('-' * len(c) for c in header.split('|')[1:-1]) + '|')
    base = SlamParams()
    systems = [('slam_py', base), ('slam_py Karto gates', base.replace(loop_verification=False)),
               ('slam_py no loops', base.replace(do_loop_closing=False)),
               # without the scan refinement: Karto's lattice result
               ('slam_py lattice', base.replace(use_scan_refinement=False))]
    for name, records, truth_all in runs(args.only, args.seed_offset):
        taken = None
        for label, params in systems:
            seconds, taken, mapper, wall = run_slam_py(records, params)
            truth = truth_all[taken]
            loops = mapper.graph.loop_edges()
            hits = [n.scan.hits for n in mapper.nodes]
            row = score([(e.a, e.b) for e in loops], [e.measurement for e in loops],
                        mapper.poses(), truth, hits)
            _print(name, label, len(taken), row, mapper.stats['loop_pruned'], truth, wall)
        if not args.no_yag:
            began = time.perf_counter()
            *_, poses, _, edges = run_yag_slam(records, base, taken)
            row = score([(a, b) for a, b, _ in edges], [m for *_, m in edges], poses,
                        truth_all[taken], hits)
            _print(name, 'yag-slam', len(taken), row, None, truth_all[taken],
                   time.perf_counter() - began)


def _print(name, label, nodes, row, pruned, truth, wall) -> None:
    loops, false, disputed, open_revisits, ate = row
    pruned_text = '-' if pruned is None else str(pruned)
    print(f'| {name:44s} | {label:19s} | {nodes:5d} | {loops:10d} | {false:5d} | '
          f'{disputed:8d} | {pruned_text:>6s} | {open_revisits:13d} | '
          f'{len(revisits(truth)):8d} | {ate:7.3f} | {wall:6.1f} |', flush=True)


if __name__ == '__main__':
    main()
