"""Loop closure: branch and bound is exact, Karto's candidate chains, the spatial index."""

import numpy as np
import pytest
from slam_py.core import matcher as matcher_module
from slam_py.core.loop import (
    candidate_chains, gate_coarse, near_chains, REJECT_COARSE_RESPONSE, REJECT_COARSE_VARIANCE,
    SpatialIndex)
from slam_py.core.matcher import CorrelativeScanMatcher, MatcherConfig
from slam_py.params import SlamParams
from test_matcher import reference_at, scan_at

LOOP_CONFIG = MatcherConfig.loop(SlamParams(), 12.0)


@pytest.mark.parametrize('give_up', [False, True])
@pytest.mark.parametrize('seed', range(4))
def test_branch_and_bound_returns_the_exhaustive_optimum(seed, give_up, monkeypatch):
    """Pose, response, covariance and runner-up equal the exhaustive search's."""
    if give_up:  # a budget of one node: the tree gives up at once, the exhaustive pass runs
        monkeypatch.setattr(matcher_module, 'BNB_NODE_COST', 10 ** 9)
    rng = np.random.default_rng(seed)
    truth = np.array([4.0 + rng.uniform(-1, 1), 1.0, rng.uniform(-0.2, 0.2)])
    hits = scan_at(truth)
    hits = hits + rng.normal(0, 0.01, hits.shape)
    reference = reference_at(*(truth + np.array([dx, rng.normal(0, 0.05), 0.0])
                               for dx in np.linspace(-1.5, 1.5, 8)))
    predicted = truth + np.array([rng.uniform(-3, 3), rng.uniform(-0.5, 0.5),
                                  rng.uniform(-0.3, 0.3)])
    matcher = CorrelativeScanMatcher(LOOP_CONFIG)
    exhaustive = matcher.match(hits, predicted, reference, penalize=False, refine=False,
                               distinct=(0.3, 0.0873))
    bnb = matcher.match(hits, predicted, reference, penalize=False, refine=False,
                        branch_and_bound=True, distinct=(0.3, 0.0873))
    assert exhaustive.response > 0.3  # a clear peak, so the band is narrow
    np.testing.assert_allclose(bnb.pose, exhaustive.pose, atol=1e-12)
    assert bnb.response == exhaustive.response
    assert bnb.runner_up == exhaustive.runner_up
    np.testing.assert_allclose(bnb.covariance, exhaustive.covariance, atol=1e-12)
    # the exhaustive pass ran after the tree gave up, or the tree alone scored far fewer
    assert (bnb.scored_poses > exhaustive.scored_poses) == give_up


def test_branch_and_bound_that_gives_up_returns_the_exhaustive_answer():
    """A weak, flat response (a scan against unrelated points) falls back to the full pass."""
    rng = np.random.default_rng(5)
    hits = scan_at(np.array([4.0, 1.0, 0.1]))
    reference = rng.uniform(-2.0, 10.0, (60, 2))
    matcher = CorrelativeScanMatcher(LOOP_CONFIG)
    exhaustive = matcher.match(hits, np.array([4.0, 1.0, 0.0]), reference, penalize=False,
                               refine=False, distinct=(0.3, 0.0873))
    bnb = matcher.match(hits, np.array([4.0, 1.0, 0.0]), reference, penalize=False,
                        refine=False, branch_and_bound=True, distinct=(0.3, 0.0873))
    # the tree gave up and the exhaustive pass ran: more than the window's poses scored
    assert bnb.scored_poses > exhaustive.scored_poses
    np.testing.assert_allclose(bnb.pose, exhaustive.pose, atol=1e-12)
    assert bnb.response == exhaustive.response
    assert bnb.runner_up == exhaustive.runner_up
    np.testing.assert_allclose(bnb.covariance, exhaustive.covariance, atol=1e-12)


def test_branch_and_bound_refuses_penalties():
    """Its bound does not model the motion penalties, so it refuses them."""
    with pytest.raises(ValueError, match='penalties'):
        CorrelativeScanMatcher(LOOP_CONFIG).match(np.ones((3, 2)), np.zeros(3), np.ones((3, 2)),
                                                  branch_and_bound=True)


def test_coarse_gates():
    """Response must exceed the minimum and both variances stay under the maximum."""
    cov = np.diag([0.5, 0.5, 0.1])
    assert gate_coarse(0.6, cov, 0.35, 9.0) is None
    assert gate_coarse(0.35, cov, 0.35, 9.0) == REJECT_COARSE_RESPONSE
    assert gate_coarse(0.6, np.diag([10.0, 0.5, 0.1]), 0.35, 9.0) == REJECT_COARSE_VARIANCE


def line_positions(n):
    """Nodes 0..n-1 along x at 0.5 m, then back along the same line (a revisit)."""
    out = [(0.5 * i, 0.0) for i in range(n)] + [(0.5 * (n - 1 - i), 0.1) for i in range(n)]
    return np.array(out)


def test_candidate_chains_follow_karto():
    """Runs of old nodes within the radius, not linked to the current one, long enough."""
    positions = line_positions(30)
    current = 50  # at x = 4.5 on the way back
    adjacency = {i: {i - 1, i + 1} for i in range(1, current)}
    adjacency[0] = {1}
    adjacency[current] = {current - 1}
    index = SpatialIndex(3.0)
    for i in range(current + 1):
        index.add(i, positions[i])
    chains = candidate_chains(current, index, adjacency, positions[:current + 1], 3.0, 5)
    assert chains == [list(range(4, 15))]  # x from 2.0 to 7.0, within 3 m of (4.5, 0.1)
    # A loop edge linking node 10 to the current node makes its whole run its own past.
    adjacency[10].add(current)
    adjacency[current].add(10)
    linked = candidate_chains(current, index, adjacency, positions[:current + 1], 3.0, 5)
    assert all(10 not in c for c in linked) and linked == []
    assert candidate_chains(current, index, {}, positions[:current + 1], 3.0, 20) == []


def test_near_chains_skip_the_current_past():
    """Near chains are older passes linked nearby; the current node's own run is not one."""
    positions = line_positions(30)
    current = 50
    adjacency = {i: {i - 1, i + 1} for i in range(1, current)}
    adjacency[current] = {current - 1, 9}
    adjacency[9].add(current)
    chains = near_chains(current, adjacency, positions[:current + 1], 1.5, 3)
    assert chains == [list(range(7, 12))]  # x from 3.5 to 5.5, within 1.5 m


def test_spatial_index_matches_brute_force():
    """Radius queries return exactly the nodes a full scan would."""
    rng = np.random.default_rng(0)
    points = rng.uniform(-20, 20, (500, 2))
    index = SpatialIndex(3.0)
    index.rebuild(points)
    for centre in rng.uniform(-20, 20, (20, 2)):
        want = np.nonzero(np.hypot(*(points - centre).T) < 3.0)[0].tolist()
        assert index.within(centre, 3.0) == want


def test_spatial_index_moves_many_as_one_by_one():
    """move_many re-indexes as move() per node, across cells too, and queries stay exact."""
    rng = np.random.default_rng(1)
    points = rng.uniform(-20, 20, (300, 2))
    one, many = SpatialIndex(3.0), SpatialIndex(3.0)
    for i, xy in enumerate(points):
        one.add(i, xy)
        many.add(i, xy)
    ids = np.sort(rng.choice(300, 120, replace=False))
    moved = points[ids] + rng.normal(0.0, 4.0, (120, 2))  # many leave their cell
    for i, xy in zip(ids, moved):
        one.move(int(i), xy)
    many.move_many(ids, moved, points[ids])
    now = points.copy()
    now[ids] = moved
    for centre in rng.uniform(-20, 20, (30, 2)):
        want = np.nonzero(np.hypot(*(now - centre).T) < 3.0)[0].tolist()
        assert one.within(centre, 3.0) == want
        assert many.within(centre, 3.0) == want


def test_sparse_chains_qualify_by_path_length():
    """Few widely spaced nodes covering enough path form a candidate; few close ones do not."""
    sparse = np.array([(1.0 * i, 0.0) for i in range(7)] + [(3.0, 0.2)])
    index = SpatialIndex(3.0)
    index.rebuild(sparse)
    current = 7
    adjacency = {current: set()}
    # Karto's count alone rejects the 5 nodes within 3 m; their 4 m of path does not.
    assert candidate_chains(current, index, adjacency, sparse, 3.0, 10) == []
    assert candidate_chains(current, index, adjacency, sparse, 3.0, 10, 4.0) == [
        [1, 2, 3, 4, 5]]
    assert candidate_chains(current, index, adjacency, sparse, 3.0, 10, 4.5) == []
