"""The correlative scan matcher: offsets recovered, penalties, expansion, covariance, twin."""

from dataclasses import replace
import math

import numpy as np
import pytest
from slam_py.core.matcher import (
    CorrelativeScanMatcher, MatcherConfig, MAX_VARIANCE, OCCUPIED, penalties)
from slam_py.core.scan import scan_to_points
from slam_py.core.se2 import transform_points
from slam_py.params import SlamParams
from slam_py.sim.lidar import cast, LidarModel
from slam_py.sim.scenarios import geometry_of
from slam_py.sim.world import loop_building

MODEL = LidarModel(360, 2 * np.pi, 0.1, 12.0, 0.0)
WORLD = loop_building()
CONFIG = MatcherConfig.sequential(SlamParams())
KARTO = MatcherConfig.sequential(SlamParams().replace(use_scan_refinement=False))


def scan_at(pose):
    """Return the noise-free hits (base frame) of a scan taken at pose."""
    return scan_to_points(cast(WORLD, np.asarray(pose), MODEL), geometry_of(MODEL),
                          max_laser_range=12.0).hits


def reference_at(*poses):
    """Return the map-frame points of scans taken at poses."""
    return np.vstack([transform_points(np.asarray(p), scan_at(p)) for p in poses])


@pytest.mark.parametrize('offset', [(0.0, 0.0, 0.0), (0.1, -0.15, 0.1), (-0.2, 0.06, -0.25),
                                    (0.03, 0.2, 0.3)])
def test_known_offsets_recovered_within_one_step(offset):
    """Without penalties the true pose is found within a cell and two fine angle steps."""
    truth = np.array([5.0, 1.1, 0.2])
    reference = reference_at(truth + [-0.3, 0.05, -0.05], truth + [0.25, -0.05, 0.05])
    predicted = truth - np.array(offset)
    result = CorrelativeScanMatcher(CONFIG).match(scan_at(truth), predicted, reference,
                                                  penalize=False)
    assert np.hypot(*(result.pose[:2] - truth[:2])) <= CONFIG.resolution * 1.01
    assert abs(result.pose[2] - truth[2]) <= CONFIG.fine_search_angle_resolution * 2.01
    assert result.response > 0.9


def test_penalty_formula_and_floors():
    """1 at the centre, 1 - 0.2 d^2 / variance nearby, floored at the minimum penalties."""
    cfg = CONFIG
    assert penalties(0.0, 0.0, 0.0, cfg) == pytest.approx(1.0)
    assert penalties(0.1, 0.0, 0.0, cfg) == pytest.approx(1 - 0.2 * 0.01 / 0.25)
    assert penalties(0.0, 0.0, 0.2, cfg) == pytest.approx(1 - 0.2 * 0.04 / 1.0)
    assert penalties(10.0, 0.0, 10.0, cfg) == pytest.approx(0.5 * 0.9)


def test_penalties_pull_an_ambiguous_match_towards_the_prediction():
    """Along a featureless corridor the penalised match stays at the prediction."""
    x = np.arange(-6.0, 6.0, 0.02)
    walls = np.vstack([np.stack([x, np.full_like(x, -1.0)], 1),
                       np.stack([x, np.full_like(x, 1.0)], 1)])
    hits = walls[np.abs(walls[:, 0]) < 4.0]
    predicted = np.array([0.12, 0.0, 0.0])
    matcher = CorrelativeScanMatcher(CONFIG)
    result = matcher.match(hits, predicted, walls)
    assert abs(result.pose[0] - 0.12) <= 0.02 and abs(result.pose[1]) <= 0.01
    # The corridor says nothing along its axis: the x variance dwarfs the y variance.
    assert result.covariance[0, 0] > 10 * result.covariance[1, 1]
    assert np.all(np.linalg.eigvalsh(result.covariance) > 0)


def test_response_expansion_widens_the_angle_search():
    """A rotation beyond the coarse range is found only with use_response_expansion."""
    bearing = np.linspace(-0.05, 0.05, 40)
    hits = np.stack([5.0 * np.cos(bearing), 5.0 * np.sin(bearing)], 1)
    turn = 0.6
    rotation = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
    reference = hits @ rotation.T
    cfg = MatcherConfig(smear_deviation=0.03, use_response_expansion=False)
    stuck = CorrelativeScanMatcher(cfg).match(hits, np.zeros(3), reference)
    assert stuck.response == 0.0
    expanded = CorrelativeScanMatcher(
        MatcherConfig(smear_deviation=0.03, use_response_expansion=True)).match(
        hits, np.zeros(3), reference)
    assert expanded.response > 0.5
    assert abs(expanded.pose[2] - turn) < 0.01


def test_no_points_gives_maximal_variance():
    """An empty scan or chain matches nothing and says so in the covariance."""
    result = CorrelativeScanMatcher(CONFIG).match(np.zeros((0, 2)), np.ones(3), np.ones((5, 2)))
    assert result.response == 0.0 and result.covariance[0, 0] == MAX_VARIANCE
    np.testing.assert_array_equal(result.pose, np.ones(3))


# -- the brute-force twin -----------------------------------------------------------------

def twin_kernel(cfg):
    half = int(math.floor(2 * cfg.smear_deviation / cfg.resolution + 0.5))
    d = np.arange(-half, half + 1) * cfg.resolution
    z = np.exp(-0.5 * (d[None, :] ** 2 + d[:, None] ** 2) / cfg.smear_deviation ** 2)
    return np.floor(z * OCCUPIED + 0.5).astype(np.uint8)


def twin_grid(reference, centre, cfg, size_m):
    """Build a dense smeared grid around the centre point by point, as Karto does."""
    kernel = twin_kernel(cfg)
    half = kernel.shape[0] // 2
    n = int(size_m / cfg.resolution)
    origin = centre[:2] - n * cfg.resolution
    grid = np.zeros((2 * n + 1 + 2 * half, 2 * n + 1 + 2 * half), dtype=np.uint8)
    near = np.all(np.abs(reference - centre[:2]) <= cfg.range_threshold, axis=1)
    for p in reference[near]:
        c, r = np.floor((p - origin) / cfg.resolution + 0.5).astype(int)
        # Karto skips a point whose cell another point's smear already made fully occupied.
        if 0 <= r < 2 * n + 1 and 0 <= c < 2 * n + 1 and grid[r + half, c + half] != OCCUPIED:
            window = grid[r:r + 2 * half + 1, c:c + 2 * half + 1]
            np.maximum(window, kernel, out=window)
    return grid[half:-half, half:-half], origin


def twin_score(grid, origin, hits, pose, res):
    c, s = math.cos(pose[2]), math.sin(pose[2])
    pts = hits @ np.array([[c, s], [-s, c]]) + pose[:2]
    cells = np.floor((pts - origin) / res + 0.5).astype(int)
    ok = ((cells >= 0) & (cells < np.array(grid.shape)[::-1])).all(axis=1)
    return grid[cells[ok, 1], cells[ok, 0]].astype(float).sum() / (len(hits) * OCCUPIED)


def twin_search(grid, origin, hits, centre, cfg, dxy, dth, penalize):
    """Score every pose of the window one by one; average the best ones (Karto)."""
    scored = []
    for a in dth:
        for y in dxy:
            for x in dxy:
                pose = centre + np.array([x, y, a])
                score = twin_score(grid, origin, hits, pose, cfg.resolution)
                if penalize:
                    score *= penalties(x, y, a, cfg)
                scored.append((score, pose))
    best = max(s for s, _ in scored)
    tied = np.array([p for s, p in scored if abs(s - best) < 1e-6])
    heading = math.atan2(np.sin(tied[:, 2]).mean(), np.cos(tied[:, 2]).mean())
    return np.array([tied[:, 0].mean(), tied[:, 1].mean(), heading]), best


def steps(offset, resolution):
    return -offset + resolution * np.arange(int(math.floor(2 * offset / resolution + 0.5)) + 1)


def brute_force_match(hits, centre, reference, cfg, refine):
    """Karto's coarse-to-fine search written out pose by pose."""
    grid, origin = twin_grid(reference, centre, cfg, 14.0)
    coarse, coarse_best = twin_search(grid, origin, hits, centre, cfg,
                                      steps(cfg.search_size / 2, 2 * cfg.resolution),
                                      steps(cfg.coarse_search_angle_offset,
                                            cfg.coarse_angle_resolution), True)
    if not refine:
        return coarse, coarse_best
    return twin_fine(grid, origin, hits, coarse, cfg, True)


def twin_fine(grid, origin, hits, centre, cfg, penalize):
    """Karto's fine pass written out: +-1 cell, angles within half a coarse step."""
    return twin_search(grid, origin, hits, centre, cfg, steps(cfg.resolution, cfg.resolution),
                       steps(cfg.coarse_angle_resolution / 2, cfg.fine_search_angle_resolution),
                       penalize)


def noisy_case(seed: int, every: int):
    """Return (hits, reference, predicted): every k-th beam with 1 cm noise, two scans, a guess."""
    truth = np.array([2.0, 1.0, 0.4])
    rng = np.random.default_rng(seed)
    hits = scan_at(truth)[::every]
    hits = hits + rng.normal(0, 0.01, hits.shape)
    reference = reference_at(truth + [-0.4, 0.02, -0.1], truth + [0.3, -0.04, 0.08])
    return hits, reference, truth + np.array([0.07, -0.11, 0.12])


@pytest.mark.parametrize('refine', [False, True])
def test_brute_force_twin_agrees(refine):
    """The fast matcher returns the brute-force search's pose and response."""
    hits, reference, predicted = noisy_case(11, 3)
    result = CorrelativeScanMatcher(KARTO).match(hits, predicted, reference, refine=refine)
    pose, response = brute_force_match(hits, predicted, reference, KARTO, refine)
    np.testing.assert_allclose(result.pose, pose, atol=1e-9)
    assert result.response == pytest.approx(response, abs=1e-9)


@pytest.mark.parametrize('penalize', [True, False])
def test_refinement_off_is_the_lattice_result_exactly(penalize):
    """
    use_scan_refinement false gives Karto's lattice result, bit for bit.

    The refined match keeps that result beside its own (lattice_pose, lattice_covariance),
    and its responses are the lattice's; a bare MatcherConfig is Karto's matcher too.
    """
    truth = np.array([9.0, 1.2, -0.3])
    rng = np.random.default_rng(12)
    hits = scan_at(truth) + rng.normal(0, 0.01, (360, 2))
    reference = reference_at(truth + [-0.5, 0.03, 0.04], truth + [-1.0, -0.02, -0.03])
    predicted = truth + np.array([0.04, -0.03, 0.02])
    off = CorrelativeScanMatcher(KARTO).match(hits, predicted, reference, penalize=penalize)
    bare = CorrelativeScanMatcher(MatcherConfig()).match(hits, predicted, reference,
                                                         penalize=penalize)
    on = CorrelativeScanMatcher(CONFIG).match(hits, predicted, reference, penalize=penalize)
    assert off.lattice_pose is None and off.lattice_covariance is None
    np.testing.assert_array_equal(on.lattice_pose, off.pose)
    np.testing.assert_array_equal(on.lattice_covariance, off.covariance)
    np.testing.assert_array_equal(on.covariance, off.covariance)  # the default: Karto's
    np.testing.assert_array_equal(bare.pose, off.pose)
    assert (on.response, on.coarse_response, on.runner_up) == (
        off.response, off.coarse_response, off.runner_up)
    assert not np.array_equal(on.pose, off.pose)  # the refinement did something
    assert np.hypot(*(on.pose[:2] - truth[:2])) < 0.003 and abs(on.pose[2] - truth[2]) < 0.001


def test_on_angle_border_tells_when_the_near_best_poses_reach_the_angle_range_ends():
    """A heading error near the range's end reaches it; a good prediction does not."""
    truth = np.array([6.0, 1.0, 0.15])
    hits = scan_at(truth)
    reference = reference_at(truth + [-0.4, 0.03, -0.05], truth + [0.3, -0.02, 0.04])
    narrow = replace(CONFIG, coarse_search_angle_offset=0.1745, report_angle_border=True)
    inside = CorrelativeScanMatcher(narrow).match(hits, truth + [0.05, -0.03, 0.02], reference)
    edge = CorrelativeScanMatcher(narrow).match(hits, truth + [0.05, -0.03, -0.16], reference)
    assert inside.on_angle_border is False and edge.on_angle_border is True
    assert abs(edge.pose[2] - truth[2]) < 0.01  # found, at the range's end
    assert CorrelativeScanMatcher(CONFIG).match(hits, truth, reference).on_angle_border is None


LOOP = replace(MatcherConfig.loop(SlamParams().replace(use_scan_refinement=False)),
               search_size=1.0)


def test_peaks_are_the_brute_force_tops_of_the_best_and_the_runner_up():
    """peak_response and runner_up_peak: the best of Karto's fine pass around each pose."""
    hits, reference, predicted = noisy_case(5, 2)
    matcher = CorrelativeScanMatcher(LOOP)
    result = matcher.match(hits, predicted, reference, penalize=False, refine=False,
                           distinct=(0.1, 0.05), peaks=True)
    assert result.runner_up_pose is not None
    grid, origin = twin_grid(reference, predicted, LOOP, 14.0)
    for pose, peak in ((result.pose, result.peak_response),
                       (result.runner_up_pose, result.runner_up_peak)):
        _, top = twin_fine(grid, origin, hits, pose, LOOP, False)
        assert peak == pytest.approx(top, abs=1e-9)
    assert result.peak_response > result.coarse_response
    plain = matcher.match(hits, predicted, reference, penalize=False, refine=False)
    assert plain.peak_response is None and plain.runner_up_peak is None
    with pytest.raises(ValueError, match='without motion penalties'):
        matcher.match(hits, predicted, reference, peaks=True)
    empty = matcher.match(hits, predicted, np.zeros((0, 2)), penalize=False, peaks=True)
    assert empty.peak_response == 0.0 and empty.runner_up_peak is None
    # with the fine pass as well (refine), the optimum's peak is that pass's own response
    refined = matcher.match(hits, predicted, reference, penalize=False,
                            distinct=(0.1, 0.05), peaks=True)
    assert refined.peak_response == pytest.approx(result.peak_response, abs=1e-12)
    assert refined.peak_response == pytest.approx(refined.response, abs=1e-12)
    assert refined.runner_up_peak == pytest.approx(result.runner_up_peak, abs=1e-12)


def test_the_peak_response_does_not_depend_on_where_the_lattice_falls():
    """Moving the coarse lattice by half a step moves its best response, not the peak's."""
    truth = np.array([2.0, 1.0, 0.4])
    hits = scan_at(truth)
    reference = reference_at(truth + [-0.3, 0.02, -0.05], truth + [0.25, -0.03, 0.04])
    step = 2 * LOOP.resolution
    lattice, peak = [], []
    turn = LOOP.coarse_angle_resolution
    # (not half a step off in x and y at once: the lattice point nearest the top is then a
    # cell off in both, and a point at another heading scores best; its fine pass is on
    # another peak's slope)
    for shift in ((0.0, 0.0, 0.0), (step / 2, 0.0, 0.0), (0.0, step / 2, 0.0),
                  (0.0, 0.0, turn / 2), (step / 4, step / 4, turn / 4)):
        result = CorrelativeScanMatcher(LOOP).match(hits, truth + np.array(shift), reference,
                                                    penalize=False, refine=False, peaks=True)
        lattice.append(result.coarse_response)
        peak.append(result.peak_response)
    assert max(lattice) / min(lattice) > 1.5
    assert max(peak) / min(peak) < 1.05
