"""slam_py tune, explain and batch replays: local workers and Ray, errors, re-runs."""

import json
import os
import re
import time

import numpy as np
import pytest
from slam_py import batch
from slam_py.batch import Job, RowRecords, run_batch, run_job, STATUS_TIMEOUT
from slam_py.cli import main
from slam_py.explain import explain
from slam_py.sim.scenarios import (
    corridor_revisit, write_offset_revisits, write_sim_recording)
from slam_py.tune import parse_vary, summarize, tune

# Only the loop search radius decides the loop count here: the revisit runs 1.4 m beside
# the first leg, and every candidate's fine response is far above both thresholds.
VARY = {'loop_search_maximum_distance': [1.0, 3.0],
        'loop_match_minimum_response_fine': [0.4, 0.45]}
TIMING = ('scan_ms_median', 'scan_ms_p95', 'wall_s')


@pytest.fixture(scope='module')
def recordings(tmp_path_factory):
    """Write two small runs of the offset revisit (two seeds) with their ground truth."""
    return write_offset_revisits(tmp_path_factory.mktemp('recordings'))


@pytest.fixture(scope='module')
def local_sweep(recordings, tmp_path_factory):
    """Run the 2 x 2 sweep over both recordings in two local worker processes."""
    bags, truths = recordings
    out = tmp_path_factory.mktemp('local')
    return out, tune(bags, VARY, out, ground_truth=truths, workers=2, progress=False)


@pytest.fixture(scope='module')
def local_ray():
    """Start one local Ray instance with 2 CPUs for the module; shut it down after."""
    from slam_py.batch import ray_init
    ray = ray_init('local', 2)
    assert ray.cluster_resources().get('CPU') == 2
    yield ray
    ray.shutdown()
    assert not ray.is_initialized()


def _comparable(lines):
    return [{k: v for k, v in line.items() if k not in TIMING} for line in lines]


def test_local_sweep_measures_every_setting(local_sweep):
    """Every grid point and the default run, per recording, with loops, ATE and files."""
    out, found = local_sweep
    lines = found['lines']
    assert len(lines) == 2 * (1 + 4)
    assert all(line['status'] == 'ok' for line in lines), lines
    for line in lines:
        narrow = line['loop_search_maximum_distance'] == 1.0
        assert (line['loops_accepted'] == 0) == narrow
        assert line['ate_m'] < 0.05 and line['rpe_1m_m'] < 0.05
        assert 0.5 < line['map_sharpness'] <= 1.0
        assert line['scan_ms_median'] > 0 and line['scan_ms_p95'] >= line['scan_ms_median']
        if not narrow:
            assert line['loop_residual_max_m'] < 0.1
    defaults = [line for line in lines if line['default']]
    assert len(defaults) == 2 and all(line['agreement_m'] == pytest.approx(0.0, abs=1e-9)
                                      for line in defaults)
    header = (out / 'results.csv').read_text().splitlines()[0].split(',')
    assert {'loop_search_maximum_distance', 'loops_accepted', 'ate_m', 'rpe_1m_m',
            'map_sharpness', 'agreement_m', 'scan_ms_p95'} <= set(header)
    on_disk = json.loads((out / 'results.json').read_text())
    assert len(on_disk['rows']) == len(lines)
    for name in VARY:
        assert (out / f'plot_{name}.png').read_bytes().startswith(b'\x89PNG')
    for line in lines:  # each run's replay outputs are kept, for slam_py explain
        assert (out / 'runs' / line['run'] / 'report.json').exists()


def test_summary_names_the_parameter_that_changed_the_loops(local_sweep):
    """Only the search radius changes the loop count; the summary says so, with numbers."""
    out, found = local_sweep
    summary = found['summary']
    loops = [line for line in summary if line.startswith('loop closures')]
    assert len(loops) == 1, summary
    assert re.match(r'loop closures 0 -> [1-9]\d* when loop_search_maximum_distance goes '
                    r'1 -> 3; ATE \d\.\d{3} -> \d\.\d{3} m', loops[0]), loops[0]
    assert not any('when loop_match_minimum_response_fine goes' in line for line in summary)
    assert any(line.startswith('no change') and 'loop_match_minimum_response_fine' in line
               for line in summary), summary
    assert (out / 'summary.txt').read_text().splitlines() == summary


def test_without_ground_truth_the_summary_uses_the_default_run(local_sweep):
    """With no ATE, the trajectory's distance from the default run is the error measure."""
    lines = [dict(line, ate_m=None, rpe_1m_m=None) for line in local_sweep[1]['lines']]
    summary = summarize(lines, VARY)
    assert summary[0].startswith('loop closures 0 -> ') and 'difference from the default run' \
        in summary[0] and 'when loop_search_maximum_distance goes 1 -> 3' in summary[0]
    wide = [line for line in lines if line['loop_search_maximum_distance'] == 3.0]
    assert all(line['agreement_m'] < 1e-6 for line in wide)  # the default run's settings


def test_explain_measures_link_distances_from_the_pose_graph(local_sweep, capsys):
    """A run whose refused candidates lay too far from their chains: distances and the fix."""
    out, found = local_sweep
    line = next(ln for ln in found['lines'] if ln.get('rejected_link_distance'))
    assert main(['explain', str(out / 'runs' / line['run'])]) == 0
    text = capsys.readouterr().out
    assert f"link_distance: refused {line['rejected_link_distance']}; parameter " \
        'link_scan_maximum_distance' in text
    far = [float(v) for v in re.findall(r'closest chain scan ([\d.]+) m away', text)]
    assert far and all(d > 1.5 for d in far)  # beyond the default 1.5 m, as the gate said


def test_local_ray_gives_the_same_table(local_sweep, local_ray, recordings, tmp_path):
    """The same sweep as Ray tasks on 2 CPUs: the same rows, timings aside."""
    bags, truths = recordings
    found = tune(bags, VARY, tmp_path, ground_truth=truths, workers=2, ray_address='local',
                 progress=False)
    assert local_ray.is_initialized()  # the module's instance was used, and left running
    assert _comparable(found['lines']) == _comparable(local_sweep[1]['lines'])
    pids = {row['pid'] for row in found['rows']}  # Ray's workers, not this process
    assert all(isinstance(p, int) for p in pids) and os.getpid() not in pids


def test_a_run_that_raises_is_a_row_and_a_rerun_skips_finished_rows(recordings, tmp_path):
    """A damaged recording's runs are rows with its error; the good runs are not run again."""
    bags, _ = recordings
    broken = tmp_path / 'broken'
    broken.mkdir()
    mcap = next(bags[0].glob('*.mcap'))
    (broken / mcap.name).write_bytes(mcap.read_bytes()[:5000])
    (broken / 'metadata.yaml').write_bytes((bags[0] / 'metadata.yaml').read_bytes())
    vary = {'loop_search_maximum_distance': [3.0]}
    first = tune([bags[0], broken], vary, tmp_path / 'out', workers=2, progress=False)
    by_bag = {line['bag']: line for line in first['lines'] if line['default']}
    assert by_bag['room0']['status'] == 'ok' and by_bag['room0']['loops_accepted'] >= 1
    assert by_bag['broken']['status'] == 'error'
    assert 'broken' in by_bag['broken']['error'] and '\n' not in by_bag['broken']['error']
    assert any('failed' in line for line in first['summary'])
    again = tune([bags[0], broken], vary, tmp_path / 'out', workers=2, progress=False)
    skipped = {row['key']: row['skipped'] for row in again['rows']}
    assert skipped[by_bag['room0']['run']] is True  # recorded and finished: reused
    assert skipped[by_bag['broken']['run']] is False  # failed: run again
    assert _comparable(again['lines']) == _comparable(first['lines'])


def test_a_run_past_its_time_limit_is_a_row(recordings, tmp_path):
    """A time limit stops the run in its worker; the row says so."""
    bags, _ = recordings
    from slam_py.tune import replay_spec
    spec = replay_spec(bags[0], tmp_path / 'run', measure=True)
    rows = run_batch([Job('slow', 'slam_py.tune:measure_task', spec, 0.05)],
                     records=RowRecords(tmp_path / 'rows'), workers=1, progress=False)
    assert rows[0]['status'] == STATUS_TIMEOUT and 'timed out after 0.05 s' in rows[0]['error']
    assert json.loads((tmp_path / 'rows' / 'slow.json').read_text())['status'] == STATUS_TIMEOUT


def test_a_run_past_its_limit_is_a_timeout_row_even_if_the_alarm_is_lost(monkeypatch):
    """A task that keeps the alarm (a handler that catches everything) still times out."""
    def keeps_the_alarm(job):
        end = time.perf_counter() + 0.2
        while time.perf_counter() < end:
            try:
                time.sleep(0.01)
            except BaseException:  # the alarm is lost here, on purpose
                pass
        return {'done': True}

    monkeypatch.setattr(batch, '_task', lambda name: keeps_the_alarm)
    row = run_job(Job('lost', 'slam_py.tune:measure_task', {}, 0.05))
    assert row['status'] == STATUS_TIMEOUT and row['result'] is None
    assert row['error'] == 'timed out after 0.05 s' and row['elapsed_s'] > 0.05
    monkeypatch.setattr(batch, '_task', lambda name: lambda job: {'done': True})
    assert run_job(Job('quick', 'slam_py.tune:measure_task', {}, 5.0))['status'] == 'ok'


@pytest.mark.parametrize('vary, problem', [
    ('no_such_parameter=1,2', "'no_such_parameter' is not a slam_py parameter"),
    ('loop_search_maximum_distance=2,-1', "'loop_search_maximum_distance': value -1.0 is "
                                          'not allowed; allowed [0, 1000]'),
    ('do_loop_closing=yes,maybe', "'do_loop_closing': value 'maybe' has the wrong type"),
    ('loop_search_space_resolution=0.05,5', 'must be at most half of'),
    ('solver_plugin=a,b', 'no effect in slam_py'),
    ('resolution', 'is not NAME=V1,V2'),
])
def test_vary_is_validated_before_any_run(recordings, tmp_path, capsys, vary, problem):
    """A bad --vary ends at once with one line naming it; nothing runs."""
    bags, _ = recordings
    status = main(['tune', str(bags[0]), '--vary', vary, '--out', str(tmp_path / 'o'),
                   '--no-progress'])
    err = capsys.readouterr().err
    assert status == 2 and problem in err and err.count('\n') == 1, err
    assert not (tmp_path / 'o').exists()


def test_vary_values_keep_their_types():
    """Values are read as a parameter file would give them, then checked by the contract."""
    varied = parse_vary(['do_loop_closing=true,false', 'scan_buffer_size=5,10',
                         'loop_search_maximum_distance=2,4.5',
                         'ceres_loss_function=None,HuberLoss', 'resolution=1e-2,5E-2'])
    assert varied == {'do_loop_closing': [True, False], 'scan_buffer_size': [5, 10],
                      'loop_search_maximum_distance': [2.0, 4.5],
                      'ceres_loss_function': ['None', 'HuberLoss'],
                      'resolution': [0.01, 0.05]}


def test_explain_names_the_gate_and_the_parameter(tmp_path, capsys):
    """The defaults refuse most of a corridor of identical doors' revisit as ambiguous."""
    write_sim_recording(corridor_revisit(seed=0), tmp_path / 'corridor')
    assert main(['replay', str(tmp_path / 'corridor'), '--out', str(tmp_path / 'a'),
                 '--no-progress']) == 0
    report = json.loads((tmp_path / 'a' / 'report.json').read_text())
    accepted = report['loop_closures']['accepted']
    assert report['loop_closures']['rejected_by'].get('ambiguous', 0) > accepted
    capsys.readouterr()
    assert main(['explain', str(tmp_path / 'a' / 'report.json')]) == 0
    out = capsys.readouterr().out
    assert re.search(r'^ambiguous: refused \d+; parameter loop_match_ambiguity_ratio', out,
                     re.MULTILINE), out
    assert 'runner-up / best peak 0.9' in out and '>= 0.850' in out
    best = float(re.search(r'loop_match_ambiguity_ratio above ([\d.]+) lets one through',
                           out).group(1))
    # The value explain names does let a loop through.
    params = tmp_path / 'p.yaml'
    params.write_text('slam_toolbox:\n  ros__parameters:\n'
                      f'    loop_match_ambiguity_ratio: {min(best + 0.005, 1.0)}\n')
    assert main(['replay', str(tmp_path / 'corridor'), '--out', str(tmp_path / 'b'),
                 '--params', str(params), '--no-progress']) == 0
    again = json.loads((tmp_path / 'b' / 'report.json').read_text())
    assert again['loop_closures']['accepted'] > accepted


def test_explain_reads_the_values_the_gates_read():
    """With the peaks recorded (loop_match_peak_response) the coarse gate read them."""
    gate = {'accepted': False, 'rejected_by': 'coarse_response', 'node_id': 9, 'chain': [1, 4],
            'coarse_response': 0.21, 'min_coarse_response': 0.35}
    report = {'loop_closures': {'candidates': [dict(gate, coarse_peak=0.3), gate]}}
    lines = explain(report)
    assert any('coarse peak response 0.300 <= 0.350' in line for line in lines), lines
    assert any('coarse response 0.210 <= 0.350' in line for line in lines), lines
    assert any('below 0.3 lets the best through, below 0.21 all 2' in line
               for line in lines), lines


def test_explain_says_once_a_value_that_lets_all_through():
    """One value for all the refused (or one refused): said once, not 'one ... all 1'."""
    gate = {'accepted': False, 'rejected_by': 'coarse_response', 'node_id': 9, 'chain': [1, 4],
            'coarse_response': 0.3, 'min_coarse_response': 0.35}
    lines = explain({'loop_closures': {'candidates': [gate]}})
    assert any(line.strip() == 'loop_match_minimum_response_coarse below 0.3 lets it through'
               for line in lines), lines
    lines = explain({'loop_closures': {'candidates': [gate, dict(gate, node_id=10)]}})
    assert any(line.strip() == 'loop_match_minimum_response_coarse below 0.3 lets all 2 '
               'through' for line in lines), lines


def test_explain_names_the_window_check_and_what_it_measured():
    """A beyond_window refusal says where the wider view landed and how to switch it off."""
    cand = {'accepted': False, 'rejected_by': 'beyond_window', 'node_id': 7, 'chain': [1, 3],
            'wider_offset': [6.01, 0.002], 'wider_response': 0.8, 'wider_runner_up': 0.76,
            'max_ambiguity_ratio': 0.85}
    lines = explain({'loop_closures': {'candidates': [cand]}})
    assert any(line.startswith('beyond_window: refused 1; parameter loop_match_window_check')
               for line in lines), lines
    assert any('landed 6.01 m, 0.002 rad from the match, runner-up / best 0.950 '
               '(ambiguous at 0.850)' in line
               for line in lines), lines
    assert any('loop_match_window_check: false' in line for line in lines), lines


def test_explain_names_the_fine_deviation_and_the_value_that_passes():
    """A fine_variance refusal says the deviation measured and the limit that lets it pass."""
    cand = {'accepted': False, 'rejected_by': 'fine_variance', 'node_id': 7, 'chain': [1, 3],
            'fine_deviation': 0.3142, 'max_fine_deviation': 0.28}
    lines = explain({'loop_closures': {'candidates': [cand, dict(cand, fine_deviation=0.29)]}})
    assert any(line.startswith('fine_variance: refused 2; parameter '
                               'loop_match_maximum_deviation_fine') for line in lines), lines
    assert any('fine deviation 0.314 m > 0.280 m; passes with loop_match_maximum_deviation_fine '
               'at least 0.3142' in line for line in lines), lines
    assert any(line.strip() == 'loop_match_maximum_deviation_fine at 0.290 lets one through, '
               'at 0.315 all 2' for line in lines), lines
    lines = explain({'loop_closures': {'candidates': [dict(cand, fine_deviation=None)]}})
    assert any('fine deviation not recorded; passes with no value of it' in line
               for line in lines), lines


def test_explain_refuses_what_is_not_a_report(tmp_path, capsys):
    """A file that is not a replay report is named in one line."""
    (tmp_path / 'r.json').write_text('[1, 2]')
    assert main(['explain', str(tmp_path / 'r.json')]) == 2
    assert 'not a replay report' in capsys.readouterr().err


def test_replay_of_several_recordings(recordings, tmp_path, capsys):
    """One folder per recording, through the batch runner; the maps are a single replay's."""
    bags, _ = recordings
    out = tmp_path / 'many'
    assert main(['replay', *map(str, bags), '--out', str(out), '--jobs', '2',
                 '--no-progress']) == 0
    printed = capsys.readouterr().out
    assert '2 of 2 replays done' in printed
    assert main(['replay', str(bags[0]), '--out', str(tmp_path / 'one'), '--no-progress']) == 0
    for bag in bags:
        assert json.loads((out / bag.name / 'report.json').read_text())['scans_read'] > 300
    single = np.loadtxt(tmp_path / 'one' / 'trajectory.tum')
    batch = np.loadtxt(out / 'room0' / 'trajectory.tum')
    np.testing.assert_allclose(batch, single, atol=1e-6)
    assert main(['replay', *map(str, bags), '--out', str(out), '--no-progress']) == 0
    assert printed.count('recorded before') == 0
    assert capsys.readouterr().out.count('(recorded before)') == 2
