"""slam_py replay in mode localization: a recording localized on a saved map, into files."""

import json

from conftest import CONFIG_DIR
import numpy as np
import pytest
from slam_py.cli import main
from slam_py.core.scan import LaserMount
from slam_py.fileio.bags import write_recording
from slam_py.fileio.logs import LaserRecord
from slam_py.fileio.posegraph import read_pose_graph
from slam_py.sim.lidar import SCAN_360
from slam_py.sim.scenarios import building_loop, geometry_of, kidnapped_run, second_run

LOCALIZATION_YAML = str(CONFIG_DIR / 'mapper_params_localization.yaml')


def records_of(seq):
    geometry = geometry_of(seq.model)
    return [LaserRecord(float(t), r, geometry, LaserMount(), o)
            for t, r, o in zip(seq.stamps, seq.ranges, seq.odom_poses)]


def read_tum(path):
    rows = np.loadtxt(path).reshape(-1, 8)
    return rows[:, 0], rows[:, 1:3]


@pytest.fixture(scope='module')
def saved(tmp_path_factory):
    """Map the building loop with slam_py replay; give the folder of its outputs."""
    folder = tmp_path_factory.mktemp('mapped')
    bag = folder / 'loop.mcap'
    write_recording(bag, records_of(building_loop(SCAN_360)), storage='mcap')
    assert main(['replay', str(bag), '--out', str(folder / 'out'), '--no-progress']) == 0
    return folder / 'out' / 'posegraph.npz'


def test_a_recording_is_localized_on_the_saved_map(saved, tmp_path, capsys):
    """--params localization.yaml --map --start-pose: the trajectory in the map's frame."""
    before = saved.read_bytes()
    run = second_run(SCAN_360)
    bag = tmp_path / 'second.mcap'
    write_recording(bag, records_of(run), storage='mcap')
    out = tmp_path / 'loc'
    x, y, theta = run.true_poses[0]
    assert main(['replay', str(bag), '--params', LOCALIZATION_YAML, '--map', str(saved),
                 '--start-pose', str(x), str(y), str(theta), '--out', str(out),
                 '--no-progress']) == 0
    assert 'localized on' in capsys.readouterr().out
    stamps, xy = read_tum(out / 'trajectory.tum')
    index = np.searchsorted(run.stamps, stamps - 1e-6)
    errors = np.hypot(*(xy - run.true_poses[index][:, :2]).T)
    assert len(stamps) > 100 and np.sqrt((errors ** 2).mean()) <= 0.05
    report = json.loads((out / 'report.json').read_text())
    assert report['mode'] == 'localization' and report['lost'] == 0
    assert report['scans_localized'] == len(stamps) == len(report['scans'])
    assert all({'stamp', 'ms', 'response', 'state'} <= set(s) for s in report['scans'])
    assert report['timing']['process_scan']['p95_ms'] > 0
    assert report['buffer_peak'] <= report['scan_buffer_size'] == 3
    assert (out / 'map.png').stat().st_size > 0 and not (out / 'posegraph.npz').exists()
    assert saved.read_bytes() == before


def test_lost_and_recovered_events_are_reported(saved, tmp_path):
    """A kidnapped run: report.json holds the lost and the recovered event."""
    run, k = kidnapped_run(SCAN_360)
    bag = tmp_path / 'kidnapped.mcap'
    write_recording(bag, records_of(run), storage='mcap')
    x, y, theta = run.true_poses[0]
    out = tmp_path / 'loc'
    assert main(['replay', str(bag), '--params', LOCALIZATION_YAML, '--map', str(saved),
                 '--start-pose', str(x), str(y), str(theta), '--out', str(out),
                 '--no-progress']) == 0
    report = json.loads((out / 'report.json').read_text())
    assert [e['event'] for e in report['events']][:2] == ['lost', 'recovered']
    assert report['lost'] >= 1 and report['recovered'] >= 1
    assert report['events'][1]['stamp'] - run.stamps[k] <= 5.0
    assert any(s['state'] == 'lost' for s in report['scans'])


def test_mapping_with_a_map_continues_it(saved, tmp_path):
    """Mode mapping with --map: the saved graph is continued, its nodes kept."""
    run = second_run(SCAN_360)
    bag = tmp_path / 'second.mcap'
    write_recording(bag, records_of(run), storage='mcap')
    out = tmp_path / 'continued'
    x, y, theta = run.true_poses[0]
    assert main(['replay', str(bag), '--map', str(saved), '--start-pose', str(x), str(y),
                 str(theta), '--out', str(out), '--no-progress']) == 0
    old, new = read_pose_graph(saved), read_pose_graph(out / 'posegraph.npz')
    assert len(new) > len(old) + 50
    np.testing.assert_allclose(new.poses[len(old)][:2], run.true_poses[0][:2], atol=0.1)


def test_localization_without_a_map_is_refused(tmp_path, capsys):
    """Mode localization needs map_file_name: one line naming it, status 2."""
    bag = tmp_path / 'second.mcap'
    write_recording(bag, records_of(second_run(SCAN_360))[:5], storage='mcap')
    params = tmp_path / 'loc.yaml'
    params.write_text('slam_toolbox:\n  ros__parameters:\n    mode: localization\n')
    assert main(['replay', str(bag), '--params', str(params), '--out', str(tmp_path / 'o'),
                 '--no-progress']) == 2
    assert 'map_file_name' in capsys.readouterr().err
    assert main(['replay', str(bag), '--params', str(params), '--map', str(tmp_path / 'none'),
                 '--out', str(tmp_path / 'o'), '--no-progress']) == 2
    assert 'none.npz' in capsys.readouterr().err
