"""
The false loop edges of one bench/loops.py run, looked at scan by scan.

For every loop edge of slam_py's final graph that bench/loops.py calls false (more than
0.3 m or 5 degrees from the reference's relative pose), this prints the edge, its error, and
how well the two scans agree at the edge's measurement and at the reference's relative
pose: the fraction of b's points within 5 cm of a's neighbourhood (a's scan and up to 3
scans each side of it, placed at their reference poses), with b placed by the edge, by the
reference, and where b's scan alone matches that neighbourhood from the reference pose
(slam_toolbox's loop then sequential matcher, as sim.metrics.edge_disputed does). It also
checks each reference pose against its own sequential neighbours (sim.metrics
reference_disagrees; when a's disagrees, a is placed where its scan fits them), matches b's
scan against its own neighbours, moves b's seven scans by the edge, gives the reference's
fastest turn per node near a and b (fast turns are where a corrected log's poses go wrong),
and the same fit of b with every scan where slam_py's final graph holds it. With --figure,
it draws each edge's overlay (a's neighbourhood grey, b's scan by the edge in red and by
the reference in blue) into one PNG.

The corrected logs' references are a particle filter's output, not a measured truth: when
b's scan fits better at the edge than at the reference, against a's neighbourhood and its
own alike, the reference's pose of b is what is wrong; when b's whole stretch fits better
at the reference, the edge is.

Run: .venv/bin/python bench/loop_edges.py csail [--figure docs/csail-false-edges.png]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import tempfile

from loops import runs
import numpy as np
from slam import run_slam_py
from slam_py.core.se2 import compose, inverse, pose_difference, relative, transform_points
from slam_py.params import SlamParams
from slam_py.sim.metrics import (_near_fraction, _scans_prefer, false_edges, graph_edge_errors,
                                 reference_disagrees)

NEIGHBOURS = 3
WITHIN = 0.05


def _height(value) -> str:
    """Return a peak's height (loop_match_peak_response) as the table prints it."""
    return '-' if value is None else f'{value:.3f}'


def _record(name: str, seed_offset: int):
    """Return (records, truth) of the bench/loops.py run whose name contains name."""
    for label, records, truth in runs(name, seed_offset):
        return label, records, truth
    msg = f'no bench/loops.py run matches {name!r}'
    raise SystemExit(msg)


def _turn(truth: np.ndarray, node: int) -> float:
    """Return the reference's largest turn (deg) between consecutive nodes around a node."""
    seg = np.unwrap(truth[max(node - 2, 0):node + 3, 2])
    return float(np.degrees(np.abs(np.diff(seg)).max())) if len(seg) > 1 else 0.0


def describe(mapper, truth: np.ndarray) -> list[dict]:
    """Return one dict per false loop edge of the final graph: errors and scan agreement."""
    loops = mapper.graph.loop_edges()
    if not loops:
        return []
    errors = graph_edge_errors(loops, truth)
    hits = [n.scan.hits for n in mapper.nodes]
    graph = mapper.poses()
    out = []
    for edge, error, false in zip(loops, errors, false_edges(errors)):
        if not false:
            continue
        a, b = edge.a, edge.b
        # a's own reference pose, or where its scan matches its neighbours when the
        # reference contradicts them (then the edge is judged from where a's scan is)
        a_off = reference_disagrees(a, truth, hits)
        a_pose = truth[a]
        if a_off:
            near_a = [i for i in range(a - NEIGHBOURS, a + NEIGHBOURS + 1)
                      if 0 <= i < len(truth) and i != a]
            a_pose = _scans_prefer(a, near_a, truth, hits, WITHIN)[0]
        placed = truth.copy()
        placed[a] = a_pose
        ids = [i for i in range(a - NEIGHBOURS, a + NEIGHBOURS + 1)
               if 0 <= i < len(truth) and i != b]
        found, at_truth, at_found = _scans_prefer(b, ids, placed, hits, WITHIN)
        reference = np.vstack([transform_points(placed[i], hits[i]) for i in ids])
        by_edge = compose(a_pose, np.asarray(edge.measurement))
        at_edge = _near_fraction(transform_points(by_edge, hits[b]), reference, WITHIN)
        # b's whole neighbourhood (b and 3 scans each side at their reference poses, b's
        # own sequential stretch) against a's, as the reference has it and as the edge
        # would move it: one scan can fit by chance, seven in a row hardly
        group = [i for i in range(b - NEIGHBOURS, b + NEIGHBOURS + 1)
                 if 0 <= i < len(truth) and abs(i - a) > NEIGHBOURS]
        shift = compose(by_edge, inverse(truth[b]))
        group_ref = np.vstack([transform_points(truth[i], hits[i]) for i in group])
        group_edge = transform_points(shift, group_ref)
        group_at_reference = _near_fraction(group_ref, reference, WITHIN)
        group_at_edge = _near_fraction(group_edge, reference, WITHIN)
        # b's scan against its own neighbours (b +-3 at the reference): where it sits
        own = [i for i in range(b - NEIGHBOURS, b + NEIGHBOURS + 1)
               if 0 <= i < len(truth) and i != b]
        own_found, own_at_truth, own_at_found = _scans_prefer(b, own, truth, hits, WITHIN)
        # the same fit with every scan where slam_py's final graph holds it
        in_graph = np.vstack([transform_points(graph[i], hits[i]) for i in ids])
        graph_fit = _near_fraction(transform_points(graph[b], hits[b]), in_graph, WITHIN)
        out.append({
            'a': a, 'b': b, 'error_m': float(error[0]), 'error_deg': float(np.degrees(error[1])),
            'fit_at_edge': at_edge, 'fit_at_reference': at_truth, 'fit_at_match': at_found,
            'match_from_edge': [float(v) for v in pose_difference(by_edge, found)],
            'match_from_reference': [float(v) for v in pose_difference(truth[b], found)],
            'reference_a_disagrees': a_off,
            'group_at_reference': group_at_reference, 'group_at_edge': group_at_edge,
            'own_offset': [float(v) for v in pose_difference(truth[b], own_found)],
            'own_fit': (own_at_truth, own_at_found),
            'turn_a': _turn(truth, a), 'turn_b': _turn(truth, b), 'graph_fit': graph_fit,
            'reference_b_disagrees': reference_disagrees(b, truth, hits),
            'by_edge': by_edge, 'reference': reference, 'hits_b': hits[b], 'truth_b': truth[b],
            'measured_rel': np.asarray(edge.measurement),
            'reference_rel': relative(truth[a], truth[b]),
        })
    return out


def draw(edges: list[dict], title: str, path: Path) -> None:
    """Draw each false edge's overlay into one PNG, written atomically."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib.figure import Figure
    n = max(len(edges), 1)
    fig = Figure(figsize=(5.0 * n, 5.4))
    for k, e in enumerate(edges):
        ax = fig.add_subplot(1, n, k + 1)
        ref = e['reference']
        fixed = ' (node a where its scan fits)' if e['reference_a_disagrees'] else ''
        ax.plot(ref[:, 0], ref[:, 1], '.', ms=1.5, color='0.6', label=f"node {e['a']} +-3 "
                f'(reference poses{fixed})')
        placements = ((e['truth_b'], 'tab:blue', 'reference', 'fit_at_reference'),
                      (e['by_edge'], 'tab:red', 'edge', 'fit_at_edge'))
        for pose, colour, text, fit in placements:
            pts = transform_points(pose, e['hits_b'])
            ax.plot(pts[:, 0], pts[:, 1], '.', ms=1.5, color=colour,
                    label=f"node {e['b']} by the {text}: {100 * e[fit]:.0f} % within 5 cm")
        centre = e['truth_b'][:2]
        ax.set_xlim(centre[0] - 8, centre[0] + 8)
        ax.set_ylim(centre[1] - 8, centre[1] + 8)
        ax.set_aspect('equal')
        ax.set_title(f"edge {e['a']} -> {e['b']}: {e['error_m']:.2f} m, "
                     f"{e['error_deg']:.1f} deg from the reference", fontsize=9)
        ax.legend(loc='lower left', fontsize=7, markerscale=6)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix='.png', dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=90)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def main() -> None:
    """Run slam_py at the defaults on one bench/loops.py run; print its false loop edges."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('name', help='a bench/loops.py run name, or part of one')
    parser.add_argument('--seed-offset', type=int, default=0)
    parser.add_argument('--figure', type=Path, help='draw the overlays into this PNG')
    args = parser.parse_args()
    label, records, truth_all = _record(args.name, args.seed_offset)
    _, taken, mapper, _ = run_slam_py(records, SlamParams())
    truth = truth_all[taken]
    edges = describe(mapper, truth)
    print(f'# {label}: {len(mapper.loop_edges())} loop edges, {len(edges)} false')
    print('| edge | error m | error deg | fit at edge | fit at reference | b alone matches '
          '(m, deg from edge) | (from reference) | reference a / b off its neighbours | '
          "b's 7 scans: fit at reference / at edge | b alone vs b +-3: offset m, deg (fit) | "
          'reference turn per node near a / b, deg | fit in the graph |')
    print('|---|---|---|---|---|---|---|---|---|---|---|---|')
    for e in edges:
        fe, fr = e['match_from_edge'], e['match_from_reference']
        print(f"| {e['a']} -> {e['b']} | {e['error_m']:.3f} | {e['error_deg']:.1f} | "
              f"{e['fit_at_edge']:.2f} | {e['fit_at_reference']:.2f} | "
              f'{fe[0]:.3f}, {np.degrees(fe[1]):.1f} | {fr[0]:.3f}, {np.degrees(fr[1]):.1f} | '
              f"{e['reference_a_disagrees']} / {e['reference_b_disagrees']} | "
              f"{e['group_at_reference']:.2f} / {e['group_at_edge']:.2f} | "
              f"{e['own_offset'][0]:.3f}, {np.degrees(e['own_offset'][1]):.1f} "
              f"({e['own_fit'][0]:.2f} -> {e['own_fit'][1]:.2f}) | "
              f"{e['turn_a']:.0f} / {e['turn_b']:.0f} | {e['graph_fit']:.2f} |")
    print('| edge | coarse response (peak) | coarse variance x, y | runner-up (peak) | '
          'fine response | correction m, rad | allowed | wide response / runner-up (peaks) |')
    print('|---|---|---|---|---|---|---|---|')
    for e in edges:
        for r in mapper.loop_records:
            if r.accepted and r.node_id == e['b'] and e['a'] in r.chain:
                wide = ('-' if r.wide_response is None
                        else f'{r.wide_response:.3f} / {r.wide_runner_up:.3f}')
                print(f"| {e['a']} -> {e['b']} | {r.coarse_response:.3f} "
                      f'({_height(r.coarse_peak)}) | '
                      f'{r.coarse_variance[0]:.5f}, {r.coarse_variance[1]:.5f} | '
                      f'{r.runner_up:.3f} ({_height(r.runner_up_peak)}) | '
                      f'{r.fine_response:.3f} | '
                      f'{r.correction[0]:.3f}, {r.correction[1]:.3f} | '
                      f'{r.allowed_correction[0]:.3f}, {r.allowed_correction[1]:.3f} | {wide} |')
    if args.figure is not None:
        draw(edges, f'{label}: false loop edges of slam_py (defaults)', args.figure)
        print(f'# figure: {args.figure}')


if __name__ == '__main__':
    main()
