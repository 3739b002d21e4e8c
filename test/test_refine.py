"""The scan refinement (core/refine.py): accuracy, calibration, its box, the lattice kept."""

import numpy as np
import pytest
from slam_py.core.mapper import Mapper
from slam_py.core.matcher import CorrelativeScanMatcher, MatcherConfig
from slam_py.core.refine import refine_pose
from slam_py.core.scan import scan_to_points
from slam_py.core.se2 import transform_points, wrap_angle
from slam_py.params import SlamParams
from slam_py.sim.lidar import cast, SCAN_270, SCAN_360
from slam_py.sim.metrics import ate_rmse, relative_error
from slam_py.sim.scenarios import CORRIDOR_WAYPOINTS, geometry_of, office_loop, STRONG_DRIFT
from slam_py.sim.trajectory import simulate
from slam_py.sim.world import featureless_corridor, office_floor

WORLD = office_floor()


def scan(pose, model, rng):
    """Return the noisy hits (base frame) of a scan taken at pose."""
    return scan_to_points(cast(WORLD, np.asarray(pose), model, rng), geometry_of(model),
                          max_laser_range=20.0).hits


def synthetic_matches(model, n, seed):
    """
    Match scans at known poses along the office corridor against scans taken behind them.

    :returns: (truth, result) pairs, the reference scans placed at their true poses.
    """
    rng = np.random.default_rng(seed)
    params = SlamParams().replace(scan_refinement_covariance='hessian')
    config = MatcherConfig.sequential(params, min(20.0, model.range_max))
    matcher = CorrelativeScanMatcher(config)
    pairs = []
    for _ in range(n):
        x = rng.uniform(4.0, 16.0)
        heading = rng.choice([0.0, np.pi]) + rng.normal(0.0, 0.3)
        truth = np.array([x, 3.0 + rng.normal(0.0, 0.2), heading])
        back = np.array([np.cos(heading), np.sin(heading), 0.0])
        poses = [truth - 0.5 * k * back + [0.0, 0.0, rng.normal(0.0, 0.05)] for k in (1, 2, 3)]
        reference = np.vstack([transform_points(p, scan(p, model, rng)) for p in poses])
        predicted = truth + rng.normal(0.0, [0.03, 0.03, 0.02])
        pairs.append((truth, matcher.match(scan(truth, model, rng), predicted, reference)))
    return pairs


def error(pose, truth):
    """Return pose - truth, the heading wrapped."""
    difference = np.asarray(pose) - truth
    difference[2] = wrap_angle(difference[2])
    return difference


@pytest.fixture(scope='module', params=[SCAN_360, SCAN_270], ids=['360 beams', '1081 beams'])
def matches(request):
    """Synthetic matches with known truth, for one lidar."""
    return synthetic_matches(request.param, 40, seed=21)


def test_refined_pose_is_several_times_more_accurate(matches):
    """Against the truth, the refined heading error is a fraction of the lattice's."""
    refined = np.array([error(r.pose, t) for t, r in matches])
    lattice = np.array([error(r.lattice_pose, t) for t, r in matches])
    rms = np.sqrt((refined ** 2).mean(axis=0))
    rms_lattice = np.sqrt((lattice ** 2).mean(axis=0))
    assert rms[2] < 0.3 * rms_lattice[2]
    assert np.hypot(*rms[:2]) < 0.7 * np.hypot(*rms_lattice[:2])


def test_covariance_is_calibrated(matches):
    """With the fit's Hessian covariance, the normalised squared error is 0.5 to 2 per DOF."""
    nees = [error(r.pose, t) @ np.linalg.solve(r.covariance, error(r.pose, t))
            for t, r in matches]
    assert 0.5 <= np.mean(nees) / 3 <= 2.0


def corridor_points(length=8.0, spacing=0.01, features=True):
    """Return the two walls of a corridor along x at y = +-1, with a pillar if features."""
    x = np.arange(-length / 2, length / 2, spacing)
    points = [np.stack([x, np.full_like(x, -1.0)], 1), np.stack([x, np.full_like(x, 1.0)], 1)]
    if features:
        y = np.arange(-1.0, -0.6, spacing)
        points += [np.stack([np.full_like(y, 1.5), y], 1), np.stack([np.full_like(y, 1.9), y], 1)]
    return np.vstack(points)


def test_refinement_stays_in_its_box_and_says_so():
    """A reference 5 cm away along y: the pose stops at the box, the covariance covers it."""
    rng = np.random.default_rng(3)
    hits = corridor_points() + rng.normal(0.0, 0.002, corridor_points().shape)
    reference = corridor_points() + [0.0, 0.05]
    low, high = np.array([-0.02, -0.02, -0.03]), np.array([0.02, 0.02, 0.03])
    result = refine_pose(hits, reference, np.zeros(3), low, high, max_gate=0.1, min_gate=0.01)
    assert result is not None and result.bounded
    assert np.all(result.pose >= low - 1e-12) and np.all(result.pose <= high + 1e-12)
    assert result.pose[1] == pytest.approx(0.02)
    assert result.covariance[1, 1] >= 0.03 ** 2 * 0.9  # the 3 cm the box held back
    free = refine_pose(hits, reference, np.zeros(3), -np.ones(3), np.ones(3), max_gate=0.1,
                       min_gate=0.01)
    assert free.pose[1] == pytest.approx(0.05, abs=0.002) and not free.bounded


def test_unobserved_direction_keeps_the_lattice_value():
    """In a featureless corridor x is not observed: it stays put and is marked degenerate."""
    walls = corridor_points(features=False)
    hits = walls[np.abs(walls[:, 0]) < 3.0]
    start = np.array([0.013, 0.004, 0.002])
    low, high = -np.full(3, 0.02), np.full(3, 0.02)
    result = refine_pose(hits, walls, start, low, high, max_gate=0.1, min_gate=0.01)
    assert result.degenerate
    assert result.pose[0] == pytest.approx(start[0], abs=1e-9)
    assert abs(result.pose[1]) < 1e-3 and abs(result.pose[2]) < 1e-4
    with_pillar = refine_pose(corridor_points()[::2], corridor_points(), start,
                              low, high, max_gate=0.1, min_gate=0.01)
    assert not with_pillar.degenerate and np.abs(with_pillar.pose).max() < 1e-3


def test_unobserved_direction_takes_the_prediction():
    """Given a prediction, the corridor's axis takes its x; y and theta stay the fit's."""
    walls = corridor_points(features=False)
    hits = walls[np.abs(walls[:, 0]) < 3.0]
    start = np.array([0.013, 0.004, 0.002])
    prediction = np.array([0.081, 0.03, 0.02])  # off in every direction
    low, high = -np.full(3, 0.02), np.full(3, 0.02)
    result = refine_pose(hits, walls, start, low, high, max_gate=0.1, min_gate=0.01,
                         prediction=prediction)
    assert result.degenerate and result.predicted
    assert result.pose[0] == pytest.approx(prediction[0], abs=1e-6)  # outside the box too
    assert abs(result.pose[1]) < 1e-3 and abs(result.pose[2]) < 1e-4
    with_pillar = refine_pose(corridor_points()[::2], corridor_points(), start, low, high,
                              max_gate=0.1, min_gate=0.01, prediction=prediction)
    assert not with_pillar.predicted and np.abs(with_pillar.pose).max() < 1e-3


@pytest.mark.parametrize('flag', [True, False])
def test_only_an_odometry_centre_is_taken_along_the_axis(flag):
    """The matcher remaps to its centre only when told it is odometry, and the flag allows."""
    rng = np.random.default_rng(8)
    walls = corridor_points(length=16.0, features=False)
    hits = walls[np.abs(walls[:, 0]) < 5.0][::3]
    hits = hits + rng.normal(0.0, 0.003, hits.shape)
    params = SlamParams().replace(scan_refinement_unobserved_from_odometry=flag)
    matcher = CorrelativeScanMatcher(MatcherConfig.sequential(params))
    centre = np.array([0.07, 0.02, 0.01])  # the truth is the origin
    odometry = matcher.match(hits, centre, walls, from_odometry=True)
    graph = matcher.match(hits, centre, walls, from_odometry=False)
    loop_like = matcher.match(hits, centre, walls, penalize=False, from_odometry=False)
    assert odometry.unobserved_from_odometry is flag
    assert not graph.unobserved_from_odometry and not loop_like.unobserved_from_odometry
    for result in (odometry, graph, loop_like):  # across the axis every one is the scan's
        assert abs(result.pose[1]) < 3e-3 and abs(result.pose[2]) < 2e-3
    if flag:
        assert odometry.pose[0] == pytest.approx(centre[0], abs=1e-6)
    else:
        assert odometry.pose[0] == pytest.approx(graph.pose[0], abs=1e-9)


def featureless_corridor_ate(params, seed):
    """Map a drive up and down a bare 36 m corridor (bench/loops.py's row); return the ATE."""
    seq = simulate(featureless_corridor(), CORRIDOR_WAYPOINTS, SCAN_360, error=STRONG_DRIFT,
                   seed=seed)
    return mapped(params, seq)[0]


@pytest.mark.parametrize('seed', [0, 1])
def test_a_featureless_corridor_takes_its_axis_from_odometry(seed):
    """
    Where no scan observes the corridor's axis, the odometry's value beats the lattice's.

    The lattice's correlation with the chain behind the scan peaks behind the truth there
    (docs/results.md, "The corridors"); bench/loops.py's four seeds: ATE 0.305 -> 0.167 m.
    """
    params = SlamParams()
    on = featureless_corridor_ate(params, seed)
    off = featureless_corridor_ate(
        params.replace(scan_refinement_unobserved_from_odometry=False), seed)
    assert on <= 0.75 * off


def test_the_heading_is_weighed_against_the_lattice_step():
    """A fit far finer than heading_limit keeps its heading; a loose one gives way to start's."""
    rng = np.random.default_rng(5)
    hits = corridor_points()[::2] + rng.normal(0.0, 0.002, corridor_points()[::2].shape)
    start = np.array([0.012, -0.009, 0.004])
    low, high = -np.full(3, 0.02), np.full(3, 0.02)
    free = refine_pose(hits, corridor_points(), start, low, high, max_gate=0.1, min_gate=0.01)
    assert free.heading_weight == 1.0 and abs(free.pose[2]) < 5e-4
    deviation = np.sqrt(free.covariance[2, 2])
    assert 1e-6 < deviation < np.radians(1.0)
    fine = refine_pose(hits, corridor_points(), start, low, high, max_gate=0.1,
                       min_gate=0.01, heading_limit=10.0 * deviation)
    assert fine.heading_weight > 0.98 and fine.pose == pytest.approx(free.pose)
    equal = refine_pose(hits, corridor_points(), start, low, high, max_gate=0.1,
                        min_gate=0.01, heading_limit=deviation)
    assert equal.heading_weight == pytest.approx(0.5, abs=0.01)
    assert equal.pose[2] == pytest.approx(0.5 * (start[2] + free.pose[2]), abs=1e-6)
    held = refine_pose(hits, corridor_points(), start, low, high, max_gate=0.1,
                       min_gate=0.01, heading_limit=1e-3 * deviation)
    assert held.heading_weight < 1e-5
    assert held.pose[2] == pytest.approx(start[2], abs=1e-7)
    # held at 4 mrad, the best x, y move a little off the truth (the pillar is 1.5 m out),
    # and still most of the way from start to it
    assert np.hypot(*held.pose[:2]) < 0.5 * np.hypot(*start[:2])
    assert held.covariance[2, 2] == pytest.approx(free.covariance[2, 2])


def test_sparse_noisy_scans_keep_mostly_the_lattice_heading(matches):
    """The matcher's limit: dense 1 cm-noise scans keep the fit; 90-beam 3 cm-noise ones not."""
    assert np.mean([r.heading_weight for _, r in matches]) > 0.9
    rng = np.random.default_rng(8)
    config = MatcherConfig.sequential(SlamParams(), 12.0)
    limit = config.fine_search_angle_resolution / np.sqrt(12.0)
    truth = np.array([10.0, 3.0, 0.1])
    reference = np.vstack([transform_points(p, scan(p, SCAN_360, rng))
                           for p in (truth - [0.5, 0.0, 0.0], truth - [1.0, 0.0, 0.0])])
    hits = scan(truth, SCAN_360, rng)[::4]
    hits = hits + rng.normal(0.0, 0.03, hits.shape)
    low, high = -np.full(3, 0.02), np.full(3, 0.03)
    start = truth + [0.005, 0.005, 0.002]
    result = refine_pose(hits, reference, start, low, high, max_gate=0.1, min_gate=0.01)
    weighed = refine_pose(hits, reference, start, low, high, max_gate=0.1, min_gate=0.01,
                          heading_limit=limit)
    assert weighed.heading_weight < 0.5
    moved = wrap_angle(result.pose[2] - start[2])
    assert wrap_angle(weighed.pose[2] - start[2]) == pytest.approx(
        weighed.heading_weight * moved, abs=1e-9)


def test_too_few_points_decline():
    """With almost nothing to pair, there is no refinement."""
    hits = np.array([[1.0, 0.0], [0.0, 1.0]])
    assert refine_pose(hits, corridor_points(), np.zeros(3), -np.ones(3), np.ones(3),
                       max_gate=0.1, min_gate=0.01) is None


@pytest.mark.parametrize('bad', [np.nan, np.inf, -np.inf])
def test_a_non_finite_point_gives_no_refinement_and_a_bad_reference_point_is_ignored(bad):
    """A scan point that is not finite: no fit; such a reference point: the same fit."""
    hits = corridor_points()[::2].copy()
    box = (-np.full(3, 0.02), np.full(3, 0.02))
    clean = refine_pose(hits, corridor_points(), np.zeros(3), *box, max_gate=0.1,
                        min_gate=0.01)
    broken = hits.copy()
    broken[5] = [bad, 0.3]
    with np.errstate(all='ignore'):
        assert refine_pose(broken, corridor_points(), np.zeros(3), *box, max_gate=0.1,
                           min_gate=0.01) is None
        reference = corridor_points().copy()
        reference[7] = [bad, 0.5]
        result = refine_pose(hits, reference, np.zeros(3), *box, max_gate=0.1,
                             min_gate=0.01)
    assert np.isfinite(result.pose).all() and np.isfinite(result.covariance).all()
    np.testing.assert_allclose(result.pose, clean.pose, atol=1e-9)


def mapped(params, seq):
    """Map a whole run; return the ATE against the truth, rotation per metre and mapper."""
    mapper = Mapper(params)
    geometry = geometry_of(seq.model)
    taken = [i for i in range(len(seq.stamps)) if mapper.process_ranges(
        seq.ranges[i], geometry, seq.odom_poses[i], seq.stamps[i]).accepted]
    truth = seq.true_poses[taken]
    return ate_rmse(mapper.poses(), truth), relative_error(mapper.poses(), truth)[1], mapper


@pytest.fixture(scope='module')
def office():
    """Once around the office floor: 1081 beams, drifting odometry."""
    return office_loop()


def test_office_sequential_matching_halves_the_lattice_error(office):
    """At slam_toolbox's defaults, sequential matching alone: ATE and rotation per m halved."""
    sequential = SlamParams().replace(do_loop_closing=False)
    lattice_ate, lattice_turn, _ = mapped(sequential.replace(use_scan_refinement=False), office)
    refined_ate, refined_turn, _ = mapped(sequential, office)
    assert refined_ate <= 0.5 * lattice_ate
    assert refined_turn <= 0.5 * lattice_turn


def test_office_full_slam_within_a_centimetre(office):
    """Full SLAM at slam_toolbox's defaults maps the office floor to 1 cm ATE."""
    ate, _, mapper = mapped(SlamParams(), office)
    assert mapper.stats['loop_closures'] >= 1
    assert ate <= 0.010
