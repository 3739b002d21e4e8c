"""
How far each loop candidate's graph estimate lies from the truth, gate by gate.

For every loop candidate of slam_py on one bench/loops.py run, this measures the offset
between where the graph holds the scan, relative to each node of the candidate chain, and
where the reference puts it (the median over the chain's nodes): the distance the loop
search would have to reach to find the true place. Printed per gate (the candidates it
refused, or accepted): the count, the offset's median, p95 and max, and how many lie past
the loop window's half-width (loop_search_space_dimension / 2), where the true place is
outside the search; then the nodes of the candidates refused past it.

It is how the MIT infinite corridor's two modes were told apart (docs/results.md): in the
bad one, a revisit's candidates lie 5 to 6.6 m off, past the 4 m half-width, and it goes
unclosed; in the good one every candidate lies within 3.7 m.

Run: .venv/bin/python bench/loop_offsets.py infinite [--seed-offset 0]
"""

from __future__ import annotations

import argparse
from collections import defaultdict

from loops import runs
import numpy as np
from slam_py.core.mapper import Mapper
from slam_py.core.se2 import relative
from slam_py.params import SlamParams


class OffsetMapper(Mapper):
    """A Mapper that notes each loop candidate's offset from the truth and its verdict."""

    def __init__(self, params, truth, records_of):
        super().__init__(params)
        self.truth, self.records_of, self.offsets = truth, records_of, []

    def loop_match(self, hits, pose, reference, threshold, node_id, chain):
        """Match as the Mapper does; note (node, chain start, offset m, verdict)."""
        match = super().loop_match(hits, pose, reference, threshold, node_id, chain)
        record = self.records_of(node_id)
        offsets = [np.hypot(*(relative(self.nodes[c].pose, pose)[:2]
                              - relative(self.truth[self.records_of(c)], self.truth[record])[:2]))
                   for c in chain]
        self.offsets.append((node_id, chain[0], float(np.median(offsets)),
                             match[2] or 'matched'))
        return match


def main() -> None:
    """Run slam_py on the chosen rows and print the offsets per gate."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('only', help="the rows whose name contains this (bench/loops.py's)")
    parser.add_argument('--seed-offset', type=int, default=0,
                        help="added to each corrected log's odometry-noise seed (its index)")
    args = parser.parse_args()
    params = SlamParams()
    half = params.loop_search_space_dimension / 2.0
    for name, records, truth in runs(args.only, args.seed_offset):
        taken, current = [], [0]
        mapper = OffsetMapper(params, truth,
                              lambda k: taken[k] if k < len(taken) else current[0])
        for i, rec in enumerate(records):
            current[0] = i
            if mapper.process_ranges(rec.ranges, rec.geometry, rec.odom_pose, rec.stamp,
                                     mount=rec.mount).accepted:
                taken.append(i)
        by_gate = defaultdict(list)
        for _, _, offset, verdict in mapper.offsets:
            by_gate[verdict].append(offset)
        print(f'# {name}, seed offset {args.seed_offset}: {len(taken)} nodes, '
              f"{mapper.stats['loop_closures']} loop closures; loop window half-width {half} m")
        print('| verdict (gate) | candidates | offset m median | p95 | max | past the window |')
        print('|---|---|---|---|---|---|')
        for verdict, values in sorted(by_gate.items()):
            v = np.array(values)
            print(f'| {verdict} | {len(v)} | {np.median(v):.2f} | {np.percentile(v, 95):.2f} | '
                  f'{v.max():.2f} | {int((v > half).sum())} |')
        past = [(n, c, round(o, 1)) for n, c, o, verdict in mapper.offsets
                if verdict != 'matched' and o > half]
        shown = ', '.join(f'{n} -> {c} {o} m' for n, c, o in past[:20])
        more = f' and {len(past) - 20} more' if len(past) > 20 else ''
        print(f'# {len(past)} refused past the window (node -> chain start, offset): '
              f'{shown or "none"}{more}')


if __name__ == '__main__':
    main()
