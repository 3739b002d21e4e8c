"""Every numba kernel agrees with a plain-numpy twin written from its definition."""

import numpy as np
import pytest
from slam_py.core import kernels


def facing_twin(points, viewpoint):
    """Karto's FindValidPoints as a plain loop over a Python list."""
    keep = [False] * len(points)
    first = points[0]
    trailing = 0
    for i, current in enumerate(points):
        if np.sum((first - current) ** 2) > 0.01:
            a = viewpoint[1] - first[1]
            b = first[0] - viewpoint[0]
            c = first[1] * viewpoint[0] - first[0] * viewpoint[1]
            side = current[0] * a + current[1] * b + c
            first = current
            if side >= 0.0:
                for j in range(trailing, i):
                    keep[j] = True
            trailing = i
    return np.array(keep)


def test_facing_points_mask_matches_twin():
    """Points facing the viewpoint are kept, the far side of a box is dropped."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        points = np.cumsum(rng.normal(0, 0.2, (80, 2)), axis=0)
        view = rng.normal(0, 2, 2)
        np.testing.assert_array_equal(kernels.facing_points_mask(points, view[0], view[1]),
                                      facing_twin(points, view))
    # A square's walls seen from inside all face the viewpoint; seen from outside, the far
    # side is dropped.
    t = np.linspace(0, 1, 50, endpoint=False)
    square = np.concatenate([np.stack([t, 0 * t], 1), np.stack([1 + 0 * t, t], 1),
                             np.stack([1 - t, 1 + 0 * t], 1), np.stack([0 * t, 1 - t], 1)])
    inside = kernels.facing_points_mask(square, 0.5, 0.5)
    outside = kernels.facing_points_mask(square, 0.5, -3.0)
    assert inside.sum() > outside.sum() > 0


def smear_twin(shape, rows, cols, kernel):
    grid = np.zeros(shape, dtype=np.uint8)
    half = kernel.shape[0] // 2
    padded = np.zeros((shape[0] + 2 * half, shape[1] + 2 * half), dtype=np.uint8)
    for r, c in zip(rows, cols):
        if 0 <= r < shape[0] and 0 <= c < shape[1] and padded[r + half, c + half] != 100:
            window = padded[r:r + 2 * half + 1, c:c + 2 * half + 1]
            np.maximum(window, kernel, out=window)
    grid[:] = padded[half:half + shape[0], half:half + shape[1]]
    return grid


def test_smear_points_matches_twin():
    """Max-composited kernels, clipped at the edges; off-grid or already-full centres skipped."""
    rng = np.random.default_rng(4)
    kernel = rng.integers(0, 100, (7, 7)).astype(np.uint8)
    kernel[2:5, 2:5] = kernels.OCCUPIED  # neighbours at 100 too, as Karto's narrow kernels
    rows = rng.integers(-3, 43, 200)
    cols = rng.integers(-3, 33, 200)
    grid = np.zeros((40, 30), dtype=np.uint8)
    kernels.smear_points(grid, rows, cols, kernel)
    np.testing.assert_array_equal(grid, smear_twin((40, 30), rows, cols, kernel))


def test_smeared_lookup_matches_twin():
    """The lookup grid of the reference points within the range threshold, smeared."""
    from slam_py.core.grid import karto_round
    rng = np.random.default_rng(5)
    kernel = rng.integers(0, 100, (7, 7)).astype(np.uint8)
    kernel[3, 3] = kernels.OCCUPIED
    reference = rng.uniform(-1.0, 1.5, (400, 2))
    centre, threshold, origin, res = np.array([0.2, 0.1]), 0.9, np.array([-0.6, -0.7]), 0.05
    near = reference[np.all(np.abs(reference - centre) <= threshold, axis=1)]
    cells = karto_round((near - origin) / res)
    want = smear_twin((30, 26), cells[:, 1], cells[:, 0], kernel)
    got = kernels.smeared_lookup(reference, *centre, threshold, *origin, res, 30, 26, kernel)
    assert 0 < len(near) < len(reference)
    np.testing.assert_array_equal(got, want)


def test_world_rays_matches_transform_points():
    """Each scan's origin and ends moved by its own pose; its hits marked, free ends not."""
    from slam_py.core.se2 import transform_points
    rng = np.random.default_rng(9)
    sizes = [(5, 2), (0, 3), (7, 0), (0, 0), (4, 4)]
    poses = rng.normal(0.0, 2.0, (len(sizes), 3))
    scan_origins = rng.normal(0.0, 0.2, (len(sizes), 2))
    hits = [rng.normal(0.0, 5.0, (h, 2)) for h, _ in sizes]
    free = [rng.normal(0.0, 5.0, (f, 2)) for _, f in sizes]
    local = np.concatenate([p for pair in zip(hits, free) for p in pair])
    hit_counts = np.array([h for h, _ in sizes])
    starts = np.concatenate([[0], np.cumsum([h + f for h, f in sizes])])
    origins, ends, is_hit = kernels.world_rays(poses, scan_origins, local, starts, hit_counts)
    for k, pose in enumerate(poses):
        np.testing.assert_allclose(origins[k], transform_points(pose, scan_origins[k:k + 1])[0],
                                   atol=1e-12)
        want = transform_points(pose, np.concatenate([hits[k], free[k]]).reshape(-1, 2))
        np.testing.assert_allclose(ends[starts[k]:starts[k + 1]], want, atol=1e-12)
        assert is_hit[starts[k]:starts[k + 1]].tolist() == [True] * sizes[k][0] + [
            False] * sizes[k][1]
    # world_extent: the corners of those origins and ends, exactly; the scan without rays
    # lies far away, so its origin alone sets the upper corner
    poses[3] = [40.0, 30.0, 0.5]
    origins, ends, is_hit = kernels.world_rays(poses, scan_origins, local, starts, hit_counts)
    low, high = kernels.world_extent(poses, scan_origins, local, starts)
    np.testing.assert_array_equal(high, origins[3])
    every = np.vstack([origins, ends])
    np.testing.assert_array_equal(low, every.min(axis=0))
    np.testing.assert_array_equal(high, every.max(axis=0))


def test_rotated_cells_matches_twin():
    """The scan rotated by each angle, in cells rounded half up."""
    rng = np.random.default_rng(13)
    hits = rng.normal(0.0, 6.0, (300, 2))
    angles = rng.uniform(-np.pi, np.pi, 9)
    rows, cols = kernels.rotated_cells(hits, angles, 0.05)
    c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
    x = c * hits[None, :, 0] - s * hits[None, :, 1]
    y = s * hits[None, :, 0] + c * hits[None, :, 1]
    np.testing.assert_array_equal(rows, np.floor(y / 0.05 + 0.5).astype(np.int64))
    np.testing.assert_array_equal(cols, np.floor(x / 0.05 + 0.5).astype(np.int64))


@pytest.mark.parametrize('penalize', [True, False])
def test_window_response_matches_twin(penalize):
    """Sum over the points' best, times Karto's motion penalties when asked."""
    rng = np.random.default_rng(14)
    sums = rng.integers(0, 30000, (5, 7, 7)).astype(np.int32)
    dxy, dth = np.linspace(-0.3, 0.3, 7), np.linspace(-0.35, 0.35, 5)
    got = kernels.window_response(sums, 400, dxy, dth, penalize, 0.09, 0.12, 0.5, 0.9)
    want = sums / (400 * 100.0)
    if penalize:
        distance = 1.0 - 0.2 * (dxy[None, None, :] ** 2 + dxy[None, :, None] ** 2) / 0.09
        angle = 1.0 - 0.2 * dth[:, None, None] ** 2 / 0.12
        want = want * (np.maximum(distance, 0.5) * np.maximum(angle, 0.9))
    np.testing.assert_allclose(got, want, rtol=1e-14)


def test_mean_of_best_matches_twin():
    """The mean pose of the poses tied with the best, headings averaged on the circle."""
    rng = np.random.default_rng(15)
    response = rng.integers(0, 5, (6, 8, 8)) / 4.0
    xs, ys = rng.normal(0.0, 1.0, 8), rng.normal(0.0, 1.0, 8)
    angles = np.linspace(3.0, 3.3, 6)  # across the wrap: a plain mean would be wrong
    x, y, heading, best = kernels.mean_of_best(response, xs, ys, angles, 1e-6)
    a_idx, y_idx, x_idx = np.nonzero(response == response.max())
    assert len(a_idx) > 1 and best == response.max()
    want = np.arctan2(np.sin(angles[a_idx]).mean(), np.cos(angles[a_idx]).mean())
    np.testing.assert_allclose([x, y, heading], [xs[x_idx].mean(), ys[y_idx].mean(), want],
                               atol=1e-12)


def test_surface_moments_matches_twin():
    """Weighted second moments of the best-over-angles surface within the band."""
    rng = np.random.default_rng(16)
    response = rng.uniform(0.0, 1.0, (4, 9, 9))
    dxy = np.linspace(-0.2, 0.2, 9)
    surface = response.max(axis=0)
    best = surface.max()
    weights = np.where(surface >= best - 0.1, surface, 0.0)
    ox, oy = dxy[None, :] - 0.013, dxy[:, None] + 0.02
    want = [weights.sum(), (weights * ox * ox).sum(), (weights * oy * oy).sum(),
            (weights * ox * oy).sum()]
    got = kernels.surface_moments(response, best, 0.1, 0.013, -0.02, dxy)
    assert 0 < np.count_nonzero(weights) < weights.size
    np.testing.assert_allclose(got, want, rtol=1e-12)


def classify_twin(ranges, low, range_max):
    """Return the valid mask and the five counts, with numpy masks (the code before)."""
    nan, inf = np.isnan(ranges), np.isinf(ranges)
    finite = ~(nan | inf)
    with np.errstate(invalid='ignore'):
        nonpositive = finite & (ranges <= 0.0)
        short = finite & ~nonpositive & (ranges < low)
        no_return = finite & (ranges >= range_max)
    counts = [m.sum() for m in (nan, inf, nonpositive, short, no_return)]
    return finite & ~nonpositive & ~short & ~no_return, counts


@pytest.mark.parametrize('low, range_max, use_range', [(0.1, 10.0, 6.0), (3.0, 2.0, 2.0)])
def test_scan_points_matches_twin(low, range_max, use_range):
    """Counts by reason; hits within use_range and free ends beyond it, in beam order."""
    rng = np.random.default_rng(17)
    ranges = rng.uniform(-1.0, 12.0, 400)
    ranges[rng.choice(400, 30, replace=False)] = np.nan
    ranges[rng.choice(400, 20, replace=False)] = np.inf
    ranges[rng.choice(400, 10, replace=False)] = -np.inf
    angles = np.linspace(-2.0, 2.0, 400) + 0.3
    counts, hits, free = kernels.scan_points(ranges, np.cos(angles), np.sin(angles), low,
                                             range_max, use_range, 0.2, -0.1)
    valid, want_counts = classify_twin(ranges, low, range_max)
    assert counts.tolist() == want_counts
    reach = np.minimum(ranges, use_range)
    points = np.stack([0.2 + reach * np.cos(angles), -0.1 + reach * np.sin(angles)], axis=1)
    beyond = valid & (ranges > use_range)
    np.testing.assert_array_equal(hits, points[valid & ~beyond])
    np.testing.assert_array_equal(free, points[beyond])
    assert len(hits) + len(free) == (valid.sum() if low < range_max else 0)


def correlate_twin(grid, offset_rows, offset_cols, row0, col0, step, ny, nx):
    out = np.zeros((offset_rows.shape[0], ny, nx), dtype=np.int64)
    for a in range(offset_rows.shape[0]):
        for y in range(ny):
            for x in range(nx):
                r = row0 + step * y + offset_rows[a]
                c = col0 + step * x + offset_cols[a]
                ok = (r >= 0) & (r < grid.shape[0]) & (c >= 0) & (c < grid.shape[1])
                out[a, y, x] = grid[r[ok], c[ok]].astype(np.int64).sum()
    return out


def test_correlate_sliced_matches_twin_for_every_step():
    """The sliced sums agree with the twin for the inlined steps 1 and 2 and any other."""
    rng = np.random.default_rng(15)
    grid = rng.integers(0, 256, (70, 60)).astype(np.uint8)  # the whole uint8 range
    offset_rows = rng.integers(-45, 45, (5, 80))
    offset_cols = rng.integers(-45, 45, (5, 80))
    cases = ((35, 30, 2, 6, 5), (3, 55, 2, 4, 4), (35, 30, 1, 3, 3), (68, 2, 1, 3, 3),
             (30, 30, 1, 1, 1), (20, 25, 3, 5, 4), (35, 30, 2, 26, 26))
    for row0, col0, step, ny, nx in cases:
        want = correlate_twin(grid, offset_rows, offset_cols, row0, col0, step, ny, nx)
        got = kernels.correlate_sliced(grid, offset_rows, offset_cols, row0, col0, step, ny,
                                       nx)
        assert got.dtype == np.int32
        np.testing.assert_array_equal(got, want)
        # the points that fall off the grid are the edge path's: some must, some must not
        assert 0 < want.sum() < 255 * want.size * offset_rows.shape[1]


def karto_line_twin(r0, c0, r1, c1):
    """Cells of Karto's TraceLine from (r0, c0) to (r1, c1), both ends, as a list."""
    x0, y0, x1, y1 = c0, r0, c1, r1
    steep = abs(y1 - y0) > abs(x1 - x0)
    if steep:
        x0, y0, x1, y1 = y0, x0, y1, x1
    if x0 > x1:
        x0, x1, y0, y1 = x1, x0, y1, y0
    cells, error, y = [], 0, y0
    for x in range(x0, x1 + 1):
        cells.append((x, y) if steep else (y, x))
        error += abs(y1 - y0)
        if 2 * error >= x1 - x0:
            y += 1 if y0 < y1 else -1
            error -= x1 - x0
    return cells


def test_trace_rays_matches_twin():
    """A pass on every cell of each ray; one more pass and a hit at a hit's end."""
    rng = np.random.default_rng(6)
    shape = (30, 40)
    origins = rng.integers(0, 30, (3, 2))
    ends = rng.integers(-5, 45, (30, 2))
    is_hit = rng.random(30) < 0.6
    starts = np.array([0, 10, 20, 30])
    passes = np.zeros(shape, np.int32)
    hits = np.zeros(shape, np.int32)
    kernels.trace_rays(passes, hits, origins[:, 0], origins[:, 1], starts, ends[:, 0],
                       ends[:, 1], is_hit)
    want_p = np.zeros(shape, np.int64)
    want_h = np.zeros(shape, np.int64)
    for s in range(3):
        for k in range(starts[s], starts[s + 1]):
            cells = karto_line_twin(*origins[s], *ends[k])
            assert tuple(cells[0]) in (tuple(origins[s]), tuple(ends[k]))
            if is_hit[k]:
                cells = cells + [tuple(ends[k])]
                r, c = ends[k]
                if 0 <= r < shape[0] and 0 <= c < shape[1]:
                    want_h[r, c] += 1
            for r, c in cells:
                if 0 <= r < shape[0] and 0 <= c < shape[1]:
                    want_p[r, c] += 1
    np.testing.assert_array_equal(passes, want_p)
    np.testing.assert_array_equal(hits, want_h)
    # in parallel, added to counts already there: the first group's, then the spares'
    par_p = np.ones(shape, np.int32)
    par_h = np.full(shape, 2, np.int32)
    spare = np.zeros((2, 2) + shape, np.int32)
    kernels.trace_rays_parallel(par_p, par_h, spare[0], spare[1], origins[:, 0],
                                origins[:, 1], starts, ends[:, 0], ends[:, 1], is_hit)
    assert spare[0, 0].sum() > 0 and spare[0, 1].sum() > 0
    np.testing.assert_array_equal(par_p + spare[0].sum(axis=0), want_p + 1)
    np.testing.assert_array_equal(par_h + spare[1].sum(axis=0), want_h + 2)


def test_occupancy_values_matches_twin():
    """Unknown up to min_pass_through passes, then occupied above the hit ratio."""
    rng = np.random.default_rng(7)
    passes = rng.integers(0, 6, (20, 20)).astype(np.int32)
    hits = np.minimum(rng.integers(0, 3, (20, 20)), passes).astype(np.int32)
    got = kernels.occupancy_values(passes, hits, 2, 0.3)
    with np.errstate(divide='ignore', invalid='ignore'):
        want = np.where(passes > 2, np.where(hits / passes > 0.3, 100, 0), -1)
    np.testing.assert_array_equal(got, want)


def bins_twin(points, origin, size, nx, ny):
    """Group points by bin: a dict from bin index to its points, about the bin's corner."""
    cells = np.floor((points - origin) / size).astype(int)
    groups = {}
    for p, (bx, by) in zip(points, cells):
        if 0 <= bx < nx and 0 <= by < ny:
            groups.setdefault(by * nx + bx, []).append(p - origin - np.array([bx, by]) * size)
    return groups


def test_bin_moments_matches_twin():
    """Each occupied bin holds its count and moments about its corner; the rest are -1."""
    rng = np.random.default_rng(6)
    points = rng.uniform(-1.0, 3.0, (500, 2))
    origin, size, nx, ny = np.array([0.0, -0.5]), 0.3, 8, 9
    slots, moments = kernels.bin_moments(points, origin[0], origin[1], size, nx, ny)
    groups = bins_twin(points, origin, size, nx, ny)
    assert sorted(np.nonzero(slots >= 0)[0]) == sorted(groups)
    assert len(moments) == len(groups)
    for b, offsets in groups.items():
        d = np.array(offsets)
        want = [len(d), d[:, 0].sum(), d[:, 1].sum(), (d[:, 0] ** 2).sum(),
                (d[:, 0] * d[:, 1]).sum(), (d[:, 1] ** 2).sum()]
        np.testing.assert_allclose(moments[slots[b]], want, atol=1e-12)


def lines_twin(points, origin, size, nx, ny, queries, min_count, max_ratio):
    """Fit each query's 3 x 3 bins of points with numpy's eigen-decomposition."""
    cells = np.floor((points - origin) / size).astype(int)
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < nx) & (cells[:, 1] >= 0) & (cells[:, 1] < ny)
    centres, normals, ok = np.zeros((len(queries), 2)), np.zeros((len(queries), 2)), []
    for k, q in enumerate(queries):
        bx, by = np.floor((q - origin) / size).astype(int)
        near = inside & (np.abs(cells[:, 0] - bx) <= 1) & (np.abs(cells[:, 1] - by) <= 1)
        pts = points[near]
        if len(pts) < min_count:
            ok.append(False)
            continue
        values, vectors = np.linalg.eigh(np.cov(pts.T, bias=True))
        ok.append(bool(values[1] > 0 and values[0] <= max_ratio * values[1]))
        if ok[-1]:
            centres[k], normals[k] = pts.mean(axis=0), vectors[:, 0]
    return centres, normals, np.array(ok)


def test_local_lines_matches_twin():
    """Centroid and normal of the 3 x 3 bins' points; sparse bins and corners are refused."""
    rng = np.random.default_rng(7)
    t = rng.uniform(0.0, 4.0, 600)
    walls = np.concatenate([np.stack([t, 0.3 * t + 1.0], 1),  # a slanted wall
                            np.stack([np.full(200, 2.0), t[:200] * 0.5], 1)])  # a corner
    walls += rng.normal(0.0, 0.005, walls.shape)
    queries = np.concatenate([walls[::7] + rng.normal(0.0, 0.02, walls[::7].shape),
                              rng.uniform(-1.0, 5.0, (40, 2))])  # some far from any point
    origin, size, nx, ny = np.array([-0.5, -0.5]), 0.1, 60, 40
    slots, moments = kernels.bin_moments(walls, origin[0], origin[1], size, nx, ny)
    got = kernels.local_lines(slots, moments, origin[0], origin[1], size, nx, ny, queries, 3,
                              0.1)
    want = lines_twin(walls, origin, size, nx, ny, queries, 3, 0.1)
    np.testing.assert_array_equal(got[2], want[2])
    assert 0.3 * len(queries) < got[2].sum() < len(queries)  # some refused, most fitted
    ok = got[2]
    np.testing.assert_allclose(got[0][ok], want[0][ok], atol=1e-9)
    # a normal's sign is arbitrary: compare the lines, |n . n_twin| = 1
    dots = np.abs((got[1][ok] * want[1][ok]).sum(axis=1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-6)


def test_point_to_line_system_matches_twin():
    """Residuals of every point; normal equations of the used ones only."""
    rng = np.random.default_rng(8)
    hits = rng.normal(0.0, 3.0, (50, 2))
    centres = rng.normal(0.0, 3.0, (50, 2))
    angle = rng.uniform(0.0, 2 * np.pi, 50)
    normals = np.stack([np.cos(angle), np.sin(angle)], 1)
    use = rng.random(50) < 0.7
    x, y, theta = 0.3, -0.2, 0.4
    residuals, hessian, gradient, total, used = kernels.point_to_line_system(
        hits, x, y, theta, centres, normals, use)
    c, s = np.cos(theta), np.sin(theta)
    rotated = hits @ np.array([[c, s], [-s, c]])
    want_r = ((rotated + [x, y] - centres) * normals).sum(axis=1)
    # d(R p)/dtheta = (-ry, rx): the rotated point turned a quarter
    jac = np.column_stack([normals, (normals * np.column_stack([-rotated[:, 1],
                                                                rotated[:, 0]])).sum(axis=1)])
    np.testing.assert_allclose(residuals, want_r, atol=1e-12)
    np.testing.assert_allclose(hessian, jac[use].T @ jac[use], atol=1e-9)
    np.testing.assert_allclose(gradient, jac[use].T @ want_r[use], atol=1e-9)
    assert total == pytest.approx((want_r[use] ** 2).sum()) and used == use.sum()


def eigen_twin_check(matrix):
    """Assert symmetric_eigen's values and vectors against numpy's eigh."""
    values, vectors = kernels.symmetric_eigen(matrix)
    np.testing.assert_allclose(np.sort(values), np.linalg.eigh(matrix)[0],
                               atol=1e-12 * max(1.0, np.abs(matrix).max()))
    np.testing.assert_allclose(vectors.T @ vectors, np.eye(len(matrix)), atol=1e-12)
    np.testing.assert_allclose(vectors @ np.diag(values) @ vectors.T, matrix,
                               atol=1e-12 * max(1.0, np.abs(matrix).max()))


def test_symmetric_eigen_matches_numpy():
    """Jacobi's eigen-pairs agree with LAPACK's, on ill-scaled, singular and diagonal input."""
    rng = np.random.default_rng(11)
    for n in (2, 3):
        for _ in range(50):
            a = rng.normal(size=(n, n)) * rng.choice([1e-4, 1.0, 1e4], size=(n, n))
            eigen_twin_check(a @ a.T)
        eigen_twin_check(np.diag(rng.uniform(0.0, 5.0, n)))
        eigen_twin_check(np.zeros((n, n)))
    line = np.array([1.0, 2.0, 0.5])
    eigen_twin_check(np.outer(line, line))  # rank one: two zero eigenvalues


def refine_passes_twin(hits, slots, moments, origin, size, nx, ny, start, low, high, scale,
                       max_gate, min_gate, heading, associations, min_points, min_neighbours,
                       line_ratio, gate_deviations, degenerate_ratio, slack, converged):
    """Run the refinement's passes in numpy, as core/refine.py ran them before the kernel."""
    def solve(hessian, gradient, scale):
        scaled_h = hessian / np.outer(scale, scale)
        values, vectors = np.linalg.eigh(scaled_h)
        keep = values > degenerate_ratio * max(values[-1], 0.0)
        if values[-1] <= 0.0:
            return np.zeros(len(gradient)), True, np.eye(len(gradient))
        coefficients = (vectors[:, keep].T @ (gradient / scale)) / values[keep]
        # the dropped directions' projection, in unscaled coordinates: S^-1 V V^T S
        dropped = vectors[:, ~keep]
        unobserved = (dropped @ dropped.T) * np.outer(1.0 / scale, scale)
        return -(vectors[:, keep] @ coefficients) / scale, not bool(keep.all()), unobserved

    def covariance(hessian, variance, scale):
        values, vectors = np.linalg.eigh(hessian / np.outer(scale, scale))
        keep = values > degenerate_ratio * max(values[-1], 0.0)
        inverse = (vectors[:, keep] / values[keep]) @ vectors[:, keep].T
        return variance * inverse / np.outer(scale, scale)

    offset = np.zeros(3)
    gate = max_gate
    for _ in range(associations):
        pose = start + offset
        c, s = np.cos(pose[2]), np.sin(pose[2])
        queries = hits @ np.array([[c, s], [-s, c]]) + pose[:2]
        centres, normals, found = kernels.local_lines(  # its own twin: lines_twin above
            slots, moments, origin[0], origin[1], size, nx, ny, np.ascontiguousarray(queries),
            min_neighbours, line_ratio)
        residuals = kernels.point_to_line_system(hits, *pose, centres, normals, found)[0]
        inside = np.abs(residuals[found])
        inside = inside[inside <= gate]
        if len(inside) >= min_points:
            gate = min(max(gate_deviations * 1.4826 * float(np.median(inside)), min_gate), gate)
        use = found & (np.abs(residuals) <= gate)
        _, hessian, gradient, total, used = kernels.point_to_line_system(
            hits, *pose, centres, normals, use)
        if used < min_points:
            return False, None, None, used, True, None
        unobserved = np.zeros((3, 3))
        if heading:
            step, degenerate, unobserved = solve(hessian, gradient, scale)
        else:
            step, degenerate, unobserved[:2, :2] = solve(hessian[:2, :2], gradient[:2],
                                                         scale[:2])
            step = np.append(step, 0.0)
        free = offset + step
        moved = np.clip(free, slack * low, slack * high)
        done = np.abs((moved - offset) * scale).max() < converged
        offset = moved
        if done:
            break
    fitted = np.zeros((3, 3))
    if heading:
        fitted = covariance(hessian, total / (used - 3), scale)
    else:
        fitted[:2, :2] = covariance(hessian[:2, :2], total / (used - 2), scale[:2])
    return True, free, fitted, used, degenerate, unobserved


def test_observed_solve_projects_onto_the_dropped_direction():
    """
    A null direction that mixes x and theta, theta scaled by an extent of 3.

    The projection keeps that direction, removes the step's, and H sees nothing of it.
    """
    rng = np.random.default_rng(13)
    null = np.array([1.0, 0.0, 0.5])
    rows = rng.normal(size=(40, 3))
    rows -= np.outer(rows @ null / (null @ null), null)  # every row blind to null
    hessian = rows.T @ rows
    gradient = rows.T @ rng.normal(size=40)  # J^T r, as a least-squares gradient is
    scale = np.array([1.0, 1.0, 3.0])
    step, dropped, inverse, unobserved = kernels._observed_solve(hessian, gradient, scale, 3,
                                                                 1e-3)
    assert dropped
    np.testing.assert_allclose(unobserved @ null, null, atol=1e-9)
    np.testing.assert_allclose(unobserved @ unobserved, unobserved, atol=1e-9)
    np.testing.assert_allclose(unobserved @ step, 0.0, atol=1e-9)
    np.testing.assert_allclose(hessian @ unobserved, 0.0, atol=1e-9 * np.abs(hessian).max())
    np.testing.assert_allclose(hessian @ step, -gradient, atol=1e-9)  # solved where H sees
    full = kernels._observed_solve(rows.T @ rows + np.outer(null, null), gradient, scale, 3,
                                   1e-3)
    assert not full[1] and not full[3].any()


@pytest.mark.parametrize('heading', [True, False])
def test_refine_passes_matches_twin(heading):
    """Pose offset, covariance, points used and degeneracy as the numpy passes give them."""
    from slam_py.core import refine
    rng = np.random.default_rng(12)
    t = rng.uniform(0.0, 6.0, 900)
    room = np.concatenate([np.stack([t, 0.0 * t], 1), np.stack([0.0 * t, t], 1),
                           np.stack([t, 0.4 * t + 2.0], 1)])[rng.permutation(2700)][:1200]
    corridor = np.concatenate([np.stack([t, 0.0 * t], 1), np.stack([t, 0.0 * t + 2.0], 1)])
    checked = 0
    for walls, degenerate in ((room, False), (corridor, True)):
        walls = walls + rng.normal(0.0, 0.004, walls.shape)
        for _ in range(10):
            truth = np.array([rng.uniform(1.0, 2.0), rng.uniform(0.5, 1.0),
                              rng.normal(0.0, 0.1)])
            c, s = np.cos(truth[2]), np.sin(truth[2])
            inside = walls[(walls[:, 0] > 0.5) & (walls[:, 0] < 5.5)][::2]
            hits = (inside - truth[:2]) @ np.array([[c, -s], [s, c]])
            hits = np.ascontiguousarray(hits + rng.normal(0.0, 0.005, hits.shape))
            start = truth + rng.normal(0.0, [0.01, 0.01, 0.003])
            low, high = np.array([-0.03, -0.03, -0.01]), np.array([0.03, 0.03, 0.01])
            lines = refine.LineReference(walls, hits, 0.5)
            scale = np.array([1.0, 1.0, 2.0])
            args = (hits, lines.slots, lines.moments, lines.origin, refine.BIN_SIZE,
                    *lines.shape, start, low, high, scale, 0.1, 0.01, heading,
                    refine.ASSOCIATIONS, refine.MIN_POINTS, refine.MIN_NEIGHBOURS,
                    refine.LINE_RATIO, refine.GATE_DEVIATIONS, refine.DEGENERATE, refine.SLACK,
                    refine.CONVERGED)
            got = kernels.refine_passes(*args[:3], args[3][0], args[3][1], *args[4:])
            want = refine_passes_twin(*args)
            assert got[0] == want[0] and got[3] == want[3] and got[4] == want[4]
            assert got[4] == degenerate  # a corridor's axis is dropped, with or without heading
            np.testing.assert_allclose(got[1], want[1], atol=1e-9)
            np.testing.assert_allclose(got[2], want[2], rtol=1e-6, atol=1e-15)
            np.testing.assert_allclose(got[5], want[5], atol=1e-9)
            if degenerate:  # the corridor's axis, x here, is what the scan does not observe
                assert got[5][0, 0] == pytest.approx(1.0, abs=1e-2)
                assert np.abs(got[5][1]).max() < 1e-2
            else:
                assert not got[5].any()
            checked += 1
    assert checked == 20


def _brute_window(grid, rows, cols, row0, col0, step, n_pos):
    """Numpy twin of the exhaustive window: every angle and position's grid sum."""
    height, width = grid.shape
    sums = np.zeros((rows.shape[0], n_pos, n_pos), dtype=np.int64)
    for y in range(n_pos):
        for x in range(n_pos):
            r = row0 + step * y + rows
            c = col0 + step * x + cols
            inside = (r >= 0) & (r < height) & (c >= 0) & (c < width)
            sums[:, y, x] = np.where(inside, grid[np.clip(r, 0, height - 1),
                                                  np.clip(c, 0, width - 1)], 0).sum(axis=1)
    return sums


def _pooled_levels_twin(grid, step, levels):
    """
    Return matcher.pooled_levels from its definition.

    Level h's cell (r, c) is the grid's largest value over the 2^h x 2^h positions
    (r + step i, c + step j), cells past the grid empty.
    """
    height, width = grid.shape
    pyramid = np.zeros((levels, height, width), dtype=grid.dtype)
    padded = np.zeros((height + step * 2 ** levels, width + step * 2 ** levels), grid.dtype)
    padded[:height, :width] = grid
    for h in range(levels):
        n = 2 ** h
        for i in range(n):
            for j in range(n):
                block = padded[step * i:step * i + height, step * j:step * j + width]
                pyramid[h] = np.maximum(pyramid[h], block)
    return pyramid


@pytest.mark.parametrize('shape, step, levels', [((60, 70), 2, 5), ((9, 31), 1, 4),
                                                 ((17, 5), 2, 6), ((1, 1), 2, 3)])
def test_pooled_levels_follow_their_definition(shape, step, levels):
    from slam_py.core.matcher import pooled_levels

    rng = np.random.default_rng(sum(shape) + step + levels)
    grid = (rng.random(shape) ** 4 * 100).astype(np.uint8)
    got = pooled_levels(grid, step, levels)
    assert got.dtype == np.uint8 and got.shape == (levels,) + shape
    np.testing.assert_array_equal(got, _pooled_levels_twin(grid, step, levels))


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_branch_and_bound_returns_the_band_in_nonzero_order(seed):
    from slam_py.core.matcher import pooled_levels

    rng = np.random.default_rng(seed)
    grid = (rng.random((60, 70)) ** 6 * 100).astype(np.uint8)
    rows = rng.integers(-20, 21, (5, 30))
    cols = rng.integers(-20, 21, (5, 30))
    n_pos, step, band = 13, 2, 150
    pooled = pooled_levels(grid, step, int(np.ceil(np.log2(n_pos))) + 1)
    a, y, x, s, scored, finished = kernels.branch_and_bound(pooled, rows, cols, 22, 24, step,
                                                            n_pos, band, 10 ** 9)
    assert finished
    brute = _brute_window(grid, rows, cols, 22, 24, step, n_pos)
    ea, ey, ex = np.nonzero(brute >= brute.max() - band)
    np.testing.assert_array_equal(a, ea)
    np.testing.assert_array_equal(y, ey)
    np.testing.assert_array_equal(x, ex)
    np.testing.assert_array_equal(s, brute[ea, ey, ex])
    # every kept position was scored, and no node of the tree is scored twice
    levels = pooled.shape[0]
    nodes = sum((-(-n_pos // 2 ** h)) ** 2 for h in range(levels)) * rows.shape[0]
    assert len(a) <= scored <= nodes
    # with too small a budget it gives up and says so
    *kept, scored, finished = kernels.branch_and_bound(pooled, rows, cols, 22, 24, step,
                                                       n_pos, band, 6)
    assert not finished and all(len(k) == 0 for k in kept) and scored <= 6 + 4


@pytest.mark.parametrize('edge', ['top', 'bottom', 'left', 'right', 'corner'])
def test_branch_and_bound_is_exact_where_the_window_meets_the_grid_edge(edge):
    # nodes near an edge take the checked node sums, the rest the unchecked ones: the
    # choice must never read a wrong cell. The window may run past the far edges (cells
    # there count as empty) but starts inside the grid: a bound is read at a node's first
    # position (the matcher's lookup grid covers every cell the window reaches)
    from slam_py.core.matcher import pooled_levels

    height, width, n_pos, step = 40, 50, 11, 2
    reach = step * (n_pos - 1)  # the window's extent in cells
    low = 4  # the offsets below reach 4 cells up and left of a position
    origins = {'top': (low, 20), 'bottom': (height - reach // 2, 20),
               'left': (15, low), 'right': (15, width - reach // 2),
               'corner': (height - reach // 2, width - reach // 2)}
    row0, col0 = origins[edge]
    for seed in range(12):
        rng = np.random.default_rng(seed)
        grid = (rng.random((height, width)) ** 3 * 100).astype(np.uint8)
        rows = rng.integers(-low, low + 1, (3, 25))
        cols = rng.integers(-low, low + 1, (3, 25))
        rows[:, 0] = cols[:, 0] = -low  # the window's first reads on the grid's first cells
        band = int(rng.integers(0, 400))
        pooled = pooled_levels(grid, step, int(np.ceil(np.log2(n_pos))) + 1)
        a, y, x, s, _, finished = kernels.branch_and_bound(pooled, rows, cols, row0, col0,
                                                           step, n_pos, band, 10 ** 9)
        brute = _brute_window(grid, rows, cols, row0, col0, step, n_pos)
        ea, ey, ex = np.nonzero(brute >= brute.max() - band)
        assert finished
        np.testing.assert_array_equal(np.stack([a, y, x]), np.stack([ea, ey, ex]))
        np.testing.assert_array_equal(s, brute[ea, ey, ex])


def test_branch_and_bound_gives_up_at_once_on_a_band_wider_than_any_bound():
    from slam_py.core.matcher import pooled_levels

    grid = np.full((40, 40), 3, dtype=np.uint8)
    rows = np.zeros((2, 4), dtype=np.int64)
    cols = np.arange(8).reshape(2, 4)
    pooled = pooled_levels(grid, 2, 4)
    *_, scored, finished = kernels.branch_and_bound(pooled, rows, cols, 10, 10, 2, 8, 12,
                                                    10 ** 9)
    assert not finished and scored == 2  # the two roots, nothing below
    # a budget of 0 never gives up: every position is in the band and comes back
    a, y, x, s, scored, finished = kernels.branch_and_bound(pooled, rows, cols, 10, 10, 2, 8,
                                                            12, 0)
    assert finished and len(a) == 2 * 8 * 8 and np.all(s == 12)


def test_branch_and_bound_one_position_window():
    grid = np.arange(100, dtype=np.uint8).reshape(10, 10)
    rows = np.array([[0, 1], [2, 3]])
    cols = np.array([[0, 0], [1, 1]])
    pooled = grid[None].copy()
    a, y, x, s, scored, finished = kernels.branch_and_bound(pooled, rows, cols, 4, 4, 2, 1, 0,
                                                            10)
    assert finished and scored == 2
    np.testing.assert_array_equal(a, [1])
    assert s[0] == int(grid[6, 5]) + int(grid[7, 5])
