"""Loop verification: ambiguity, graph consistency and back-end pruning of loop edges."""

from dataclasses import replace
import math

import numpy as np
import pytest
from slam_py.core.loop import (
    beyond_window_path, consistency_limit, graph_path_at_least, path_needed, REJECT_AMBIGUOUS,
    REJECT_BEYOND_WINDOW, REJECT_FINE_VARIANCE, REJECT_INCONSISTENT, REJECT_PAIR,
    weakest_deviation)
from slam_py.core.mapper import LoopJob, Mapper, thin_points, WideMatch, WINDOW_CHECK_SCALE
from slam_py.core.matcher import CorrelativeScanMatcher, MatcherConfig, MatchResult, runner_up
from slam_py.core.scan import scan_to_points
from slam_py.core.se2 import compose, pose_difference, relative, transform_points
from slam_py.graph import EDGE_LOOP, EDGE_SEQUENTIAL, PoseGraph
from slam_py.params import SlamParams
from slam_py.sim.faults import force_false_loop
from slam_py.sim.lidar import cast, SCAN_360
from slam_py.sim.metrics import (ate_rmse, edge_disputed, edge_errors, false_edges,
                                 graph_edge_errors, reference_disagrees, revisits, unclosed)
from slam_py.sim.scenarios import aliasing_runs, building_loop, geometry_of, STRONG_DRIFT
from slam_py.sim.trajectory import simulate
from slam_py.sim.world import (_furnish, featureless_corridor, periodic_corridor, polyline,
                               room, World)
from test_mapper import run
from test_matcher import reference_at, scan_at

LOOP_CONFIG = MatcherConfig.loop(SlamParams(), 12.0)
DISTINCT = (0.3, math.radians(5.0))


def false_loop_count(mapper, truth) -> int:
    """Return how many loop edges of the mapper's graph disagree with the truth."""
    loops = [e for e in mapper.graph.edges if e.kind == EDGE_LOOP]
    return int(false_edges(graph_edge_errors(loops, truth)).sum())


# -- the runner-up: the second peak of the loop search ---------------------------------------

def test_runner_up_numpy_semantics():
    """The best response of the poses far enough from the optimum in position or heading."""
    xs = np.array([0.0, 0.1, 1.0, 0.0])
    ys = np.zeros(4)
    thetas = np.array([0.0, 0.0, 0.0, 0.2])
    responses = np.array([0.9, 0.85, 0.6, 0.7])
    optimum = np.zeros(3)
    assert runner_up(xs, ys, thetas, responses, optimum, 0.3, 0.1) == 0.7
    assert runner_up(xs, ys, thetas, responses, optimum, 0.3, 0.5) == 0.6
    assert runner_up(xs, ys, thetas, responses, optimum, 2.0, 0.5) == 0.0


@pytest.mark.parametrize('seed', range(3))
def test_branch_and_bound_reports_the_exhaustive_runner_up(seed):
    """Both searches see the same second peak, so the ambiguity gate gives one verdict."""
    rng = np.random.default_rng(seed)
    truth = np.array([4.0 + rng.uniform(-1, 1), 1.0, rng.uniform(-0.2, 0.2)])
    hits = scan_at(truth) + rng.normal(0, 0.01, (len(scan_at(truth)), 2))
    reference = reference_at(*(truth + np.array([dx, 0.0, 0.0])
                               for dx in np.linspace(-1.5, 1.5, 6)))
    predicted = truth + np.array([rng.uniform(-2, 2), rng.uniform(-0.3, 0.3), 0.0])
    matcher = CorrelativeScanMatcher(LOOP_CONFIG)
    exhaustive = matcher.match(hits, predicted, reference, penalize=False, refine=False,
                               distinct=DISTINCT)
    bnb = matcher.match(hits, predicted, reference, penalize=False, refine=False,
                        branch_and_bound=True, distinct=DISTINCT)
    assert bnb.runner_up == exhaustive.runner_up
    assert bnb.response == exhaustive.response


def _match_in(world, pose, predicted):
    """Loop-match a scan taken at pose against scans of the same world around it."""
    rng = np.random.default_rng(1)
    geometry = geometry_of(SCAN_360)

    def points(at):
        return scan_to_points(cast(world, at, SCAN_360, rng), geometry,
                              max_laser_range=SCAN_360.range_max).hits

    reference = [transform_points(at, points(at))
                 for at in (pose + np.array([dx, 0.0, 0.0]) for dx in np.linspace(-1.0, 1.0, 5))]
    matcher = CorrelativeScanMatcher(LOOP_CONFIG)
    return matcher.match(points(pose), predicted, np.vstack(reference), penalize=False,
                         refine=False, branch_and_bound=True, distinct=DISTINCT)


def test_corridor_match_is_ambiguous_and_a_room_is_not():
    """A bare corridor's ridge holds distinct poses as high as the best; a room does not."""
    corridor = _match_in(featureless_corridor(), np.array([18.0, 1.0, 0.0]),
                         np.array([18.6, 1.1, 0.02]))
    assert corridor.runner_up >= 0.9 * corridor.response
    office = _match_in(room(8.0, 6.0), np.array([4.0, 3.0, 0.0]), np.array([4.5, 3.2, 0.05]))
    assert office.response > 0.5
    assert office.runner_up < 0.9 * office.response


# -- graph consistency -----------------------------------------------------------------------

def _dijkstra_all(adjacency, positions, start):
    """Plain Dijkstra to every node: the reference for graph_path_at_least."""
    dist = {start: 0.0}
    todo = set(adjacency)
    while todo:
        node = min(todo, key=lambda n: dist.get(n, math.inf))
        todo.discard(node)
        if node not in dist:
            break
        for other in adjacency[node]:
            d = dist[node] + float(np.hypot(*(positions[other] - positions[node])))
            if d < dist.get(other, math.inf):
                dist[other] = d
    return dist


def test_graph_path_matches_dijkstra_and_stops_at_the_limit():
    """Shortest paths agree with a plain search; past the limit it returns a lower bound."""
    rng = np.random.default_rng(0)
    positions = rng.uniform(0, 20, (60, 2))
    adjacency = {i: set() for i in range(60)}
    for i in range(59):  # a chain, plus random shortcuts
        adjacency[i].add(i + 1)
        adjacency[i + 1].add(i)
    for a, b in rng.integers(0, 60, (15, 2)):
        if a != b:
            adjacency[int(a)].add(int(b))
            adjacency[int(b)].add(int(a))
    want = _dijkstra_all(adjacency, positions, 0)
    for goal in (5, 30, 59):
        assert graph_path_at_least(0, goal, adjacency, positions, math.inf) == pytest.approx(
            want[goal])
        limit = want[goal] / 2
        bound = graph_path_at_least(0, goal, adjacency, positions, limit)
        assert limit < bound <= want[goal] + 1e-9
    adjacency[60] = set()
    assert graph_path_at_least(0, 60, adjacency, np.vstack([positions, [[0, 0]]]),
                               math.inf) == math.inf


def test_consistency_limit_and_the_path_it_needs_agree():
    """path_needed is the inverse of consistency_limit for each of its two terms."""
    params = SlamParams()
    for correction in ((0.2, 0.05), (3.0, 0.1), (0.4, 1.0), (5.0, 2.0)):
        need = path_needed(correction, params)
        allowed = consistency_limit(need, params)
        assert correction[0] <= allowed[0] + 1e-9 and correction[1] <= allowed[1] + 1e-9
        if need > 0:
            tighter = consistency_limit(need * 0.99, params)
            assert correction[0] > tighter[0] or correction[1] > tighter[1]


# -- the back-end: an accepted edge switched off ---------------------------------------------

@pytest.mark.parametrize('solver', ['isam2', 'batch'])
def test_removed_edge_leaves_the_solution(solver):
    """After remove_edge the graph solves as if the edge had never been added."""
    def build():
        graph = PoseGraph(solver=solver)
        poses = [np.array([float(i), 0.0, 0.0]) for i in range(6)]
        for i, pose in enumerate(poses):
            graph.add_node(i, pose)
            if i:
                graph.add_edge(i - 1, i, poses[i - 1], pose, np.diag([1e-3, 1e-3, 1e-4]),
                               EDGE_SEQUENTIAL)
        graph.update()
        return graph, poses
    clean, _ = build()
    want = clean.optimize()
    graph, poses = build()
    wrong = graph.add_edge(0, 5, poses[0], np.array([2.0, 1.5, 0.3]),
                           np.diag([1e-3, 1e-3, 1e-4]), EDGE_LOOP)
    bent = graph.optimize()
    assert np.abs(bent - want).max() > 0.1  # the wrong edge bends the chain
    assert graph.residuals([wrong], want)[0, 0] > 1.0
    graph.remove_edge(wrong)
    assert wrong not in graph.edges and graph.removed == [wrong]
    np.testing.assert_allclose(graph.optimize(), want, atol=1e-6)


def test_back_end_switches_off_a_contradicted_loop_edge():
    """A false loop edge forced into a closed loop is found by its residual and dropped."""
    seq = building_loop(SCAN_360)
    mapper = Mapper(SlamParams())
    taken = run(mapper, seq)
    truth = seq.true_poses[taken]
    loops_before = len(mapper.loop_edges())
    assert loops_before >= 1
    # Node 40 claimed to be 1 m and 11 degrees from where node 10 sees it, by a match as
    # weak as the 30 sequential edges between them together: the graph cannot bend to it.
    a, b = 10, 40
    force_false_loop(mapper, a, b)
    mapper.apply_poses(mapper.graph.optimize())
    assert ate_rmse(mapper.poses(), truth) > 0.1  # the map is folded
    mapper.prune_loops(len(mapper.nodes) - 1)
    assert mapper.stats['loop_pruned'] == 1
    assert (mapper.pruned_loops[0]['from'], mapper.pruned_loops[0]['to']) == (a, b)
    assert len(mapper.loop_edges()) == loops_before
    assert b not in mapper.adjacency[a]
    assert ate_rmse(mapper.poses(), truth) < 0.05


# -- pair agreement: the node a loop edge joins must agree with the match on its own ----------

@pytest.fixture(scope='module')
def closed_loop():
    """Map the building loop with loop closing; return the sequence, mapper and indices."""
    seq = building_loop(SCAN_360)
    mapper = Mapper(SlamParams())
    return seq, mapper, run(mapper, seq)


def _turned(mapper, node_id: int, angle: float):
    """Return a copy of the node turned about its position, as a bad sequential match does."""
    from dataclasses import replace
    node = mapper.nodes[node_id]
    return replace(node, pose=node.pose + np.array([0.0, 0.0, angle]))


def test_a_loop_links_past_a_node_the_graph_holds_turned(closed_loop):
    """The closest chain node, turned 20 degrees in the graph, is skipped for its neighbour."""
    seq, mapper, taken = closed_loop
    edge = next(e for e in mapper.graph.edges if e.kind == EDGE_LOOP)
    a, b = edge.a, edge.b
    pose_b = mapper.nodes[b].pose
    threshold = SlamParams().max_laser_range
    assert mapper._pair_agrees(b, a, pose_b, threshold)
    original = mapper.nodes[a]
    mapper.nodes[a] = _turned(mapper, a, math.radians(20.0))
    try:
        assert not mapper._pair_agrees(b, a, pose_b, threshold)
        # a chain of the turned node and its neighbours: the edge goes to a neighbour
        chain = [a - 1, a, a + 1]
        graph_edges = len(mapper.graph.edges)
        fine = type('Fine', (), {'pose': pose_b, 'covariance': np.diag([1e-3, 1e-3, 1e-4])})
        for other in chain:
            mapper.adjacency[other].discard(b)
            mapper.adjacency[b].discard(other)
        assert mapper._link_loop(b, chain, fine, threshold, True) is None
        new = mapper.graph.edges[graph_edges:]
        assert len(new) == 1 and new[0].a in (a - 1, a + 1) and new[0].b == b
        # alone, the turned node is refused: the loop names the pair that disagrees
        assert mapper._link_loop(b, [a], fine, threshold, True) == REJECT_PAIR
        # without verification Karto links the closest node, turned or not
        mapper.adjacency[a].discard(b)
        assert mapper._link_loop(b, [a], fine, threshold, False) is None
    finally:
        mapper.nodes[a] = original


def test_a_pair_that_hardly_overlaps_confirms_nothing(closed_loop):
    """
    A node whose scan the scan does not see fits it below link_match_minimum_response_fine.

    Its pair match then stays near the pose it started from and would agree with any loop;
    it does not, and with the limit at 0 (no response asked) it would.
    """
    seq, mapper, taken = closed_loop
    edge = next(e for e in mapper.graph.edges if e.kind == EDGE_LOOP)
    a, b = edge.a, edge.b
    pose_b = mapper.nodes[b].pose
    threshold = SlamParams().max_laser_range
    assert mapper._pair_agrees(b, a, pose_b, threshold)  # the loop's own pair fits
    # the node furthest from b along the loop: its scan shares nothing with b's
    far = max(range(len(mapper.nodes)),
              key=lambda i: np.hypot(*(mapper.nodes[i].pose[:2] - pose_b[:2])))
    reference = mapper._reference([far], pose_b[:2])
    pair = mapper._matcher('sequential', threshold).match(
        mapper.nodes[b].scan.hits, pose_b, reference, penalize=False)
    assert pair.response < 0.1 and pose_difference(pair.pose, pose_b)[0] < 0.3
    assert not mapper._pair_agrees(b, far, pose_b, threshold)
    params = mapper.params
    mapper.params = params.replace(link_match_minimum_response_fine=0.0)
    try:
        assert mapper._pair_agrees(b, far, pose_b, threshold)
    finally:
        mapper.params = params


def test_reference_glitch_and_edge_dispute_are_found_by_the_scans(closed_loop):
    """A reference pose turned 20 degrees is caught; an edge the scans support is disputed."""
    seq, mapper, taken = closed_loop
    truth = seq.true_poses[taken].copy()
    hits = [n.scan.hits for n in mapper.nodes]
    assert not any(reference_disagrees(i, truth, hits) for i in (5, 30, 60))
    glitched = truth.copy()
    glitched[30, 2] += math.radians(20.0)
    assert reference_disagrees(30, glitched, hits)
    # an edge measured right is "false" against the glitched reference, and disputed
    right = relative(truth[29], truth[30])
    assert false_edges(edge_errors([(29, 30)], [right], glitched))[0]
    assert edge_disputed(29, 30, right, glitched, hits)
    # an edge measured 0.5 m wrong, against the right reference, is not
    wrong = relative(truth[29], compose(truth[30], np.array([0.5, 0.0, 0.0])))
    assert false_edges(edge_errors([(29, 30)], [wrong], truth))[0]
    assert not edge_disputed(29, 30, wrong, truth, hits)
    # a loop edge measured right, where the reference's second pass sits 0.57 m off
    edge = next(e for e in mapper.graph.edges if e.kind == EDGE_LOOP and e.b - e.a > 20)
    shifted = truth.copy()
    shifted[edge.b - 10:, :2] += np.array([0.4, 0.4])
    measured = relative(truth[edge.a], truth[edge.b])
    assert not reference_disagrees(edge.b, shifted, hits)
    assert edge_disputed(edge.a, edge.b, measured, shifted, hits)
    assert not edge_disputed(edge.a, edge.b, measured, truth, hits)


# -- whole runs through aliased worlds ---------------------------------------------------------

ALIASED = aliasing_runs(error=STRONG_DRIFT)


@pytest.mark.parametrize('name', ['identical rooms off a corridor',
                                  'featureless 36 m corridor'])
def test_aliased_worlds_close_no_false_loop(name):
    """Karto's gates alone fold these maps; with verification no loop edge is false."""
    seq = ALIASED[name]
    karto = Mapper(SlamParams().replace(loop_verification=False))
    taken = run(karto, seq)
    assert false_loop_count(karto, seq.true_poses[taken]) > 0  # the world really aliases
    mapper = Mapper(SlamParams())
    taken = run(mapper, seq)
    truth = seq.true_poses[taken]
    assert false_loop_count(mapper, truth) == 0
    gates = {r.rejected_by for r in mapper.loop_records}
    assert gates & {REJECT_AMBIGUOUS, REJECT_INCONSISTENT}
    for record in mapper.loop_records:
        if record.rejected_by == REJECT_AMBIGUOUS:
            assert record.runner_up >= record.max_ambiguity_ratio * record.coarse_response
        if record.rejected_by == REJECT_INCONSISTENT:
            assert any(c > a for c, a in zip(record.correction, record.allowed_correction))
    no_loops = Mapper(SlamParams().replace(do_loop_closing=False))
    run(no_loops, seq)
    assert ate_rmse(mapper.poses(), truth) <= ate_rmse(no_loops.poses(), truth) + 0.02


def test_periodic_doors_are_seen_and_their_loops_closed_true():
    """The doors are gaps in the walls (scans see the recesses); their revisits close true."""
    world = periodic_corridor()
    ranges = cast(world, np.array([18.0, 1.0, 0.0]), SCAN_360, np.random.default_rng(0))
    angles = SCAN_360.angle_min + SCAN_360.angle_increment * np.arange(len(ranges))
    seen = np.isfinite(ranges) & (ranges < SCAN_360.range_max)
    y = 1.0 + ranges[seen] * np.sin(angles[seen])
    assert np.sum(y < -0.1) > 5 and np.sum(y > 2.1) > 5  # points inside the recesses
    seq = ALIASED['corridor with periodic doors']
    mapper = Mapper(SlamParams())
    taken = run(mapper, seq)
    truth = seq.true_poses[taken]
    # the doors alias every 3 m, within the loop window: refused candidates, true closures
    assert any(r.rejected_by == REJECT_AMBIGUOUS for r in mapper.loop_records)
    assert mapper.loop_edges() and false_loop_count(mapper, truth) == 0
    assert unclosed(revisits(truth), [b for _, b in mapper.loop_edges()]) == 0


def test_true_loops_among_aliased_candidates_are_closed():
    """In identical rooms the twin rooms are refused and every room's own revisit closes."""
    seq = ALIASED['identical rooms off a corridor']
    mapper = Mapper(SlamParams())
    taken = run(mapper, seq)
    truth = seq.true_poses[taken]
    accepted = [r for r in mapper.loop_records if r.accepted]
    refused = [r for r in mapper.loop_records
               if r.rejected_by in (REJECT_AMBIGUOUS, REJECT_INCONSISTENT)]
    assert refused and len(accepted) >= 4
    # every revisit of the run (each room and the corridor, on the way back) is closed
    assert revisits(truth) and unclosed(revisits(truth), [r.node_id for r in accepted]) == 0
    assert false_loop_count(mapper, truth) == 0
    assert ate_rmse(mapper.poses(), truth) < 0.05


def test_records_carry_the_verification_values():
    """Every record of a verified run names its ratio and, past the fine gate, the path."""
    seq = building_loop(SCAN_360)
    mapper = Mapper(SlamParams())
    run(mapper, seq)
    assert mapper.loop_records
    for record in mapper.loop_records:
        values = record.as_dict()
        assert values['max_ambiguity_ratio'] == 0.85 and values['runner_up'] is not None
        # the gates read the peaks' heights, at least the lattice's samples of them
        assert values['coarse_peak'] >= values['coarse_response']
        assert (values['runner_up_peak'] is None) == (values['runner_up'] == 0.0)
        if record.accepted:
            assert values['path_length'] > 0 and len(values['allowed_correction']) == 2
            assert 0 < values['fine_deviation'] <= values['max_fine_deviation'] == 0.28
    off = Mapper(SlamParams().replace(loop_verification=False,
                                      loop_match_maximum_deviation_fine=0.01))
    run(off, seq)
    assert all(r.runner_up is None and r.path_length is None and r.coarse_peak is None
               and r.fine_deviation is None and r.max_fine_deviation is None
               for r in off.loop_records)
    # without verification the deviation gate does not run, however low its limit
    assert any(r.accepted for r in off.loop_records)
    assert all(r.rejected_by != REJECT_FINE_VARIANCE for r in off.loop_records)


@pytest.mark.parametrize('peaks', [True, False])
def test_the_ambiguity_test_compares_peaks_or_the_lattice_samples(peaks):
    """With loop_match_peak_response the peaks' heights decide; without, Karto's samples."""
    mapper = Mapper(SlamParams().replace(loop_match_peak_response=peaks))
    pose, cov = np.zeros(3), np.eye(3)
    # the lattice sampled the best on its slope: its runner-up looks nearly as good
    sampled_low = MatchResult(pose, cov, 0.5, 0.5, 0.45, runner_up_pose=pose,
                              peak_response=0.8, runner_up_peak=0.5)
    # the lattice sampled the runner-up on its slope: it hides a second peak as high
    sampled_high = MatchResult(pose, cov, 0.6, 0.6, 0.5, runner_up_pose=pose,
                               peak_response=0.7, runner_up_peak=0.68)
    assert mapper._ambiguous(sampled_low) is not peaks
    assert mapper._ambiguous(sampled_high) is peaks
    alone = MatchResult(pose, cov, 0.6, 0.6, 0.0, peak_response=0.7)
    assert not mapper._ambiguous(alone)
    # a chain whose points all face away leaves an empty reference: refused, not a crash
    hits = scan_at(np.zeros(3))
    coarse, fine, rejected, *_ = mapper.loop_match(hits, np.zeros(3), np.zeros((0, 2)), 12.0,
                                                   0, [0])
    assert rejected == 'coarse_response' and fine is None


def test_after_a_loop_the_candidates_are_found_again_past_the_closed_chain():
    """As Karto's FindPossibleLoopClosure: later candidates start past the closed chain."""
    from slam_py.sim.scenarios import LOOP_WAYPOINTS
    from slam_py.sim.trajectory import simulate
    from slam_py.sim.world import loop_building
    laps = LOOP_WAYPOINTS[:-1] * 3 + LOOP_WAYPOINTS[-1:]
    seq = simulate(loop_building(), laps, SCAN_360, seed=1)
    mapper = Mapper(SlamParams())
    taken = run(mapper, seq)
    by_node = {}
    for record in mapper.loop_records:
        by_node.setdefault(record.node_id, []).append(record)
    for records in by_node.values():
        for k, record in enumerate(records):
            if record.accepted:
                assert all(r.chain[0] > record.chain[-1] for r in records[k + 1:])
    assert mapper.stats['loop_closures'] >= 3  # every lap closes on the ones before
    assert false_loop_count(mapper, seq.true_poses[taken]) == 0
    assert ate_rmse(mapper.poses(), seq.true_poses[taken]) < 0.05


# -- the wide view: an ambiguous scan matched with its own recent past ------------------------

def _corridor_past_a_hall(length: float = 40.0, hall_at: float = 27.0) -> World:
    """Return a plain corridor, 2 m wide, that passes a furnished hall open to one side."""
    x = hall_at
    return World(np.vstack([
        polyline([(0, 0), (x, 0), (x, -6), (x + 8, -6), (x + 8, 0), (length, 0)]),
        polyline([(0, 2), (length, 2)]), polyline([(0, 0), (0, 2)]),
        polyline([(length, 0), (length, 2)]), *_furnish(x, -6.0, 8.0, 5.0)]),
        'plain corridor past a hall')


def test_thin_points_keeps_the_first_point_of_each_cell_in_order():
    """One point per occupied cell, the first one met, in the order given."""
    points = np.array([[0.01, 0.01], [0.5, 0.5], [0.02, 0.03], [-0.01, 0.0], [0.51, 0.52]])
    kept = thin_points(points, 0.1)
    assert kept.tolist() == [[0.01, 0.01], [0.5, 0.5], [-0.01, 0.0]]
    assert thin_points(np.zeros((0, 2)), 0.1).shape == (0, 2)


def _corridor_scan_a_metre_off():
    """
    Return (mapper, node, chain, where the truth puts the node) back down a plain corridor.

    Back down the corridor, out of range of the hall it passed, the scan fits the first
    pass anywhere along it; the graph holds that pass, up to the scan's own past, 1 m off.
    """
    seq = simulate(_corridor_past_a_hall(), [(1.0, 1.0), (39.0, 1.0), (14.0, 1.0)],
                   SCAN_360, seed=0)
    mapper = Mapper(SlamParams().replace(do_loop_closing=False))
    taken = run(mapper, seq)
    truth = seq.true_poses[taken]
    current = len(mapper.nodes) - 1
    pose = mapper.nodes[current].pose
    past = mapper._own_past(current, mapper.params.loop_match_wide_view_distance)
    for i in range(min(past)):
        mapper.nodes[i] = replace(mapper.nodes[i], pose=mapper.nodes[i].pose + [1.0, 0, 0])
        mapper._store_position(i)
    chain = [i for i in range(current // 2) if abs(mapper.nodes[i].pose[0] - pose[0]) < 3.0]
    assert len(chain) >= 5 and chain == list(range(chain[0], chain[-1] + 1))
    # where the current scan truly is, in the frame the graph holds the first pass in
    closest = min(chain, key=lambda i: abs(truth[i, 0] - truth[current, 0]))
    expected = compose(mapper.nodes[closest].pose, relative(truth[closest], truth[current]))
    assert pose_difference(pose, expected)[0] > 0.8  # the passes really are apart
    return mapper, current, chain, expected


def test_wide_view_makes_a_corridor_match_unique_at_the_true_place():
    """
    A scan that fits a plain corridor anywhere fits one place with its own recent past.

    The scan's own recent past saw the hall, which the first pass saw too: matched
    together they fit one place, the true one, a metre from where the graph holds the scan.
    """
    mapper, current, chain, expected = _corridor_scan_a_metre_off()
    pose = mapper.nodes[current].pose
    reference = mapper._reference(chain, pose[:2])
    loop = mapper._matcher('loop', SCAN_360.range_max)
    alone = loop.match(mapper.nodes[current].scan.hits, pose, reference, penalize=False,
                       refine=False, branch_and_bound=True, distinct=DISTINCT)
    assert alone.runner_up >= 0.85 * alone.response  # the scan alone is ambiguous
    wide = mapper._wide_match(current, chain, SCAN_360.range_max, DISTINCT)
    assert wide.unique and len(wide.query) > 2 * len(mapper.nodes[current].scan.hits)
    moved, turned = pose_difference(wide.pose, expected)
    assert moved < 0.15 and turned < math.radians(2.0)


@pytest.mark.parametrize('setting', ['fuse', 'record'])
def test_a_loop_the_wide_view_made_unique_can_lean_on_its_local_map(setting):
    """
    With loop_match_local_map_pose the loop's pose leans on the local map's fine match.

    From the wide view's pose the scan alone, fine-matched, slides along the corridor by a
    decimetre (a false edge of this kind reaches the distinct distance, 0.3 m, on the
    recorded corridors of bench/loops.py); the scan with its recent past, matched finely
    against the same reference as the wide view, stays at the true place, and the fused
    pose follows it along the corridor, where the scan alone's covariance is wide. With
    record the loop keeps the scan alone's pose; the record holds all three either way, and
    off (the default) matches the scan alone only.
    """
    mapper, current, chain, expected = _corridor_scan_a_metre_off()
    fused = setting == 'fuse'
    mapper.params = mapper.params.replace(do_loop_closing=True,
                                          loop_match_local_map_pose=setting)
    node = mapper.nodes[current]
    reference = mapper._reference(chain, node.pose[:2])
    coarse, fine, rejected, _, wide = mapper.loop_match(
        node.scan.hits, node.pose, reference, SCAN_360.range_max, current, chain)
    assert rejected is None and wide is not None and wide.unique
    alone = mapper._matcher('sequential', SCAN_360.range_max).match(
        node.scan.hits, wide.pose, reference, penalize=False)
    assert pose_difference(alone.pose, expected)[0] > 0.05  # the scan alone slides
    assert pose_difference(wide.local_map_pose, expected)[0] < 0.02
    moved, turned = pose_difference(wide.fused_pose, expected)
    assert moved < 0.03 and turned < math.radians(0.5)
    np.testing.assert_allclose(wide.scan_pose, alone.pose)
    np.testing.assert_allclose(fine.pose, wide.fused_pose if fused else alone.pose)
    # the scan alone still decides the gate and the covariance
    assert fine.response == alone.response
    np.testing.assert_array_equal(fine.covariance, alone.covariance)
    record = mapper._try_chain(current, chain, SCAN_360.range_max)
    assert record.local_map_pose == tuple(wide.local_map_pose)
    assert record.fused_pose == tuple(wide.fused_pose)
    assert record.scan_pose == tuple(alone.pose) and record.pose == tuple(fine.pose)
    # off: the scan alone only, nothing recorded
    mapper.params = mapper.params.replace(loop_match_local_map_pose='off')
    _, plain, _, _, wide = mapper.loop_match(
        node.scan.hits, node.pose, reference, SCAN_360.range_max, current, chain)
    np.testing.assert_allclose(plain.pose, alone.pose)
    assert wide.scan_pose is None and wide.local_map_pose is None and wide.fused_pose is None


def test_a_scan_that_slides_from_its_wide_view_further_than_allowed_is_refused():
    """loop_match_wide_view_slide: the scan alone may land that far from the wide view."""
    mapper, current, chain, _ = _corridor_scan_a_metre_off()
    node = mapper.nodes[current]
    reference = mapper._reference(chain, node.pose[:2])
    verdicts = {}
    for slide in (0.3, 0.01):  # the default; less than this scan slides (test above)
        mapper.params = mapper.params.replace(do_loop_closing=True,
                                              loop_match_wide_view_slide=slide)
        _, fine, rejected, _, wide = mapper.loop_match(
            node.scan.hits, node.pose, reference, SCAN_360.range_max, current, chain)
        assert wide is not None and wide.unique and fine is not None
        verdicts[slide] = (rejected, pose_difference(fine.pose, wide.pose)[0])
    assert verdicts[0.3][0] is None and verdicts[0.3][1] > 0.01
    assert verdicts[0.01][0] == REJECT_AMBIGUOUS


def test_weakest_deviation_is_the_largest_positional_axis():
    """The positional block's largest eigenvalue, rotated or not; the heading is left out."""
    assert weakest_deviation(np.diag([0.01, 0.09, 5.0])) == pytest.approx(0.3)
    turn = np.array([[math.cos(0.5), -math.sin(0.5)], [math.sin(0.5), math.cos(0.5)]])
    rotated = np.eye(3)
    rotated[:2, :2] = turn @ np.diag([0.0004, 0.0625]) @ turn.T
    assert weakest_deviation(rotated) == pytest.approx(0.25)
    assert weakest_deviation(np.diag([0.04, 0.04, 0.0])) == pytest.approx(0.2)
    # a covariance that is not finite is refused, not passed
    assert weakest_deviation(np.diag([0.01, np.nan, 0.01])) == math.inf


def test_the_deviation_gate_reads_kartos_covariance_under_a_hessian_one():
    """
    scan_refinement_covariance 'hessian': the gate and the record read Karto's covariance.

    On the building loop the fit's Hessian gives the loop edges millimetres, Karto's
    response covariance 6 to 10 cm: a 3 cm limit refuses both loops, a 0.28 m one keeps them.
    """
    seq = building_loop(SCAN_360)
    verdicts = {}
    for limit in (0.28, 0.03):
        mapper = Mapper(SlamParams().replace(scan_refinement_covariance='hessian',
                                             loop_match_maximum_deviation_fine=limit))
        run(mapper, seq)
        verdicts[limit] = mapper
    kept = verdicts[0.28]
    loops = [e for e in kept.graph.edges if e.kind == EDGE_LOOP]
    assert loops and all(weakest_deviation(e.covariance) < 0.01 for e in loops)  # Hessian
    accepted = [r for r in kept.loop_records if r.accepted]
    assert len(accepted) == len(loops) and all(0.03 < r.fine_deviation for r in accepted)
    refused = verdicts[0.03]
    assert not [e for e in refused.graph.edges if e.kind == EDGE_LOOP]
    assert {r.rejected_by for r in refused.loop_records if r.fine_response is not None
            and r.fine_response >= r.min_fine_response} == {REJECT_FINE_VARIANCE}


def test_a_loop_whose_fine_match_is_too_uncertain_along_the_corridor_is_refused():
    """
    loop_match_maximum_deviation_fine: the edge's own deviation along its weakest axis.

    Down a plain corridor the wide view makes the match unique, and the scan alone,
    fine-matched from it, is uncertain along the corridor (its response near-flat there):
    above the limit set the loop is refused as fine_variance, and the record says by how
    much; at the default (0.28 m) this scan (0.18 m) passes.
    """
    mapper, current, chain, _ = _corridor_scan_a_metre_off()
    node = mapper.nodes[current]
    reference = mapper._reference(chain, node.pose[:2])
    verdicts = {}
    for limit in (0.28, 0.1):
        mapper.params = mapper.params.replace(do_loop_closing=True,
                                              loop_match_maximum_deviation_fine=limit)
        _, fine, rejected, _, wide = mapper.loop_match(
            node.scan.hits, node.pose, reference, SCAN_360.range_max, current, chain)
        assert wide is not None and wide.unique and fine is not None
        verdicts[limit] = (rejected, weakest_deviation(fine.covariance))
    deviation = verdicts[0.28][1]
    assert 0.1 < deviation < 0.28
    # the axis it is uncertain along is the corridor's (x)
    assert math.sqrt(fine.covariance[0, 0]) == pytest.approx(deviation, rel=0.05)
    assert verdicts[0.28][0] is None and verdicts[0.1] == (REJECT_FINE_VARIANCE, deviation)
    record = mapper._try_chain(current, chain, SCAN_360.range_max)
    assert not record.accepted and record.rejected_by == REJECT_FINE_VARIANCE
    assert record.fine_deviation == pytest.approx(deviation) and record.max_fine_deviation == 0.1
    assert all(current not in mapper.adjacency[c] for c in chain)  # nothing linked


# -- the window check: drift past the loop window, and an alias inside it --------------------

def _corridor_of_alcoves(length: float = 60.0, at=(20.0, 26.0, 32.0)) -> World:
    """Return a corridor, 2 m wide, with identical 2 m alcoves every 6 m along one wall."""
    bottom = [(0.0, 0.0)]
    for x in at:
        bottom += [(x, 0.0), (x, -2.0), (x + 2.0, -2.0), (x + 2.0, 0.0)]
    bottom.append((length, 0.0))
    return World(np.vstack([polyline(bottom), polyline([(0, 2), (length, 2)]),
                            polyline([(0, 0), (0, 2)]), polyline([(length, 0), (length, 2)])]),
                 'corridor of alcoves')


def _drifted_past_the_window(check: bool, **options):
    """
    Return (mapper, node, chain, where the truth puts the node) with the first pass 6 m off.

    Down a corridor of identical alcoves 6 m apart and back, the graph holds the first pass
    one period (6 m) off, past the loop window's 4 m half-width: inside the window only an
    alias of the true place is left, and it fits uniquely. loop_consistency_drift 1.0 lets
    drift over this graph path reach past half the window, so the window check applies.
    """
    seq = simulate(_corridor_of_alcoves(), [(1.0, 1.0), (59.0, 1.0), (27.0, 1.0)], SCAN_360,
                   seed=0)
    mapper = Mapper(SlamParams().replace(do_loop_closing=False, loop_consistency_drift=1.0,
                                         loop_match_window_check=check), **options)
    taken = run(mapper, seq)
    truth = seq.true_poses[taken]
    current = len(mapper.nodes) - 1
    past = mapper._own_past(current, mapper.params.loop_match_wide_view_distance)
    for i in range(min(past)):
        mapper.nodes[i] = replace(mapper.nodes[i], pose=mapper.nodes[i].pose + [6.0, 0, 0])
        mapper._store_position(i)
    pose = mapper.nodes[current].pose
    chain = [i for i in range(current // 2) if abs(mapper.nodes[i].pose[0] - pose[0]) < 3.0]
    closest = min(chain, key=lambda i: abs(truth[i, 0] - truth[current, 0]))
    expected = compose(mapper.nodes[closest].pose, relative(truth[closest], truth[current]))
    assert pose_difference(pose, expected)[0] > 5.5  # the true place is outside the window
    mapper.params = mapper.params.replace(do_loop_closing=True)
    return mapper, current, chain, expected


def test_window_check_refuses_the_alias_that_drift_past_the_window_leaves():
    """
    Karto's gates and the others close the loop on the alias; the window check refuses it.

    The wide view over twice the window reaches the true place, where the scan and its
    recent past fit best, 6 m from the match.
    """
    mapper, current, chain, expected = _drifted_past_the_window(check=False)
    folded = mapper._try_chain(current, chain, SCAN_360.range_max)
    assert folded.accepted and folded.wider_offset is None
    assert pose_difference(np.array(folded.pose), expected)[0] > 5.5  # the fold

    mapper, current, chain, expected = _drifted_past_the_window(check=True)
    assert mapper._consistency(current, chain, mapper.nodes[current].pose)['beyond']
    record = mapper._try_chain(current, chain, SCAN_360.range_max)
    assert not record.accepted and record.rejected_by == REJECT_BEYOND_WINDOW
    assert record.wider_offset[0] > 5.5  # and it fits well enough to count:
    assert record.wider_response >= mapper.params.loop_match_minimum_response_coarse
    wider = mapper._wide_match(current, chain, SCAN_360.range_max, DISTINCT,
                               WINDOW_CHECK_SCALE)
    assert pose_difference(wider.pose, expected)[0] < 0.1  # it found the true place
    assert not mapper.graph.loop_edges()


def test_window_check_needs_a_graph_path_long_enough_for_that_drift():
    """
    At the defaults the check starts at 75 m of graph path (4 m of drift at 5 %).

    Below that path the check does not run: drift cannot have carried the scan out of the
    window, so a unique match inside it is taken (here the alias, as the graph was moved
    by more than its drift allows, and by the whole period, so it needs no correction).
    """
    params = SlamParams()
    assert beyond_window_path(params) == pytest.approx((4.0 - 0.25) / 0.05)
    assert consistency_limit(beyond_window_path(params), params)[0] == pytest.approx(4.0)
    mapper, current, chain, _ = _drifted_past_the_window(check=True)
    mapper.params = mapper.params.replace(loop_consistency_drift=0.01)  # 375 m: not here
    record = mapper._try_chain(current, chain, SCAN_360.range_max)
    assert record.wider_offset is None and record.wider_response is None
    assert record.accepted and record.correction[0] < 0.25


def test_background_closer_matches_the_window_checks_wide_view_outside_the_lock():
    """
    A background job's chain that needs the check goes back to the front of the job, marked.

    loop_finish (under the lock) does not match it; loop_prematch (outside it) does the
    next time round, and loop_finish then refuses the chain as the inline mapper does.
    """
    mapper, current, chain, _ = _drifted_past_the_window(check=True, background_loops=True)
    assert mapper._deferred
    job = LoopJob(current, SCAN_360.range_max, chains=[chain])
    verdicts, marked = [], []
    while (snapshot := mapper.loop_pick(job)) is not None:
        match = mapper.loop_match(*snapshot)
        mapper.loop_prematch(job, match)
        verdicts.append(mapper.loop_finish(job, match))
        marked.append(set(job.beyond))
    assert verdicts[0] is None and marked[0] == {chain[0]}
    assert len(verdicts) == 2 and verdicts[1].rejected_by == REJECT_BEYOND_WINDOW
    assert verdicts[1].wider_offset[0] > 5.5 and not job.wider and not job.beyond


def test_window_check_lets_a_loop_stand_when_its_wide_view_fits_too_weakly_to_tell():
    """Below the coarse response gate the wide view's verdict does not count."""
    verdicts = {}
    for fit in (0.2, 0.5):  # either side of loop_match_minimum_response_coarse (0.35)
        mapper, current, chain, _ = _drifted_past_the_window(check=True)
        pose = mapper.nodes[current].pose
        elsewhere = WideMatch(pose + np.array([7.0, 0.0, 0.0]), fit, 0.9 * fit, False,
                              np.zeros((0, 2)), np.zeros((0, 2)))
        mapper._wide_match = lambda *args, found=elsewhere: found
        verdicts[fit] = mapper._try_chain(current, chain, SCAN_360.range_max)
    assert verdicts[0.2].accepted and verdicts[0.2].wider_response == 0.2
    assert verdicts[0.5].rejected_by == REJECT_BEYOND_WINDOW
