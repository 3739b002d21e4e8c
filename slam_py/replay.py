"""
Offline replay: a recording through the Mapper as fast as the CPU allows, into files.

Writes map.pgm + map.yaml (map_server), map.png (map, trajectory, loop edges),
trajectory.tum, posegraph.npz and report.json, as one set (fileio.outputs.OutputSet): all
of them, or the previous set untouched. An interrupted replay (Ctrl-C) still writes what
it has; a recording that breaks off while its scans are read writes what came before and
then stops with the reader's error. Messages the recording lists but the reader could not
read (damaged chunks) are reported per topic, as a warning and in report.json.
"""

from __future__ import annotations

from collections import Counter
import logging
import math
import os
from pathlib import Path
import sys
import time
from typing import Callable, Iterable

import numpy as np

from slam_py.core.mapper import Mapper
from slam_py.errors import InputError
from slam_py.fileio.logs import LaserRecord
from slam_py.fileio.outputs import (
    Interrupted, OutputSet, render_png, write_atomic, write_json, write_map, write_tum)
from slam_py.fileio.posegraph import write_pose_graph
from slam_py.gcpolicy import LongLivedFreezer
from slam_py.localize import start_mapper
from slam_py.params import SlamParams

_LOG = logging.getLogger(__name__)
MAX_RESTART_WARNINGS = 3  # a recording whose clock restarts more often: the rest are counted
OUTPUTS = ('map.pgm', 'map.yaml', 'map.png', 'trajectory.tum', 'posegraph.npz', 'report.json')


def _summary(seconds) -> dict:
    values = np.asarray(seconds, dtype=float) * 1e3
    if values.size == 0:
        return {'count': 0}
    return {'count': int(values.size), 'median_ms': float(np.median(values)),
            'p95_ms': float(np.percentile(values, 95)), 'max_ms': float(values.max())}


def _progress(records, total, enabled):
    """Wrap records in a tqdm bar on a terminal (scans/s, nodes, loop closures)."""
    if not enabled or not sys.stderr.isatty():
        return records, None
    from tqdm import tqdm
    bar = tqdm(records, total=total, unit='scan', dynamic_ncols=True)
    return bar, bar


def replay(records: Iterable[LaserRecord], out_dir: str | os.PathLike[str], *,
           params: SlamParams = SlamParams(), source: str = '', total: int | None = None,
           progress: bool = True, reader_skips: Counter | None = None,
           message_counts: Callable[[], dict] | None = None,
           unreadable_lines: list[int] | None = None,
           on_done: Callable[[Mapper, dict], None] | None = None) -> dict:
    """
    Map a recording and write every output; return the report (also report.json).

    :param records: the scans, in time order.
    :param out_dir: where the files go (created; checked before anything is mapped).
    :param reader_skips: scans the reader skipped, by reason (counted in the report).
    :param message_counts: called after the scans: per topic read to its end, the messages
        the recording lists and those read ({'listed': n, 'read': m}).
    :param unreadable_lines: line numbers of a text log's unreadable lines.
    :param on_done: called with the Mapper and the report once the outputs are written
        (slam_py tune measures the map and graph there).
    """
    out = Path(out_dir)
    output_set = OutputSet(out, OUTPUTS)
    mapper = start_mapper(params)  # map_file_name: continue that map
    clock = RecordingClock(source)
    read_seconds = []
    interrupted = False
    stopped: InputError | None = None
    iterator, bar = _progress(records, total, progress)
    started = time.perf_counter()
    freeze = LongLivedFreezer()
    try:
        tick = time.perf_counter()
        for rec in iterator:
            read_seconds.append(time.perf_counter() - tick)
            clock.step(rec.stamp, mapper)
            mapper.process_ranges(rec.ranges, rec.geometry, rec.odom_pose, rec.stamp,
                                  mount=rec.mount)
            freeze(len(mapper.nodes))
            if bar is not None:
                bar.set_postfix(nodes=len(mapper.nodes), loops=mapper.stats['loop_closures'],
                                refresh=False)
            tick = time.perf_counter()
    except KeyboardInterrupt:
        interrupted = True
        _LOG.warning('replay interrupted: writing what was mapped so far')
    except InputError as err:  # the recording broke off: keep what came before, then stop
        if not mapper.stats['scans']:
            raise
        stopped = err
    finally:
        if bar is not None:
            bar.close()
    if interrupted and not mapper.stats['scans']:  # keep the previous set: nothing to add
        raise Interrupted(out, 'interrupted before the first scan: nothing written')
    mapper.settle()  # the last small loop solves' estimate (mapper.UNREAD_SMALL_SOLVES)
    processing = time.perf_counter() - started
    for reason, n in sorted((reader_skips or {}).items()):
        if n:
            _LOG.warning('%s: %d scans skipped by the reader: %s', source or 'replay', n,
                         reason)
    counts = _losses(source, message_counts, unreadable_lines)
    with output_set:
        report = _write_outputs(mapper, output_set.staging, source=source)
        wall = time.perf_counter() - started
        skipped = {k[len('skipped_'):]: v for k, v in mapper.stats.items()
                   if k.startswith('skipped_')}
        skipped.update({k[len('rejected_'):]: v for k, v in mapper.stats.items()
                        if k.startswith('rejected_')})
        skipped.update(dict(reader_skips or {}))
        records_loop = [r.as_dict() for r in mapper.loop_records]
        report.update(counts)
        report.update({
            'source': source,
            'interrupted': interrupted,
            'stopped': str(stopped) if stopped is not None else None,
            'scans_read': int(mapper.stats['scans']) + sum((reader_skips or {}).values()),
            'scans_accepted': int(mapper.stats['accepted']),
            'scans_skipped': skipped,
            'invalid_beams': int(mapper.stats['invalid_beams']),
            # sequential matches whose unobserved directions took the odometry's value
            'scans_unobserved_from_odometry': int(mapper.stats['unobserved_from_odometry']),
            'loop_closures': {
                'accepted': sum(r['accepted'] for r in records_loop),
                'rejected': sum(not r['accepted'] for r in records_loop),
                'rejected_by': dict(Counter(r['rejected_by'] for r in records_loop
                                            if not r['accepted'])),
                'pruned': len(mapper.pruned_loops),
                'pruned_edges': mapper.pruned_loops,
                'candidates': records_loop,
            },
            'timing': {'read': _summary(read_seconds),
                       'process_accepted_scan': _summary(mapper.timing['process']),
                       'near_chains': _summary(mapper.timing['near_chains']),
                       'loop_search': _summary(mapper.timing['loop_search'])},
            'clock_restarts': clock.restarts,
            'recording_s': clock.recording,
            'processing_s': processing,
            'wall_s': wall,
            'real_time_factor': clock.recording / wall if wall > 0 else None,
        })
        write_json(output_set.staging / 'report.json', report)
    if stopped is not None:
        msg = (f'{stopped}; stopped there: the outputs in {out} hold the '
               f'{report["scans_read"]} scans read before')
        raise InputError(msg) from stopped
    if on_done is not None:
        on_done(mapper, report)
    return report


class RecordingClock:
    """
    The stamps of a replay: the seconds of recording they span, and restarts of its clock.

    Stamps that go backwards mean the recording's clock restarted: the target (a Mapper or
    a Localizer) measures from the new stamp (restart_clock), as the node does
    (ros/node.py _process), with a warning for the first MAX_RESTART_WARNINGS. NaN and inf
    stamps (skipped and counted by the target) are passed over.
    """

    def __init__(self, source: str) -> None:
        self.source = source or 'replay'
        self.last: float | None = None
        self.recording = 0.0  # s: the forward steps (a restart adds none)
        self.restarts = 0

    def step(self, stamp: float, target) -> None:
        """Take the next scan's stamp; restart the target's clock if time went backwards."""
        if not math.isfinite(stamp):
            return
        if self.last is not None and stamp < self.last - 1e-6:
            self.restarts += 1
            if self.restarts <= MAX_RESTART_WARNINGS:
                _LOG.warning('%s: time went backwards on the scans (%.3f s after %.3f s): '
                             'filter clock restarted%s', self.source, stamp, self.last,
                             '; further restarts are only counted (report.json '
                             'clock_restarts)' if self.restarts == MAX_RESTART_WARNINGS else '')
            target.restart_clock(stamp)
        elif self.last is not None:
            self.recording += stamp - self.last
        self.last = stamp


def _losses(source: str, message_counts, unreadable_lines) -> dict:
    """Return the report's account of what the reader could not read; warn about each."""
    found = {}
    topics = message_counts() if message_counts is not None else {}
    lost_total = 0
    for topic, count in sorted(topics.items()):
        lost = count['listed'] - count['read']
        found.setdefault('messages', {})[topic] = dict(count, lost=lost)
        if lost > 0:
            lost_total += lost
            _LOG.warning('%s: %s: %d of the %d messages the recording lists could not be read '
                         '(damaged); replayed the %d that could', source, topic, lost,
                         count['listed'], count['read'])
        elif lost < 0:
            _LOG.warning('%s: %s: %d messages read, more than the %d the recording lists',
                         source, topic, count['read'], count['listed'])
    if topics:
        found['messages_lost'] = lost_total
    if unreadable_lines:
        found['unreadable_lines'] = {'count': len(unreadable_lines),
                                     'first': list(unreadable_lines[:10])}
        _LOG.warning('%s: %d unreadable lines skipped (the first on line %d)', source,
                     len(unreadable_lines), unreadable_lines[0])
    return found


def _write_outputs(mapper: Mapper, out: Path, *, source: str) -> dict:
    """Write the map, picture, trajectory and graph; return their names and build time."""
    started = time.perf_counter()
    outputs = {}
    if mapper.nodes:
        grid_map = mapper.occupancy_map()
        map_seconds = time.perf_counter() - started
        pgm, yaml_path = write_map(grid_map, out)
        png = write_atomic(out / 'map.png',
                           render_png(grid_map, mapper.poses(), mapper.loop_edges()))
        outputs = {'map_pgm': pgm.name, 'map_yaml': yaml_path.name, 'map_png': png.name}
    else:
        map_seconds = 0.0
        _LOG.warning('%s: no scan was accepted; no map written', source or 'replay')
    outputs['trajectory'] = write_tum(out / 'trajectory.tum', mapper.stamps(),
                                      mapper.poses()).name
    graph_file = write_pose_graph(out / 'posegraph.npz', mapper.pose_graph_file())
    outputs['pose_graph'] = graph_file.name
    return {'outputs': outputs, 'map_build_s': map_seconds}
