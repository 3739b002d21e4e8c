"""
Readers of the classic 2D laser text logs.

CARMEN (FLASER, ROBOTLASER1), the Duke DP-SLAM log, MRPT's LASER2D text export (Málaga)
and the CoreSLAM (Mines ParisTech) wheel-tick logs.
Each yields LaserRecords in time order; a line that cannot be parsed is skipped, counted
and reported once with its line number.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import logging
import math
import os
from pathlib import Path
from typing import Iterator

import numpy as np

from slam_py.core.scan import LaserMount, ScanGeometry
from slam_py.core.se2 import relative
from slam_py.errors import InputError, os_problem

_LOG = logging.getLogger(__name__)

CARMEN_NO_RETURN = 81.9  # SICK lasers in CARMEN logs report 81.91 for "no return"


class LogFormatError(InputError):
    """A file that is not a laser log of any known format."""


@dataclass(frozen=True)
class LaserRecord:
    """One scan of a recording: stamp (s), ranges (m), geometry, mount and odometry."""

    stamp: float
    ranges: np.ndarray
    geometry: ScanGeometry
    mount: LaserMount
    odom_pose: np.ndarray | None


@dataclass
class LogStats:
    """What a reader skipped: line numbers of unparsable lines, by format."""

    bad_lines: list[int] = field(default_factory=list)

    def note(self, path: str, number: int, problem: str) -> None:
        """Count one bad line; warn for the first."""
        if not self.bad_lines:
            _LOG.warning('%s:%d: skipped an unreadable line: %s', path, number, problem)
        self.bad_lines.append(number)


def _beam_count(field: str) -> int:
    """Return a line's beam count; fewer than 2 beams cannot say where the beams point."""
    n = int(field)
    if n < 2:
        raise ValueError(f'{n} beams (a scan needs at least 2)')
    return n


def _half_circle(n: int, range_max: float) -> ScanGeometry:
    """Return a 180 degree scan from -90 deg: n odd spans it end to end, n even in n steps."""
    inc = math.pi / (n - 1) if n % 2 else math.pi / n
    return ScanGeometry(-math.pi / 2, inc, 0.0, range_max, -math.pi / 2 + inc * (n - 1))


def _flaser(fields: list[str]) -> LaserRecord:
    n = _beam_count(fields[1])
    ranges = np.array(fields[2:2 + n], dtype=float)
    laser = np.array(fields[2 + n:5 + n], dtype=float)
    odom = np.array(fields[5 + n:8 + n], dtype=float)
    stamp = float(fields[8 + n])
    offset = relative(odom, laser)
    return LaserRecord(stamp, ranges, _half_circle(n, CARMEN_NO_RETURN),
                       LaserMount(float(offset[0]), float(offset[1]), float(offset[2])), odom)


def _robotlaser1(fields: list[str]) -> LaserRecord:
    start, fov, res, max_range = (float(v) for v in fields[2:6])
    n = _beam_count(fields[8])
    ranges = np.array(fields[9:9 + n], dtype=float)
    k = 9 + n
    k += 1 + int(fields[k])  # remissions
    laser = np.array(fields[k:k + 3], dtype=float)
    odom = np.array(fields[k + 3:k + 6], dtype=float)
    stamp = float(fields[k + 11])
    offset = relative(odom, laser)
    geometry = ScanGeometry(start, res, 0.0, min(max_range, CARMEN_NO_RETURN),
                            start + res * (n - 1))
    del fov
    return LaserRecord(stamp, ranges, geometry,
                       LaserMount(float(offset[0]), float(offset[1]), float(offset[2])), odom)


def _line_problem(err: Exception, fields: list[str]) -> str:
    """Say in words what is wrong with a line that did not parse."""
    if isinstance(err, IndexError):
        return f'a {fields[0]} line cut short ({len(fields)} fields)'
    text = str(err)
    if 'could not convert' in text or 'invalid literal' in text:
        return f'a {fields[0]} line with a field that is not a number ({text.split(": ")[-1]})'
    return f'a {fields[0]} line: {text}'


def _parse_lines(path, stats: LogStats, keywords: tuple[str, ...] | None, parse
                 ) -> Iterator[LaserRecord]:
    """
    Yield parse(fields) for the lines starting with a keyword; count unreadable ones.

    :param keywords: the first words of the lines to parse; None parses every line.
    """
    with open(path, encoding='ascii', errors='replace') as stream:
        for number, line in enumerate(stream, 1):
            fields = line.split()
            if not fields or (keywords is not None and fields[0] not in keywords):
                continue
            try:
                record = parse(fields)
            except (ValueError, IndexError) as err:
                stats.note(os.fspath(path), number, _line_problem(err, fields))
                continue
            if record is not None:
                yield record


def read_carmen(path: str | os.PathLike[str], stats: LogStats | None = None
                ) -> Iterator[LaserRecord]:
    """Yield the FLASER and ROBOTLASER1 scans of a CARMEN log with their odometry."""
    return _parse_lines(path, stats if stats is not None else LogStats(),
                        ('FLASER', 'ROBOTLASER1'),
                        lambda f: _flaser(f) if f[0] == 'FLASER' else _robotlaser1(f))


def read_duke(path: str | os.PathLike[str], *, period: float = 1.0,
              stats: LogStats | None = None) -> Iterator[LaserRecord]:
    """
    Yield the scans of a DP-SLAM log (Odometry / Laser line pairs, no timestamps).

    :param period: seconds assigned between scans, since the log has no stamps.
    """
    state = {'odom': None, 'count': 0}

    def parse(fields):
        if fields[0] == 'Odometry':
            state['odom'] = np.array(fields[1:4], dtype=float)
            return None
        n = _beam_count(fields[1])
        ranges = np.array(fields[2:2 + n], dtype=float)
        if len(ranges) != n:
            raise ValueError(f'{len(ranges)} of {n} ranges')
        record = LaserRecord(state['count'] * period, ranges, _half_circle(n, 8.19),
                             LaserMount(), state['odom'])
        state['count'] += 1
        return record

    return _parse_lines(path, stats if stats is not None else LogStats(),
                        ('Odometry', 'Laser'), parse)


def _laser2d(fields: list[str]) -> LaserRecord:
    stamp = float(fields[1])
    n = _beam_count(fields[2])
    aperture, angle_min = float(fields[3]), float(fields[4])
    right_to_left = fields[5] == '1'
    max_range = float(fields[6])
    sensor = [float(v) for v in fields[7:10]]
    odom = np.array(fields[10:13], dtype=float)
    ranges = np.array(fields[13:13 + n], dtype=float)
    valid = np.array(fields[13 + n:13 + 2 * n], dtype=int).astype(bool)
    if len(ranges) != n or len(valid) != n:
        raise ValueError(f'{len(ranges)} ranges and {len(valid)} flags of {n}')
    ranges[~valid] = np.nan
    inc = aperture / (n - 1)
    first = angle_min if right_to_left else -angle_min
    step = inc if right_to_left else -inc
    geometry = ScanGeometry(first, step, 0.0, max_range, first + step * (n - 1))
    return LaserRecord(stamp, ranges, geometry, LaserMount(*sensor), odom)


def read_mrpt_laser2d(path: str | os.PathLike[str], stats: LogStats | None = None
                      ) -> Iterator[LaserRecord]:
    """Yield the scans of MRPT's LASER2D text export (the Málaga recordings)."""
    return _parse_lines(path, stats if stats is not None else LogStats(), ('LASER2D',),
                        _laser2d)


MINES_WHEEL_RADIUS = 0.077  # m
MINES_HALF_AXLE = 0.165  # m
MINES_TICKS_PER_TURN = 2000
MINES_BEAMS = 682  # Hokuyo URG-04LX over 240 degrees, ranges in mm, 0 = no return
MINES_LASER_OFFSET = 0.145  # m ahead of the axle
# header fields before the ranges -> where the left and right tick counters are
MINES_LAYOUTS = {25: (2, 3), 13: (1, 2)}  # exp*.dat; test_lab*.dat


def read_mines(path: str | os.PathLike[str], stats: LogStats | None = None,
               *, flip_right: bool | None = None) -> Iterator[LaserRecord]:
    """
    Yield the scans of a CoreSLAM (Mines ParisTech) log, odometry from the wheel ticks.

    Lines: time in microseconds, header fields holding the left and right wheel tick
    counters (25 fields in the exp logs, 13 in the test_lab logs), then the 682 ranges in
    mm. Differential-drive odometry from the ticks; the test_lab logs count the right wheel
    backwards (flip_right, guessed from the file name).

    :param flip_right: negate the right wheel counter; None guesses from the file name.
    """
    if flip_right is None:
        flip_right = Path(path).name.startswith('test_lab')
    inc = math.radians(240.0) / (MINES_BEAMS - 1)
    geometry = ScanGeometry(-math.radians(120.0), inc, 0.02, 4.0,
                            -math.radians(120.0) + inc * (MINES_BEAMS - 1))
    mount = LaserMount(MINES_LASER_OFFSET, 0.0, 0.0)
    metres_per_tick = 2 * math.pi * MINES_WHEEL_RADIUS / MINES_TICKS_PER_TURN
    state = {'ticks': None, 'pose': np.zeros(3)}

    def parse(fields):
        layout = MINES_LAYOUTS.get(len(fields) - MINES_BEAMS)
        if layout is None:
            raise ValueError(f'{len(fields)} fields, expected 682 ranges after a header')
        left = int(float(fields[layout[0]]))
        right = int(float(fields[layout[1]])) * (-1 if flip_right else 1)
        if state['ticks'] is not None:
            d_left = (left - state['ticks'][0]) * metres_per_tick
            d_right = (right - state['ticks'][1]) * metres_per_tick
            distance = (d_left + d_right) / 2
            turn = (d_right - d_left) / (2 * MINES_HALF_AXLE)
            pose = state['pose']
            heading = pose[2] + turn / 2
            state['pose'] = np.array([pose[0] + distance * math.cos(heading),
                                      pose[1] + distance * math.sin(heading), pose[2] + turn])
        state['ticks'] = (left, right)
        ranges = np.array(fields[-MINES_BEAMS:], dtype=float) / 1000.0
        ranges[ranges <= 0.0] = np.nan  # no return
        return LaserRecord(int(fields[0]) * 1e-6, ranges, geometry, mount, state['pose'].copy())

    return _parse_lines(path, stats if stats is not None else LogStats(), None, parse)


def read_log(path: str | os.PathLike[str], stats: LogStats | None = None
             ) -> Iterator[LaserRecord]:
    """Yield the scans of a text laser log, recognising its format from its content."""
    try:
        with open(path, encoding='ascii', errors='replace') as stream:
            head = stream.read(65536)
    except IsADirectoryError:
        raise LogFormatError(path, 'is a folder, not a laser log') from None
    except OSError as err:
        raise LogFormatError(path, f'cannot read the log: {os_problem(err)}') from None
    if not head.strip():
        raise LogFormatError(path, 'an empty file, not a laser log')
    words = {line.split()[0] for line in head.splitlines() if line.split()}
    if words & {'FLASER', 'ROBOTLASER1'}:
        return read_carmen(path, stats)
    if 'LASER2D' in words:
        return read_mrpt_laser2d(path, stats)
    if 'Laser' in words and 'Odometry' in words:
        return read_duke(path, stats=stats)
    first = head.split('\n', 1)[0].split()
    if len(first) - MINES_BEAMS in MINES_LAYOUTS and first[0].isdigit():
        return read_mines(path, stats)
    raise LogFormatError(path, 'not a CARMEN, DP-SLAM, MRPT LASER2D or CoreSLAM laser log')
