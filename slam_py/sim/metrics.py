"""Trajectory error after rigid alignment (absolute trajectory error, ATE)."""

from __future__ import annotations

import math

import numpy as np

from slam_py.core.se2 import pose_difference, relative


def align_rigid(estimate_xy: np.ndarray, truth_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the rotation R and translation t minimising |R @ est + t - truth| (Umeyama)."""
    mu_e = estimate_xy.mean(axis=0)
    mu_t = truth_xy.mean(axis=0)
    cov = (truth_xy - mu_t).T @ (estimate_xy - mu_e)
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    rot = u @ np.diag([1.0, d]) @ vt
    return rot, mu_t - rot @ mu_e


def ate_rmse(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Return the position RMSE (m) of estimated poses against the truth after alignment."""
    est = np.asarray(estimate)[:, :2]
    ref = np.asarray(truth)[:, :2]
    rot, trans = align_rigid(est, ref)
    residual = est @ rot.T + trans - ref
    return float(np.sqrt((residual ** 2).sum(axis=1).mean()))


FALSE_EDGE_TRANSLATION = 0.3  # m: a loop edge further than this from the truth is false
FALSE_EDGE_ROTATION = np.radians(5.0)


def edge_errors(edges, measurements, truth: np.ndarray) -> np.ndarray:
    """
    Return each edge's (translation m, rotation rad) error against the true relative pose.

    :param edges: (K, 2) node index pairs (a, b); the measurement is b's pose in a's frame.
    :param measurements: (K, 3) the edges' measured relative poses.
    :param truth: (N, 3) the nodes' true poses.
    """
    edges = np.asarray(edges, dtype=int).reshape(-1, 2)
    if len(edges) == 0:
        return np.zeros((0, 2))
    true_rel = relative(truth[edges[:, 0]], truth[edges[:, 1]])
    return pose_difference(true_rel, np.asarray(measurements, dtype=float).reshape(-1, 3))


def graph_edge_errors(edges, truth: np.ndarray) -> np.ndarray:
    """Return edge_errors of pose-graph edges (objects with a, b and measurement)."""
    return edge_errors([(e.a, e.b) for e in edges], [e.measurement for e in edges], truth)


def false_edges(errors: np.ndarray) -> np.ndarray:
    """Return which edges are false: off by more than 0.3 m or 5 degrees (a boolean mask)."""
    errors = np.asarray(errors).reshape(-1, 2)
    return (errors[:, 0] > FALSE_EDGE_TRANSLATION) | (errors[:, 1] > FALSE_EDGE_ROTATION)


def revisits(truth: np.ndarray, *, radius: float = 1.0, separation: float = 10.0,
             gap: int = 3) -> list[tuple[int, int]]:
    """
    Return the revisits of a true trajectory as (first, last) node ranges.

    A node revisits when an older node lies within radius of it and more than separation
    metres of path before it; consecutive revisiting nodes (at most gap apart) form one
    revisit, which a loop closure anywhere in it closes.
    """
    xy = np.asarray(truth)[:, :2]
    path = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    found = []
    for n in range(len(xy)):
        older = np.nonzero(path[n] - path[:n] > separation)[0]
        if len(older) and np.min(np.hypot(*(xy[older] - xy[n]).T)) < radius:
            found.append(n)
    runs: list[tuple[int, int]] = []
    for n in found:
        if runs and n - runs[-1][1] <= gap:
            runs[-1] = (runs[-1][0], n)
        else:
            runs.append((n, n))
    return runs


def unclosed(revisit_runs, loop_nodes, margin: int = 3) -> int:
    """Return how many revisits have no loop closure at any of their nodes (within margin)."""
    loop_nodes = np.asarray(sorted({int(n) for n in loop_nodes}), dtype=int)
    count = 0
    for first, last in revisit_runs:
        hit = loop_nodes[(loop_nodes >= first - margin) & (loop_nodes <= last + margin)]
        count += len(hit) == 0
    return count


def _near_fraction(points: np.ndarray, reference: np.ndarray, within: float) -> float:
    """Return the fraction of points within a distance of their nearest reference point."""
    if len(points) == 0 or len(reference) == 0:
        return 0.0
    nearest = np.full(len(points), np.inf)
    for start in range(0, len(reference), 2048):  # bounded memory: points x 2048 at a time
        block = reference[start:start + 2048]
        d2 = ((points[:, None, :] - block[None, :, :]) ** 2).sum(axis=2)
        nearest = np.minimum(nearest, d2.min(axis=1))
    return float(np.mean(nearest < within * within))


def _scans_prefer(node: int, ids: list[int], truth: np.ndarray, hits: list[np.ndarray],
                  within: float) -> tuple[np.ndarray, float, float]:
    """
    Match a node's scan to other scans placed at their reference poses.

    Returns the matched pose (slam_toolbox's loop search, then its sequential matcher, both
    started at the node's reference pose) and the fractions of the scan's points within
    `within` of the others' at the reference pose and at the matched pose.
    """
    from slam_py.core.matcher import CorrelativeScanMatcher, MatcherConfig
    from slam_py.core.se2 import transform_points
    from slam_py.params import SlamParams
    reference = np.vstack([transform_points(truth[i], hits[i]) for i in ids])
    params = SlamParams()
    coarse = CorrelativeScanMatcher(MatcherConfig.loop(params)).match(
        hits[node], truth[node], reference, penalize=False, refine=False)
    found = CorrelativeScanMatcher(MatcherConfig.sequential(params)).match(
        hits[node], coarse.pose, reference, penalize=False).pose
    at_truth = _near_fraction(transform_points(truth[node], hits[node]), reference, within)
    at_found = _near_fraction(transform_points(found, hits[node]), reference, within)
    return found, at_truth, at_found


def _false_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Return how far pose b is from pose a in units of the false-edge limits."""
    moved, turned = pose_difference(a, b)
    return max(moved / FALSE_EDGE_TRANSLATION, turned / FALSE_EDGE_ROTATION)


def reference_disagrees(node: int, truth: np.ndarray, hits: list[np.ndarray], *,
                        neighbours: int = 3, within: float = 0.05, margin: float = 0.2) -> bool:
    """
    Return whether a node's reference pose disagrees with its own scan and its neighbours'.

    Corrected logs are a particle filter's estimate, not a measured truth: now and then one
    pose is off by a few degrees or decimetres. An edge judged against such a pose is
    "false" by the reference's error, not the edge's. The test: place the neighbouring scans
    (up to `neighbours` each side) at their reference poses, match the node's scan to them,
    and call the reference wrong when the match lands a false-edge distance away (0.3 m or
    5 degrees) and puts at least `margin` more of the scan's points within `within` of the
    neighbours' points.

    :param hits: every node's scan points in its own frame.
    """
    ids = [i for i in range(node - neighbours, node + neighbours + 1)
           if i != node and 0 <= i < len(truth)]
    found, at_truth, at_found = _scans_prefer(node, ids, truth, hits, within)
    return _false_distance(truth[node], found) > 1.0 and at_found >= at_truth + margin


def edge_disputed(a: int, b: int, measurement: np.ndarray, truth: np.ndarray,
                  hits: list[np.ndarray], *, neighbours: int = 3, within: float = 0.05,
                  margin: float = 0.2) -> bool:
    """
    Return whether the scans side with an edge (a -> b, measured) against the reference.

    Either node's reference pose contradicts its own neighbours (reference_disagrees), or
    b's scan matched to a's neighbourhood at the reference lands nearer the pose the edge
    measures than the reference pose of b, and fits that neighbourhood better by `margin`:
    the reference's two passes disagree with each other where the edge does not.
    """
    if reference_disagrees(a, truth, hits, neighbours=neighbours, within=within,
                           margin=margin) or reference_disagrees(
                               b, truth, hits, neighbours=neighbours, within=within,
                               margin=margin):
        return True
    from slam_py.core.se2 import compose
    ids = [i for i in range(a - neighbours, a + neighbours + 1) if 0 <= i < len(truth)
           and i != b]
    found, at_truth, at_found = _scans_prefer(b, ids, truth, hits, within)
    measured = compose(truth[a], np.asarray(measurement, dtype=float))
    nearer = _false_distance(measured, found) < _false_distance(truth[b], found)
    return nearer and at_found >= at_truth + margin


def relative_error(estimate: np.ndarray, truth: np.ndarray,
                   distance: float = 1.0) -> tuple[float, float]:
    """
    Return the RMS error (m, rad) of the motion over each stretch of distance metres.

    For every node, the stretch ends at the first later node at least distance metres on
    along the true path; the error is the estimated motion over it against the true one
    (the relative pose error of Kuemmerle et al. 2009, after no alignment).
    """
    truth = np.asarray(truth)
    estimate = np.asarray(estimate)
    path = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(truth[:, :2], axis=0).T))])
    ends = np.searchsorted(path, path + distance)
    starts = np.nonzero(ends < len(path))[0]
    if len(starts) == 0:
        return 0.0, 0.0
    errors = pose_difference(relative(truth[starts], truth[ends[starts]]),
                             relative(estimate[starts], estimate[ends[starts]]))
    return tuple(float(v) for v in np.sqrt((errors ** 2).mean(axis=0)))


def seed_summary(by_seed: dict) -> dict:
    """
    Return the mean and the worst over seeds of one system's results on one run.

    :param by_seed: seed -> (loop edges, false loop edges, ATE m).
    :returns: seeds, loops_mean, loops_min, false_mean, false_max, ate_mean, ate_worst
        (the worst: fewest loop edges, most false ones, highest ATE).
    """
    if not by_seed:
        raise ValueError('seed_summary needs the results of at least one seed')
    loops, false, ate = (np.array(v, dtype=float) for v in zip(*by_seed.values()))
    return {'seeds': len(by_seed), 'loops_mean': float(loops.mean()),
            'loops_min': int(loops.min()), 'false_mean': float(false.mean()),
            'false_max': int(false.max()), 'ate_mean': float(ate.mean()),
            'ate_worst': float(ate.max())}


def seeds_worse(a: dict, b: dict, *, higher_is_worse: bool = True,
                tolerance: float = 0.0) -> tuple[int, int]:
    """
    Return on how many seeds a is worse than b by more than tolerance, and how many both have.

    :param a: seed -> value (an ATE, a count of loop edges) of one system.
    :param b: seed -> the same value of the other system.
    :param higher_is_worse: True for an ATE or false edges, False for loop edges.
    :param tolerance: a difference up to this is a tie (not worse).
    """
    if tolerance < 0:
        raise ValueError(f'seeds_worse: tolerance must be >= 0, got {tolerance}')
    common = sorted(set(a) & set(b))
    sign = 1.0 if higher_is_worse else -1.0
    return sum(sign * (a[s] - b[s]) > tolerance for s in common), len(common)


# Student's t, 97.5% quantile, for 1, 2, ... degrees of freedom (the last for 30 and more)
T_975 = (float('nan'), 12.71, 4.30, 3.18, 2.78, 2.57, 2.45, 2.36, 2.31, 2.26, 2.23, 2.20,
         2.18, 2.16, 2.14, 2.13, 2.12, 2.11, 2.10, 2.09, 2.09, 2.08, 2.07, 2.07, 2.06, 2.06,
         2.06, 2.05, 2.05, 2.05, 2.04)


def half_width_95(values) -> float:
    """Return the half-width of the 95% t interval of the mean of 2 or more samples."""
    values = np.asarray(values, dtype=float).ravel()
    return float(T_975[min(len(values) - 1, len(T_975) - 1)] * values.std(ddof=1)
                 / math.sqrt(len(values)))


def mean_interval(values) -> tuple[float, float, float]:
    """
    Return the mean of independent samples and its two-sided 95% t interval (low, high).

    With fewer than two samples the interval is unknown: (mean, nan, nan).
    """
    values = np.asarray(values, dtype=float).ravel()
    if len(values) == 0:
        raise ValueError('mean_interval needs at least one value')
    mean = float(values.mean())
    if len(values) < 2:
        return mean, math.nan, math.nan
    half = half_width_95(values)
    return mean, mean - half, mean + half


def paired_difference(a: dict, b: dict) -> tuple[float, float, float, int]:
    """
    Return a - b over the seeds both have: mean, 95% interval (low, high), seeds.

    Each seed draws the odometry noise (and the synthetic worlds' noise) afresh, so the
    seeds' differences are independent samples; where the interval spans 0 the seeds do
    not tell the two systems apart.
    """
    common = sorted(set(a) & set(b))
    if not common:
        raise ValueError('paired_difference: the two systems share no seed')
    return (*mean_interval([a[s] - b[s] for s in common]), len(common))
