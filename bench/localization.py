"""
Localization on a saved map: per-scan time, accuracy in the map frame, and recovery.

A map of the ring-corridor building is made by one drive (slam_py mapping) and serialized;
a second, different drive (the other way round, 0.3 m off the first line, other odometry
noise) is localized on it from map_start_pose, and a third drive is kidnapped (carried 3 m
and turned 90 degrees, unseen by the odometry). Printed per lidar: the per-scan time of
localization (median, p95; conversion, matching and bookkeeping) beside slam_py mapping the
same drive, the ATE in the map frame without any alignment (against the ground truth, so
it includes the saved map's own error, printed beside it: the saved nodes against the truth
in the same frame), and for the kidnapping the data
seconds until the loss is declared and until the robot is found again, and the time of one
whole-map recovery search. No peer: slam_toolbox's localization cannot recover by itself
and runs only as a ROS node.

Run: make bench   (or .venv/bin/python bench/localization.py)
"""

from __future__ import annotations

import time

from machine import machine_line
import numpy as np
from slam_py.core.localizer import EVENT_LOST, EVENT_RECOVERED, Localizer
from slam_py.core.mapper import Mapper
from slam_py.params import SlamParams
from slam_py.sim.lidar import SCAN_270, SCAN_360
from slam_py.sim.scenarios import building_loop, geometry_of, kidnapped_run, second_run

LIDARS = {'360 beams, 12 m': SCAN_360, '1081 beams 270 deg, 30 m': SCAN_270}
PARAMS = SlamParams().replace(mode='localization')


def timed(engine, seq):
    """Run a drive through a Mapper or Localizer; return (indices, results, seconds)."""
    geometry = geometry_of(seq.model)
    out, seconds = [], []
    for i in range(len(seq.stamps)):
        start = time.perf_counter()
        result = engine.process_ranges(seq.ranges[i], geometry, seq.odom_poses[i],
                                       seq.stamps[i])
        elapsed = time.perf_counter() - start
        if result.accepted:
            out.append((i, result))
            seconds.append(elapsed)
    return out, np.array(seconds)


def map_frame_ate(results, truth) -> float:
    """Return the RMSE of the positions against the truth, in the map frame (no alignment)."""
    errors = [np.hypot(*(r.pose[:2] - truth[i][:2])) for i, r in results]
    return float(np.sqrt(np.mean(np.square(errors))))


def main() -> None:
    """Print the tracking table and the kidnapping table."""
    print(machine_line(__file__))
    print('# slam_toolbox default parameters, mode localization; per-scan time of the '
          'processed scans (conversion, matching, bookkeeping)')
    header = (f"| {'lidar':26s} | {'run':22s} | {'scans':>5s} | {'median ms':>9s} | "
              f"{'p95 ms':>7s} | {'ATE map frame m':>15s} | {'map error m':>11s} |")
    rule = '|' + '|'.join('-' * len(c) for c in header.split('|')[1:-1]) + '|'
    kidnap_header = (f"| {'lidar':26s} | {'lost after s':>12s} | {'found after s':>13s} | "
                     f"{'search ms (found)':>17s} | {'search ms (all, median)':>23s} | "
                     f"{'ATE after m':>11s} | {'p95 ms':>7s} |")
    kidnap_rule = '|' + '|'.join('-' * len(c) for c in kidnap_header.split('|')[1:-1]) + '|'
    tracking, kidnapping = [], []
    for name, model in LIDARS.items():
        mapper, map_error = _mapped(building_loop(model))
        record = mapper.pose_graph_file()
        run = second_run(model)
        localizer = Localizer(record, PARAMS, start=run.true_poses[0])
        results, seconds = timed(localizer, run)
        tracking.append(f'| {name:26s} | {"localization":22s} | {len(seconds):5d} | '
                        f'{np.median(seconds) * 1e3:9.2f} | '
                        f'{np.percentile(seconds, 95) * 1e3:7.2f} | '
                        f'{map_frame_ate(results, run.true_poses):15.3f} | {map_error:11.3f} |')
        mapped, map_seconds = timed(Mapper(SlamParams()), run)
        tracking.append(f'| {name:26s} | {"mapping (for scale)":22s} | {len(map_seconds):5d} | '
                        f'{np.median(map_seconds) * 1e3:9.2f} | '
                        f'{np.percentile(map_seconds, 95) * 1e3:7.2f} | {"-":>15s} | '
                        f'{"-":>11s} |')
        run, k = kidnapped_run(model)
        localizer = Localizer(record, PARAMS, start=run.true_poses[0])
        results, seconds = timed(localizer, run)
        events = {e['event']: e for e in reversed(localizer.events)}
        kidnap = run.stamps[k]
        lost = events.get(EVENT_LOST, {}).get('stamp')
        found = events.get(EVENT_RECOVERED, {})
        after = [(i, r) for i, r in results if 'stamp' in found
                 and run.stamps[i] >= found['stamp']]
        searches = np.concatenate([localizer.timing['recovery'],
                                   localizer.timing['recovery_failed']]) * 1e3
        kidnapping.append(
            f'| {name:26s} | '
            + (f'{lost - kidnap:12.1f}' if lost is not None else f'{"never":>12s}') + ' | '
            + (f'{found["stamp"] - kidnap:13.1f} | {found["search_ms"]:17.1f}'
               if found else f'{"never":>13s} | {"-":>17s}')
            + f' | {np.median(searches) if len(searches) else 0.0:23.1f} | '
            + (f'{map_frame_ate(after, run.true_poses):11.3f}' if after else f'{"-":>11s}')
            + f' | {np.percentile(seconds, 95) * 1e3:7.2f} |')
    print(header)
    print(rule)
    print('\n'.join(tracking))
    print()
    print('# kidnapped at (12, 1) heading east, set down at (15, 1) heading north: 3 m, 90 deg; '
          'seconds of data after the kidnapping; search: one whole-map branch and bound')
    print(kidnap_header)
    print(kidnap_rule)
    print('\n'.join(kidnapping))


def _mapped(seq) -> tuple[Mapper, float]:
    """Map a drive; return the mapper and its nodes' error in the map frame (RMSE, m)."""
    mapper = Mapper(SlamParams())
    results, _ = timed(mapper, seq)
    truth = seq.true_poses[[i for i, _ in results]]
    errors = np.hypot(*(mapper.poses()[:, :2] - truth[:, :2]).T)
    return mapper, float(np.sqrt(np.mean(errors ** 2)))


if __name__ == '__main__':
    main()
