"""Text laser logs: CARMEN, DP-SLAM and MRPT LASER2D readers."""

import logging
import math

from conftest import ROOT
import numpy as np
import pytest
from slam_py.fileio.logs import LogFormatError, LogStats, read_log

EXCERPTS = ROOT / 'test' / 'data'  # cut from the real recordings, see its README.md


def test_carmen_flaser_with_laser_offset(tmp_path):
    """FLASER: ranges, 180 degrees from -90, odometry, and the laser offset as the mount."""
    ranges = ' '.join(['1.5'] * 181)
    path = tmp_path / 'a.clf'
    path.write_text('# comment\nPARAM x 1\n'
                    f'FLASER 181 {ranges} 1.1 2.0 0.0 1.0 2.0 0.0 100.5 host 0.5\n'
                    'FLASER 181 1.0 broken\n'
                    f'FLASER 181 {ranges} 2.1 2.0 0.0 2.0 2.0 0.0 101.5 host 1.5\n')
    stats = LogStats()
    records = list(read_log(path, stats))
    assert len(records) == 2 and stats.bad_lines == [4]
    first = records[0]
    assert first.stamp == 100.5 and first.ranges.shape == (181,)
    assert first.geometry.angle_min == pytest.approx(-math.pi / 2)
    assert first.geometry.angle_increment == pytest.approx(math.pi / 180)
    np.testing.assert_allclose(first.odom_pose, [1.0, 2.0, 0.0])
    assert first.mount.x == pytest.approx(0.1) and first.mount.y == pytest.approx(0.0)


def test_duke_and_mrpt_formats(tmp_path):
    """DP-SLAM pairs get synthetic stamps; LASER2D invalid flags become NaN."""
    duke = tmp_path / 'loop.log'
    duke.write_text('Odometry 1.0 2.0 0.5\nLaser 3 1.0 2.0 3.0\nOdometry 1.5 2.0 0.5\n'
                    'Laser 3 1.0 2.0 3.0\n')
    records = list(read_log(duke))
    assert [r.stamp for r in records] == [0.0, 1.0]
    np.testing.assert_allclose(records[1].odom_pose, [1.5, 2.0, 0.5])
    mrpt = tmp_path / 'x.laser2d.txt'
    mrpt.write_text('LASER2D 10.5 3 3.141593 -1.570796 1 80.0 0.78 0.0 0.0 1.0 2.0 0.1 '
                    '1.0 2.0 3.0 1 0 1\n')
    (record,) = read_log(mrpt)
    assert np.isnan(record.ranges[1]) and record.ranges[2] == 3.0
    assert record.mount.x == pytest.approx(0.78)
    assert record.geometry.angle_increment == pytest.approx(math.pi / 2, rel=1e-6)


@pytest.mark.parametrize('name, bad', [
    ('a.clf', 'FLASER 0 0 0 0 0 0 0 10.0 host 10.0'),
    ('b.clf', 'FLASER 1 3.0 0 0 0 0 0 0 10.0 host 10.0'),
    ('loop.log', 'Laser 1 3.0'),
    ('x.laser2d.txt', 'LASER2D 10.5 1 3.141593 -1.570796 1 80.0 0.78 0.0 0.0 1.0 2.0 0.1 '
                      '1.0 1'),
])
def test_a_scan_of_fewer_than_two_beams_is_an_unreadable_line(tmp_path, name, bad):
    """0 or 1 beams cannot give the beams' angles: the line is counted, the rest read."""
    good = {'a.clf': 'FLASER 3 1 2 3 0 0 0 0 0 0 {t} host {t}',
            'b.clf': 'FLASER 3 1 2 3 0 0 0 0 0 0 {t} host {t}',
            'loop.log': 'Odometry 1.0 2.0 0.5\nLaser 3 1.0 2.0 3.0',
            'x.laser2d.txt': 'LASER2D {t} 3 3.141593 -1.570796 1 80.0 0.78 0.0 0.0 1.0 2.0 '
                             '0.1 1.0 2.0 3.0 1 0 1'}[name]
    path = tmp_path / name
    path.write_text('\n'.join([good.format(t=1.0), bad, good.format(t=2.0)]) + '\n')
    stats = LogStats()
    assert len(list(read_log(path, stats))) == 2 and len(stats.bad_lines) == 1


def test_unknown_format_is_refused(tmp_path):
    """A file that is no laser log is refused with its name."""
    path = tmp_path / 'notes.txt'
    path.write_text('hello world\n')
    with pytest.raises(LogFormatError, match='notes.txt'):
        read_log(path)


def test_real_recordings_read_completely():
    """Excerpts of the real recordings read with their scan counts and beam layouts."""
    expected = {'mit-csail-head.clf': (10, 361, 0),
                'duke-loop5-head.log': (10, 181, 0),
                'malaga-sena-head.laser2d.txt': (10, 361, 0),
                'mines-exp1-head.dat': (10, 682, 0),
                'test_lab-head.dat': (10, 682, 1)}  # its last line is cut short
    for rel, (scans, beams, bad) in expected.items():
        stats = LogStats()
        records = list(read_log(EXCERPTS / rel, stats))
        assert len(records) == scans and len(stats.bad_lines) == bad, rel
        assert all(r.ranges.shape == (beams,) for r in records), rel
        stamps = np.array([r.stamp for r in records])
        assert np.all(np.diff(stamps) >= 0), rel


def test_mines_wheel_ticks_make_odometry(tmp_path):
    """Equal ticks on both wheels drive straight; opposite ticks turn on the spot."""
    ranges = ' '.join(['1000'] * 682)
    header = ' '.join(['0'] * 21)
    lines = [f'{t} 0 {left} {right} {header} {ranges}' for t, left, right in
             ((1000000, 0, 0), (1100000, 2000, 2000), (1200000, 1000, 3000))]
    path = tmp_path / 'run.dat'
    path.write_text('\n'.join(lines) + '\n')
    records = list(read_log(path))
    turn = 2 * math.pi * 0.077  # one wheel turn in metres
    np.testing.assert_allclose(records[1].odom_pose, [turn, 0.0, 0.0], atol=1e-12)
    # half a turn back on the left, half forward on the right: (0.5 + 0.5) turn / axle
    assert records[2].odom_pose[2] == pytest.approx(turn / 0.33)
    assert records[0].stamp == 1.0 and records[0].ranges[0] == 1.0
    assert records[0].mount.x == pytest.approx(0.145)


def test_mines_bad_lines_warn_once(tmp_path, caplog):
    """A CoreSLAM log's unreadable lines are counted and warned about once, as in the others."""
    ranges = ' '.join(['1000'] * 682)
    header = ' '.join(['0'] * 21)
    good = [f'{t} 0 0 0 {header} {ranges}' for t in (1000000, 1100000, 1200000)]
    path = tmp_path / 'run.dat'
    path.write_text('\n'.join([good[0], '1050000 0 0 0 cut short', good[1], 'x 1 2',
                               good[2], f'1300000 0 0 0 {header} {ranges} 7']) + '\n')
    with caplog.at_level(logging.WARNING, logger='slam_py'):
        assert len(list(read_log(path))) == 3
    assert len(caplog.records) == 1 and 'run.dat:2' in caplog.records[0].getMessage()
    stats = LogStats()
    assert len(list(read_log(path, stats))) == 3 and stats.bad_lines == [2, 4, 6]
