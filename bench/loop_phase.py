"""
The loop search's responses against the phase of its coarse lattice.

Karto's coarse loop search scores poses on a lattice two grid cells apart (10 cm at
slam_toolbox's defaults) and coarse_angle_resolution apart, while the loop grid's smear is 3
cm: a lattice point can sit anywhere on the slope of a response peak, so the best coarse
response, which Karto's coarse gate (loop_match_minimum_response_coarse) reads, depends on
where the lattice happens to fall. The peak's height (matcher._peak, a fine pass on the
loop grid around the lattice optimum; loop_match_peak_response, on by default) should not.

For every loop candidate slam_py meets on each run of bench/loops.py (first seed), the
candidate's search is run again with the window's centre moved by half a lattice step in x,
in y, in both, by half an angle step, and in all three at once: six phases in all, the
first the search's own. Columns, per run: candidates; their best coarse response (median,
own phase); over the six phases, the largest response divided by the smallest (median and
p90 over the candidates), for the lattice's best and for the peak; and the candidates
whose coarse gate verdict changes with the phase, reading the lattice's best and reading
the peak.

Run: .venv/bin/python bench/loop_phase.py [--only NAME[,NAME]] [--datasets DIR]
(the real rows need ../shared/datasets; the synthetic ones run without it)
"""

from __future__ import annotations

import loops
from machine import machine_line
import numpy as np
from slam_py.core.mapper import Mapper
from slam_py.params import SlamParams


class PhaseMapper(Mapper):
    """The Mapper, matching each loop candidate again at the other lattice phases."""

    def __init__(self, params: SlamParams) -> None:
        super().__init__(params)
        self.phases: list[tuple[list[float], list[float]]] = []  # (lattice, peak) per phase

    def loop_match(self, hits, pose, reference, threshold, node_id, chain):
        """Match as the Mapper does; record the responses of the six phases."""
        matcher = self._matcher('loop', threshold)
        step = 2 * matcher.config.resolution
        turn = matcher.config.coarse_angle_resolution
        lattice, peak = [], []
        for shift in ((0, 0, 0), (step / 2, 0, 0), (0, step / 2, 0), (step / 2, step / 2, 0),
                      (0, 0, turn / 2), (step / 2, step / 2, turn / 2)):
            moved = np.asarray(pose, dtype=float) + np.array(shift, dtype=float)
            result = matcher.match(hits, moved, reference, penalize=False, refine=False,
                                   peaks=True)
            lattice.append(result.coarse_response)
            peak.append(result.peak_response)
        self.phases.append((lattice, peak))
        return super().loop_match(hits, pose, reference, threshold, node_id, chain)


def _spread(values: np.ndarray) -> np.ndarray:
    """Return each row's largest value over its smallest (inf where the smallest is 0)."""
    low = values.min(axis=1)
    return np.where(low > 0, values.max(axis=1) / np.where(low > 0, low, 1.0), np.inf)


def main() -> None:
    """Print the table."""
    args = loops.parse_run_options(__doc__.split('\n')[1])
    params = SlamParams()
    gate = params.loop_match_minimum_response_coarse
    print(machine_line(__file__))
    print('# slam_toolbox defaults; every loop candidate searched again at six lattice phases; '
          f'the coarse gate at {gate}')
    print('| run | candidates | best coarse response, median | lattice max / min, median / '
          'p90 | peak max / min, median / p90 | gate verdict moves with the phase, lattice | '
          'the same, peak |')
    print('|---|---|---|---|---|---|---|')
    for name, records, _ in loops.runs(args.only):
        mapper = PhaseMapper(params)
        try:
            for rec in records:
                mapper.process_ranges(rec.ranges, rec.geometry, rec.odom_pose, rec.stamp,
                                      mount=rec.mount)
        finally:
            mapper.close()
        if not mapper.phases:
            print(f'| {name} | 0 | - | - | - | - | - |')
            continue
        lattice = np.array([p[0] for p in mapper.phases])
        peak = np.array([p[1] for p in mapper.phases])
        cells = [f'{len(lattice)}', f'{np.median(lattice[:, 0]):.3f}']
        for values in (lattice, peak):
            spread = _spread(values)
            cells.append(f'{np.median(spread):.2f} / {np.percentile(spread, 90):.2f}')
        for values in (lattice, peak):
            moves = int(((values.max(axis=1) > gate) & (values.min(axis=1) <= gate)).sum())
            cells.append(f'{moves}')
        print(f'| {name} | ' + ' | '.join(cells) + ' |', flush=True)


if __name__ == '__main__':
    main()
