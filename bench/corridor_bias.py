"""
Sequential matching along a corridor, each scan against a running chain placed at the truth.

Where bench/loops.py's sequential chains drift, this isolates the matcher: every scan of a
synthetic run is matched, from its true pose and without the motion penalty, against the
10 scans before it placed at their true poses (the running chain as Karto builds it, with
no drift in it), by slam_py's matcher (lattice, and with the sub-cell refinement) and by
Karto's own C++ matcher (karto_scanmatcher, the one yag-slam runs). The error of each match
is split along the robot's heading and across it; a matcher without bias gives a mean of
zero along the heading. Printed per stretch of the corridor: near an end wall (within the
laser's range of it) and in its middle (no end in range).

Run: .venv/bin/python bench/corridor_bias.py  (after pip install -r bench/requirements.txt)
"""

from __future__ import annotations

from collections import Counter
import datetime

import numpy as np
from slam import karto_matcher_config, synthetic_records, yag_scan
from slam_py.core.filter import ScanFilter
from slam_py.core.mapper import facing_reference
from slam_py.core.matcher import CorrelativeScanMatcher, MatcherConfig
from slam_py.core.scan import convert_ranges
from slam_py.core.se2 import relative, transform_points
from slam_py.params import SlamParams
from slam_py.sim.lidar import SCAN_360
from slam_py.sim.scenarios import aliasing_runs

CHAIN = 10
WORLDS = ('featureless 36 m corridor', 'corridor with periodic doors')
LENGTH = 36.0  # both corridors run from x = 0 to x = 36


def _taken(records, params):
    """Return the scans the scan filter takes: (indices, hits in the base frame)."""
    scan_filter = ScanFilter.from_params(params)
    taken, hits = [], []
    for i, r in enumerate(records):
        scan, _ = convert_ranges(r.ranges, r.geometry, r.odom_pose, r.stamp, params,
                                 Counter(), mount=r.mount)
        if scan is None or len(scan.hits) == 0:
            continue
        if scan_filter.check(r.stamp, np.asarray(r.odom_pose, dtype=float)) is not None:
            continue
        taken.append(i)
        hits.append(scan.hits)
    return taken, hits


def _karto(records, taken, truth, params):
    """Return Karto's C++ matches (as yag-slam calls it) of every scan from CHAIN on."""
    from yag_slam.scan_matching import Scan2DMatcherCpp
    matcher = Scan2DMatcherCpp(karto_matcher_config(params))
    scans = [yag_scan(records[i], params, truth[k]) for k, i in enumerate(taken)]
    poses = []
    for n in range(CHAIN, len(scans)):
        best = matcher.match_scan(scans[n], scans[n - CHAIN:n], False, True).best_pose
        poses.append([best.x, best.y, best.euler[-1]])
    return np.array(poses)


def _slam_py(hits, truth, config):
    """Return slam_py's matches of every scan from CHAIN on against its chain at the truth."""
    matcher = CorrelativeScanMatcher(config)
    poses = []
    for n in range(CHAIN, len(hits)):
        chain = [transform_points(truth[i], hits[i]) for i in range(n - CHAIN, n)]
        poses.append(matcher.match(hits[n], truth[n], facing_reference(chain, truth[n][:2]),
                                   penalize=False).pose)
    return np.array(poses)


def main() -> None:
    """Print the bias table."""
    params = SlamParams()
    print(f'# bench/corridor_bias.py  {datetime.date.today()}  chain of {CHAIN} scans at the '
          'truth, no motion penalty; error of each match in the robot frame, m')
    header = (f"| {'world':28s} | {'matcher':22s} | {'stretch':7s} | scans | mean along | "
              'rms along | rms across |')
    print(header)
    print('|' + '|'.join('-' * len(c) for c in header.split('|')[1:-1]) + '|')
    for world in WORLDS:
        records, truth_all = synthetic_records(aliasing_runs()[world])
        taken, hits = _taken(records, params)
        truth = truth_all[taken]
        x = truth[CHAIN:, 0]
        reach = SCAN_360.range_max
        middle = (x > reach) & (x < LENGTH - reach)
        matchers = {
            'slam_py lattice': _slam_py(hits, truth, MatcherConfig.sequential(
                params.replace(use_scan_refinement=False))),
            'slam_py refined': _slam_py(hits, truth, MatcherConfig.sequential(params)),
        }
        try:
            matchers['Karto C++ (yag-slam)'] = _karto(records, taken, truth, params)
        except ImportError:
            print('# skipped: Karto C++ (pip install -r bench/requirements.txt)')
        for label, poses in matchers.items():
            errors = relative(truth[CHAIN:], poses)
            for stretch, mask in (('middle', middle), ('ends', ~middle)):
                e = errors[mask]
                print(f'| {world:28s} | {label:22s} | {stretch:7s} | {len(e):5d} | '
                      f'{e[:, 0].mean():10.3f} | {np.sqrt((e[:, 0] ** 2).mean()):9.3f} | '
                      f'{np.sqrt((e[:, 1] ** 2).mean()):10.3f} |', flush=True)


if __name__ == '__main__':
    main()
