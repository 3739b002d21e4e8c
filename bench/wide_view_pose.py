"""
Which pose a loop the wide view made unique should take: the scan's, its local map's, fused.

A loop match that the scan alone cannot place (a corridor, a periodic wall) is tried again
as a wide view, the scan with its recent past; once that is unique, the scan alone and the
local map are each fine-matched from the wide view's pose (Mapper.loop_match, with
loop_match_local_map_pose record or fuse). The loop takes the scan alone's pose (record),
or the two fused by their covariances (fuse); its record keeps all three
(LoopRecord.scan_pose, local_map_pose, fused_pose).
For every such loop edge left in the final graph of bench/loops.py's runs, this scores the
edge against the true relative pose of its two nodes three ways, on the same graph (the
edge's measurement moved by each alternative's offset from the pose it was measured at):
fused, with the local map's pose and with the scan alone's. Per row over the seeds: the
edges, the false ones (> 0.3 m or 5 degrees, as bench/loops.py counts them) and the median
and largest translation error of each.

Run: .venv/bin/python bench/wide_view_pose.py [--seeds 4] [--only NAME] [--seed-offset K]
[--local-map-pose fuse] (the runs with the fused pose; default record: the scan alone's,
as the default code has it)
"""

from __future__ import annotations

import argparse

from loops import runs
from machine import machine_line
import numpy as np
from slam import run_slam_py
from slam_py.core.se2 import compose, relative
from slam_py.params import SlamParams
from slam_py.sim.metrics import edge_errors, false_edges

WAYS = ('fused', 'local map', 'scan alone')


def scored_edges(mapper, truth: np.ndarray) -> list[np.ndarray]:
    """Return the (K, 2) errors of the wide-view loop edges, for each of WAYS."""
    records = {}
    for record in mapper.loop_records:
        if record.accepted and record.fused_pose is not None:
            records[(record.node_id, record.chain)] = record
    pairs, measured, used, fused, local, alone = [], [], [], [], [], []
    for edge in mapper.graph.loop_edges():
        found = [r for (node, chain), r in records.items()
                 if node == edge.b and edge.a in chain]
        if not found:
            continue
        record = found[-1]  # the latest judgement of that node against that chain
        pairs.append((edge.a, edge.b))
        measured.append(edge.measurement)
        used.append(record.pose)
        fused.append(record.fused_pose)
        local.append(record.local_map_pose)
        alone.append(record.scan_pose)
    if not pairs:
        return [np.zeros((0, 2))] * len(WAYS)
    measured, used = np.array(measured), np.array(used)
    out = []
    for poses in (np.array(fused), np.array(local), np.array(alone)):
        # b's pose in a's frame, with b at the alternative pose instead of the one used
        moved = compose(measured, relative(used, poses))
        out.append(edge_errors(pairs, moved, truth))
    return out


def main() -> None:
    """Run slam_py on every bench/loops.py row and seed; print the three ways' errors."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--seeds', type=int, default=4)
    parser.add_argument('--seed-offset', type=int, default=0)
    parser.add_argument('--only', help='run only the rows whose name contains this')
    parser.add_argument('--local-map-pose', choices=('record', 'fuse'), default='record',
                        help="loop_match_local_map_pose: record (the scan alone's pose, as "
                        'the default off has it) or fuse')
    args = parser.parse_args()
    params = SlamParams().replace(loop_match_local_map_pose=args.local_map_pose)
    print(machine_line(__file__))
    print(f'# slam_toolbox default parameters, loop_match_local_map_pose '
          f'{args.local_map_pose}; wide-view loop edges of the final graph, each '
          'scored with the fused pose, the local map pose and the scan alone pose; false: '
          '> 0.3 m or > 5 deg from the truth')
    totals: dict[str, list] = {}
    for k in range(args.seeds):
        seed = args.seed_offset + k
        for name, records, truth_all in runs(args.only, seed, synthetic_seed=seed):
            _, taken, mapper, _ = run_slam_py(records, params)
            errors = scored_edges(mapper, truth_all[taken])
            row = totals.setdefault(name, [[] for _ in WAYS])
            for kept, found in zip(row, errors):
                kept.append(found)
    print(f'| run | seeds | edges | false: {" / ".join(WAYS)} | median error m | '
          'largest error m |')
    print('|---|---|---|---|---|---|')
    sums = np.zeros(len(WAYS), dtype=int)
    for name, row in totals.items():
        errors = [np.vstack(parts) for parts in row]
        if not len(errors[0]):
            continue
        false = np.array([int(false_edges(e).sum()) for e in errors])
        sums += false
        print(f'| {name} | {args.seeds} | {len(errors[0])} | '
              f'{" / ".join(str(f) for f in false)} | '
              f'{" / ".join(f"{np.median(e[:, 0]):.3f}" for e in errors)} | '
              f'{" / ".join(f"{e[:, 0].max():.3f}" for e in errors)} |')
    print(f'# false edges over every row: {" / ".join(f"{w} {n}" for w, n in zip(WAYS, sums))}')


if __name__ == '__main__':
    main()
