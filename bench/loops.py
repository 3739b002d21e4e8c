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
(loop_verification: false), slam_py without loop closing, slam_py without the scan
refinement (use_scan_refinement: false), and yag-slam (Karto-style, on slam_toolbox's own
matcher). A loop edge is false when its measurement differs from the true
relative pose of its two nodes by more than 0.3 m or 5 degrees; a revisit is a stretch of
nodes within 1 m of a place passed more than 10 m of path before, open when no loop edge
touches it. Counted in the final graph, after the back-end has switched edges off. A false
edge is also counted as disputed when the scans side with it against the reference
(sim.metrics.edge_disputed): the corrected logs are a particle filter's estimate, and a few
of their poses are off by the width of a false edge.

Run: make bench   (or .venv/bin/python bench/loops.py after pip install -r
bench/requirements.txt); --no-yag skips yag-slam, --only NAME runs the rows whose name
contains NAME (NAME,NAME2: either), --seed-offset K draws other odometry noise for the
corrected logs, --systems slam_py,noloops,lattice,yag runs only those systems (karto:
Karto's gates).

--seeds N runs every row N times: the corrected logs with N odometry-noise draws (seed
offsets K to K+N-1), the synthetic worlds simulated with seeds K to K+N-1 (odometry and
range noise; seed 0 is the one-seed table's run). It prints each run's row as it goes, then
per row and system the mean and the worst over seeds of loop edges, false edges and ATE and
the revisits left open over all seeds, the number of seeds on which one system was worse
than another (refined against lattice in ATE, loop edges and revisits left open; slam_py
against yag-slam and against no loops in ATE), slam_py's ATE minus each other system's
with its 95% interval over the seeds (sim.metrics.paired_difference), the refined runs'
loop edges and open revisits minus the lattice's (the same way), and slam_py's false
edges by seed as record indices (comparable across seeds, unlike node numbers).
"""

from __future__ import annotations

import argparse
from pathlib import Path
import time

from machine import machine_line
import numpy as np
from slam import DATASETS, run_slam_py, run_yag_slam, synthetic_records
from slam_py.fileio.logs import LaserRecord, read_log
from slam_py.params import SlamParams
from slam_py.sim.metrics import (ate_rmse, edge_disputed, edge_errors, false_edges,
                                 paired_difference, revisits, seed_summary, seeds_worse,
                                 unclosed)
from slam_py.sim.scenarios import aliasing_runs, building_loop, STRONG_DRIFT
from slam_py.sim.trajectory import drift_odometry, OdometryError

PLE = 'ple_carmen_corrected'
ODOMETRY_NOISE = OdometryError(scale=0.02, heading_bias=0.005, translation_noise=0.05,
                               rotation_noise=0.002, rotation_noise_per_m=0.01,
                               turn_noise=0.05)
ATE_TIE = 0.001  # m: ATEs closer than the table's last digit count as a tie over seeds
# the synthetic rows (simulated only when --only names one of them)
SYNTHETIC = ('ring corridor loop', 'identical rooms off a corridor',
             'corridor with periodic doors', 'featureless 36 m corridor',
             'warehouse of identical shelf rows')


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


def parse_run_options(description: str) -> argparse.Namespace:
    """
    Parse the options of a bench that maps runs() (--only, --datasets) and apply them.

    --datasets replaces the folder of the real recordings (../shared/datasets by default).
    """
    global DATASETS
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument('--only', help='comma-separated parts of run names')
    parser.add_argument('--datasets', type=Path, default=None,
                        help='folder of the real recordings (default: ../shared/datasets)')
    args = parser.parse_args()
    if args.datasets is not None:
        DATASETS = args.datasets
    return args


def _wanted(only: str | None, name: str) -> bool:
    """Return whether a row is run: --only is a comma-separated list of name parts."""
    return only is None or any(part and part in name for part in only.split(','))


def runs(only: str | None, seed_offset: int = 0, synthetic_seed: int = 0):
    """Yield (name, records, truth) for every run; print the rows skipped."""
    if any(_wanted(only, f'synthetic {name}') for name in SYNTHETIC):
        synthetic = {'ring corridor loop': building_loop(error=STRONG_DRIFT,
                                                         seed=synthetic_seed)}
        synthetic.update(aliasing_runs(seed=synthetic_seed))
        for name, seq in synthetic.items():
            if _wanted(only, f'synthetic {name}'):
                records, truth = synthetic_records(seq)
                yield f'synthetic {name}', records, truth
    folder = DATASETS / PLE
    logs = sorted(folder.glob('*-corrected.log')) if folder.is_dir() else []
    if not logs:
        print(f'# skipped: every {PLE} row ({folder} is absent)')
    for seed, path in enumerate(logs):
        name = f"{path.name.replace('-corrected.log', '')} (corrected, noisy odom)"
        if _wanted(only, name):
            records, truth = noisy_log(path, seed + seed_offset)
            yield name, records, truth


def score(edges, measurements, poses, truth, hits, taken, revisit_runs) -> tuple[tuple, list]:
    """
    Return one output's loop edges, false ones, disputed ones, revisits left open and ATE.

    Also returns its false edges as (record a, record b, error m, error deg, disputed). A
    false edge is disputed when the scans side with it against the reference
    (metrics.edge_disputed): the corrected logs carry glitches, and the edge may then be
    right where the reference is not.

    :param taken: the record index of each node.
    :param revisit_runs: the true trajectory's revisits (metrics.revisits).
    """
    errors = edge_errors(edges, measurements, truth)
    found = [(taken[a], taken[b], float(e[0]), float(np.degrees(e[1])),
              edge_disputed(a, b, m, truth, hits))
             for (a, b), m, e, f in zip(edges, measurements, errors, false_edges(errors)) if f]
    disputed = sum(f[4] for f in found)
    open_revisits = unclosed(revisit_runs, [b for _, b in edges])
    return (len(edges), len(found), disputed, open_revisits, ate_rmse(poses, truth)), found


def system_table(base: SlamParams, chosen: list[str]) -> list[tuple[str, SlamParams | None]]:
    """Return the (label, parameters) of the chosen systems; yag-slam's parameters are None."""
    table = {'slam_py': ('slam_py', base),
             'karto': ('slam_py Karto gates', base.replace(loop_verification=False)),
             'noloops': ('slam_py no loops', base.replace(do_loop_closing=False)),
             # without the scan refinement: Karto's lattice result
             'lattice': ('slam_py lattice', base.replace(use_scan_refinement=False)),
             'yag': ('yag-slam', None)}
    unknown = [c for c in chosen if c not in table]
    if unknown:
        raise SystemExit(f'--systems: unknown {unknown}; choose from {", ".join(table)}')
    return [table[c] for c in chosen]


def run_row(name, records, truth_all, systems, base):
    """
    Run every system on one run, print its rows, and return their results.

    :returns: label -> (nodes, loop edges, false, disputed, pruned, open revisits, ATE,
        false edges as score gives them, revisits).
    """
    taken, hits, out = None, None, {}
    for label, params in systems:
        if params is None:
            if taken is None:
                # yag-slam runs on the scans slam_py takes
                _, taken, mapper, _ = run_slam_py(records, base)
                hits = [n.scan.hits for n in mapper.nodes]
            began = time.perf_counter()
            *_, poses, _, yag = run_yag_slam(records, base, taken)
            edges, measurements = [(a, b) for a, b, _ in yag], [m for *_, m in yag]
            pruned, wall = None, time.perf_counter() - began
        else:
            _, taken, mapper, wall = run_slam_py(records, params)
            loops = mapper.graph.loop_edges()
            hits = [n.scan.hits for n in mapper.nodes]
            edges, measurements = [(e.a, e.b) for e in loops], [e.measurement for e in loops]
            poses, pruned = mapper.poses(), mapper.stats['loop_pruned']
        truth = truth_all[taken]
        revisit_runs = revisits(truth)
        row, found = score(edges, measurements, poses, truth, hits, taken, revisit_runs)
        _print(name, label, len(taken), row, pruned, len(revisit_runs), wall)
        out[label] = (len(taken), *row[:2], row[2], pruned, row[3], row[4], found,
                      len(revisit_runs))
    return out


def main() -> None:
    """Run every system on every run and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--no-yag', action='store_true', help='skip the yag-slam runs')
    parser.add_argument('--only', help='run only the rows whose name contains this (or any '
                        'of these, comma-separated)')
    parser.add_argument('--seed-offset', type=int, default=0,
                        help="added to each corrected log's odometry-noise seed (its index)")
    parser.add_argument('--seeds', type=int, default=None,
                        help='run every row with this many seeds and print the summary')
    parser.add_argument('--systems', default='slam_py,karto,noloops,lattice,yag',
                        help='comma-separated: slam_py, karto, noloops, lattice, yag')
    args = parser.parse_args()
    if args.seeds is not None and args.seeds < 1:
        raise SystemExit('--seeds must be at least 1')
    chosen = [c.strip() for c in args.systems.split(',') if c.strip()]
    if args.no_yag:
        chosen = [c for c in chosen if c != 'yag']
    base = SlamParams()
    systems = system_table(base, chosen)
    print(machine_line(__file__))
    print('# slam_toolbox default parameters; false edge: > 0.3 m or > 5 deg from the truth; '
          'disputed: false edges the scans side with against the reference; open: revisits '
          'without a loop edge; pruned: loop edges the back-end switched off')
    header = (f"| {'run':44s} | {'system':19s} | nodes | loop edges | false | disputed | "
              'pruned | open revisits | revisits |   ATE m | wall s |')
    print(header)
    print('|' + '|'.join('-' * len(c) for c in header.split('|')[1:-1]) + '|')
    if args.seeds is None:
        for name, records, truth_all in runs(args.only, args.seed_offset):
            run_row(name, records, truth_all, systems, base)
        return
    results = {}  # run -> label -> seed -> run_row's tuple
    for k in range(args.seeds):
        seed = args.seed_offset + k
        for name, records, truth_all in runs(args.only, seed, synthetic_seed=seed):
            row = run_row(f'{name} #{seed}', records, truth_all, systems, base)
            for label, value in row.items():
                results.setdefault(name, {}).setdefault(label, {})[seed] = value
    print_seed_tables(results)


def print_seed_tables(results) -> None:
    """Print the mean and worst over seeds, the seeds one system lost on, the false edges."""
    print('\n# over seeds: mean and worst (fewest loop edges, most false, highest ATE); open '
          'revisits: summed over the seeds, of the revisits summed')
    print('| run | system | seeds | loop edges mean (min) | false mean (max) | open revisits | '
          'ATE mean m | ATE worst m |')
    print('|---|---|---|---|---|---|---|---|')
    for name, by_label in results.items():
        for label, by_seed in by_label.items():
            s = seed_summary({k: (v[1], v[2], v[6]) for k, v in by_seed.items()})
            still_open = sum(v[5] for v in by_seed.values())
            print(f"| {name} | {label} | {s['seeds']} | {s['loops_mean']:.1f} "
                  f"({s['loops_min']}) | {s['false_mean']:.2f} ({s['false_max']}) | "
                  f'{still_open} of {sum(v[8] for v in by_seed.values())} | '
                  f"{s['ate_mean']:.3f} | {s['ate_worst']:.3f} |")
    pairs = [('refined ATE > lattice', 'slam_py', 'slam_py lattice', 6, True, ATE_TIE),
             ('refined loops < lattice', 'slam_py', 'slam_py lattice', 1, False, 0),
             # fewer loop edges need not mean a revisit left open: a map already consistent
             # there links the pass as a near chain, or needs one loop where a drifted one
             # needs several
             ('refined open revisits > lattice', 'slam_py', 'slam_py lattice', 5, True, 0),
             ('ATE > yag-slam', 'slam_py', 'yag-slam', 6, True, ATE_TIE),
             ('ATE > no loops', 'slam_py', 'slam_py no loops', 6, True, ATE_TIE)]
    print('\n# seeds on which slam_py (refined) was worse than the other system, of the seeds '
          f'both ran (an ATE worse by more than {ATE_TIE * 1000:.0f} mm)')
    print('| run | ' + ' | '.join(p[0] for p in pairs) + ' |')
    print('|---|' + '---|' * len(pairs))
    for name, by_label in results.items():
        cells = []
        for _, a, b, index, higher, tie in pairs:
            if a not in by_label or b not in by_label:
                cells.append('-')
                continue
            worse, both = seeds_worse({k: v[index] for k, v in by_label[a].items()},
                                      {k: v[index] for k, v in by_label[b].items()},
                                      higher_is_worse=higher, tolerance=tie)
            cells.append(f'{worse} of {both}')
        print(f'| {name} | ' + ' | '.join(cells) + ' |')
    print('\n# slam_py (refined) minus the other system, ATE m over the seeds both ran: mean '
          '[95% interval]; an interval that spans 0: the seeds do not tell the two apart')
    others = [('lattice', 'slam_py lattice'), ('yag-slam', 'yag-slam'),
              ('no loops', 'slam_py no loops')]
    print('| run | ' + ' | '.join(f'- {title}' for title, _ in others) + ' |')
    print('|---|' + '---|' * len(others))
    for name, by_label in results.items():
        cells = []
        for _, other in others:
            if 'slam_py' not in by_label or other not in by_label:
                cells.append('-')
                continue
            cells.append(_paired_cell(by_label['slam_py'], by_label[other], 6, 3))
        print(f'| {name} | ' + ' | '.join(cells) + ' |')
    print('\n# slam_py (refined) minus slam_py lattice, over the seeds both ran: mean [95% '
          'interval] of loop edges and of open revisits; below 0: fewer with the refinement')
    print('| run | loop edges, refined - lattice | open revisits, refined - lattice |')
    print('|---|---|---|')
    for name, by_label in results.items():
        if 'slam_py' in by_label and 'slam_py lattice' in by_label:
            cells = [_paired_cell(by_label['slam_py'], by_label['slam_py lattice'], index, 1)
                     for index in (1, 5)]
            print(f'| {name} | ' + ' | '.join(cells) + ' |')
    print("\n# slam_py's false loop edges by seed (record a -> record b, error m / deg; "
          'disputed: the scans side with the edge against the reference)')
    for name, by_label in results.items():
        for seed, value in sorted(by_label.get('slam_py', {}).items()):
            if value[7]:
                text = ', '.join(f'{a} -> {b} ({m:.2f} m / {d:.1f} deg'
                                 f"{', disputed' if disputed else ''})"
                                 for a, b, m, d, disputed in value[7])
                print(f'# {name} seed {seed}: {text}')


def _paired_cell(a: dict, b: dict, index: int, digits: int) -> str:
    """Return 'mean [low, high]' of a - b in run_row's field index over their common seeds."""
    mean, low, high, _ = paired_difference({k: v[index] for k, v in a.items()},
                                           {k: v[index] for k, v in b.items()})
    if np.isnan(low):  # one seed: no interval
        return f'{mean:+.{digits}f} [-, -]'
    return f'{mean:+.{digits}f} [{low:+.{digits}f}, {high:+.{digits}f}]'


def _print(name, label, nodes, row, pruned, n_revisits, wall) -> None:
    loops, false, disputed, open_revisits, ate = row
    pruned_text = '-' if pruned is None else str(pruned)
    print(f'| {name:44s} | {label:19s} | {nodes:5d} | {loops:10d} | {false:5d} | '
          f'{disputed:8d} | {pruned_text:>6s} | {open_revisits:13d} | '
          f'{n_revisits:8d} | {ate:7.3f} | {wall:6.1f} |', flush=True)


if __name__ == '__main__':
    main()
