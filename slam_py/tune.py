"""
slam_py tune: replay recordings over a grid of parameter settings and say what mattered.

Every combination of the --vary values (a full grid) is replayed on every recording, plus
one run per recording with the base parameters alone (the default run), through the batch
runner (slam_py.batch: local worker processes or Ray). Each run is measured:

- loop closures accepted, and the candidates each gate refused (report.json's records);
- with ground truth (a TUM file per recording): ATE after a rigid alignment and the 1 m
  relative error (sim.metrics, Kuemmerle et al. 2009), the estimate interpolated to no
  truth stamp, the truth interpolated to each node's stamp;
- without it: the loop edges' residuals after the final optimisation (a graph at peace
  with its loops has small ones), the map's sharpness (of the cells the map decided, the
  share whose beams agree: hit ratio at most half the occupancy threshold, or at least
  one half; walls smeared by a bad trajectory leave cells in between), and the agreement
  with the default run (RMSE between the two trajectories after a rigid alignment);
- the time per accepted scan (median, p95).

Outputs in the --out folder: results.csv and results.json (one row per run),
plot_<parameter>.png per varied parameter (matplotlib, Agg), summary.txt naming the
parameters that changed the loop closures or the ATE (or, without ground truth, the
agreement with the default run) and how; runs/<run>/ holds each replay's own outputs
(report.json for ``slam_py explain``), rows/ the batch records a re-run reuses.
"""

from __future__ import annotations

import csv
import io
import itertools
import logging
import math
import os
from pathlib import Path
import re
from typing import Any, Iterable

import numpy as np

from slam_py.batch import Job, RowRecords, run_batch, spec_hash, STATUS_OK
from slam_py.errors import InputError, os_problem, shown
from slam_py.fileio.outputs import OutputSet, write_atomic, write_json
from slam_py.params import (
    load_parameter_file, load_params, make_params, ParameterError, SPEC_BY_NAME, yaml_value)

MEASURE_TASK = 'slam_py.tune:measure_task'
MAX_RUNS = 10000
# A change in ATE (or agreement) counts when it is this large, absolutely and relatively.
ATE_CHANGE_M = 0.01
ATE_CHANGE_SHARE = 0.1
TRUTH_GAP_S = 0.5  # no truth interpolated across a gap longer than this


# -- the grid --------------------------------------------------------------------------------

def parse_vary(texts: Iterable[str]) -> dict[str, list]:
    """
    Parse --vary NAME=V1,V2,... options into {name: [values]} (in the order given).

    Each name must be a slam_py parameter that has an effect here, each value one it
    accepts (type and range, as in a parameter file); InputError names what is wrong.
    """
    varied: dict[str, list] = {}
    for text in texts:
        name, sep, values_text = text.partition('=')
        name = name.strip()
        if not sep or not name or not values_text.strip():
            raise InputError('--vary', f'{shown(text)} is not NAME=V1,V2,...')
        spec = SPEC_BY_NAME.get(name)
        if spec is None:
            raise InputError('--vary', f'{shown(name)} is not a slam_py parameter (see '
                                       '`slam_py params`)')
        if spec.cpp_only:
            raise InputError('--vary', f'{name} has no effect in slam_py (C++ only)')
        if spec.kind is tuple:
            raise InputError('--vary', f'{name} is a list; only single values can be varied')
        if name in {'mode', 'map_file_name'}:
            raise InputError('--vary', f'{name} cannot be varied (tune maps recordings)')
        if name in varied:
            raise InputError('--vary', f'{name} is given twice; list all its values once')
        values = []
        for item in values_text.split(','):
            value = yaml_value(item.strip()) if item.strip() else None
            if spec.kind is str and value is not None:
                value = item.strip()
            try:
                values.append(spec.coerce(value))
            except ParameterError as err:
                raise InputError('--vary', str(err)) from None
        if len(set(map(repr, values))) != len(values):
            raise InputError('--vary', f'{name} lists a value twice')
        varied[name] = values
    if not varied:
        raise InputError('--vary', 'give at least one NAME=V1,V2,...')
    return varied


def grid(varied: dict[str, list]) -> list[dict]:
    """Return every combination of the varied values, the first parameter slowest."""
    names = list(varied)
    return [dict(zip(names, combo)) for combo in itertools.product(*varied.values())]


def _sha256(path: str | None) -> str | None:
    if path is None:
        return None
    import hashlib
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as err:
        raise InputError(path, f'cannot read: {os_problem(err)}') from None


def recording_stamp(path: Path) -> list:
    """Return what identifies a recording's contents cheaply: sizes and mtimes of its files."""
    files = sorted(p for p in path.rglob('*') if p.is_file()) if path.is_dir() else [path]
    return [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in files]


def replay_spec(bag: Path, out: Path, *, params_file: str | None = None,
                overrides: dict | None = None, scan_topic: str = '/scan',
                odom_topic: str | None = None, no_odometry: bool = False,
                ground_truth: str | None = None, measure: bool = False) -> dict:
    """Return the JSON description of one replay job (what a recorded row is checked by)."""
    if not bag.exists():
        raise InputError(bag, 'no such recording')
    return {'bag': str(bag.resolve()), 'bag_files': recording_stamp(bag),
            'out': str(out.resolve()),
            'params_file': str(Path(params_file).resolve()) if params_file else None,
            'params_sha256': _sha256(params_file), 'overrides': dict(overrides or {}),
            'scan_topic': scan_topic, 'odom_topic': odom_topic, 'no_odometry': no_odometry,
            'ground_truth': str(Path(ground_truth).resolve()) if ground_truth else None,
            'ground_truth_sha256': _sha256(ground_truth), 'measure': measure}


def params_of_spec(spec: dict):
    """Return the SlamParams of a replay job: its file, its overrides, --no-odometry."""
    params = load_params(spec['params_file'], overrides=spec['overrides'])
    if spec.get('no_odometry'):
        params = params.replace(use_odometry=False)
    return params


def _label(path: Path) -> str:
    stem = path.name
    for suffix in ('.mcap', '.db3', '.bag', '.clf', '.log', '.txt', '.dat', '.laser2d'):
        if stem.endswith(suffix) and len(stem) > len(suffix):
            stem = stem[:-len(suffix)]
    return re.sub(r'[^A-Za-z0-9_.=-]', '_', stem).lstrip('.') or 'recording'


def labels(paths: list[Path]) -> list[str]:
    """Return a short, unique, file-name-safe label per recording (its stem)."""
    names = [_label(p) for p in paths]
    if len(set(names)) == len(names):
        return names
    return [f'{name}-{k + 1}' for k, name in enumerate(names)]


# -- ground truth ----------------------------------------------------------------------------

def read_tum(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """
    Read a TUM trajectory (stamp x y z qx qy qz qw per line) into stamps and (x, y, yaw).

    Lines starting with # are comments; anything else that is not eight numbers, or
    stamps that do not increase, raise InputError naming the file and line.
    """
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as err:
        problem = os_problem(err) if isinstance(err, OSError) else 'not a text file'
        raise InputError(path, f'cannot read the ground truth: {problem}') from None
    rows = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith('#'):
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            values = []
        if len(values) != 8 or not all(math.isfinite(v) for v in values):
            raise InputError(path, f'line {number}: not a TUM pose (stamp x y z qx qy qz qw)')
        if rows and values[0] <= rows[-1][0]:
            raise InputError(path, f'line {number}: stamps must increase')
        rows.append(values)
    if len(rows) < 2:
        raise InputError(path, 'fewer than two poses: not a ground-truth trajectory')
    data = np.array(rows)
    qx, qy, qz, qw = data[:, 4], data[:, 5], data[:, 6], data[:, 7]
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return data[:, 0], np.column_stack([data[:, 1], data[:, 2], yaw])


def truth_at(stamps: np.ndarray, truth_stamps: np.ndarray, truth: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """
    Return (which stamps have a truth, the truth there), interpolated linearly.

    A stamp outside the truth's span, or inside a gap of more than TRUTH_GAP_S, has none.
    """
    stamps = np.asarray(stamps, dtype=float)
    after = np.searchsorted(truth_stamps, stamps)
    before = np.clip(after - 1, 0, len(truth_stamps) - 1)
    after = np.clip(after, 0, len(truth_stamps) - 1)
    exact = np.isclose(truth_stamps[before], stamps, atol=1e-6) | np.isclose(
        truth_stamps[after], stamps, atol=1e-6)
    inside = (stamps >= truth_stamps[0] - 1e-6) & (stamps <= truth_stamps[-1] + 1e-6)
    gap = truth_stamps[after] - truth_stamps[before]
    ok = inside & ((gap <= TRUTH_GAP_S) | exact)
    span = np.where(gap > 0, gap, 1.0)
    w = np.clip((stamps - truth_stamps[before]) / span, 0.0, 1.0)[:, None]
    yaw0 = truth[before, 2]
    turn = np.angle(np.exp(1j * (truth[after, 2] - yaw0)))
    xy = truth[before, :2] * (1 - w) + truth[after, :2] * w
    poses = np.column_stack([xy, yaw0 + turn * w[:, 0]])
    return ok, poses


# -- one run ---------------------------------------------------------------------------------

def map_sharpness(pass_count: np.ndarray, hit_count: np.ndarray, min_pass_through: int,
                  occupancy_threshold: float) -> tuple[float, int]:
    """
    Return the share of decided cells whose beams agree, and how many cells were decided.

    A cell is decided with more than min_pass_through passes (Karto); it is clearly free
    when at most half the occupancy threshold of its passes ended in it, clearly occupied
    when at least half did. A wall drawn twice (a trajectory that is off) spreads its hits
    over cells in between.
    """
    known = pass_count > min_pass_through
    count = int(known.sum())
    if not count:
        return 0.0, 0
    ratio = hit_count[known] / pass_count[known]
    clear = (ratio <= 0.5 * occupancy_threshold) | (ratio >= 0.5)
    return float(clear.mean()), count


def measure_task(job: Job) -> dict:
    """Replay one job's recording with its parameters and measure the run (a batch task)."""
    from slam_py.cli import run_replay
    spec = job.spec
    params = params_of_spec(spec)
    found: dict[str, Any] = {}

    def inspect(mapper, report) -> None:
        loops = mapper.graph.loop_edges()
        residuals = mapper.graph.loop_residuals(mapper.poses())
        grid_ = mapper.map_builder.grid
        sharp, known = map_sharpness(grid_.pass_count, grid_.hit_count,
                                     params.min_pass_through, params.occupancy_threshold)
        found.update(
            stamps=mapper.stamps(), poses=mapper.poses(), loop_edges=len(loops),
            loop_residual_median_m=float(np.median(residuals[:, 0])) if len(loops) else None,
            loop_residual_max_m=float(residuals[:, 0].max()) if len(loops) else None,
            loop_residual_max_rad=float(residuals[:, 1].max()) if len(loops) else None,
            map_sharpness=sharp, map_decided_cells=known)

    report = run_replay(Path(spec['bag']), Path(spec['out']), params,
                        scan_topic=spec['scan_topic'], odom_topic=spec['odom_topic'],
                        progress=False, on_done=inspect)
    loops = report['loop_closures']
    timing = report['timing']['process_accepted_scan']
    result = {
        'scans_read': report['scans_read'], 'scans_accepted': report['scans_accepted'],
        'loops_accepted': loops['accepted'], 'loops_rejected': loops['rejected'],
        'rejected_by': dict(sorted(loops['rejected_by'].items())),
        'loops_pruned': loops['pruned'],
        'scan_ms_median': timing.get('median_ms'), 'scan_ms_p95': timing.get('p95_ms'),
        'wall_s': report['wall_s'], 'ate_m': None, 'rpe_1m_m': None, 'rpe_1m_rad': None,
        'interrupted': report['interrupted'],
    }
    result.update({k: v for k, v in found.items() if k not in ('stamps', 'poses')})
    if spec.get('ground_truth') and len(found.get('stamps', ())) >= 2:
        result.update(truth_errors(found['stamps'], found['poses'],
                                   *read_tum(spec['ground_truth'])))
    return result


def truth_errors(stamps, poses, truth_stamps, truth) -> dict:
    """Return ATE (m) and the 1 m relative error (m, rad) of a trajectory against the truth."""
    from slam_py.sim.metrics import ate_rmse, relative_error
    ok, ref = truth_at(stamps, truth_stamps, truth)
    if ok.sum() < 2:
        raise InputError('--ground-truth', 'the ground truth covers fewer than two of the '
                                           "run's node stamps: is it this recording's?")
    ate = ate_rmse(np.asarray(poses)[ok], ref[ok])
    rpe = relative_error(np.asarray(poses)[ok], ref[ok], 1.0)
    return {'ate_m': ate, 'rpe_1m_m': rpe[0], 'rpe_1m_rad': rpe[1],
            'truth_matched': int(ok.sum())}


def agreement(a_stamps, a_poses, b_stamps, b_poses) -> float | None:
    """Return the RMSE (m) between two runs' trajectories at their common node stamps."""
    from slam_py.sim.metrics import ate_rmse
    common, ia, ib = np.intersect1d(np.round(a_stamps, 6), np.round(b_stamps, 6),
                                    return_indices=True)
    if len(common) < 2:
        return None
    return ate_rmse(a_poses[ia], b_poses[ib])


def _trajectory(run_dir: str) -> tuple[np.ndarray, np.ndarray] | None:
    try:
        stamps, poses = read_tum(Path(run_dir) / 'trajectory.tum')
    except InputError:
        return None
    return stamps, poses


# -- the sweep -------------------------------------------------------------------------------

def plan(bags: list[Path], varied: dict[str, list], out: Path, *,
         params_file: str | None = None, ground_truth: list[str] | None = None,
         scan_topic: str = '/scan', odom_topic: str | None = None,
         no_odometry: bool = False, timeout_s: float | None = None
         ) -> tuple[list[Job], list[dict]]:
    """
    Validate a sweep and return its jobs and, per run, where it sits in the table.

    Every grid point's parameters are validated together with the base file before any
    run starts; overrides equal to the base value are dropped, so a grid point that is
    the base run is run once.
    """
    if ground_truth and len(ground_truth) != len(bags):
        raise InputError('--ground-truth', f'{len(ground_truth)} files for {len(bags)} '
                                           'recordings: give one per recording, in order')
    truths = list(ground_truth or [None] * len(bags))
    for truth in truths:
        if truth is not None:
            read_tum(truth)
    base = load_params(params_file)
    if base.mode == 'localization':
        raise InputError(params_file or 'parameters', 'mode localization: tune maps '
                                                      'recordings (mode mapping)')
    base_values = base.as_dict()
    points = grid(varied)
    if len(points) * len(bags) > MAX_RUNS:
        raise InputError('--vary', f'{len(points) * len(bags)} runs: more than {MAX_RUNS}')
    file_values = load_parameter_file(params_file) if params_file else {}
    quiet = logging.getLogger('slam_py.params')
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # the file's warnings were given once, by load_params
    try:
        for point in points:
            where = '--vary ' + ', '.join(f'{k}={_fmt(v)}' for k, v in point.items())
            try:
                make_params({**file_values, **point}, source=where)
            except ParameterError as err:
                raise InputError('--vary', str(err)) from None
    finally:
        quiet.setLevel(level)
    jobs: dict[str, Job] = {}
    cells: list[dict] = []
    for bag, label, truth in zip(bags, labels(bags), truths):
        for point in [None, *points]:
            overrides = {k: v for k, v in (point or {}).items() if v != base_values[k]}
            probe = replay_spec(bag, out / 'runs' / 'x', params_file=params_file,
                                overrides=overrides, scan_topic=scan_topic,
                                odom_topic=odom_topic, no_odometry=no_odometry,
                                ground_truth=truth, measure=True)
            probe.pop('out')
            key = f'{label}-{spec_hash(probe)}'
            if key not in jobs:
                spec = dict(probe, out=str((out / 'runs' / key).resolve()))
                jobs[key] = Job(key, MEASURE_TASK, spec, timeout_s)
            values = {k: base_values[k] for k in varied} if point is None else point
            cells.append({'run': key, 'bag': label, 'default': point is None, **values})
    return list(jobs.values()), cells


def _fmt(value) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return f'{value:g}'
    return str(value)


def table(cells: list[dict], rows: list[dict], varied: dict[str, list]) -> list[dict]:
    """Return the results table: one flat dict per cell, the runs' rows measured in."""
    by_key = {row['key']: row for row in rows}
    gates = sorted({g for row in rows if row['result'] for g in row['result']['rejected_by']})
    defaults = {}
    for cell in cells:
        if cell['default']:
            row = by_key[cell['run']]
            if row['status'] == STATUS_OK:
                defaults[cell['bag']] = _trajectory(row['spec']['out'])
    out = []
    for cell in cells:
        row = by_key[cell['run']]
        result = row['result'] or {}
        line = {'run': cell['run'], 'bag': cell['bag'], 'default': cell['default']}
        line.update({k: cell[k] for k in varied})
        line.update({'status': row['status'], 'error': row['error']})
        for name in ('loops_accepted', 'loops_rejected'):
            line[name] = result.get(name)
        for gate in gates:
            line[f'rejected_{gate}'] = (result.get('rejected_by', {}).get(gate, 0)
                                        if result else None)
        for name in ('loops_pruned', 'ate_m', 'rpe_1m_m', 'rpe_1m_rad',
                     'loop_residual_median_m', 'loop_residual_max_m', 'loop_residual_max_rad',
                     'map_sharpness'):
            line[name] = result.get(name)
        line['agreement_m'] = None
        base = defaults.get(cell['bag'])
        mine = _trajectory(row['spec']['out']) if result else None
        if base is not None and mine is not None:
            line['agreement_m'] = agreement(*mine, *base)
        for name in ('scans_accepted', 'scan_ms_median', 'scan_ms_p95', 'wall_s'):
            line[name] = result.get(name)
        out.append(line)
    return out


def _changes(lines: list[dict], name: str, varied: dict[str, list], metric: str
             ) -> tuple[float, dict] | None:
    """Return the largest change of a metric along one parameter, others held, and where."""
    others = [k for k in varied if k != name]
    best = None
    groups: dict[tuple, list[dict]] = {}
    for line in lines:
        if line['default'] or line['status'] != STATUS_OK:
            continue
        groups.setdefault((line['bag'], *(repr(line[k]) for k in others)), []).append(line)
    for group in groups.values():
        group.sort(key=lambda ln: varied[name].index(ln[name]))
        values = [ln[metric] for ln in group]
        if len(group) < 2 or any(v is None for v in values):
            continue
        span = max(values) - min(values)
        if metric != 'loops_accepted':
            middle = max(abs(v) for v in values)
            if span < ATE_CHANGE_M or span < ATE_CHANGE_SHARE * middle:
                continue
        elif span == 0:
            continue
        if best is None or span > best[0]:
            best = (span, {'lines': group, 'bag': group[0]['bag'],
                           'others': {k: group[0][k] for k in others}})
    return best


def summarize(lines: list[dict], varied: dict[str, list]) -> list[str]:
    """Return the summary's lines: what each varied parameter changed, and failures."""
    has_truth = any(ln['ate_m'] is not None for ln in lines)
    error_metric, error_name = ('ate_m', 'ATE') if has_truth else (
        'agreement_m', 'difference from the default run')
    bags = sorted({ln['bag'] for ln in lines})
    text, quiet = [], []
    for name in varied:
        said = False
        for metric in ('loops_accepted', error_metric):
            found = _changes(lines, name, varied, metric)
            if found is None:
                continue
            group = found[1]
            steps = ' -> '.join(_fmt(ln[name]) for ln in group['lines'])
            loops = ' -> '.join(str(ln['loops_accepted']) for ln in group['lines'])
            errors = [ln[error_metric] for ln in group['lines']]
            error_text = (' -> '.join(f'{v:.3f}' for v in errors) + ' m'
                          if all(v is not None for v in errors) else 'n/a')
            where = [f'on {group["bag"]}'] if len(bags) > 1 else []
            where += [f'{k} = {_fmt(v)}' for k, v in group['others'].items()]
            suffix = f" ({', '.join(where)})" if where else ''
            if metric == 'loops_accepted':
                text.append(f'loop closures {loops} when {name} goes {steps}; '
                            f'{error_name} {error_text}{suffix}')
            else:
                text.append(f'{error_name} {error_text} when {name} goes {steps}; '
                            f'loop closures {loops}{suffix}')
            said = True
            break
        if not said:
            quiet.append(name)
    if quiet:
        text.append(f'no change in loop closures or {error_name}: ' + ', '.join(
            f"{n} ({', '.join(_fmt(v) for v in varied[n])})" for n in quiet))
    failed = [ln for ln in lines if ln['status'] != STATUS_OK]
    if failed:
        text.append(f'{len(failed)} of {len(lines)} runs failed; the first: {failed[0]["run"]}: '
                    f'{failed[0]["error"]}')
    return text


def _cell(value) -> str:
    if value is None:
        return ''
    return f'{value:.6g}' if isinstance(value, float) else str(value)


def _csv(lines: list[dict]) -> bytes:
    stream = io.StringIO()
    if lines:
        writer = csv.DictWriter(stream, fieldnames=list(lines[0]), lineterminator='\n')
        writer.writeheader()
        for line in lines:
            writer.writerow({k: _cell(v) for k, v in line.items()})
    return stream.getvalue().encode()


def plot(lines: list[dict], name: str, varied: dict[str, list]) -> bytes:
    """Return a PNG: loop closures and the error measure against one parameter, per bag."""
    import matplotlib
    logging.getLogger('matplotlib').setLevel(logging.WARNING)
    matplotlib.use('Agg')
    from matplotlib.figure import Figure
    has_truth = any(ln['ate_m'] is not None for ln in lines)
    metric, label = ('ate_m', 'ATE (m)') if has_truth else (
        'agreement_m', 'difference from the default run (m)')
    values = varied[name]
    figure = Figure(figsize=(8, 3.4), dpi=100)
    axes = figure.subplots(1, 2)
    for bag in sorted({ln['bag'] for ln in lines}):
        for ax, key in zip(axes, ('loops_accepted', metric)):
            ys = []
            for value in values:
                got = [ln[key] for ln in lines if ln['bag'] == bag and not ln['default']
                       and ln[name] == value and ln[key] is not None]
                ys.append(float(np.mean(got)) if got else np.nan)
            ax.plot(range(len(values)), ys, marker='o', label=bag)
    for ax, title in zip(axes, ('loop closures accepted', label)):
        ax.set_xticks(range(len(values)), [_fmt(v) for v in values])
        ax.set_xlabel(name)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if len(varied) > 1:
        figure.suptitle('mean over the other varied parameters', fontsize=9)
    figure.tight_layout()
    stream = io.BytesIO()
    figure.savefig(stream, format='png')
    return stream.getvalue()


def tune(bags: list[Path], varied: dict[str, list], out: Path, *,
         params_file: str | None = None, ground_truth: list[str] | None = None,
         workers: int = 1, ray_address: str | None = None, progress: bool = True,
         timeout_s: float | None = None, scan_topic: str = '/scan',
         odom_topic: str | None = None, no_odometry: bool = False) -> dict:
    """Run a sweep and write its results; return {'lines', 'summary', 'rows'}."""
    members = ['results.csv', 'results.json', 'summary.txt',
               *(f'plot_{n}.png' for n in varied)]
    outputs = OutputSet(out, members)  # checks --out before any run
    try:
        import matplotlib  # noqa: F401 (the plots come last: refuse now, not after the runs)
    except ImportError:
        raise InputError('matplotlib', 'not installed; slam_py tune draws its plots with it: '
                                       "pip install 'slam_py[tune]'") from None
    jobs, cells = plan(bags, varied, out, params_file=params_file, ground_truth=ground_truth,
                       scan_topic=scan_topic, odom_topic=odom_topic, no_odometry=no_odometry,
                       timeout_s=timeout_s)
    rows = run_batch(jobs, records=RowRecords(out / 'rows'), workers=workers,
                     ray_address=ray_address, progress=progress)
    lines = table(cells, rows, varied)
    summary = summarize(lines, varied)
    with outputs:
        staging = outputs.staging
        write_atomic(staging / 'results.csv', _csv(lines))
        write_json(staging / 'results.json', {
            'recordings': [str(b) for b in bags], 'params_file': params_file,
            'ground_truth': ground_truth, 'varied': varied, 'rows': lines,
            'summary': summary})
        write_atomic(staging / 'summary.txt', ('\n'.join(summary) + '\n').encode())
        for name in varied:
            write_atomic(staging / f'plot_{name}.png', plot(lines, name, varied))
    return {'lines': lines, 'summary': summary, 'rows': rows}
