"""
Bad input, one line each: replay, convert, play, params and both node executables.

Every case ends with one line `slam_py: <name>: <problem>` on stderr, the right exit status
(2 bad input or usage, 1 a runtime error, 130 interrupted) and no traceback; nothing is
lost without a warning. The command-line cases run in-process through slam_py.cli.main
(fast); a few run the installed executables, as a user would.
"""

import builtins
import errno
import json
import os
from pathlib import Path
import signal
import struct
import subprocess
import sys

from conftest import ROOT
from geometry_msgs.msg import TransformStamped
import numpy as np
import pytest
from rosbags.rosbag2.storage_mcap import McapReader
from slam_py.cli import main
from slam_py.core.scan import LaserMount, ScanGeometry
from slam_py.errors import run_guarded
from slam_py.fileio import outputs
from slam_py.fileio.bags import BagReader, write_recording
from slam_py.fileio.logs import LaserRecord
from slam_py.replay import OUTPUTS
from slam_py.ros.common import TF_QOS
from slam_py.ros.node import SlamToolboxNode
from slam_py.sim.lidar import SCAN_360
from slam_py.sim.scenarios import building_loop, geometry_of
from test_node import Session, wait_until
from tf2_msgs.msg import TFMessage

BIN = Path(sys.prefix) / 'bin'
NODES = ('async_slam_toolbox_node', 'sync_slam_toolbox_node', 'localization_slam_toolbox_node')
GOOD_PARAMS = 'slam_toolbox:\n  ros__parameters:\n    resolution: 0.05\n'


@pytest.fixture(scope='module')
def records():
    """Give the building loop's first 60 scans as records."""
    seq = building_loop(SCAN_360)
    geometry = geometry_of(seq.model)
    return [LaserRecord(float(t), r, geometry, LaserMount(), o)
            for t, r, o in zip(seq.stamps[:60], seq.ranges, seq.odom_poses)]


def assert_one_line(err: str, status: int, expected: int, *words: str) -> str:
    """Check stderr holds exactly one line, from slam_py, with the words; return it."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert status == expected, err
    assert 'Traceback' not in err, err
    assert len(lines) == 1, err
    assert lines[0].startswith('slam_py: '), err
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


def cli(capsys, *argv) -> tuple[int, str, str]:
    """Run the command line in-process; return status, stdout and stderr."""
    status = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def write_yaml_bomb(path: Path) -> None:
    """Write a small YAML whose aliases expand to 10**9 parameters once flattened."""
    lines = ['other:', '  ros__parameters:',
             '    a0: &a0 {x: 1, y: 2, z: 3, u: 4, v: 5, w: 6, p: 7, q: 8, r: 9, s: 10}']
    for i in range(1, 9):
        keys = ', '.join(f'k{j}: *a{i - 1}' for j in range(10))
        lines.append(f'    a{i}: &a{i} {{{keys}}}')
    lines.append('slam_toolbox:\n  ros__parameters:\n    tree: *a8')
    path.write_text('\n'.join(lines) + '\n')


# -- what each case is made of: (name, argv builder, status, words in the line) ------------

def _file(tmp_path, name, data=b''):
    path = tmp_path / name
    path.write_bytes(data)
    return path


def _binary(tmp_path, name='x.bag'):
    return _file(tmp_path, name, bytes(range(128, 256)) * 20)


PARAMS_CASES = {
    'not UTF-8 (a binary .bag)': (lambda t: _binary(t), 2, ['x.bag', 'not a text parameter']),
    'missing': (lambda t: t / 'none.yaml', 2, ['none.yaml', 'No such file']),
    'a directory': (lambda t: t, 2, ['is a folder']),
    'empty': (lambda t: _file(t, 'e.yaml'), 2, ['e.yaml', 'not a ROS 2 parameter file']),
    'not YAML': (lambda t: _file(t, 'b.yaml', b'a: [\n'), 2, ['b.yaml', 'not valid YAML']),
    'wrong type': (lambda t: _file(t, 'w.yaml', GOOD_PARAMS.replace('0.05', 'fine').encode()),
                   2, ["'resolution'", 'wrong type']),
    'huge value': (lambda t: _file(t, 'h.yaml', GOOD_PARAMS.replace('0.05', '1e308').encode()),
                   2, ["'resolution'", 'not allowed']),
    'NaN value': (lambda t: _file(t, 'n.yaml', GOOD_PARAMS.replace('0.05', '.nan').encode()),
                  2, ["'resolution'", 'not allowed']),
    'a list of 10**5 for a string': (
        lambda t: _file(t, 'l.yaml', (GOOD_PARAMS + '    map_frame: [' + '1, ' * 10**5
                                      + '1]\n').encode()), 2, ["'map_frame'", '...']),
    '10 MB of YAML': (lambda t: _file(t, 'big.yaml', GOOD_PARAMS.encode()
                                      + b'# padding\n' * 10**6), 2, ['big.yaml', 'too large']),
    'alias bomb': (lambda t: write_yaml_bomb(t / 'bomb.yaml') or t / 'bomb.yaml', 2,
                   ['bomb.yaml', 'more than 10000 parameters']),
    'self-containing alias': (
        lambda t: _file(t, 'self.yaml', b'slam_toolbox:\n  ros__parameters: &p\n    inner: *p\n'),
        2, ['self.yaml', 'nested more than']),
    'a section without ros__parameters': (
        lambda t: _file(t, 's.yaml', b'slam_toolbox:\n  resolution: 0.05\n'), 2,
        ['s.yaml', 'no ros__parameters']),
}


@pytest.mark.parametrize('case', PARAMS_CASES)
def test_params_matrix(case, tmp_path, capsys):
    """slam_py params and replay --params refuse each bad parameter file in one line."""
    make, status, words = PARAMS_CASES[case]
    path = make(tmp_path)
    got, _, err = cli(capsys, 'params', path)
    assert_one_line(err, got, status, *words)
    got, _, err = cli(capsys, 'replay', ROOT / 'test' / 'data' / 'mit-csail-head.clf',
                      '--params', path, '--out', tmp_path / 'out', '--no-progress')
    assert_one_line(err, got, status, *words)
    assert not (tmp_path / 'out').exists()  # refused before anything was written


def test_an_unreadable_parameter_file_is_named(tmp_path, capsys, monkeypatch):
    """Permission denied names the file (simulated when root, who may read anything)."""
    path = _file(tmp_path, 'locked.yaml', GOOD_PARAMS.encode())
    path.chmod(0)
    if os.geteuid() == 0:
        real_open = builtins.open

        def denied(file, *args, **kwargs):
            if os.fspath(file) == os.fspath(path):
                raise PermissionError(errno.EACCES, 'Permission denied', os.fspath(file))
            return real_open(file, *args, **kwargs)

        monkeypatch.setattr(builtins, 'open', denied)
    assert_one_line(cli(capsys, 'params', path)[2], 2, 2, 'locked.yaml', 'Permission denied')


def _truncated_log(tmp_path):
    lines = (ROOT / 'test' / 'data' / 'mit-csail-head.clf').read_text().splitlines(True)
    flaser = [i for i, line in enumerate(lines) if line.startswith('FLASER')]
    lines[flaser[3]] = lines[flaser[3]][:200] + '\n'  # cut short, as a crash leaves it
    return _file(tmp_path, 'cut.clf', ''.join(lines).encode())


def _bag(tmp_path, records, name='run', **kwargs):
    write_recording(tmp_path / name, records, **kwargs)
    return tmp_path / name


def _nan_static_bag(tmp_path, records):
    bad = [LaserRecord(r.stamp, r.ranges, r.geometry, LaserMount(np.nan, 0.0, 0.0),
                       r.odom_pose) for r in records[:5]]
    return _bag(tmp_path, bad)


REPLAY_CASES = {
    'missing recording': (lambda t, r: [t / 'none'], 2, ['none', 'no such file or folder']),
    'binary file named .bag': (lambda t, r: [_binary(t)], 2, ['x.bag', 'not a recording']),
    'empty .mcap': (lambda t, r: [_file(t, 'e.mcap')], 2, ['e.mcap', 'empty file']),
    'folder without metadata.yaml': (lambda t, r: [t], 2, ['metadata.yaml']),
    'empty text log': (lambda t, r: [_file(t, 'e.clf')], 2, ['e.clf', 'empty file']),
    'binary text log': (lambda t, r: [_binary(t, 'b.clf')], 2, ['b.clf', 'not a CARMEN']),
    'a text log that is a folder': (lambda t, r: [(t / 'd.clf').mkdir() or t / 'd.clf'], 2,
                                    ['d.clf', 'metadata.yaml']),
    '--out naming a file': (
        lambda t, r: [_bag(t, r[:5]), '--out', _file(t, 'afile')], 2, ['afile', 'not a folder']),
    '--out under a file': (
        lambda t, r: [_bag(t, r[:5]), '--out', _file(t, 'afile') / 'sub'], 2,
        ['afile/sub', 'cannot create the output folder']),
    'no such scan topic': (lambda t, r: [_bag(t, r[:5]), '--scan-topic', '/laser'], 2,
                           ['/laser', 'the recording has: /scan']),
    'a scan topic of another type': (lambda t, r: [_bag(t, r[:5]), '--scan-topic', '/tf'], 2,
                                     ['/tf is tf2_msgs/msg/TFMessage']),
    'no such odometry topic': (lambda t, r: [_bag(t, r[:5]), '--odom-topic', '/odom'], 2,
                               ['/odom', 'nav_msgs/Odometry']),
    'a laser mount with NaN': (lambda t, r: [_nan_static_bag(t, r)], 2,
                               ['/tf_static', 'NaN']),
    '--start-pose without a map': (
        lambda t, r: [_bag(t, r[:5]), '--start-pose', '1', '2', '0'], 2,
        ['--start-pose', 'give the map with --map']),
}


@pytest.mark.parametrize('case', REPLAY_CASES)
def test_replay_matrix(case, tmp_path, records, capsys):
    """slam_py replay refuses each bad recording or argument in one line, writing nothing."""
    make, status, words = REPLAY_CASES[case]
    argv = make(tmp_path, records)
    if '--out' not in argv:
        argv += ['--out', tmp_path / 'out']
    got, _, err = cli(capsys, 'replay', *argv, '--no-progress')
    assert_one_line(err, got, status, *words)
    assert not (tmp_path / 'out').exists()


CONVERT_CASES = {
    'missing log': (lambda t: [t / 'none.clf'], 2, ['none.clf', 'No such file']),
    'binary file': (lambda t: [_binary(t, 'b.log')], 2, ['b.log', 'not a CARMEN']),
    'empty file': (lambda t: [_file(t, 'e.log')], 2, ['e.log', 'empty file']),
    'a folder': (lambda t: [t], 2, ['is a folder']),
    'no readable scan': (lambda t: [_file(t, 'z.clf', b'FLASER 180 1 2 3\n')], 2,
                         ['z.clf', 'no readable scan (1 unreadable lines); nothing written']),
    'an existing --out': (lambda t: [ROOT / 'test' / 'data' / 'mit-csail-head.clf',
                                     '--out', (t / 'there').mkdir() or t / 'there'], 2,
                          ['there', 'already exists']),
}


@pytest.mark.parametrize('case', CONVERT_CASES)
def test_convert_matrix(case, tmp_path, capsys):
    """slam_py convert refuses each bad log in one line and leaves no recording behind."""
    make, status, words = CONVERT_CASES[case]
    argv = make(tmp_path)
    if '--out' not in argv:
        argv += ['--out', tmp_path / 'new']
    got, _, err = cli(capsys, 'convert', *argv)
    assert_one_line(err, got, status, *words)
    assert not (tmp_path / 'new').exists()
    assert not list(tmp_path.glob('.slam_py-writing-*'))


PLAY_CASES = {
    'missing': (lambda t: [t / 'none'], ['none', 'no such file or folder']),
    'binary file': (lambda t: [_binary(t)], ['x.bag', 'not a recording']),
    'empty file': (lambda t: [_file(t, 'e.mcap')], ['e.mcap', 'empty file']),
    'a text log': (lambda t: [ROOT / 'test' / 'data' / 'mit-csail-head.clf'],
                   ['mit-csail-head.clf', 'not a recording']),
    'a ROS 1 bag': (lambda t: [ROOT / 'test' / 'data' / 'handheld-head.bag'],
                    ['handheld-head.bag', 'a ROS 1 bag']),
    '--wait-for a topic it lacks': (
        lambda t: [ROOT / 'data' / 'mit-csail', '--wait-for', '/laser'],
        ['mit-csail', '--wait-for /laser', 'no such topic']),
}


@pytest.mark.parametrize('case', PLAY_CASES)
def test_play_matrix(case, tmp_path, capsys):
    """slam_py play refuses each bad recording or topic in one line."""
    make, words = PLAY_CASES[case]
    got, _, err = cli(capsys, 'play', *make(tmp_path))
    assert_one_line(err, got, 2, *words)


@pytest.mark.parametrize('argv', [['play', 'x', '--rate', '0'], ['play', 'x', '--rate', 'nan'],
                                  ['play', 'x', '--delay', '-1'], ['replay'], ['frobnicate']])
def test_usage_errors_end_with_status_2(argv, capsys):
    """Usage errors (argparse's): status 2, the problem on the last line, no traceback."""
    with pytest.raises(SystemExit) as stopped:
        main(argv)
    err = capsys.readouterr().err
    assert stopped.value.code == 2 and 'Traceback' not in err
    assert err.splitlines()[-1].startswith('slam_py')


# -- runtime failures while writing: the previous set stays, the file is named --------------

@pytest.fixture
def previous_set(tmp_path, records):
    """Replay once into out/; give the recording, out/ and the bytes of its files."""
    bag = _bag(tmp_path, records[:30])
    out = tmp_path / 'out'
    assert main(['replay', str(bag), '--out', str(out), '--no-progress']) == 0
    return bag, out, {p.name: p.read_bytes() for p in out.iterdir()}


def assert_untouched(out: Path, before: dict) -> None:
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_a_full_disk_names_the_file_and_keeps_the_previous_set(previous_set, capsys,
                                                               monkeypatch):
    """ENOSPC on the third file: status 1, the file named, the previous set byte for byte."""
    bag, out, before = previous_set
    capsys.readouterr()
    calls = []
    real_fsync = os.fsync

    def full(fd):
        calls.append(fd)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_fsync(fd)

    monkeypatch.setattr(os, 'fsync', full)
    got, _, err = cli(capsys, 'replay', bag, '--out', out, '--no-progress')
    assert_one_line(err, got, 1, f'{out}/map.png', 'No space left on device',
                    'previous outputs', 'untouched')
    assert_untouched(out, before)


def test_a_second_interrupt_while_writing_keeps_the_previous_set(previous_set, capsys,
                                                                 monkeypatch):
    """Ctrl-C while the files are written: status 130 and the previous set untouched."""
    bag, out, before = previous_set
    capsys.readouterr()

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr('slam_py.replay.write_tum', interrupted)
    got, _, err = cli(capsys, 'replay', bag, '--out', out, '--no-progress')
    assert_one_line(err, got, 130, 'interrupted while writing', 'untouched')
    assert_untouched(out, before)


def test_an_interrupt_while_the_set_is_moved_in_waits_for_the_whole_set(tmp_path,
                                                                        monkeypatch):
    """SIGINT during the renames is held until every file is in place, then delivered."""
    stage = outputs.OutputSet(tmp_path / 'out', ('a', 'b', 'c'))
    real_replace = os.replace
    moved = []
    # Python's own SIGINT handler, whatever the runner set (a run started in the background
    # inherits SIGINT ignored, and an ignored signal is rightly never delivered)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)

    def replace(src, dst):
        if not moved:
            signal.raise_signal(signal.SIGINT)  # as a second Ctrl-C would arrive
        moved.append(Path(dst).name)
        real_replace(src, dst)

    try:
        with pytest.raises(KeyboardInterrupt):
            with stage:
                for name in 'abc':
                    outputs.write_atomic(stage.staging / name, name.encode())
                monkeypatch.setattr(os, 'replace', replace)
    finally:
        monkeypatch.undo()
        signal.signal(signal.SIGINT, previous)
    assert moved == ['a', 'b', 'c']
    assert sorted(p.name for p in (tmp_path / 'out').iterdir()) == ['a', 'b', 'c']


def test_a_new_set_removes_the_members_the_old_one_had(previous_set, tmp_path, records,
                                                       capsys):
    """A run that maps nothing leaves no map of the previous run beside its trajectory."""
    _, out, _ = previous_set
    geometry = ScanGeometry(-np.pi, 2 * np.pi / 360, 0.1, 30.0)
    empty = [LaserRecord(r.stamp, np.full(360, np.nan), geometry, LaserMount(), r.odom_pose)
             for r in records[:5]]
    bag = _bag(tmp_path, empty, name='blank')
    assert main(['replay', str(bag), '--out', str(out), '--no-progress']) == 0
    names = {p.name for p in out.iterdir()}
    assert names == {'trajectory.tum', 'posegraph.npz', 'report.json'} < set(OUTPUTS)


def test_convert_on_a_full_disk_leaves_nothing(tmp_path, capsys, monkeypatch):
    """A write error while converting: status 1, --out named, no half recording."""
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr('slam_py.fileio.bags._write_records', full)
    got, _, err = cli(capsys, 'convert', ROOT / 'test' / 'data' / 'mit-csail-head.clf',
                      '--out', tmp_path / 'new')
    assert_one_line(err, got, 1, 'new', 'No space left on device')
    assert list(tmp_path.iterdir()) == []


# -- nothing lost in silence --------------------------------------------------------------

def corrupt_chunk(mcap: Path, message: int, *, chunk: int = 0, silent: bool = True) -> None:
    """
    Overwrite 16 bytes of a chunk at its message-th message record (0: the first).

    silent: the bytes end inside the record's length, leaving its top byte (zero): the
    record seems to run to the chunk's end, and rosbags reads no more of the chunk without
    a word. Otherwise the bytes start at the record: a length no reader can take.
    """
    reader = McapReader(mcap)
    reader.open()
    chunk = reader.chunks[chunk]
    reader.close()
    data = bytearray(mcap.read_bytes())
    # a chunk record: opcode, length, 3 x u64 + u32 header, compression string, data length
    start = chunk.chunk_start_offset + 9 + 40 + len(chunk.compression)
    offset = start
    seen = -1
    while True:  # records inside: opcode (1), length (8), body; messages have opcode 5
        seen += data[offset] == 5
        if seen == message:
            break
        (length,) = struct.unpack_from('<Q', data, offset + 1)
        offset += 9 + length
    start = offset - 8 if silent else offset
    data[start:start + 16] = b'\xff' * 16
    mcap.write_bytes(bytes(data))


def test_the_reported_damaged_chunk_is_counted_per_topic(tmp_path):
    """16 bad bytes in the bundled recording's first chunk: 626 scans lost, and counted."""
    bag = tmp_path / 'mit-csail'
    bag.mkdir()
    for name in ('metadata.yaml', 'mit-csail.mcap'):
        (bag / name).write_bytes((ROOT / 'data' / 'mit-csail' / name).read_bytes())
    corrupt_chunk(bag / 'mit-csail.mcap', 2)  # /tf_static, /tf, then the first scan
    with BagReader(bag) as reader:
        scans = sum(1 for _ in reader.records())
        counts = reader.message_counts()
    assert counts['/scan'] == {'listed': 1988, 'read': 1362}  # the issue's numbers
    assert counts['/tf']['read'] < 1988 and scans <= 1362


@pytest.mark.parametrize('kind', ['rosbag2 metadata.yaml', 'mcap summary', 'sqlite3',
                                  'ROS 1 index'])
def test_every_kind_of_recording_lists_its_counts(kind, tmp_path, records):
    """The counts compared with what was read come from each kind of recording's index."""
    storage = {'sqlite3': 'sqlite3', 'ROS 1 index': 'ros1'}.get(kind, 'mcap')
    bag = _bag(tmp_path, records[:12], name='run.bag' if storage == 'ros1' else 'run',
               storage=storage)
    if kind == 'mcap summary':  # the bare file, without the folder's metadata.yaml
        bag = next(bag.glob('*.mcap'))
    with BagReader(bag) as reader:
        assert sum(1 for _ in reader.records()) == 12
        counts = reader.message_counts()
    assert counts == {'/scan': {'listed': 12, 'read': 12}, '/tf': {'listed': 12, 'read': 12},
                      '/tf_static': {'listed': 1, 'read': 1}}


def test_a_damaged_chunk_replays_what_it_can_with_a_warning(tmp_path, records, capsys,
                                                            caplog):
    """The replay ends 0 with what was readable, and says per topic what was lost."""
    bag = _bag(tmp_path, records)
    corrupt_chunk(next(bag.glob('*.mcap')), 42)  # /tf_static, then /tf and /scan pairs
    got, out, err = cli(capsys, 'replay', bag, '--out', tmp_path / 'out', '--no-progress')
    assert got == 0 and err == ''
    report = json.loads((tmp_path / 'out' / 'report.json').read_text())
    assert f"{report['messages_lost']} messages the recording lists could not be read" in out
    lost = report['messages']['/scan']
    assert lost['listed'] == 60 and 0 < lost['read'] < 60
    assert lost['lost'] == 60 - lost['read'] and report['messages_lost'] > lost['lost']
    warned = [r.getMessage() for r in caplog.records if '/scan' in r.getMessage()]
    assert any(f"{lost['lost']} of the 60 messages" in w and 'could not be read' in w
               for w in warned), warned


def test_a_recording_cut_short_is_refused(tmp_path, records, capsys):
    """An mcap file cut in half: one line, status 2, nothing written."""
    bag = _bag(tmp_path, records)
    mcap = next(bag.glob('*.mcap'))
    data = mcap.read_bytes()
    mcap.write_bytes(data[:len(data) // 2])
    got, _, err = cli(capsys, 'replay', bag, '--out', tmp_path / 'out', '--no-progress')
    assert_one_line(err, got, 2, str(bag), 'damaged or cut short')
    assert not (tmp_path / 'out').exists()


def test_damage_before_the_first_scan_stops_with_nothing_written(tmp_path, records, capsys):
    """Bytes no reader can take in the first chunk: status 2, where it stopped, no files."""
    bag = _bag(tmp_path, records)
    corrupt_chunk(next(bag.glob('*.mcap')), 5, silent=False)
    got, _, err = cli(capsys, 'replay', bag, '--out', tmp_path / 'out', '--no-progress')
    assert_one_line(err, got, 2, str(bag), 'the recording is damaged after 0 of 1 /tf_static',
                    'unreadable data')
    assert not (tmp_path / 'out').exists()


def test_damage_among_the_scans_keeps_what_came_before(tmp_path, capsys):
    """Damage in the third chunk: the scans before it are mapped and written, status 2."""
    n = 40_000  # 160 kB scans: a few per 1 MiB chunk
    inc = 2 * np.pi / n
    geometry = ScanGeometry(-np.pi, inc, 0.1, 30.0, -np.pi + inc * (n - 1))
    angles = geometry.beam_angles(n)
    ranges = 3.0 + np.cos(3 * angles)  # a room with a shape to match against
    recs = [LaserRecord(float(i), ranges, geometry, LaserMount(), None) for i in range(20)]
    bag = _bag(tmp_path, recs)
    mcap = next(bag.glob('*.mcap'))
    reader = McapReader(mcap)
    reader.open()
    assert len(reader.chunks) >= 3
    before = sum(c.channel_count.get(1, 0) for c in reader.chunks[:2])
    reader.close()
    corrupt_chunk(mcap, 0, chunk=2, silent=False)
    got, _, err = cli(capsys, 'replay', bag, '--out', tmp_path / 'out', '--no-progress',
                      '--no-odometry')
    line = assert_one_line(err, got, 2, f'damaged after {before} of 20 /scan messages',
                           f'stopped there: the outputs in {tmp_path / "out"} hold the '
                           f'{before} scans read before')
    report = json.loads((tmp_path / 'out' / 'report.json').read_text())
    assert report['scans_read'] == before and report['stopped'] in line
    assert (tmp_path / 'out' / 'trajectory.tum').exists()


def test_unreadable_lines_are_counted_in_words(tmp_path, capsys, caplog):
    """A line cut short is named by its line number and kind, counted in report.json."""
    log = _truncated_log(tmp_path)
    got, _, err = cli(capsys, 'replay', log, '--out', tmp_path / 'out', '--no-progress')
    assert got == 0
    report = json.loads((tmp_path / 'out' / 'report.json').read_text())
    assert report['unreadable_lines']['count'] == 1 and report['scans_read'] == 9
    text = ' '.join(r.getMessage() for r in caplog.records)
    assert 'list index out of range' not in text
    assert f"cut.clf:{report['unreadable_lines']['first'][0]}: skipped an unreadable line: " \
        'a FLASER line cut short' in text


def test_odometry_with_nan_is_skipped_and_counted(tmp_path, records, capsys, caplog):
    """Scans whose odometry is NaN are not mapped, and the report and a warning say so."""
    bad = [LaserRecord(r.stamp, r.ranges, r.geometry, r.mount,
                       np.array([np.nan, 0.0, 0.0]) if 10 <= i < 20 else r.odom_pose)
           for i, r in enumerate(records[:40])]
    bag = _bag(tmp_path, bad)
    got, _, err = cli(capsys, 'replay', bag, '--out', tmp_path / 'out', '--no-progress')
    assert got == 0 and err == ''
    report = json.loads((tmp_path / 'out' / 'report.json').read_text())
    assert report['scans_read'] == 40 and report['scans_accepted'] >= 5
    assert any('10 odometry samples with NaN' in r.getMessage() for r in caplog.records)


def test_a_scan_of_100000_beams_is_mapped(tmp_path, capsys):
    """Huge scans are slow, not refused: each is read and mapped."""
    n = 100_000
    inc = 2 * np.pi / n
    geometry = ScanGeometry(-np.pi, inc, 0.1, 30.0, -np.pi + inc * (n - 1))
    recs = [LaserRecord(float(i), np.full(n, 4.0), geometry, LaserMount(),
                        np.array([0.6 * i, 0.0, 0.0])) for i in range(3)]
    bag = _bag(tmp_path, recs)
    got, _, err = cli(capsys, 'replay', bag, '--out', tmp_path / 'out', '--no-progress')
    assert got == 0 and err == ''
    report = json.loads((tmp_path / 'out' / 'report.json').read_text())
    assert report['scans_read'] == 3 and report['scans_accepted'] == 3


# -- --debug, --version, help ---------------------------------------------------------------

def test_debug_adds_the_traceback(tmp_path, capsys):
    """--debug (before or after the subcommand) prints the traceback, then the line."""
    path = _binary(tmp_path)
    for argv in (['--debug', 'params', path], ['params', path, '--debug']):
        got, _, err = cli(capsys, *argv)
        assert got == 2 and 'Traceback' in err
        assert err.splitlines()[-1].startswith('slam_py: ') and 'x.bag' in err.splitlines()[-1]


def test_version_is_the_package_version(capsys):
    """slam_py --version prints the version package.xml declares."""
    xml = (ROOT / 'package.xml').read_text()
    version = xml.split('<version>')[1].split('</version>')[0]
    with pytest.raises(SystemExit) as done:
        main(['--version'])
    assert done.value.code == 0
    assert capsys.readouterr().out.strip() == f'slam_py {version}'


def test_help_lists_every_format_and_the_defaults(capsys):
    """The help of replay names every input format (CoreSLAM .dat too) and the defaults."""
    with pytest.raises(SystemExit):
        main(['replay', '--help'])
    text = ' '.join(capsys.readouterr().out.split())
    for word in ('.mcap', '.db3', 'ROS 1 .bag', 'CARMEN .clf/.log', 'DP-SLAM .log',
                 'MRPT .laser2d.txt', 'CoreSLAM .dat', '(default: slam_py_out)',
                 '(default: /scan)', 'Exit status'):
        assert word in text, word


# -- the installed executables --------------------------------------------------------------

def run_exe(name: str, *args, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / name), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@pytest.mark.parametrize('argv,status,words', [
    (['params', 'test/data/handheld-head.bag'], 2, ['handheld-head.bag', 'not a text']),
    (['replay', 'data/none', '--no-progress'], 2, ['data/none', 'no such file or folder']),
    (['convert', 'test/data/handheld-head.bag', '--out', 'x'], 2, ['not a CARMEN']),
    (['play', 'test/data/handheld-head.bag'], 2, ['a ROS 1 bag']),
])
def test_the_slam_py_executable(argv, status, words):
    """The installed slam_py: one line, the status, no traceback."""
    done = run_exe('slam_py', *argv)
    assert_one_line(done.stderr, done.returncode, status, *words)
    assert not (ROOT / 'x').exists()


NODE_CASES = {
    'not UTF-8': (lambda t: _binary(t), ['x.bag', 'not a text parameter file']),
    'rcl cannot parse it': (
        lambda t: _file(t, 'mixed.yaml', GOOD_PARAMS.replace('0.05', '[1, "a"]').encode()),
        ['mixed.yaml', 'rcl cannot parse the parameter file', 'same type']),
    'not YAML': (lambda t: _file(t, 'b.yaml', b'a: [\n'), ['b.yaml', 'not valid YAML']),
    'missing': (lambda t: t / 'none.yaml', ['none.yaml', 'No such file']),
    'out of range': (lambda t: _file(t, 'r.yaml', GOOD_PARAMS.replace('0.05', '-1').encode()),
                     ["'resolution'", 'not allowed']),
    '10 MB of YAML': (lambda t: _file(t, 'big.yaml', GOOD_PARAMS.encode()
                                      + b'# padding\n' * 10**6), ['big.yaml', 'too large']),
}


@pytest.mark.parametrize('exe', NODES)
@pytest.mark.parametrize('case', NODE_CASES)
def test_node_matrix(exe, case, tmp_path):
    """Every node executable refuses a bad parameter file in one line: no RCLError trace."""
    make, words = NODE_CASES[case]
    done = run_exe(exe, '--ros-args', '--params-file', make(tmp_path))
    line = assert_one_line(done.stderr, done.returncode, 2, 'refusing to start', *words)
    assert 'RCLError' not in done.stderr and '.c:' not in line


def test_node_debug_adds_the_traceback(tmp_path):
    """--debug before --ros-args shows the traceback of a refusal too."""
    done = run_exe(NODES[0], '--debug', '--ros-args', '--params-file', _binary(tmp_path))
    assert done.returncode == 2 and 'Traceback' in done.stderr
    assert done.stderr.splitlines()[-1].startswith('slam_py: refusing to start: ')


# -- the one handler, and the node's own inputs ---------------------------------------------

@pytest.mark.parametrize('error,status,line', [
    (ValueError('a bug'), 1, 'unexpected error: ValueError: a bug (--debug shows the traceback)'),
    (FileNotFoundError(errno.ENOENT, 'No such file or directory', 'x.yaml'), 2,
     'x.yaml: No such file or directory'),
    (OSError(errno.ENOSPC, 'No space left on device'), 1,
     'No space left on device (--debug shows the traceback)'),
    (KeyboardInterrupt(), 130, 'interrupted'),
    (MemoryError(), 1, 'out of memory (--debug shows the traceback)'),
])
def test_run_guarded_makes_every_error_one_line(error, status, line, capsys):
    """Whatever escapes, the entry points print one line and return its status."""
    def body():
        raise error

    assert run_guarded(body) == status
    assert capsys.readouterr().err == f'slam_py: {line}\n'


def test_the_node_ignores_transforms_with_nan_and_says_so():
    """A /tf with NaN is counted and warned about, never put in the TF buffer."""
    session = Session()
    try:
        node = session.add(SlamToolboxNode('async', context=session.context))
        pub = session.listener.create_publisher(TFMessage, '/tf', TF_QOS)
        t = TransformStamped()
        t.header.frame_id, t.child_frame_id = 'odom', 'base_footprint'
        t.transform.translation.x = float('nan')
        t.transform.rotation.w = 1.0
        assert wait_until(lambda: pub.get_subscription_count() > 0, 10.0)
        pub.publish(TFMessage(transforms=[t]))
        assert wait_until(lambda: node.stats['transforms_not_finite'] >= 1, 10.0)
        assert node.tf_buffer.latest_stamp() is None
    finally:
        session.close()
