"""The slam_py command: params, convert then replay, and its error handling."""

from conftest import CONFIG_DIR, ROOT
from slam_py.cli import main

DUKE = ROOT.parent / 'shared' / 'datasets' / 'dpslam_duke' / 'loop5.log'


def test_params_prints_every_parameter(capsys):
    """`slam_py params` validates a file and lists each parameter with its range."""
    assert main(['params', str(CONFIG_DIR / 'mapper_params_offline.yaml')]) == 0
    out = capsys.readouterr().out
    assert 'tf_buffer_duration' in out and '14400.0' in out and '(changed)' in out
    assert '# loop closure' in out


def test_params_refuses_a_bad_file(tmp_path, capsys):
    """A bad value ends with status 2 and the parameter named."""
    path = tmp_path / 'bad.yaml'
    path.write_text('slam_toolbox:\n  ros__parameters:\n    resolution: -1.0\n')
    assert main(['params', str(path)]) == 2
    assert "'resolution'" in capsys.readouterr().err


def test_convert_then_replay(tmp_path, capsys):
    """A text log converted to a recording replays like the log itself."""
    bag = tmp_path / 'duke'
    assert main(['convert', str(DUKE), '--out', str(bag), '--storage', 'sqlite3']) == 0
    assert '551 scans written' in capsys.readouterr().out
    assert main(['replay', str(bag), '--out', str(tmp_path / 'a'), '--no-progress']) == 0
    assert main(['replay', str(DUKE), '--out', str(tmp_path / 'b'), '--no-progress']) == 0
    a = (tmp_path / 'a' / 'trajectory.tum').read_text().splitlines()
    b = (tmp_path / 'b' / 'trajectory.tum').read_text().splitlines()
    assert len(a) == len(b) > 50
    assert a[-1].split()[1][:4] == b[-1].split()[1][:4]  # same final x to a centimetre
