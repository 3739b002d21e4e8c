"""
Sub-cell scan matching: a continuous refinement of the correlative matcher's optimum.

Karto's matcher returns the best pose of a lattice (1 cm, 0.2 degrees at slam_toolbox's
defaults), and its flat-topped response (a uint8 grid smeared 10 cm wide) often leaves the
optimum more than a cell from the truth. This refines it as PL-ICP does (Censi 2008, "An ICP
variant using a point-to-line metric"): every scan point is paired with the line through the
reference points around it (their principal axis, kernels.local_lines), and Gauss-Newton
minimises the squared point-to-line distances. Pairs are re-made a few times; points far
from their line (a robust gate at three deviations of the residuals) are left out.

The refinement starts at the lattice optimum and is bounded to the coarse optimum's cell and
its neighbours (+-1 coarse step in x, y and theta around it, bounds_around_coarse), so it
settles what the lattice could not resolve and never moves to another basin of the response
(as wide as the 10 cm smear) along any direction the scan observes. Directions the scan
cannot tell apart (a corridor's axis) have no basin and are not fitted: their steps are
dropped (the degeneracy-aware solution of Zhang et al. 2016, "On degeneracy of
optimization-based state estimation problems"). Given a prediction measured otherwise (the
odometry's, passed by the sequential matcher and the localizer when they have odometry),
those directions then take the prediction's value, box or not, as Zhang et al.'s solution
remapping does: along an axis the scan does not observe, the correlation with a chain
behind the scan peaks behind the truth (14 cm on average in a featureless corridor, in
Karto's matcher as in ours; docs/results.md, "The corridors"), and the odometry is the only
measurement there. Without one (loop, near-chain and pair matches start at the graph's
estimate, mapping without odometry at a constant-velocity guess) they keep the lattice's
value; so does a fit that fails or that the matcher declines (DECLINE_EXCESS).

The heading is the variance-weighted mean of the lattice's and the fit's: the lattice's
deviation is its step's quantisation error (step / sqrt(12), the caller's heading_limit), the
fit's its Gauss-Newton one; x and y are then solved again with that heading held. On
synthetic scans (1 cm noise, 360 to 1081 beams) the fit's heading deviation is 0.01 to 0.02
degrees against 0.058 for the 0.2-degree lattice, so the fit's heading wins and the rotation
error per metre halves; on the 180-beam real logs of bench/loops.py it is 0.05 to 0.11 degrees
and the fit's heading is the noisier one (line normals fitted to sparse reference points):
taken whole, it bent the MIT infinite corridor (ATE 2.6 -> 6 to 9 m over four odometry seeds,
with fewer loops found).

The covariance is the Gauss-Newton one: the residual variance times the inverse Hessian
(as Censi 2007 and Cartographer's Ceres matcher read it), plus the squared distance to the
unbounded optimum wherever the bound held the pose back, plus a floor (1 mm, 0.1 mrad). A fit
whose unbounded optimum lies far outside the box disagrees with the lattice; the matcher then
keeps the lattice result (DECLINE_EXCESS).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from slam_py.core.kernels import bin_moments, refine_passes
from slam_py.core.se2 import transform_points, wrap_angle

BIN_SIZE = 0.1  # m: a line is fitted to the reference points of the 3 x 3 bins around
MIN_NEIGHBOURS = 3
LINE_RATIO = 0.1  # spread across / along the line above which the fit is a corner
ASSOCIATIONS = 3  # times the points are paired with lines, each followed by one step
GATE_DEVIATIONS = 3.0  # residuals beyond this many robust deviations are left out
MIN_POINTS = 20  # fewer paired points than this: no refinement
# The fit's heading is taken whole when its weight against the lattice's is at least this
# (its deviation a third of the lattice step's quantisation error or less).
FIT_HEADING_WEIGHT = 0.9
DEGENERATE = 1e-3  # Hessian eigenvalues below this fraction of the largest: no information
SLACK = 2.0  # the passes may roam this many boxes wide; the result is put back in the box
BOX_STEPS = 1.0  # the box: this many coarse steps around the coarse optimum
# A fit whose free optimum lies further than this many box half-widths outside the box
# disagrees with the lattice: the matcher keeps the lattice result (on 1-degree real scans
# such fits made the rotation error per metre worse; on synthetic scans they are rare).
DECLINE_EXCESS = 1.0
MIN_VARIANCE = (1e-6, 1e-6, 1e-8)  # m^2, m^2, rad^2: no edge is surer than 1 mm, 0.1 mrad
CONVERGED = 1e-6  # a step smaller than this (m, and rad times the scan's extent) ends


@dataclass(frozen=True)
class Refinement:
    """
    A refined pose and its Gauss-Newton covariance (x, y, theta).

    degenerate: some direction was not observed (its step dropped); the covariance then
    says nothing about that direction and the caller keeps the lattice's covariance.
    """

    pose: np.ndarray
    covariance: np.ndarray
    used: int
    degenerate: bool
    bounded: bool  # the bound held the pose back in some dimension
    excess: float = 0.0  # how far beyond the box the free optimum lay, in box half-widths
    heading_weight: float = 1.0  # the fit's share of the heading (the rest is start's)
    # the projection onto the directions the fit dropped (x, y, theta; zero when none)
    unobserved: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    predicted: bool = False  # the unobserved directions took the prediction's value


class LineReference:
    """The reference points' bin moments, for the line fits around one scan's points."""

    def __init__(self, reference: np.ndarray, queries: np.ndarray, reach: float) -> None:
        low = queries.min(axis=0) - reach - 2.0 * BIN_SIZE
        high = queries.max(axis=0) + reach + 2.0 * BIN_SIZE
        self.origin = low
        self.shape = tuple(int(v) for v in np.ceil((high - low) / BIN_SIZE).astype(int) + 1)
        self.slots, self.moments = bin_moments(np.ascontiguousarray(reference, dtype=float),
                                               low[0], low[1], BIN_SIZE, *self.shape)


def refine_pose(hits: np.ndarray, reference: np.ndarray, start: np.ndarray,
                low: np.ndarray, high: np.ndarray, *, max_gate: float,
                min_gate: float, heading_limit: float | None = None,
                prediction: np.ndarray | None = None) -> Refinement | None:
    """
    Refine a matched pose by point-to-line Gauss-Newton within a box; None if it cannot.

    :param hits: (N, 2) scan points in the scan's frame.
    :param reference: (M, 2) reference points in the map frame.
    :param start: [x, y, theta], the lattice optimum.
    :param low: the box's lower corner as offsets from start (x, y, theta), <= 0.
    :param high: its upper corner as offsets from start, >= 0.
    :param max_gate: m, the widest residual gate (the first pairing's).
    :param min_gate: m, the narrowest gate the robust deviation may set.
    :param heading_limit: rad, the deviation of start's heading (the lattice step's
        quantisation error): the heading is the variance-weighted mean of start's and the
        fit's (None: the fit's).
    :param prediction: [x, y, theta], a pose measured otherwise (odometry): the directions
        the scan does not observe take its value (None: start's, the lattice's).
    """
    hits = np.ascontiguousarray(hits, dtype=float)
    if len(hits) < MIN_POINTS or len(reference) < MIN_NEIGHBOURS:
        return None
    if not np.isfinite(hits).all():
        return None  # the scan's conversion drops such points; no fit on them regardless
    extent = float(np.sqrt((hits ** 2).sum(axis=1).mean()))  # metres per radian
    scale = np.array([1.0, 1.0, extent])  # theta in metres at the scan's extent
    reach = float(max(np.abs(low[:2]).max(), high[:2].max())
                  + max(-low[2], high[2]) * np.sqrt((hits ** 2).sum(axis=1).max()))
    lines = LineReference(reference, transform_points(start, hits), reach)
    refined = _passes(hits, lines, start, low, high, scale, max_gate, min_gate, True)
    if refined is None or heading_limit is None:
        return _unobserved_from(refined, prediction)
    # The two headings weighed by their variances: the lattice's is its step's quantisation
    # (heading_limit squared), the fit's its Gauss-Newton variance.
    weight = float(heading_limit ** 2 / (heading_limit ** 2 + refined.covariance[2, 2]))
    if weight >= FIT_HEADING_WEIGHT:
        return _unobserved_from(refined, prediction)
    # x and y solved again with the heading held at the weighted one; the heading's
    # variance stays the fit's.
    weighted = start.copy()
    weighted[2] = start[2] + weight * wrap_angle(refined.pose[2] - start[2])
    held = _passes(hits, lines, weighted, low, high, scale, max_gate, min_gate, False)
    if held is None:
        return None
    covariance = held.covariance.copy()
    covariance[2, 2] = refined.covariance[2, 2]
    return _unobserved_from(replace(held, covariance=covariance, heading_weight=weight),
                            prediction)


def _unobserved_from(refined: Refinement | None,
                     prediction: np.ndarray | None) -> Refinement | None:
    """Give the directions the fit dropped the prediction's value (Zhang et al.'s remapping)."""
    if refined is None or prediction is None or not refined.degenerate:
        return refined
    difference = np.asarray(prediction, dtype=float) - refined.pose
    difference[2] = wrap_angle(difference[2])
    pose = refined.pose + refined.unobserved @ difference
    pose[2] = wrap_angle(pose[2])
    return replace(refined, pose=pose, predicted=True)


def _passes(hits, lines, start, low, high, scale, max_gate, min_gate,
            heading: bool) -> Refinement | None:
    """Run the pairing and Gauss-Newton passes (kernels.refine_passes); heading False holds it."""
    ok, free, fitted, used, degenerate, unobserved = refine_passes(
        hits, lines.slots, lines.moments, lines.origin[0], lines.origin[1], BIN_SIZE,
        *lines.shape, np.asarray(start, dtype=float), np.asarray(low, dtype=float),
        np.asarray(high, dtype=float), scale, max_gate, min_gate, heading, ASSOCIATIONS,
        MIN_POINTS, MIN_NEIGHBOURS, LINE_RATIO, GATE_DEVIATIONS, DEGENERATE, SLACK, CONVERGED)
    if not ok:
        return None
    # The result is put back in the box; where the box held it, the error is at least the
    # way to the free optimum.
    offset = np.clip(free, low, high)
    held = free - offset
    covariance = fitted + np.outer(held, held) + np.diag(MIN_VARIANCE)
    pose = start + offset
    pose[2] = wrap_angle(pose[2])
    excess = float(np.max(np.abs(held) / np.maximum(0.5 * (high - low), 1e-12)))
    return Refinement(pose, covariance, int(used), bool(degenerate), bool(np.any(held != 0.0)),
                      excess, unobserved=unobserved)


def bounds_around_coarse(coarse_pose: np.ndarray, start: np.ndarray, resolution: float,
                         coarse_angle_resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """
    Return the box the refinement may search, as offsets from start (the fine optimum).

    The coarse optimum's cell and its neighbours: +-BOX_STEPS coarse steps (2 cells) in x and
    y and +-BOX_STEPS coarse angle steps in theta around the coarse optimum. Karto's fine
    pass covers half of that; its response, flat-topped over a 10 cm smear, often leaves the
    coarse optimum more than half a step from the truth (test_refine's synthetic matches),
    and a basin of the response is as wide as the smear, far wider than this.
    """
    half = BOX_STEPS * np.array([2.0 * resolution, 2.0 * resolution, coarse_angle_resolution])
    centre = np.array([coarse_pose[0] - start[0], coarse_pose[1] - start[1],
                       wrap_angle(coarse_pose[2] - start[2])])
    return np.minimum(centre - half, 0.0), np.maximum(centre + half, 0.0)
