"""
Sequential matches against the reference, refined and lattice, paired match by match.

Every run of bench/loops.py (its synthetic worlds with exact truth, and the corrected CARMEN
logs with the same seeded odometry noise, the corrected poses as reference) is mapped with
loop closing off. Each sequential match records both of its results: the lattice optimum
(Karto's) and the sub-cell refinement's pose, which slam_py keeps. A match's increment is
its pose relative to the previous node; its error is that against the reference's relative
pose of the two scans. Both results of one match share the scan, the reference chain and
the previous node, so their difference is the refinement's alone.

Columns: matches; RMS increment error x / y mm and heading mrad, refined and lattice; how
far the refinement moved the pose (median / p95 mm); and the paired difference of the
errors' sizes, refined minus lattice, mean with its 95% interval from the means of blocks of
20 consecutive matches (negative: the refinement is closer to the reference), for position
(mm) and heading (mrad). Where the interval spans 0, the reference cannot tell the two
apart; with 2 columns of 16 runs at 95%, one or two intervals may miss 0 by chance.

Run: .venv/bin/python bench/increments.py [--only NAME[,NAME]] [--datasets DIR]
(the real rows need ../shared/datasets; the synthetic ones run without it)
"""

from __future__ import annotations

import loops
from machine import machine_line
import numpy as np
from slam_py.core.mapper import Mapper
from slam_py.core.matcher import CorrelativeScanMatcher, MatcherConfig
from slam_py.core.se2 import compose, inverse, wrap_angle
from slam_py.params import SlamParams
from slam_py.sim.metrics import half_width_95


BLOCK = 20  # matches per block for the intervals (batch means)


class RecordingMatcher(CorrelativeScanMatcher):
    """The sequential matcher, keeping (node id, previous pose, refined, lattice) per match."""

    def __init__(self, config: MatcherConfig, mapper: Mapper, records: list) -> None:
        super().__init__(config)
        self._mapper = mapper
        self._records = records

    def match(self, hits, predicted_pose, reference, **options):
        """Match as the base class does; record the odometry-predicted (sequential) ones."""
        result = super().match(hits, predicted_pose, reference, **options)
        if options.get('from_odometry') and result.lattice_pose is not None:
            nodes = self._mapper.nodes
            self._records.append((len(nodes), nodes[-1].pose.copy(), result.pose.copy(),
                                  result.lattice_pose.copy()))
        return result


class RecordingMapper(Mapper):
    """A Mapper whose sequential matcher records both results of every match."""

    def __init__(self, params: SlamParams) -> None:
        super().__init__(params)
        self.records: list = []

    def _matcher(self, kind: str, range_threshold: float) -> CorrelativeScanMatcher:
        key = (kind, range_threshold)
        if kind == 'sequential' and key not in self._matchers:
            config = MatcherConfig.sequential(self.params, range_threshold)
            self._matchers[key] = RecordingMatcher(config, self, self.records)
        return super()._matcher(kind, range_threshold)


def increment_errors(records, truth_all, params: SlamParams):
    """Map a run; return per match the refined and lattice errors (x, y, theta) and shift."""
    mapper = RecordingMapper(params)
    taken = []
    for i, rec in enumerate(records):
        if mapper.process_ranges(rec.ranges, rec.geometry, rec.odom_pose, rec.stamp,
                                 mount=rec.mount).accepted:
            taken.append(i)
    truth = truth_all[taken]
    refined, lattice, shift = [], [], []
    # every such match is followed by its node (Mapper._add_node): record k made node k + 1
    assert len(mapper.records) == len(taken) - 1
    for node_id, previous, pose, lattice_pose in mapper.records:
        true_step = compose(inverse(truth[node_id - 1]), truth[node_id])
        for out, p in ((refined, pose), (lattice, lattice_pose)):
            error = compose(inverse(previous), p) - true_step
            error[2] = wrap_angle(error[2])
            out.append(error)
        shift.append(np.hypot(*(pose - lattice_pose)[:2]))
    return np.array(refined).reshape(-1, 3), np.array(lattice).reshape(-1, 3), np.array(shift)


def _paired(a: np.ndarray, b: np.ndarray, scale: float) -> str:
    """
    Mean of a - b with its 95% interval, scaled.

    Consecutive matches share their chain and previous node, so they are not independent:
    the interval comes from the means of blocks of BLOCK consecutive matches (batch means),
    a t interval over the blocks.
    """
    d = (a - b) * scale
    blocks = len(d) // BLOCK
    if blocks < 3:
        return f'{d.mean():+.2f} [-, -]'
    half = half_width_95(d[:blocks * BLOCK].reshape(blocks, BLOCK).mean(axis=1))
    return f'{d.mean():+.2f} [{d.mean() - half:+.2f}, {d.mean() + half:+.2f}]'


def main() -> None:
    args = loops.parse_run_options(__doc__.split('\n')[1])
    params = SlamParams().replace(do_loop_closing=False)
    print(machine_line(__file__))
    print('# slam_toolbox defaults, loop closing off; sequential matches paired: the refined '
          'pose (slam_py) and the lattice optimum (Karto) of the same match')
    print('| run | matches | refined RMS x / y mm, theta mrad | lattice RMS x / y mm, theta '
          'mrad | moved mm median / p95 | refined - lattice, position mm | refined - '
          'lattice, heading mrad |')
    print('|---|---|---|---|---|---|---|')
    for name, records, truth in loops.runs(args.only):
        refined, lattice, shift = increment_errors(records, truth, params)
        if len(refined) == 0:
            print(f'| {name} | 0 | - | - | - | - | - |')
            continue
        rms_r = np.sqrt((refined ** 2).mean(axis=0)) * 1e3
        rms_l = np.sqrt((lattice ** 2).mean(axis=0)) * 1e3
        print(f'| {name} | {len(refined)} | {rms_r[0]:.1f} / {rms_r[1]:.1f}, {rms_r[2]:.2f} | '
              f'{rms_l[0]:.1f} / {rms_l[1]:.1f}, {rms_l[2]:.2f} | '
              f'{np.median(shift) * 1e3:.1f} / {np.percentile(shift, 95) * 1e3:.1f} | '
              f'{_paired(np.hypot(*refined[:, :2].T), np.hypot(*lattice[:, :2].T), 1e3)} | '
              f'{_paired(np.abs(refined[:, 2]), np.abs(lattice[:, 2]), 1e3)} |')


if __name__ == '__main__':
    main()
