"""
Sessions on a saved map: offline localization into files, and where a session starts.

``slam_py replay BAG --params localization.yaml`` (mode localization) comes here: the saved
map named by map_file_name (``--map``) is read, never written; the robot starts at
map_start_pose (``--start-pose``). Writes trajectory.tum (the map's frame), map.png (the
saved map with the localized trajectory) and report.json: per scan its time, response and
state, every lost and recovered event, and the time per scan (median, p95).
"""

from __future__ import annotations

from collections import Counter
import logging
import os
from pathlib import Path
import time
from typing import Iterable

from slam_py.core.localizer import Localizer, start_pose
from slam_py.core.mapper import Mapper
from slam_py.fileio.logs import LaserRecord
from slam_py.fileio.outputs import OutputSet, render_png, write_atomic, write_json, write_tum
from slam_py.fileio.posegraph import read_pose_graph
from slam_py.params import ParameterError, SlamParams

_LOG = logging.getLogger(__name__)

LOCALIZATION_OUTPUTS = ('trajectory.tum', 'map.png', 'report.json')  # written as one set


def graph_file(stem: str) -> Path:
    """Return a pose-graph path: the stem with .npz added unless it has it (as the node)."""
    return Path(stem if stem.endswith('.npz') else stem + '.npz')


def start_mapper(params: SlamParams) -> Mapper:
    """Return a new Mapper, or one continuing map_file_name by the start-pose rule."""
    if not params.map_file_name:
        return Mapper(params)
    path = graph_file(params.map_file_name)
    record = read_pose_graph(path)
    pose, messages = start_pose(params, localization=False)
    for level, text in messages:
        _LOG.log(level, '%s', text)
    return Mapper.from_pose_graph(record, params.replace(
        map_start_at_dock=False, map_start_pose=tuple(float(v) for v in pose)),
        source=str(path))


def open_localizer(params: SlamParams) -> Localizer:
    """Read map_file_name and start a Localizer at the start-pose rule's pose."""
    if not params.map_file_name:
        msg = 'mode localization needs a saved map: set map_file_name (or give --map FILE)'
        raise ParameterError(msg)
    record = read_pose_graph(graph_file(params.map_file_name))
    pose, messages = start_pose(params, localization=True)
    for level, text in messages:
        _LOG.log(level, '%s', text)
    return Localizer(record, params, start=pose)


def localize_replay(records: Iterable[LaserRecord], out_dir: str | os.PathLike[str], *,
                    params: SlamParams, source: str = '', total: int | None = None,
                    progress: bool = True, reader_skips: Counter | None = None,
                    message_counts=None, unreadable_lines=None) -> dict:
    """
    Localize a recording on the saved map and write the outputs; return the report.

    The same arguments as replay.replay, whose place it takes in mode localization; the
    outputs are written as one set (fileio.outputs.OutputSet), as the replay's are.
    """
    from slam_py.replay import _losses, _progress, RecordingClock  # replay imports this module
    localizer = open_localizer(params)
    out = Path(out_dir)
    output_set = OutputSet(out, LOCALIZATION_OUTPUTS)
    per_scan = []
    clock = RecordingClock(source)
    interrupted = False
    records, bar = _progress(records, total, progress)
    started = time.perf_counter()
    try:
        for rec in records:
            clock.step(rec.stamp, localizer)
            tick = time.perf_counter()
            result = localizer.process_ranges(rec.ranges, rec.geometry, rec.odom_pose,
                                              rec.stamp, mount=rec.mount)
            if result.accepted:
                per_scan.append({'stamp': float(rec.stamp), 'response': result.response,
                                 'state': result.state,
                                 'ms': (time.perf_counter() - tick) * 1e3})
    except KeyboardInterrupt:
        interrupted = True
        _LOG.warning('localization interrupted: writing what was localized so far')
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - started
    counts = _losses(source, message_counts, unreadable_lines)
    with output_set:
        report = _localization_report(localizer, output_set.staging, params, source,
                                      interrupted, reader_skips, per_scan, clock, wall)
        report.update(counts)
        write_json(output_set.staging / 'report.json', report)
    return report


def _localization_report(localizer, out: Path, params: SlamParams, source: str,
                         interrupted: bool, reader_skips, per_scan, clock,
                         wall: float) -> dict:
    """Write the trajectory and picture into out; return the report (not yet written)."""
    from slam_py.replay import _summary  # here: replay imports this module
    outputs = {'trajectory': write_tum(out / 'trajectory.tum', localizer.stamps(),
                                       localizer.poses()).name}
    png = write_atomic(out / 'map.png', render_png(localizer.occupancy_map(),
                                                   localizer.poses()))
    outputs['map_png'] = png.name
    stats = localizer.stats
    events = [e for e in localizer.events if e['event'] != 'initial_pose']
    report = {
        'mode': 'localization',
        'source': source,
        'map_file': str(graph_file(params.map_file_name)),
        'start_pose': localizer.events[0]['pose'],
        'interrupted': interrupted,
        'outputs': outputs,
        'scans_read': int(stats['scans']) + sum((reader_skips or {}).values()),
        'scans_localized': int(stats['accepted']),
        'scans_skipped': {**{k[len('skipped_'):]: v for k, v in stats.items()
                             if k.startswith('skipped_')},
                          **{k[len('rejected_'):]: v for k, v in stats.items()
                             if k.startswith('rejected_')}, **dict(reader_skips or {})},
        'lost': int(stats['lost']),
        'recovered': int(stats['recovered']),
        'lost_at_end': localizer.state != 'tracking',
        'events': events,
        'buffer_peak': int(stats['buffer_peak']),
        'scan_buffer_size': params.scan_buffer_size,
        'timing': {'process_scan': _summary(localizer.timing['process']),
                   'recovery_found': _summary(localizer.timing['recovery']),
                   'recovery_failed': _summary(localizer.timing['recovery_failed'])},
        'scans': per_scan,
        'clock_restarts': clock.restarts,
        'recording_s': clock.recording,
        'wall_s': wall,
        'real_time_factor': clock.recording / wall if wall > 0 else None,
    }
    return report
