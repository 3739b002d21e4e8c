"""
The correlative scan matcher, with Karto's semantics as slam_toolbox configures it.

Olson 2009 (real-time correlative scan matching): the reference scans are rasterised into
a lookup grid smeared by a Gaussian; every candidate pose (x, y, theta) of a window is
scored by summing the grid under the scan's points; the best score wins and the spread
of good scores gives the covariance. Karto's coarse-to-fine variant, reproduced here:

1. coarse pass: positions over +-half the window at twice the grid resolution, angles
   over +-coarse_search_angle_offset at coarse_angle_resolution;
2. the motion penalties: response * max(min_penalty, 1 - 0.2 d^2 / variance) for distance
   and angle from the prediction (the variances are slam_toolbox's squared YAML values);
3. response expansion: if no pose scores, widen the angle range by 20 degrees, up to 3x;
4. fine pass around the coarse optimum: +-1 cell at the grid resolution, and
   +-half a coarse angle step at fine_search_angle_offset;
5. covariance: positional from the coarse response surface, angular from the fine one.

With scan_refinement (a slam_py extension, on from SlamParams) the fine optimum is then
refined past the lattice by point-to-line Gauss-Newton (refine.py); the covariance stays
Karto's unless refinement_covariance is 'hessian' (the fit's); the responses stay the
lattice's.

For the large loop-closure window the coarse pass can instead run as an exact
branch-and-bound search over a max-pooled grid pyramid (Hess et al. 2016), which returns the
same optimum, ties and covariance as the exhaustive search. Karto's covariance needs every
pose within 0.1 of the best response, so the tree can prune only below that band; when the
band is wide (a flat or weak response) the search gives up after about the exhaustive
pass's cost (BNB_NODE_COST) and runs that pass instead, with the same result.

Where Karto is slow this is not: the lookup grid only covers the cells the scan can reach
from the window instead of a fixed 2451 x 2451 grid, the rotated point sets are computed once
per angle, and the correlation runs in parallel over angles (numba).
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from slam_py.core.grid import karto_round
from slam_py.core.kernels import (
    branch_and_bound, correlate_sliced, mean_of_best, OCCUPIED, rotated_cells, smeared_lookup,
    surface_moments, window_response)
from slam_py.core.refine import bounds_around_coarse, DECLINE_EXCESS, refine_pose
from slam_py.core.se2 import wrap_angle

MAX_VARIANCE = 500.0  # Karto's variance for a dimension the match says nothing about
DISTANCE_PENALTY_GAIN = 0.2
ANGLE_PENALTY_GAIN = 0.2
TOLERANCE = 1e-6  # Karto's KT_TOLERANCE, for "equal" responses
EXPANSION_STEP = math.radians(20.0)
EXPANSION_TRIES = 3
# A branch-and-bound node sum costs about this many exhaustive positions (bench/slam.py)
BNB_NODE_COST = 16
NEAR_BEST = 0.1  # Karto keeps coarse responses within 0.1 of the best for its covariance


@dataclass(frozen=True)
class MatcherConfig:
    """
    One search window's settings (Karto's ScanMatcher and Mapper parameters).

    distance_variance and angle_variance are the variances Karto uses, i.e. the squares of
    slam_toolbox's YAML penalties (SlamParams.distance_variance and angle_variance).
    """

    search_size: float = 0.5
    resolution: float = 0.01
    smear_deviation: float = 0.1
    range_threshold: float = 20.0
    distance_variance: float = 0.25
    angle_variance: float = 1.0
    minimum_distance_penalty: float = 0.5
    minimum_angle_penalty: float = 0.9
    coarse_search_angle_offset: float = 0.349
    coarse_angle_resolution: float = 0.0349
    fine_search_angle_resolution: float = 0.00349
    use_response_expansion: bool = True
    # slam_py extensions: the continuous refinement after the fine pass (core/refine.py),
    # off here so that a bare config is Karto's matcher; SlamParams turns it on by default.
    scan_refinement: bool = False
    refinement_covariance: str = 'response'  # Karto's response covariance, or 'hessian'
    # A match whose centre is an odometry prediction (match's from_odometry) takes its value
    # along the directions the refinement cannot observe (refine.py, prediction).
    unobserved_from_prediction: bool = False
    # Fill MatchResult.on_angle_border (exhaustive coarse pass only); off by default.
    report_angle_border: bool = False

    @classmethod
    def sequential(cls, params, range_threshold: float | None = None) -> MatcherConfig:
        """Return the sequential matcher's settings from SlamParams."""
        return cls._from(params, params.correlation_search_space_dimension,
                         params.correlation_search_space_resolution,
                         params.correlation_search_space_smear_deviation, range_threshold)

    @classmethod
    def loop(cls, params, range_threshold: float | None = None) -> MatcherConfig:
        """Return the loop matcher's settings from SlamParams."""
        return cls._from(params, params.loop_search_space_dimension,
                         params.loop_search_space_resolution,
                         params.loop_search_space_smear_deviation, range_threshold)

    @classmethod
    def _from(cls, params, size, resolution, smear, range_threshold) -> MatcherConfig:
        return cls(
            search_size=size, resolution=resolution, smear_deviation=smear,
            range_threshold=params.max_laser_range if range_threshold is None
            else range_threshold,
            distance_variance=params.distance_variance, angle_variance=params.angle_variance,
            minimum_distance_penalty=params.minimum_distance_penalty,
            minimum_angle_penalty=params.minimum_angle_penalty,
            coarse_search_angle_offset=params.coarse_search_angle_offset,
            coarse_angle_resolution=params.coarse_angle_resolution,
            fine_search_angle_resolution=params.fine_search_angle_offset,
            use_response_expansion=params.use_response_expansion,
            scan_refinement=params.use_scan_refinement,
            refinement_covariance=params.scan_refinement_covariance,
            unobserved_from_prediction=params.scan_refinement_unobserved_from_odometry)


@dataclass(frozen=True)
class MatchResult:
    """The matched pose, its covariance (x, y, theta) and the responses in [0, 1]."""

    pose: np.ndarray
    covariance: np.ndarray
    response: float
    coarse_response: float
    # The best coarse response of a pose distinct from the optimum (see runner_up), 0 if none.
    runner_up: float = 0.0
    runner_up_pose: np.ndarray | None = None  # the lattice pose of runner_up, None if none
    # With the scan refinement (refine.py): the fine lattice's pose and Karto's covariance,
    # which pose and covariance replace; None without it.
    lattice_pose: np.ndarray | None = None
    lattice_covariance: np.ndarray | None = None
    # With report_angle_border: whether a coarse pose within NEAR_BEST of the best (the
    # poses of Karto's covariance and tie average) has the first or last angle of the
    # search, so that a wider angle range could change the match; else None.
    on_angle_border: bool | None = None
    # With the scan refinement: the fit's share of the heading, against the lattice's
    # (refine.py, heading_limit); 1 when the fit pins it far finer than the lattice step.
    heading_weight: float = 1.0
    # Coarse poses scored, summed over the response expansion's tries: the exhaustive pass
    # scores every lattice pose; branch and bound counts each node sum at any level.
    scored_poses: int = 0
    # With the refinement: directions the scan does not observe took the odometry
    # prediction's value (match's from_odometry; refine.py).
    unobserved_from_odometry: bool = False
    # With match's peaks (unpenalised): the best response of Karto's fine pass around the
    # coarse optimum and around the runner-up (None when there is none): each peak's own
    # height, which the coarse lattice samples at a phase of its own (_peak).
    peak_response: float | None = None
    runner_up_peak: float | None = None

    @property
    def karto_covariance(self) -> np.ndarray:
        """Return Karto's response covariance: the lattice's where a Hessian one replaced it."""
        return self.covariance if self.lattice_covariance is None else self.lattice_covariance


def smear_kernel(smear_deviation: float, resolution: float) -> np.ndarray:
    """Karto's CorrelationGrid kernel: a Gaussian out to 2 deviations, scaled to 0..100."""
    half = int(karto_round(2.0 * smear_deviation / resolution))
    steps = np.arange(-half, half + 1) * resolution
    dist2 = steps[None, :] ** 2 + steps[:, None] ** 2
    z = np.exp(-0.5 * dist2 / smear_deviation ** 2)
    return karto_round(z * OCCUPIED).astype(np.uint8)


def symmetric_steps(offset: float, resolution: float) -> np.ndarray:
    """Return the steps -offset..+offset at a resolution, as Karto counts them."""
    n = int(karto_round(offset * 2.0 / resolution)) + 1
    return -offset + resolution * np.arange(n)


def penalties(dx, dy, dtheta, config: MatcherConfig):
    """
    Return Karto's motion penalty factor for offsets from the search centre.

    The matcher applies it in kernels.window_response; this is its plain statement, which
    the tests' brute-force twin of the matcher uses.
    """
    distance = 1.0 - DISTANCE_PENALTY_GAIN * (dx * dx + dy * dy) / config.distance_variance
    angle = 1.0 - ANGLE_PENALTY_GAIN * dtheta * dtheta / config.angle_variance
    return (np.maximum(distance, config.minimum_distance_penalty)
            * np.maximum(angle, config.minimum_angle_penalty))


class LookupGrid:
    """
    The smeared lookup grid of the reference points around one search centre.

    It covers the cells from low to high (row, col offsets from the centre's cell) plus the
    kernel's reach. Cell (row, col) has its centre at origin + (col, row) * resolution; the
    search centre lies exactly on a cell centre, so window offsets are whole cells.
    """

    def __init__(self, reference: np.ndarray, centre_xy: np.ndarray, low: tuple[int, int],
                 high: tuple[int, int], config: MatcherConfig, kernel: np.ndarray) -> None:
        res = config.resolution
        half_kernel = kernel.shape[0] // 2
        self.centre_cell = (half_kernel - low[0], half_kernel - low[1])
        self.origin = centre_xy - np.array([self.centre_cell[1], self.centre_cell[0]]) * res
        self.resolution = res
        shape = (high[0] - low[0] + 2 * half_kernel + 1, high[1] - low[1] + 2 * half_kernel + 1)
        # Only reference points within the range threshold of the centre (Karto's grid ROI).
        self.grid = smeared_lookup(np.ascontiguousarray(reference, dtype=float),
                                   float(centre_xy[0]), float(centre_xy[1]),
                                   float(config.range_threshold), float(self.origin[0]),
                                   float(self.origin[1]), float(res), int(shape[0]),
                                   int(shape[1]), kernel)

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        """Return the (row, col) cell of world positions (..., 2)."""
        cells = karto_round((np.asarray(xy) - self.origin) / self.resolution)
        return cells[..., ::-1]


class CorrelativeScanMatcher:
    """Match a scan against reference points; see the module docstring for the search."""

    def __init__(self, config: MatcherConfig) -> None:
        self.config = config
        self._kernel = smear_kernel(config.smear_deviation, config.resolution)
        side = int(karto_round(config.search_size / config.resolution)) + 1
        self._window_offset = 0.5 * (side - 1) * config.resolution

    def match(self, hits: np.ndarray, predicted_pose: np.ndarray, reference: np.ndarray, *,
              penalize: bool = True, refine: bool = True,
              branch_and_bound: bool = False, exhaustive_fallback: bool = True,
              distinct: tuple[float, float] | None = None,
              from_odometry: bool = False, peaks: bool = False) -> MatchResult:
        """
        Find the pose of a scan against reference points.

        :param hits: (N, 2) scan points in the scan's own (base) frame.
        :param predicted_pose: [x, y, theta], the search centre (from odometry).
        :param reference: (M, 2) reference points in the map frame.
        :param penalize: apply the motion penalties (Karto's doPenalize).
        :param refine: run the fine pass (Karto's doRefineMatch).
        :param branch_and_bound: run the coarse pass as an exact branch-and-bound search
            (only without penalties, whose bound it does not model).
        :param exhaustive_fallback: let branch and bound give up for the exhaustive pass
            when the band is wide (False: it never does; for windows too large to hold).
        :param distinct: (metres, radians): report as runner_up the best coarse response of
            a pose further than this from the optimum (the second peak; see runner_up).
        :param from_odometry: predicted_pose is the odometry's prediction, a measurement:
            with the refinement and unobserved_from_prediction, the directions the scan
            does not observe take its value (a loop's, a near chain's or a constant-velocity
            guess's centre is not one).
        :param peaks: also read the height of the coarse optimum's peak and of the
            runner-up's (MatchResult.peak_response, runner_up_peak; see _peak).
        """
        if branch_and_bound and penalize:
            msg = 'branch_and_bound searches without motion penalties only'
            raise ValueError(msg)
        if peaks and penalize:
            msg = 'peaks are read without motion penalties only'
            raise ValueError(msg)
        cfg = self.config
        centre = np.asarray(predicted_pose, dtype=float)
        if len(hits) == 0 or len(reference) == 0:
            cov = np.diag([MAX_VARIANCE, MAX_VARIANCE, 4.0 * cfg.coarse_angle_resolution ** 2])
            return MatchResult(centre.copy(), cov, 0.0, 0.0, peak_response=0.0 if peaks else None)
        hits = np.asarray(hits, dtype=float)
        angle_offset = cfg.coarse_search_angle_offset
        tries = EXPANSION_TRIES if cfg.use_response_expansion else 0
        scored = 0
        for attempt in range(tries + 1):
            dth = symmetric_steps(angle_offset, cfg.coarse_angle_resolution)
            rows, cols = self._offsets(hits, centre[2] + dth, cfg.resolution)
            lookup = self._lookup(reference, centre, rows, cols)
            if branch_and_bound:
                coarse = self._coarse_bnb(lookup, rows, cols, centre, dth, distinct,
                                          exhaustive_fallback)
            else:
                coarse = self._coarse(lookup, rows, cols, centre, dth, penalize, distinct)
            scored += coarse[5]
            if coarse[2] > TOLERANCE or attempt == tries:
                break
            angle_offset += EXPANSION_STEP
        mean, covariance, response, (second, second_pose), on_angle_border, _ = coarse
        coarse_response = response
        # Karto's fine pass around the coarse optimum; unpenalised (peaks), it is also the
        # height of the optimum's peak (_peak), read once for both
        fine = self._fine(lookup, hits, mean, penalize) if refine else None
        heights = {}
        if peaks:
            # (the runner-up lies at least the distinct distance or angle from the best; its
            # fine pass moves at most a cell and half a coarse step towards the best's peak,
            # so it can read that peak's slope: a match then reads more ambiguous, not less)
            heights = {'peak_response': (self._peak(lookup, hits, mean) if fine is None
                                         else min(fine[2], 1.0)),
                       'runner_up_peak': (None if second_pose is None
                                          else self._peak(lookup, hits, second_pose))}
        if refine:
            coarse_pose = mean
            mean, angular_variance, response = fine
            covariance[2, 2] = angular_variance
            if cfg.scan_refinement:
                prediction = centre if from_odometry and cfg.unobserved_from_prediction \
                    else None
                pose, refined_covariance, weight, predicted = self._refined(
                    hits, reference, coarse_pose, mean, covariance, prediction)
                return MatchResult(pose, refined_covariance, min(response, 1.0),
                                   min(coarse_response, 1.0), min(second, 1.0),
                                   runner_up_pose=second_pose, lattice_pose=mean,
                                   lattice_covariance=covariance,
                                   on_angle_border=on_angle_border, heading_weight=weight,
                                   scored_poses=scored, unobserved_from_odometry=predicted,
                                   **heights)
        return MatchResult(mean, covariance, min(response, 1.0), min(coarse_response, 1.0),
                           min(second, 1.0), runner_up_pose=second_pose,
                           on_angle_border=on_angle_border, scored_poses=scored, **heights)

    def _peak(self, lookup, hits, pose) -> float:
        """
        Return the height of the response peak at a coarse pose: Karto's fine pass, unpenalised.

        The coarse lattice steps two grid cells and coarse_angle_resolution, wider than the
        smear (loop search: 10 cm against 3 cm), so a lattice point can sit anywhere on the
        slope of its peak, and the best coarse response depends on where the lattice falls
        (bench/loop_phase.py). Karto's fine pass (every grid cell within one, angles within
        half a coarse step, as _fine) around the pose reads the top of the peak when the
        lattice point is the one nearest it: what a gate on the match's quality, or a
        comparison of two peaks, should read. It does not climb further: a pose two cells
        or more from the top (the best lattice point not the nearest one, or a peak the
        lattice missed altogether) reads below it, as it does in Karto's fine pass. Climbing
        on (up to four windows a lattice step wide, the runner-up's among poses distinct
        from the best's top) made the phase matter less still, but on the MIT infinite
        corridor it kept more false loop edges (docs/results.md).
        """
        return min(self._fine(lookup, hits, np.asarray(pose, dtype=float), False)[2], 1.0)

    def _refined(self, hits, reference, coarse_pose, fine_pose, covariance, prediction=None):
        """
        Refine the fine optimum around the coarse one (refine.py).

        :returns: pose, covariance, the fit's share of the heading against the lattice's
            (whose deviation is the step's quantisation error, step / sqrt(12)), and whether
            unobserved directions took the prediction's value.
        """
        cfg = self.config
        low, high = bounds_around_coarse(coarse_pose, fine_pose, cfg.resolution,
                                         cfg.coarse_angle_resolution)
        refined = refine_pose(hits, reference, fine_pose, low, high,
                              max_gate=cfg.smear_deviation, min_gate=cfg.resolution,
                              heading_limit=cfg.fine_search_angle_resolution / math.sqrt(12.0),
                              prediction=prediction)
        if refined is None or refined.excess > DECLINE_EXCESS:
            # the fit's optimum lies well outside the box: the two disagree, keep Karto's
            # (all of it: the fit's unobserved directions are as suspect as its optimum)
            return fine_pose, covariance, 0.0, False
        if cfg.refinement_covariance == 'hessian' and not refined.degenerate:
            return refined.pose, refined.covariance, refined.heading_weight, refined.predicted
        return refined.pose, covariance, refined.heading_weight, refined.predicted

    def _lookup(self, reference, centre, rows, cols) -> LookupGrid:
        """Build the grid over every cell the rotated scan can reach from the window."""
        # The window, the fine pass's +-1 cell, and 2 cells for the arc between angle steps.
        pad = int(karto_round(self._window_offset / self.config.resolution)) + 3
        low = (int(rows.min()) - pad, int(cols.min()) - pad)
        high = (int(rows.max()) + pad, int(cols.max()) + pad)
        return LookupGrid(reference, centre[:2], low, high, self.config, self._kernel)

    def _offsets(self, hits, angles, resolution):
        """Return (angles, points) row and column cell offsets of the rotated scan."""
        return rotated_cells(hits, np.ascontiguousarray(angles, dtype=float), float(resolution))

    def _response(self, sums, n_points, dxy, dth, penalize):
        """Return the window's responses (kernels.window_response), penalised if asked."""
        cfg = self.config
        return window_response(sums, n_points, dxy, dth, penalize, cfg.distance_variance,
                               cfg.angle_variance, cfg.minimum_distance_penalty,
                               cfg.minimum_angle_penalty)

    def _coarse(self, lookup, rows, cols, centre, dth, penalize, distinct=None):
        """Coarse pass: the best mean pose, positional covariance, response and runner-up."""
        cfg = self.config
        step = 2 * cfg.resolution
        dxy = symmetric_steps(self._window_offset, step)
        row0, col0 = lookup.centre_cell
        first = int(karto_round(dxy[0] / cfg.resolution))
        sums = correlate_sliced(lookup.grid, rows, cols, row0 + first, col0 + first, 2,
                                len(dxy), len(dxy))
        response = self._response(sums, rows.shape[1], dxy, dth, penalize)
        mean, best = _mean_of_best(response, centre[0] + dxy, centre[1] + dxy, centre[2] + dth)
        covariance = self._positional_covariance(response, best, mean, centre, dxy, step)
        second = (0.0, None)
        if distinct is not None:  # only the loop search asks; the sequential path skips it
            a_idx, y_idx, x_idx = np.nonzero(response >= best - NEAR_BEST)
            second = _second_peak(centre, dxy, dth, a_idx, y_idx, x_idx,
                                  response[a_idx, y_idx, x_idx], mean, distinct)
        on_angle_border = None
        if cfg.report_angle_border:
            ends = response[[0, -1]]
            on_angle_border = bool(np.any(ends >= best - NEAR_BEST))
        return mean, covariance, best, second, on_angle_border, response.size

    def _coarse_bnb(self, lookup, rows, cols, centre, dth, distinct=None, fallback=True):
        """Run the coarse pass by branch and bound: the same result as _coarse unpenalised."""
        cfg = self.config
        step = 2 * cfg.resolution
        dxy = symmetric_steps(self._window_offset, step)
        n_pos = len(dxy)
        levels = int(math.ceil(math.log2(n_pos))) + 1
        pooled = pooled_levels(lookup.grid, 2, levels)
        row0, col0 = lookup.centre_cell
        first = int(karto_round(dxy[0] / cfg.resolution))
        n_points = rows.shape[1]
        window = len(dth) * n_pos * n_pos
        # Karto keeps responses within 0.1 of the best: 10 * N in summed grid values.
        band = 10 * n_points
        a_idx, y_idx, x_idx, sums, scored, finished = branch_and_bound(
            pooled, rows, cols, row0 + first, col0 + first, 2, n_pos, band,
            max(window // BNB_NODE_COST, 1) if fallback else 0)
        if not finished:
            # a wide band (flat or weak response): the exhaustive pass is cheaper, same answer
            dense = correlate_sliced(lookup.grid, rows, cols, row0 + first, col0 + first, 2,
                                     n_pos, n_pos)
            a_idx, y_idx, x_idx = np.nonzero(dense >= dense.max() - band)
            sums = dense[a_idx, y_idx, x_idx].astype(np.int64)
            scored += window
        response = sums / (n_points * float(OCCUPIED))
        tied = sums == sums.max()
        angles = centre[2] + dth[a_idx[tied]]
        mean = np.array([centre[0] + dxy[x_idx[tied]].mean(), centre[1] + dxy[y_idx[tied]].mean(),
                         math.atan2(np.sin(angles).mean(), np.cos(angles).mean())])
        best = float(response.max())
        surface = np.zeros((n_pos, n_pos))
        np.maximum.at(surface, (y_idx, x_idx), response)
        covariance = self._positional_covariance(surface[None], best, mean, centre, dxy, step)
        second = (0.0, None) if distinct is None else _second_peak(
            centre, dxy, dth, a_idx, y_idx, x_idx, response, mean, distinct)
        return mean, covariance, best, second, None, int(scored)

    def _positional_covariance(self, response, best, mean, centre, dxy, step):
        """
        Karto's ComputePositionalCovariance over the coarse response surface.

        :param response: (angles, y, x) responses; the surface is their best over the angles.
        """
        cfg = self.config
        covariance = np.eye(3)
        covariance[2, 2] = 4.0 * cfg.coarse_angle_resolution ** 2
        if best < TOLERANCE:
            covariance[0, 0] = covariance[1, 1] = MAX_VARIANCE
            return covariance
        norm, sum_xx, sum_yy, sum_xy = surface_moments(
            response, best, NEAR_BEST, mean[0] - centre[0], mean[1] - centre[1], dxy)
        if norm > TOLERANCE:
            min_variance = 0.1 * step * step
            var_xx = max(sum_xx / norm, min_variance)
            var_yy = max(sum_yy / norm, min_variance)
            var_xy = sum_xy / norm
            multiplier = 1.0 / best
            covariance[:2, :2] = np.array([[var_xx, var_xy], [var_xy, var_yy]]) * multiplier
        for i in range(2):
            if abs(covariance[i, i]) < TOLERANCE:
                covariance[i, i] = MAX_VARIANCE
        return covariance

    def _fine(self, lookup, hits, centre, penalize):
        """Fine pass around the coarse mean: best mean pose, angular variance, response."""
        cfg = self.config
        res = cfg.resolution
        dxy = symmetric_steps(0.5 * 2 * res, res)
        dth = symmetric_steps(0.5 * cfg.coarse_angle_resolution, cfg.fine_search_angle_resolution)
        angles = centre[2] + dth
        rows, cols = self._offsets(hits, angles, res)
        row0, col0 = lookup.cell_of(centre[:2] + dxy[0])
        sums = correlate_sliced(lookup.grid, rows, cols, row0, col0, 1, len(dxy), len(dxy))
        response = self._response(sums, len(hits), dxy, dth, penalize)
        mean, best = _mean_of_best(response, centre[0] + dxy, centre[1] + dxy, angles)
        # Karto's ComputeAngularCovariance: unpenalised responses at the best cell.
        row, col = lookup.cell_of(mean[:2])
        at_best = correlate_sliced(lookup.grid, rows, cols, row, col, 1, 1, 1)[:, 0, 0]
        at_best = at_best / (len(hits) * float(OCCUPIED))
        good = at_best >= best - 0.1
        norm = at_best[good].sum()
        if norm > TOLERANCE:
            # Karto compares absolute angles with a normalised difference here, a bug that
            # inflates the variance away from heading 0; this uses the wrapped difference.
            spread = (at_best[good] * wrap_angle(angles[good] - mean[2]) ** 2).sum()
            if spread < TOLERANCE:
                spread = cfg.fine_search_angle_resolution ** 2
            variance = spread / norm
        else:
            variance = 1000.0 * cfg.fine_search_angle_resolution ** 2
        return mean, variance, best


def pooled_levels(grid: np.ndarray, step: int, levels: int) -> np.ndarray:
    """
    Return the max-pooled grid pyramid of branch and bound (Hess et al. 2016).

    Level h holds at (r, c) the largest grid value over the 2^h x 2^h window positions
    starting there, positions being step cells apart; cells past the grid count as empty.
    """
    height, width = grid.shape
    pyramid = np.empty((levels, height, width), dtype=grid.dtype)
    pyramid[0] = grid
    wide = np.empty_like(grid)
    for h in range(1, levels):
        shift = step * (1 << (h - 1))
        below, level = pyramid[h - 1], pyramid[h]
        cut = max(width - shift, 0)  # columns with a partner shift cells on
        np.maximum(below[:, :cut], below[:, shift:], out=wide[:, :cut])
        wide[:, cut:] = below[:, cut:]
        cut = max(height - shift, 0)
        np.maximum(wide[:cut], wide[shift:], out=level[:cut])
        level[cut:] = wide[cut:]
    return pyramid


def runner_up(xs, ys, thetas, responses, optimum: np.ndarray, distance: float,
              angle: float) -> float:
    """
    Return the best response among poses distinct from the optimum, or 0.0 if none.

    A pose is distinct when it lies further than distance from the optimum's position or
    differs from its heading by more than angle. Only the poses within NEAR_BEST of the best
    response are given (all that branch and bound keeps), so a runner-up below that reads
    as 0.0, the same for both searches. A runner-up nearly as good as the best is the mark
    of an ambiguous match: the second door of a periodic corridor, a pose slid along a
    featureless corridor, the twin of an identical room.
    """
    return runner_up_pose(xs, ys, thetas, responses, optimum, distance, angle)[0]


def runner_up_pose(xs, ys, thetas, responses, optimum: np.ndarray, distance: float,
                   angle: float) -> tuple[float, np.ndarray | None]:
    """Return runner_up's response and its pose [x, y, theta] (None when there is none)."""
    xs, ys, thetas = np.asarray(xs), np.asarray(ys), np.asarray(thetas)
    far = (np.hypot(xs - optimum[0], ys - optimum[1]) > distance) | (
        np.abs(wrap_angle(thetas - optimum[2])) > angle)
    if not np.any(far):
        return 0.0, None
    k = np.nonzero(far)[0][int(np.argmax(np.asarray(responses)[far]))]
    return float(np.asarray(responses)[k]), np.array([xs[k], ys[k], thetas[k]], dtype=float)


def _second_peak(centre, dxy, dth, a_idx, y_idx, x_idx, responses, mean, distinct):
    """Return the runner-up (response, pose) among lattice poses within NEAR_BEST of the best."""
    near = responses >= responses.max() - NEAR_BEST
    return runner_up_pose(centre[0] + dxy[x_idx[near]], centre[1] + dxy[y_idx[near]],
                          centre[2] + dth[a_idx[near]], responses[near], mean, *distinct)


def _mean_of_best(response: np.ndarray, xs: np.ndarray, ys: np.ndarray, angles: np.ndarray):
    """Average the poses whose response equals the best (Karto), headings on the circle."""
    x, y, heading, best = mean_of_best(response, xs, ys, np.ascontiguousarray(angles), TOLERANCE)
    return np.array([x, y, heading]), float(best)
