"""
slam_py tune's batch runner: one sweep with 1 and 2 local workers, and on a local Ray.

The sweep of test/test_tune.py: 2 parameters x 2 values over 2 small synthetic recordings
with ground truth (the offset revisit of a 10 x 6 m room, 343 scans of 180 beams each),
plus the default run per recording: 8 distinct runs. Each configuration runs the whole
sweep `--repeats` times into fresh folders (nothing reused). Printed per configuration:
the sweep's wall time (median, p95 over repeats), the speed-up over 1 worker, the time a
run spends replaying in its worker (median, p95 over all runs; and its CPU time, which the
machine's other load does not stretch), and the overhead per run:
(wall x workers - the runs' own time) / runs, the time each run slot spends on anything
but replaying (starting workers, importing numba, GTSAM and slam_py, scheduling, passing
jobs and results), the median over the sweeps. Ray's
start (ray.init with 2 CPUs, loopback) and first sweep, which starts Ray's workers, are the
'ray, cold' row (one sample); then Ray stays up (idle while the local configurations run)
with warm workers, as on a cluster that runs sweeps nightly. The local pools start fresh
for every sweep.

Run: flock /work/bench.lock .venv/bin/python bench/tune.py   (on a shared machine)
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import tempfile
import time

from machine import machine_line
import numpy as np
from slam_py.batch import ray_init
from slam_py.sim.scenarios import write_offset_revisits
from slam_py.tune import tune

VARY = {'loop_search_maximum_distance': [1.0, 3.0],
        'loop_match_minimum_response_fine': [0.4, 0.45]}


def sweep(bags, truths, out: Path, workers: int, ray_address: str | None):
    """Run the sweep once; return its wall time and each run's own time (s)."""
    start = time.perf_counter()
    found = tune(bags, VARY, out, ground_truth=truths, workers=workers,
                 ray_address=ray_address, progress=False)
    wall = time.perf_counter() - start
    rows = found['rows']
    assert all(r['status'] == 'ok' and not r['skipped'] for r in rows), rows
    return wall, [(r['elapsed_s'], r['cpu_s']) for r in rows], found['lines']


def main() -> None:
    """Run every configuration and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--repeats', type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix='bench-tune-') as tmp:
        folder = Path(tmp)
        bags, truths = write_offset_revisits(folder)
        sweep(bags, truths, folder / 'warm', 1, None)  # numba's cache filled once
        configs = [('local', 1, None), ('local', 2, None), ('ray local', 2, 'local')]
        results = {(name, workers): ([], []) for name, workers, _ in configs}
        tables = {}
        start = time.perf_counter()
        ray = ray_init('local', 2)
        ray_start = time.perf_counter() - start
        # The first sweep on a fresh Ray starts its workers: with ray.init, the cold row.
        wall, own, _ = sweep(bags, truths, folder / 'cold-ray', 2, 'local')
        cold = (np.array([ray_start + wall]), np.array([own]))
        load = [os.getloadavg()[0]]
        try:
            # Round-robin over the configurations, so a change of the machine's load from
            # other work meets each of them alike.
            for k in range(args.repeats):
                for name, workers, address in configs:
                    wall, own, lines = sweep(bags, truths, folder / f'{name}-{workers}-{k}',
                                             workers, address)
                    results[(name, workers)][0].append(wall)
                    results[(name, workers)][1].append(own)
                    tables[(name, workers)] = lines
                load.append(os.getloadavg()[0])
        finally:
            ray.shutdown()
    # walls per sweep; runs: sweep x run x (wall, CPU) seconds
    results = {k: (np.array(w), np.array(r)) for k, (w, r) in results.items()}
    results[('ray, cold', 2)] = cold  # one sample: ray.init and the first sweep
    n_runs = results[('local', 1)][1].shape[1]
    base = np.median(results[('local', 1)][0])
    print(machine_line(__file__, f'  repeats {args.repeats}'))
    print(f'# sweep: 2 x 2 values over 2 recordings + 2 default runs = {n_runs} runs; '
          f'Ray start (2 CPUs, loopback) {ray_start:.1f} s, not in the walls; 1-minute '
          f'load average {min(load):.1f} to {max(load):.1f}')
    print('| backend    | workers | wall median s | wall p95 s | speed-up | run median s '
          '| run p95 s | run CPU median s | overhead/run s |')
    print('|------------|---------|---------------|------------|----------|--------------'
          '|-----------|------------------|----------------|')
    for (name, workers), (walls, runs) in results.items():
        seconds, cpu = runs[..., 0], runs[..., 1]
        # per sweep: the run slots' time not spent in a run, per run; the median over sweeps
        overhead = np.median((walls * workers - seconds.sum(axis=1)) / n_runs)
        print(f'| {name:10s} | {workers:7d} | {np.median(walls):13.2f} | '
              f'{np.percentile(walls, 95):10.2f} | {base / np.median(walls):7.2f}x | '
              f'{np.median(seconds):12.2f} | {np.percentile(seconds, 95):9.2f} | '
              f'{np.median(cpu):16.2f} | {overhead:14.2f} |')
    timing = ('scan_ms_median', 'scan_ms_p95', 'wall_s')
    same = len({repr([{k: v for k, v in line.items() if k not in timing} for line in lines])
                for lines in tables.values()}) == 1
    print(f'# the same table from every configuration (timings aside): {same}')


if __name__ == '__main__':
    main()
