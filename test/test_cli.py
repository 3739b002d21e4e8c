"""The slam_py command: params, convert then replay, and its error handling."""

from conftest import CONFIG_DIR
import numpy as np
from slam_py.cli import main
from slam_py.sim.lidar import LidarModel
from slam_py.sim.scenarios import building_loop

DUKE_LIDAR = LidarModel(181, np.pi, 0.1, 8.19, 0.01)  # loop5.log's SICK: 181 beams, 1 deg


def write_duke_log(path):
    """Write the building loop as a DP-SLAM log (Odometry / Laser line pairs, no stamps)."""
    seq = building_loop(DUKE_LIDAR)
    lines = []
    for odom, ranges in zip(seq.odom_poses, np.nan_to_num(seq.ranges, posinf=8.19)):
        lines.append('Odometry {:.6f} {:.6f} {:.6f}\n'.format(*odom))
        lines.append(f'Laser {len(ranges)} ' + ' '.join(f'{r:.6f}' for r in ranges) + '\n')
    path.write_text(''.join(lines))
    return len(seq.stamps)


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
    log = tmp_path / 'loop.log'
    scans = write_duke_log(log)
    bag = tmp_path / 'duke'
    assert main(['convert', str(log), '--out', str(bag), '--storage', 'sqlite3']) == 0
    assert f'{scans} scans written' in capsys.readouterr().out
    assert main(['replay', str(bag), '--out', str(tmp_path / 'a'), '--no-progress']) == 0
    assert main(['replay', str(log), '--out', str(tmp_path / 'b'), '--no-progress']) == 0
    a = np.loadtxt(tmp_path / 'a' / 'trajectory.tum')
    b = np.loadtxt(tmp_path / 'b' / 'trajectory.tum')
    assert a.shape == b.shape and len(a) > 50
    # the same scans mapped to the same poses, to a centimetre (columns: stamp x y ... qz qw)
    np.testing.assert_allclose(a[:, [0, 1, 2, 6, 7]], b[:, [0, 1, 2, 6, 7]], atol=0.01)
