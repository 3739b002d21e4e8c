"""
slam_py explain: why a replay closed its loops or did not, gate by gate.

report.json records every loop candidate the Mapper evaluated (core/loop.py): the gate
that refused it, what was measured and the threshold it was held to. Each gate is
governed by one parameter (two for graph consistency); this module reads the records
back, says per gate how many candidates it refused, the measured values against the
threshold, and the value of the parameter that would have let each candidate through
that gate. The gates run in order (coarse response, coarse variance, ambiguity, fine
response, fine deviation, graph consistency, the window check, link distance, pair
agreement; a loop the wide view made unique meets ambiguity again after the fine
deviation, where its scan alone slid from the wide view), so a candidate let through one
still meets the ones after it. The link-distance gate's distances are not in the
records; they are measured again from posegraph.npz beside the report (at the final
graph poses) when it is there.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from slam_py.core.loop import (
    REJECT_AMBIGUOUS, REJECT_BEYOND_WINDOW, REJECT_COARSE_RESPONSE, REJECT_COARSE_VARIANCE,
    REJECT_FINE_RESPONSE, REJECT_FINE_VARIANCE, REJECT_INCONSISTENT, REJECT_PAIR, REJECT_TOO_FAR)
from slam_py.errors import InputError, os_problem

MAX_REPORT_BYTES = 512 << 20
SHOWN_PER_GATE = 8

# Each gate's parameter, and what it tests.
GATE_PARAMETERS = {
    REJECT_COARSE_RESPONSE: ('loop_match_minimum_response_coarse',
                             'coarse response (its peak, with loop_match_peak_response) '
                             'must exceed it'),
    REJECT_COARSE_VARIANCE: ('loop_match_maximum_variance_coarse',
                             'coarse variance (m^2) must stay below its square'),
    REJECT_AMBIGUOUS: ('loop_match_ambiguity_ratio',
                       'runner-up / best coarse response (their peaks, with '
                       'loop_match_peak_response) must stay below it'),
    REJECT_FINE_RESPONSE: ('loop_match_minimum_response_fine',
                           'fine response must reach it'),
    REJECT_FINE_VARIANCE: ('loop_match_maximum_deviation_fine',
                           "the fine match's positional standard deviation (m) along its "
                           'weakest axis must not exceed it'),
    REJECT_INCONSISTENT: ('loop_consistency_distance',
                          'the correction must be one drift along the graph path explains '
                          '(and loop_consistency_angle for the rotation)'),
    REJECT_BEYOND_WINDOW: ('loop_match_window_check',
                           'where the graph path allows drift past half the loop window, '
                           'the scan with its recent past, matched over twice the window '
                           'and fitting at least loop_match_minimum_response_coarse, must '
                           'land within loop_match_ambiguity_distance and _angle of the '
                           'match and be unique'),
    REJECT_TOO_FAR: ('link_scan_maximum_distance',
                     'a chain scan must lie within it of the matched pose'),
    REJECT_PAIR: ('loop_match_ambiguity_distance',
                  'the closest chain scan matched alone must land within it (and within '
                  'loop_match_ambiguity_angle) of the chain match'),
}
GATE_ORDER = (REJECT_COARSE_RESPONSE, REJECT_COARSE_VARIANCE, REJECT_AMBIGUOUS,
              REJECT_FINE_RESPONSE, REJECT_FINE_VARIANCE, REJECT_INCONSISTENT,
              REJECT_BEYOND_WINDOW, REJECT_TOO_FAR, REJECT_PAIR)


def read_report(path: str | os.PathLike[str]) -> tuple[dict, Path]:
    """Read a replay's report.json (or the folder holding it); return it and its folder."""
    path = Path(path)
    if path.is_dir():
        path = path / 'report.json'
    try:
        size = path.stat().st_size
        if size > MAX_REPORT_BYTES:
            raise InputError(path, 'too large for a replay report')
        report = json.loads(path.read_text())
    except OSError as err:
        raise InputError(path, f'cannot read the report: {os_problem(err)}') from None
    except (ValueError, UnicodeDecodeError):
        raise InputError(path, 'not a replay report (not JSON)') from None
    if not isinstance(report, dict):
        raise InputError(path, 'not a replay report (a JSON object with loop_closures)')
    if report.get('mode') == 'localization':
        raise InputError(path, 'a localization report: it closes no loops')
    loops = report.get('loop_closures')
    if not (isinstance(loops, dict) and isinstance(loops.get('candidates'), list)
            and all(isinstance(c, dict) for c in loops['candidates'])):
        raise InputError(path, 'not a replay report (no loop_closures.candidates)')
    return report, path.parent


def _link_distances(folder: Path, candidates: list[dict]) -> dict[int, float]:
    """Return, per candidate index, the distance to its chain's closest scan (final poses)."""
    graph_path = folder / 'posegraph.npz'
    if not graph_path.exists():
        return {}
    from slam_py.core.se2 import transform_points
    from slam_py.fileio.posegraph import GraphFileError, read_pose_graph
    try:
        graph = read_pose_graph(graph_path)
    except (GraphFileError, OSError):
        return {}
    barycenter = bool(graph.params.get('use_scan_barycenter', True))
    n = len(graph.poses)

    def where(node: int, pose) -> np.ndarray:
        pose = np.asarray(pose, dtype=float)
        hits = graph.hits[node]
        if barycenter and len(hits):
            return transform_points(pose, hits.mean(axis=0)[None, :])[0]
        return pose[:2]

    found = {}
    for k, cand in enumerate(candidates):
        chain = [c for c in cand.get('chain') or [] if isinstance(c, int) and 0 <= c < n]
        node = cand.get('node_id')
        if cand.get('pose') is None or not chain or not isinstance(node, int) or node >= n:
            continue
        here = where(node, cand['pose'])
        found[k] = min(float(np.hypot(*(where(c, graph.poses[c]) - here))) for c in chain)
    return found


def _number(value) -> float | None:
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def _needed(gate: str, cand: dict, link: float | None) -> tuple[str, float | None, str]:
    """Return (measured in words, the value of the gate's parameter that passes, how)."""
    # with loop_match_peak_response the gates read the peaks' heights (core/loop.py)
    peaks = _number(cand.get('coarse_peak')) is not None
    if gate == REJECT_COARSE_RESPONSE:
        value = _number(cand.get('coarse_peak' if peaks else 'coarse_response'))
        threshold = _number(cand.get('min_coarse_response'))
        word = 'coarse peak response' if peaks else 'coarse response'
        return (f'{word} {value:.3f} <= {threshold:.3f}', value, 'below')
    if gate == REJECT_COARSE_VARIANCE:
        variance = max(cand.get('coarse_variance') or [math.nan])
        threshold = _number(cand.get('max_coarse_variance'))
        return (f'coarse variance {variance:.4f} m^2 >= {threshold:.4f} m^2',
                math.sqrt(variance) if variance >= 0 else None, 'above')
    if gate == REJECT_AMBIGUOUS:
        best = _number(cand.get('coarse_peak' if peaks else 'coarse_response')) or 0.0
        second = _number(cand.get('runner_up_peak' if peaks else 'runner_up')) or 0.0
        ratio = second / best if best > 0 else 1.0
        threshold = _number(cand.get('max_ambiguity_ratio'))
        word = 'runner-up / best peak' if peaks else 'runner-up / best'
        return (f'{word} {ratio:.3f} >= {threshold:.3f}',
                ratio if ratio < 1.0 else None, 'above')
    if gate == REJECT_FINE_RESPONSE:
        value = _number(cand.get('fine_response'))
        threshold = _number(cand.get('min_fine_response'))
        return (f'fine response {value:.3f} < {threshold:.3f}', value, 'at most')
    if gate == REJECT_FINE_VARIANCE:
        value = _number(cand.get('fine_deviation'))
        threshold = _number(cand.get('max_fine_deviation'))
        if value is None or threshold is None:
            return 'fine deviation not recorded', None, 'above'
        return (f'fine deviation {value:.3f} m > {threshold:.3f} m', value, 'at least')
    if gate == REJECT_INCONSISTENT:
        correction = cand.get('correction') or [math.nan, math.nan]
        allowed = cand.get('allowed_correction') or [math.nan, math.nan]
        path = _number(cand.get('path_length'))
        over = correction[0] - allowed[0]
        text = (f'correction {correction[0]:.3f} m, {correction[1]:.3f} rad; allowed '
                f'{allowed[0]:.3f} m, {allowed[1]:.3f} rad over {path:.1f} m of graph')
        if over > 0:
            return text, over, 'raised by'
        return text, correction[1] - allowed[1], 'raised by (loop_consistency_angle)'
    if gate == REJECT_BEYOND_WINDOW:
        offset = cand.get('wider_offset') or [math.nan, math.nan]
        best = _number(cand.get('wider_response')) or 0.0
        second = _number(cand.get('wider_runner_up')) or 0.0
        ratio = second / best if best > 0 else 1.0
        threshold = _number(cand.get('max_ambiguity_ratio'))
        limit = '' if threshold is None else f' (ambiguous at {threshold:.3f})'
        return (f'the wider view landed {offset[0]:.2f} m, {offset[1]:.3f} rad from the '
                f'match, runner-up / best {ratio:.3f}{limit}', None, 'above')
    if gate == REJECT_TOO_FAR:
        if link is None:
            return 'distance to the chain not recorded', None, 'above'
        return f'closest chain scan {link:.2f} m away (final graph)', link, 'above'
    return 'the closest chain scan alone matched elsewhere', None, 'above'


def explain(report: dict, folder: Path | None = None, *, shown: int = SHOWN_PER_GATE
            ) -> list[str]:
    """Return the explanation's lines for one replay report."""
    loops = report['loop_closures']
    candidates = loops['candidates']
    accepted = sum(bool(c.get('accepted')) for c in candidates)
    refused = len(candidates) - accepted
    lines = [f'{len(candidates)} loop candidates: {accepted} accepted, {refused} refused']
    if not candidates:
        lines.append('no candidate at all: no older scans formed a chain (at least '
                     'loop_match_minimum_chain_size scans) within loop_search_maximum_distance'
                     ' of a new scan that was not its own recent past; raise '
                     'loop_search_maximum_distance when the revisit runs further off, or '
                     'check do_loop_closing')
    links = _link_distances(folder, candidates) if folder is not None else {}
    by_gate: dict[str, list[int]] = {}
    for k, cand in enumerate(candidates):
        if not cand.get('accepted'):
            by_gate.setdefault(str(cand.get('rejected_by')), []).append(k)
    for gate in sorted(by_gate, key=lambda g: (GATE_ORDER + (g,)).index(g)):
        ids = by_gate[gate]
        parameter, rule = GATE_PARAMETERS.get(gate, ('(unknown gate)', ''))
        lines.append('')
        lines.append(f'{gate}: refused {len(ids)}; parameter {parameter}: {rule}')
        passes = []
        for k in ids:
            cand = candidates[k]
            measured, value, how = _needed(gate, cand, links.get(k))
            passes.append(value)
            if len(passes) <= shown:
                chain = cand.get('chain') or [0]
                if value is not None:
                    through = f'{parameter} {how} {value:.4g}'
                elif gate == REJECT_PAIR:  # the pair's own match is not in the report
                    through = 'a larger value (how large is not in the report)'
                else:
                    through = 'no value of it'
                lines.append(f'  node {cand.get("node_id")} with chain {chain[0]}-{chain[-1]}:'
                             f' {measured}; passes with {through}')
        if len(ids) > shown:
            lines.append(f'  ... and {len(ids) - shown} more')
        lines.append('  ' + _suggestion(gate, parameter, [v for v in passes if v is not None],
                                        len(ids)))
    if loops.get('pruned'):
        lines.append('')
        lines.append(f'{loops["pruned"]} accepted loop edges were switched off after the '
                     'solve: the optimised graph still contradicted them by more than '
                     'loop_prune_residual_distance or loop_prune_residual_angle')
        for edge in (loops.get('pruned_edges') or [])[:shown]:
            residual = edge.get('residual') or [math.nan, math.nan]
            lines.append(f'  edge {edge.get("from")} -> {edge.get("to")}: residual '
                         f'{residual[0]:.3f} m, {residual[1]:.3f} rad')
    if refused:
        lines.append('')
        lines.append('gates run in order (' + ', '.join(GATE_ORDER) + '; a loop the wide '
                     'view made unique meets ambiguous again after fine_variance, where its '
                     'scan alone slid from the wide view): a candidate let through one still '
                     'meets those after it')
    return lines


def _suggestion(gate: str, parameter: str, values: list[float], count: int) -> str:
    """Return the line saying which value of the parameter lets how many through."""
    if not values:
        if gate == REJECT_BEYOND_WINDOW:
            return ('set loop_match_window_check: false to let these through; beware: the '
                    'true place may lie outside the loop window, and one false loop folds '
                    'the map')
        if gate == REJECT_PAIR:
            return ('raise loop_match_ambiguity_distance / loop_match_ambiguity_angle, or '
                    'set loop_verification: false (Karto gates only)')
        return f'no value of {parameter} lets these through'
    values = sorted(values)
    one = f'{values[0]:.3g}' == f'{values[-1]:.3g}'  # a single value lets them all through
    them = 'it' if len(values) == 1 else f'all {len(values)}'
    if gate in (REJECT_COARSE_RESPONSE, REJECT_FINE_RESPONSE):
        best, all_ = values[-1], values[0]
        word = 'below' if gate == REJECT_COARSE_RESPONSE else 'at most'
        text = (f'{parameter} {word} {all_:.3g} lets {them} through' if one else
                f'{parameter} {word} {best:.3g} lets the best through, {word} {all_:.3g} '
                f'all {len(values)}')
    elif gate == REJECT_INCONSISTENT:
        text = (f'raising loop_consistency_distance (or _angle) by {values[0]:.3g} lets '
                f'{them} through' if one else
                f'raising loop_consistency_distance (or _angle) by {values[0]:.3g} lets one '
                f'through, by {values[-1]:.3g} all {len(values)}')
    elif gate == REJECT_FINE_VARIANCE:
        # refused above the limit: a limit at the deviation, rounded up, lets it through
        low, high = (math.ceil(v * 1000.0) / 1000.0 for v in (values[0], values[-1]))
        text = (f'{parameter} at {low:.3f} lets {them} through' if low == high else
                f'{parameter} at {low:.3f} lets one through, at {high:.3f} all {len(values)}')
    else:
        text = (f'{parameter} above {values[0]:.3g} lets {them} through' if one else
                f'{parameter} above {values[0]:.3g} lets one through, above '
                f'{values[-1]:.3g} all {len(values)}')
    if len(values) < count:
        text += f' ({count - len(values)} pass with no value)'
    if gate == REJECT_AMBIGUOUS:
        text += ('; beware: such a scan fits elsewhere nearly as well (repeating rooms, '
                 'doors, shelves), and one false loop folds the map')
    return text
