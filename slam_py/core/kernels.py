"""
Every numba kernel of the core, each with a plain-numpy twin in test/test_kernels.py.

Grids are row-major [row = y cell, col = x cell]. Kernels take only arrays and scalars.
"""

from __future__ import annotations

import ctypes.util
import heapq
import os
from pathlib import Path

# numba caches compiled kernels beside this file; in a read-only install (a colcon install
# space, a system site-packages) point it at the user's cache instead, before numba loads.
if 'NUMBA_CACHE_DIR' not in os.environ and not os.access(Path(__file__).parent, os.W_OK):
    os.environ['NUMBA_CACHE_DIR'] = str(Path.home() / '.cache' / 'slam_py' / 'numba')

# The node calls parallel kernels from two threads (scan processing and map building);
# numba's default workqueue layer aborts on that, OpenMP and TBB do not.
if 'NUMBA_THREADING_LAYER' not in os.environ and (
        ctypes.util.find_library('gomp') or ctypes.util.find_library('tbb')):
    os.environ['NUMBA_THREADING_LAYER'] = 'threadsafe'

import numba  # noqa: E402
import numpy as np  # noqa: E402

OCCUPIED = 100  # Karto's GridStates_Occupied: the top value of the lookup grid


@numba.njit(cache=True, nogil=True)
def facing_points_mask(points, viewpoint_x, viewpoint_y):
    """
    Mark the points of one scan (in beam order) that face the viewpoint.

    Karto's ScanMatcher::FindValidPoints: walking the scan, a stretch of points more than
    0.1 m from the last kept reference point is kept when it turns counterclockwise as seen
    from the viewpoint (the surface faces it), and dropped otherwise.
    """
    n = points.shape[0]
    keep = np.zeros(n, dtype=np.bool_)
    if n == 0:
        return keep
    min_sq = 0.1 * 0.1
    first_x = points[0, 0]
    first_y = points[0, 1]
    trailing = 0
    for i in range(n):
        cx = points[i, 0]
        cy = points[i, 1]
        dx = first_x - cx
        dy = first_y - cy
        if dx * dx + dy * dy > min_sq:
            a = viewpoint_y - first_y
            b = first_x - viewpoint_x
            c = first_y * viewpoint_x - first_x * viewpoint_y
            side = cx * a + cy * b + c
            first_x = cx
            first_y = cy
            if side < 0.0:
                trailing = i
            else:
                for j in range(trailing, i):
                    keep[j] = True
                trailing = i
    return keep


@numba.njit(cache=True, nogil=True)
def smear_points(grid, rows, cols, kernel):
    """
    Stamp a smear kernel (max-composited) at each cell (rows[i], cols[i]) of a uint8 grid.

    Karto's CorrelationGrid::SmearPoint: each cell keeps the largest kernel value that
    reaches it; cells outside the grid are skipped.
    """
    height, width = grid.shape
    half = kernel.shape[0] // 2
    for i in range(rows.shape[0]):
        r0 = rows[i]
        c0 = cols[i]
        if r0 < 0 or r0 >= height or c0 < 0 or c0 >= width:
            continue
        if grid[r0, c0] == OCCUPIED:
            continue  # an identical kernel is already there
        c_lo = max(c0 - half, 0)
        c_hi = min(c0 + half + 1, width)
        k_lo = c_lo - c0 + half
        k_hi = c_hi - c0 + half
        for kr in range(-half, half + 1):
            r = r0 + kr
            if r < 0 or r >= height:
                continue
            # a whole-row ufunc on slices: no per-cell index checks, so it vectorises
            row = grid[r, c_lo:c_hi]
            np.maximum(row, kernel[kr + half, k_lo:k_hi], row)


@numba.njit(cache=True, nogil=True)
def smeared_lookup(reference, centre_x, centre_y, range_threshold, origin_x, origin_y,
                   resolution, height, width, kernel):
    """
    Return the matcher's lookup grid: the reference points near the centre, smeared.

    A zeroed uint8 grid with smear_points stamped at the cell of every reference point
    within range_threshold of the centre (per axis, Karto's grid ROI); a point's cell is
    Karto's round of (point - origin) / resolution.

    Allocating and zeroing the grid (millions of cells at 1 cm) here, not in numpy, runs
    without the GIL.
    """
    grid = np.zeros((height, width), dtype=np.uint8)
    rows = np.empty(reference.shape[0], dtype=np.int64)
    cols = np.empty(reference.shape[0], dtype=np.int64)
    kept = 0
    for i in range(reference.shape[0]):
        x = reference[i, 0]
        y = reference[i, 1]
        if abs(x - centre_x) <= range_threshold and abs(y - centre_y) <= range_threshold:
            cols[kept] = int(np.floor((x - origin_x) / resolution + 0.5))
            rows[kept] = int(np.floor((y - origin_y) / resolution + 0.5))
            kept += 1
    smear_points(grid, rows[:kept], cols[:kept], kernel)
    return grid


@numba.njit(cache=True, nogil=True, inline='always')
def _window_sums(grid, offset_rows, offset_cols, a, row0, col0, step, ny, nx, acc):
    """Add angle a's window sums into acc (ny, nx): correlate_sliced's loop for one angle."""
    height, width = grid.shape
    for i in range(offset_rows.shape[1]):
        r = row0 + offset_rows[a, i]
        c = col0 + offset_cols[a, i]
        if r >= 0 and r + step * (ny - 1) < height and c >= 0 and c + step * (nx - 1) < width:
            for y in range(ny):
                source = grid[r + step * y]
                for x in range(nx):
                    acc[y, x] += source[c + step * x]
        else:
            for y in range(ny):
                row = r + step * y
                if row < 0 or row >= height:
                    continue
                for x in range(nx):
                    col = c + step * x
                    if 0 <= col < width:
                        acc[y, x] += grid[row, col]


@numba.njit(cache=True, nogil=True, parallel=True)
def correlate_sliced(grid, offset_rows, offset_cols, row0, col0, step, ny, nx):
    """
    Sum the grid under each angle's point set for every position of a window.

    Olson 2009 / Karto's ScanMatcher::GetResponse, for all poses at once: for angle a and
    position (row0 + step * y, col0 + step * x) the sum over points i of
    grid[row + offset_rows[a, i], col + offset_cols[a, i]]; points that fall off the grid add
    nothing. The window's positions along a grid row are step cells apart; with the step a
    compile-time constant (1 for the fine pass, 2 for the coarse one, inlined copies of one
    loop) LLVM turns the inner loop into strided vector loads, about 2.5 times less work
    than a run-time stride on 1081-beam scans. Parallel over angles.

    :returns: (angles, ny, nx) int32 sums.
    """
    n_angles = offset_rows.shape[0]
    out = np.zeros((n_angles, ny, nx), dtype=np.int32)
    for a in numba.prange(n_angles):
        acc = np.zeros((ny, nx), dtype=np.int32)
        if step == 1:
            _window_sums(grid, offset_rows, offset_cols, a, row0, col0, 1, ny, nx, acc)
        elif step == 2:
            _window_sums(grid, offset_rows, offset_cols, a, row0, col0, 2, ny, nx, acc)
        else:
            _window_sums(grid, offset_rows, offset_cols, a, row0, col0, step, ny, nx, acc)
        out[a] = acc
    return out


@numba.njit(cache=True, nogil=True)
def _trace_line(pass_count, r0, c0, r1, c1, step):
    """
    Add step passes to every cell of a line, both ends included (Karto's Grid::TraceLine).

    Karto's Bresenham: step along the longer axis from the lower end, cells off the grid
    skipped. The cells chosen depend on that orientation, so it is kept as Karto has it.
    """
    height, width = pass_count.shape
    x0, y0, x1, y1 = c0, r0, c1, r1
    steep = abs(y1 - y0) > abs(x1 - x0)
    if steep:
        x0, y0 = y0, x0
        x1, y1 = y1, x1
    if x0 > x1:
        x0, x1 = x1, x0
        y0, y1 = y1, y0
    delta_x = x1 - x0
    delta_y = abs(y1 - y0)
    error = 0
    y_step = 1 if y0 < y1 else -1
    y = y0
    for x in range(x0, x1 + 1):
        if steep:
            col, row = y, x
        else:
            col, row = x, y
        error += delta_y
        if 2 * error >= delta_x:
            y += y_step
            error -= delta_x
        if 0 <= row < height and 0 <= col < width:
            pass_count[row, col] += step


@numba.njit(cache=True, nogil=True)
def trace_rays(pass_count, hit_count, origin_rows, origin_cols, starts, end_rows, end_cols,
               is_hit, step=1):
    """
    Count beam passes and hits along every ray of a batch of scans, as Karto's OccupancyGrid.

    step is what each pass and hit adds: 1 to add the scans, -1 to take them out again (the
    counts are integers, so a scan traced and then untraced leaves the grid as it was).

    Scan s casts rays from (origin_rows[s], origin_cols[s]) to the ends starts[s] to
    starts[s + 1]. Every cell of a ray, both ends included, gets one pass (TraceLine); the
    end cell of a hit then gets one more pass and a hit (Karto's RayTrace for a valid end
    point); a free ray (a beam beyond max_laser_range) gets nothing more.
    """
    height, width = pass_count.shape
    for s in range(origin_rows.shape[0]):
        r0 = origin_rows[s]
        c0 = origin_cols[s]
        for k in range(starts[s], starts[s + 1]):
            r1 = end_rows[k]
            c1 = end_cols[k]
            _trace_line(pass_count, r0, c0, r1, c1, step)
            if is_hit[k] and 0 <= r1 < height and 0 <= c1 < width:
                pass_count[r1, c1] += step
                hit_count[r1, c1] += step


@numba.njit(cache=True, nogil=True, parallel=True)
def trace_rays_parallel(pass_count, hit_count, spare_passes, spare_hits, origin_rows,
                        origin_cols, starts, end_rows, end_cols, is_hit):
    """
    Run trace_rays over groups of scans in parallel, one group more than spare grids.

    The first group traces into pass_count and hit_count, group k > 0 into spare_passes[k -
    1] and spare_hits[k - 1] (int32, shaped as the counts); the caller adds the spares in
    once its last batch of scans is traced.
    """
    n_scans = origin_rows.shape[0]
    n_chunks = spare_passes.shape[0] + 1
    for chunk in numba.prange(n_chunks):
        lo = chunk * n_scans // n_chunks
        hi = (chunk + 1) * n_scans // n_chunks
        if chunk == 0:
            trace_rays(pass_count, hit_count, origin_rows[lo:hi], origin_cols[lo:hi],
                       starts[lo:hi + 1], end_rows, end_cols, is_hit)
        else:
            trace_rays(spare_passes[chunk - 1], spare_hits[chunk - 1], origin_rows[lo:hi],
                       origin_cols[lo:hi], starts[lo:hi + 1], end_rows, end_cols, is_hit)


@numba.njit(cache=True, nogil=True, parallel=True)
def occupancy_values(pass_count, hit_count, min_pass_through, occupancy_threshold):
    """
    Turn pass and hit counts into -1 unknown, 0 free, 100 occupied (Karto's UpdateCell).

    A cell is decided once it has more than min_pass_through passes; it is occupied when
    hits / passes exceeds occupancy_threshold.
    """
    height, width = pass_count.shape
    out = np.empty((height, width), dtype=np.int8)
    for r in numba.prange(height):
        for c in range(width):
            passes = pass_count[r, c]
            if passes > min_pass_through:
                if hit_count[r, c] / passes > occupancy_threshold:
                    out[r, c] = 100
                else:
                    out[r, c] = 0
            else:
                out[r, c] = -1
    return out


@numba.njit(cache=True, nogil=True)
def _block_sum(level, a, y0, x0, offset_rows, offset_cols, row0, col0, step):
    """Sum one pooled level under angle a's points placed at window position (y0, x0)."""
    height, width = level.shape
    r_base = row0 + step * y0
    c_base = col0 + step * x0
    total = 0
    for i in range(offset_rows.shape[1]):
        r = r_base + offset_rows[a, i]
        c = c_base + offset_cols[a, i]
        if 0 <= r < height and 0 <= c < width:
            total += level[r, c]
    return total


@numba.njit(cache=True, nogil=True)
def _four_sums(level, a, r_base, c_base, d, offset_rows, offset_cols):
    """
    Sum one level under angle a's points at a node's first cell and three cells further.

    One pass over the points for the four children of a node whose first position reads
    from cell (r_base, c_base), the others d cells right, down, and both: each as
    _block_sum would give it, cells past the level empty (_four_sums_inside without them).
    """
    height, width = level.shape
    s00 = 0
    s01 = 0
    s10 = 0
    s11 = 0
    for i in range(offset_rows.shape[1]):
        r = r_base + offset_rows[a, i]
        c = c_base + offset_cols[a, i]
        if 0 <= r < height:
            if 0 <= c < width:
                s00 += level[r, c]
            if 0 <= c + d < width:
                s01 += level[r, c + d]
        if 0 <= r + d < height:
            if 0 <= c < width:
                s10 += level[r + d, c]
            if 0 <= c + d < width:
                s11 += level[r + d, c + d]
    return s00, s01, s10, s11


@numba.njit(cache=True, nogil=True)
def _four_sums_inside(level, a, r_base, c_base, d, offsets):
    """
    _four_sums for a node whose four children read inside the level: no bounds checks.

    offsets[a, i] is angle a's point i as a flat index (row * width + col) into the level;
    one index per point and no branch (most nodes of a loop search lie inside the grid).
    """
    width = level.shape[1]
    flat = level.reshape(level.size)
    base = r_base * width + c_base
    down = d * width
    s00 = 0
    s01 = 0
    s10 = 0
    s11 = 0
    for i in range(offsets.shape[1]):
        k = base + offsets[a, i]
        s00 += flat[k]
        s01 += flat[k + d]
        s10 += flat[k + down]
        s11 += flat[k + down + d]
    return s00, s01, s10, s11


@numba.njit(cache=True, nogil=True)
def branch_and_bound(pooled, offset_rows, offset_cols, row0, col0, step, n_pos, band, budget):
    """
    Exact search of a window of n_pos x n_pos positions and every angle (Hess et al. 2016).

    pooled[h][r, c] is the maximum of the lookup grid over the 2^h x 2^h window positions
    starting at cell (r, c) (positions step cells apart), so a node's sum on level h bounds
    every position below it. Best first: nodes are expanded in order of their bound, and
    the search goes on while bounds reach the best found minus band. The leaves (single
    positions) are scored when their parent is expanded, never queued; every position
    scoring at least best - band is returned, which is all that Karto's tie averaging,
    covariance and runner-up use. Each kept position's ancestors bound it from above and so
    are never pruned, which makes the result exact.

    The window's first position reads inside the grid (a node's bound is read at its first
    position; past the far edges cells count as empty, as the pyramid has them), pooled is
    C-contiguous (the unchecked node sums index each level flat), step >= 1 and n_pos >= 1;
    the packed heap key needs levels * angles * n_pos^2 < 2^63, far beyond any grid that
    fits in memory. The matcher's lookup grid covers every cell the window reaches.

    A node sum is a scattered read per offset, many times the cost of a position of the
    exhaustive search (correlate_sliced's strided vector loads). When the band is wide (a
    flat or weak response: below band, every position is in it) the tree cannot prune, so
    the search gives up once it has scored budget nodes, and at once when no root reaches
    band, and says so; the caller then runs the exhaustive search, which gives the same
    answer. A budget of 0 or less never gives up (a whole-map search, whose exhaustive
    pass would not fit in memory).

    :returns: angle, y, x indices and sums of those positions, in (angle, y, x) order
        as numpy.nonzero gives them; the number of window positions scored at any level
        (a node's sum counts once; the exhaustive search scores n_angles * n_pos * n_pos);
        and whether the search finished (False: it gave up, the arrays are empty).
    """
    top = pooled.shape[0] - 1
    n_angles = offset_rows.shape[0]
    height, width = pooled.shape[1], pooled.shape[2]
    # each angle's points as flat indices, and their extent, for the unchecked node sums
    flat_offsets = offset_rows * width + offset_cols
    row_low = np.zeros(n_angles, dtype=np.int64)
    row_high = np.zeros(n_angles, dtype=np.int64)
    col_low = np.zeros(n_angles, dtype=np.int64)
    col_high = np.zeros(n_angles, dtype=np.int64)
    if offset_rows.shape[1] > 0:
        for a in range(n_angles):
            row_low[a] = offset_rows[a].min()
            row_high[a] = offset_rows[a].max()
            col_low[a] = offset_cols[a].min()
            col_high[a] = offset_cols[a].max()
    # heap entries: (-bound, node), node = ((level * n_angles + angle) * n_pos + y) * n_pos
    # + x: ordered as (-bound, level, angle, y, x) tuples are, and cheaper to move
    heap = [(np.int64(0), np.int64(0))]
    heap.pop()
    scored = np.int64(0)
    out_a = [np.int64(0)]
    out_y = [np.int64(0)]
    out_x = [np.int64(0)]
    out_s = [np.int64(0)]
    out_a.pop()
    out_y.pop()
    out_x.pop()
    out_s.pop()
    empty = np.zeros(0, dtype=np.int64)
    best = np.int64(-1)
    highest = np.int64(0)
    for a in range(n_angles):
        bound = _block_sum(pooled[top], a, 0, 0, offset_rows, offset_cols, row0, col0, step)
        scored += 1
        highest = max(highest, np.int64(bound))
        if top == 0:  # a one-position window: the roots are the leaves
            out_a.append(np.int64(a))
            out_y.append(np.int64(0))
            out_x.append(np.int64(0))
            out_s.append(np.int64(bound))
            best = max(best, np.int64(bound))
        else:
            root = (top * n_angles + a) * n_pos * n_pos
            heapq.heappush(heap, (np.int64(-bound), np.int64(root)))
    if budget > 0 and top > 0 and highest <= band:
        return empty, empty, empty, empty, scored, False  # the whole window is in the band
    while len(heap) > 0:
        neg, node = heapq.heappop(heap)
        x0 = node % n_pos
        y0 = (node // n_pos) % n_pos
        a = (node // (n_pos * n_pos)) % n_angles
        h = node // (n_pos * n_pos * n_angles)
        if best >= 0 and -neg < best - band:
            break  # every remaining node is bounded lower still
        if 0 < budget <= scored:
            return empty, empty, empty, empty, scored, False
        half = np.int64(1) << (h - 1)
        r_base = row0 + step * y0
        c_base = col0 + step * x0
        d = step * half
        if (r_base + row_low[a] >= 0 and r_base + d + row_high[a] < height
                and c_base + col_low[a] >= 0 and c_base + d + col_high[a] < width):
            sums = _four_sums_inside(pooled[h - 1], a, r_base, c_base, d, flat_offsets)
        else:
            sums = _four_sums(pooled[h - 1], a, r_base, c_base, d, offset_rows, offset_cols)
        for k in range(4):
            cy = y0 + (k >> 1) * half
            cx = x0 + (k & 1) * half
            if cy >= n_pos or cx >= n_pos:
                continue
            scored += 1
            child = np.int64(sums[k])
            if best >= 0 and child < best - band:
                continue
            if h == 1:  # a leaf: scored, never queued
                out_a.append(np.int64(a))
                out_y.append(np.int64(cy))
                out_x.append(np.int64(cx))
                out_s.append(child)
                if child > best:
                    best = child
            else:
                node = (((h - 1) * n_angles + a) * n_pos + cy) * n_pos + cx
                heapq.heappush(heap, (-child, np.int64(node)))
    keep_a = np.array(out_a, dtype=np.int64)
    keep_y = np.array(out_y, dtype=np.int64)
    keep_x = np.array(out_x, dtype=np.int64)
    keep_s = np.array(out_s, dtype=np.int64)
    # leaves kept before the best was found may fall below it minus band
    kept = keep_s >= best - band
    keep_a, keep_y, keep_x, keep_s = keep_a[kept], keep_y[kept], keep_x[kept], keep_s[kept]
    order = np.argsort((keep_a * n_pos + keep_y) * n_pos + keep_x)
    return keep_a[order], keep_y[order], keep_x[order], keep_s[order], scored, True


@numba.njit(cache=True, nogil=True)
def bin_moments(points, origin_x, origin_y, size, nx, ny):
    """
    Sum the points of each square bin: count and first and second moments (NDT's cells).

    Biber and Strasser 2003 (NDT) keep per cell the mean and covariance of the reference
    points; these are the sums behind them, about each bin's lower corner so that they stay
    exact far from the origin. Bin (by, bx) covers x in [origin_x + bx * size, + size),
    likewise y; points outside the nx x ny bins are left out.

    :returns: (slots (ny * nx,) int32, -1 for an empty bin, else the bin's row of moments;
        moments (k, 6): count, sum dx, sum dy, sum dx^2, sum dx dy, sum dy^2).
    """
    slots = np.full(nx * ny, -1, dtype=np.int32)
    moments = np.zeros((points.shape[0], 6))
    used = 0
    for i in range(points.shape[0]):
        fx = (points[i, 0] - origin_x) / size
        fy = (points[i, 1] - origin_y) / size
        bx = int(np.floor(fx))
        by = int(np.floor(fy))
        if bx < 0 or bx >= nx or by < 0 or by >= ny:
            continue
        b = by * nx + bx
        if slots[b] < 0:
            slots[b] = used
            used += 1
        row = slots[b]
        dx = (fx - bx) * size
        dy = (fy - by) * size
        moments[row, 0] += 1.0
        moments[row, 1] += dx
        moments[row, 2] += dy
        moments[row, 3] += dx * dx
        moments[row, 4] += dx * dy
        moments[row, 5] += dy * dy
    return slots, moments[:used]


@numba.njit(cache=True, nogil=True)
def local_lines(slots, moments, origin_x, origin_y, size, nx, ny, queries, min_count,
                max_ratio):
    """
    Fit a line to the reference points of the 3 x 3 bins around each query point.

    Censi 2008 (PL-ICP) pairs each scan point with the line through its nearest reference
    points; here the line is the principal axis of the points of the query's bin and its
    eight neighbours (bin_moments): their centroid and the unit normal of least spread. A
    fit counts when it has at least min_count points and its spread across the line is at
    most max_ratio of its spread along it (not a corner).

    :returns: (centres (n, 2), normals (n, 2), ok (n,) bool).
    """
    n = queries.shape[0]
    centres = np.zeros((n, 2))
    normals = np.zeros((n, 2))
    ok = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        bx = int(np.floor((queries[k, 0] - origin_x) / size))
        by = int(np.floor((queries[k, 1] - origin_y) / size))
        count = sx = sy = sxx = sxy = syy = 0.0
        for yy in range(max(by - 1, 0), min(by + 2, ny)):
            for xx in range(max(bx - 1, 0), min(bx + 2, nx)):
                row = slots[yy * nx + xx]
                if row < 0:
                    continue
                # the bin's sums about its own corner, moved to the query bin's corner
                ox = (xx - bx) * size
                oy = (yy - by) * size
                m = moments[row]
                count += m[0]
                sx += m[1] + ox * m[0]
                sy += m[2] + oy * m[0]
                sxx += m[3] + 2.0 * ox * m[1] + ox * ox * m[0]
                sxy += m[4] + ox * m[2] + oy * m[1] + ox * oy * m[0]
                syy += m[5] + 2.0 * oy * m[2] + oy * oy * m[0]
        if count < min_count:
            continue
        mx = sx / count
        my = sy / count
        a = sxx / count - mx * mx
        c = syy / count - my * my
        b = sxy / count - mx * my
        half_gap = np.sqrt(0.25 * (a - c) * (a - c) + b * b)
        low = 0.5 * (a + c) - half_gap
        high = 0.5 * (a + c) + half_gap
        if high <= 0.0 or low > max_ratio * high:
            continue
        # the eigenvector of the smaller eigenvalue: (b, low - a) or (low - c, b), the longer
        ux = b
        uy = low - a
        if ux * ux + uy * uy < (low - c) * (low - c) + b * b:
            ux = low - c
            uy = b
        norm = np.sqrt(ux * ux + uy * uy)
        if norm <= 0.0:  # an axis-aligned line: b = 0 and low equals a or c
            ux, uy, norm = (0.0, 1.0, 1.0) if a >= c else (1.0, 0.0, 1.0)
        centres[k, 0] = origin_x + bx * size + mx
        centres[k, 1] = origin_y + by * size + my
        normals[k, 0] = ux / norm
        normals[k, 1] = uy / norm
        ok[k] = True
    return centres, normals, ok


@numba.njit(cache=True, nogil=True)
def point_to_line_system(hits, x, y, theta, centres, normals, use):
    """
    Accumulate the Gauss-Newton normal equations of point-to-line residuals (Censi 2008).

    Residual i is normals[i] . (R(theta) hits[i] + (x, y) - centres[i]); its Jacobian in
    (x, y, theta) is (n_x, n_y, n . dR/dtheta hits[i]). Only the points where use is true
    enter H = sum J^T J, g = sum J^T r and the squared-residual sum.

    :returns: (residuals (n,) of every point, H (3, 3), g (3,), sum of used r^2, used count).
    """
    c = np.cos(theta)
    s = np.sin(theta)
    n = hits.shape[0]
    residuals = np.empty(n)
    hessian = np.zeros((3, 3))
    gradient = np.zeros(3)
    total = 0.0
    used = 0
    for i in range(n):
        rx = c * hits[i, 0] - s * hits[i, 1]
        ry = s * hits[i, 0] + c * hits[i, 1]
        nx = normals[i, 0]
        ny = normals[i, 1]
        r = nx * (rx + x - centres[i, 0]) + ny * (ry + y - centres[i, 1])
        residuals[i] = r
        if not use[i]:
            continue
        jac = (nx, ny, ny * rx - nx * ry)
        for p in range(3):
            gradient[p] += jac[p] * r
            for q in range(3):
                hessian[p, q] += jac[p] * jac[q]
        total += r * r
        used += 1
    return residuals, hessian, gradient, total, used


@numba.njit(cache=True, nogil=True)
def symmetric_eigen(matrix):
    """
    Return the eigenvalues and eigenvectors (columns) of a small symmetric matrix.

    Cyclic Jacobi rotations (Golub and Van Loan, section 8.5): each rotation zeroes one
    off-diagonal pair; sweeps run until the off-diagonal part is negligible. For the 2 x 2
    and 3 x 3 normal equations of the refinement, without LAPACK (numba's np.linalg needs
    SciPy). The values are in no particular order.
    """
    n = matrix.shape[0]
    m = matrix.copy()
    vectors = np.eye(n)
    for _ in range(32):
        off = 0.0
        total = 0.0
        for p in range(n):
            for q in range(n):
                total += m[p, q] * m[p, q]
                if p != q:
                    off += m[p, q] * m[p, q]
        if off <= 1e-30 * total:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                if m[p, q] == 0.0:
                    continue
                theta = (m[q, q] - m[p, p]) / (2.0 * m[p, q])
                t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / np.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):  # m <- m J, with J's (p, p), (p, q), (q, p), (q, q)
                    mkp = m[k, p]
                    mkq = m[k, q]
                    m[k, p] = c * mkp - s * mkq
                    m[k, q] = s * mkp + c * mkq
                for k in range(n):  # m <- J^T m
                    mpk = m[p, k]
                    mqk = m[q, k]
                    m[p, k] = c * mpk - s * mqk
                    m[q, k] = s * mpk + c * mqk
                for k in range(n):
                    vkp = vectors[k, p]
                    vkq = vectors[k, q]
                    vectors[k, p] = c * vkp - s * vkq
                    vectors[k, q] = s * vkp + c * vkq
    values = np.empty(n)
    for k in range(n):
        values[k] = m[k, k]
    return values, vectors


@numba.njit(cache=True, nogil=True)
def _observed_solve(hessian, gradient, scale, dims, degenerate_ratio):
    """
    Solve the first dims rows of H step = -g in the observed directions (refine_passes).

    H and g are scaled by scale (theta in metres); eigen-directions with an eigenvalue below
    degenerate_ratio of the largest are dropped. Returns (step (3,), dropped any,
    H^-1 over the observed directions (3, 3), zero elsewhere, and the projection onto the
    dropped directions along the observed ones (3, 3): P @ d is the part of an offset d that
    the scan cannot observe).
    """
    scaled = np.empty((dims, dims))
    for p in range(dims):
        for q in range(dims):
            scaled[p, q] = hessian[p, q] / (scale[p] * scale[q])
    values, vectors = symmetric_eigen(scaled)
    largest = max(values.max(), 0.0)
    step = np.zeros(3)
    inverse = np.zeros((3, 3))
    unobserved = np.zeros((3, 3))
    if largest <= 0.0:
        for p in range(dims):
            unobserved[p, p] = 1.0
        return step, True, inverse, unobserved
    dropped = False
    for k in range(dims):
        if values[k] <= degenerate_ratio * largest:
            dropped = True
            # in the scaled coordinates the projection is v v^T; unscaled, S^-1 v v^T S
            for p in range(dims):
                for q in range(dims):
                    unobserved[p, q] += vectors[p, k] * vectors[q, k] * scale[q] / scale[p]
            continue
        along = 0.0
        for p in range(dims):
            along += vectors[p, k] * gradient[p] / scale[p]
        for p in range(dims):
            step[p] -= vectors[p, k] * along / values[k] / scale[p]
            for q in range(dims):
                inverse[p, q] += (vectors[p, k] * vectors[q, k] / values[k]
                                  / (scale[p] * scale[q]))
    return step, dropped, inverse, unobserved


@numba.njit(cache=True, nogil=True)
def refine_passes(hits, slots, moments, origin_x, origin_y, size, nx, ny, start, low, high,
                  scale, max_gate, min_gate, heading, associations, min_points,
                  min_neighbours, line_ratio, gate_deviations, degenerate_ratio, slack,
                  converged):
    """
    Run the refinement's pairing and Gauss-Newton passes (core/refine.py, Censi 2008).

    Each pass pairs every point with the line of the reference points around it at the
    current pose (local_lines), sets the residual gate to gate_deviations robust deviations
    (1.4826 * the median of |r| within the last gate, never below min_gate nor above the
    last gate), and takes one Gauss-Newton step on the gated point-to-line residuals,
    unobserved directions dropped; the offset may roam slack boxes wide. heading False
    holds start's heading (x and y alone).

    :returns: (ok: enough points were paired on every pass, free: the last pass's offset
        from start before the box (3,), covariance: the residual variance times H^-1 over
        the observed directions (3, 3), used: points in the last system, degenerate: some
        direction was dropped in the last solve, unobserved: the projection onto the
        directions the last solve dropped (3, 3; _observed_solve)).
    """
    dims = 3 if heading else 2
    offset = np.zeros(3)
    free = np.zeros(3)
    pose = np.empty(3)
    queries = np.empty_like(hits)
    gate = max_gate
    inverse = np.zeros((3, 3))
    unobserved = np.zeros((3, 3))
    total = 0.0
    used = 0
    dropped = False
    for _ in range(associations):
        for d in range(3):
            pose[d] = start[d] + offset[d]
        c = np.cos(pose[2])
        s = np.sin(pose[2])
        for i in range(hits.shape[0]):
            queries[i, 0] = pose[0] + c * hits[i, 0] - s * hits[i, 1]
            queries[i, 1] = pose[1] + s * hits[i, 0] + c * hits[i, 1]
        centres, normals, found = local_lines(slots, moments, origin_x, origin_y, size, nx, ny,
                                              queries, min_neighbours, line_ratio)
        residuals = point_to_line_system(hits, pose[0], pose[1], pose[2], centres, normals,
                                         found)[0]
        inside = np.abs(residuals[found])
        inside = inside[inside <= gate]
        if inside.shape[0] >= min_points:
            deviation = 1.4826 * np.median(inside)
            gate = min(max(gate_deviations * deviation, min_gate), gate)
        use = found & (np.abs(residuals) <= gate)
        _, hessian, gradient, total, used = point_to_line_system(
            hits, pose[0], pose[1], pose[2], centres, normals, use)
        if used < min_points:
            return False, free, np.zeros((3, 3)), used, True, unobserved
        step, dropped, inverse, unobserved = _observed_solve(hessian, gradient, scale, dims,
                                                             degenerate_ratio)
        largest = 0.0
        for d in range(3):
            free[d] = offset[d] + step[d]
            moved = min(max(free[d], slack * low[d]), slack * high[d])
            largest = max(largest, abs((moved - offset[d]) * scale[d]))
            offset[d] = moved
        if largest < converged:
            break
    # the last pass's system: its residual variance times its inverse
    return True, free, inverse * (total / (used - dims)), used, dropped, unobserved


@numba.njit(cache=True, nogil=True)
def world_rays(poses, scan_origins, local_ends, starts, hit_counts):
    """
    Move every scan's ray origin and ends into the world at its pose (the grid's rays).

    Scan k's ends are local_ends[starts[k]:starts[k + 1]] in its base frame, its first
    hit_counts[k] of them hits (the rest free ends); scan_origins[k] is its laser's position
    in that frame.

    :returns: (origins (n, 2), ends (m, 2), is_hit (m,) bool) in the world frame.
    """
    n = poses.shape[0]
    origins = np.empty((n, 2))
    ends = np.empty_like(local_ends)
    is_hit = np.zeros(local_ends.shape[0], dtype=np.bool_)
    for k in range(n):
        x = poses[k, 0]
        y = poses[k, 1]
        c = np.cos(poses[k, 2])
        s = np.sin(poses[k, 2])
        origins[k, 0], origins[k, 1] = _to_world(x, y, c, s, scan_origins[k, 0],
                                                 scan_origins[k, 1])
        for i in range(starts[k], starts[k + 1]):
            ends[i, 0], ends[i, 1] = _to_world(x, y, c, s, local_ends[i, 0], local_ends[i, 1])
        for i in range(starts[k], starts[k] + hit_counts[k]):
            is_hit[i] = True
    return origins, ends, is_hit


@numba.njit(cache=True, nogil=True)
def world_extent(poses, scan_origins, local_ends, starts):
    """
    Return the lower and upper world corner (x, y) of the rays world_rays would give.

    The same arithmetic as world_rays (_to_world), without holding the rays.
    """
    low = np.full(2, np.inf)
    high = np.full(2, -np.inf)
    for k in range(poses.shape[0]):
        x = poses[k, 0]
        y = poses[k, 1]
        c = np.cos(poses[k, 2])
        s = np.sin(poses[k, 2])
        wx, wy = _to_world(x, y, c, s, scan_origins[k, 0], scan_origins[k, 1])
        _take_in(low, high, wx, wy)
        for i in range(starts[k], starts[k + 1]):
            wx, wy = _to_world(x, y, c, s, local_ends[i, 0], local_ends[i, 1])
            _take_in(low, high, wx, wy)
    return low, high


@numba.njit(cache=True, nogil=True, inline='always')
def _to_world(x, y, c, s, px, py):
    """Return the point (px, py) of a frame at (x, y), heading cos c and sin s, in the world."""
    return x + c * px - s * py, y + s * px + c * py


@numba.njit(cache=True, nogil=True, inline='always')
def _take_in(low, high, x, y):
    """Widen the corners low and high (x, y) to take in the point (x, y)."""
    low[0] = min(low[0], x)
    low[1] = min(low[1], y)
    high[0] = max(high[0], x)
    high[1] = max(high[1], y)


@numba.njit(cache=True, nogil=True)
def rotated_cells(hits, angles, resolution):
    """
    Return the cell offsets (rows, cols), each (angles, points), of a scan at each angle.

    The scan's points rotated by each angle, divided by the resolution and rounded half up
    (Karto's math::Round), as the correlation's offset_rows and offset_cols.
    """
    n_angles = angles.shape[0]
    n = hits.shape[0]
    rows = np.empty((n_angles, n), dtype=np.int64)
    cols = np.empty((n_angles, n), dtype=np.int64)
    for a in range(n_angles):
        c = np.cos(angles[a])
        s = np.sin(angles[a])
        for i in range(n):
            x = c * hits[i, 0] - s * hits[i, 1]
            y = s * hits[i, 0] + c * hits[i, 1]
            rows[a, i] = int(np.floor(y / resolution + 0.5))
            cols[a, i] = int(np.floor(x / resolution + 0.5))
    return rows, cols


@numba.njit(cache=True, nogil=True)
def window_response(sums, n_points, dxy, dth, penalize, distance_variance, angle_variance,
                    minimum_distance_penalty, minimum_angle_penalty):
    """
    Return the response of every window pose: its sum over the points' best sum.

    Karto's response is sum / (points * OCCUPIED); with penalize, times its motion penalty
    max(min, 1 - 0.2 d^2 / variance) for the distance and for the angle from the search
    centre (dxy[x], dxy[y], dth[a] are the pose's offsets).
    """
    n_angles, ny, nx = sums.shape
    out = np.empty((n_angles, ny, nx))
    norm = n_points * float(OCCUPIED)
    for a in range(n_angles):
        angle = 1.0
        if penalize:
            angle = max(1.0 - 0.2 * dth[a] * dth[a] / angle_variance, minimum_angle_penalty)
        for y in range(ny):
            for x in range(nx):
                value = sums[a, y, x] / norm
                if penalize:
                    distance = 1.0 - 0.2 * (dxy[x] * dxy[x] + dxy[y] * dxy[y]) / distance_variance
                    value = value * (max(distance, minimum_distance_penalty) * angle)
                out[a, y, x] = value
    return out


@numba.njit(cache=True, nogil=True)
def mean_of_best(response, xs, ys, angles, tolerance):
    """
    Return (x, y, heading, best): the mean pose of the window's best responses (Karto).

    Every pose within tolerance of the best response counts; the heading is their mean on
    the circle (atan2 of the mean sine and cosine). The pose of response[a, y, x] is
    (xs[x], ys[y], angles[a]).
    """
    n_angles, ny, nx = response.shape
    best = response[0, 0, 0]
    for a in range(n_angles):
        for y in range(ny):
            for x in range(nx):
                best = max(best, response[a, y, x])
    count = 0
    sum_x = sum_y = sum_sin = sum_cos = 0.0
    for a in range(n_angles):
        sin_a = np.sin(angles[a])
        cos_a = np.cos(angles[a])
        for y in range(ny):
            for x in range(nx):
                if abs(response[a, y, x] - best) < tolerance:
                    count += 1
                    sum_x += xs[x]
                    sum_y += ys[y]
                    sum_sin += sin_a
                    sum_cos += cos_a
    return (sum_x / count, sum_y / count, np.arctan2(sum_sin / count, sum_cos / count), best)


@numba.njit(cache=True, nogil=True)
def surface_moments(response, best, band, offset_x, offset_y, dxy):
    """
    Return Karto's positional covariance sums over the coarse response surface.

    The surface at (y, x) is the best response over the angles there (Karto's search-space
    probabilities); positions within band of the best weigh by it. With ox = dxy[x] -
    offset_x and oy = dxy[y] - offset_y: (sum w, sum w ox^2, sum w oy^2, sum w ox oy).
    """
    n_angles, ny, nx = response.shape
    norm = sxx = syy = sxy = 0.0
    for y in range(ny):
        oy = dxy[y] - offset_y
        for x in range(nx):
            value = response[0, y, x]
            for a in range(1, n_angles):
                value = max(value, response[a, y, x])
            if value >= best - band:
                ox = dxy[x] - offset_x
                norm += value
                sxx += value * ox * ox
                syy += value * oy * oy
                sxy += value * ox * oy
    return norm, sxx, syy, sxy


@numba.njit(cache=True, nogil=True)
def scan_points(ranges, cosines, sines, low, range_max, use_range, mount_x, mount_y):
    """
    Classify a scan's beams and return their points in the base frame (scan.scan_to_points).

    A beam is NaN, infinite, non-positive, shorter than low, or at or beyond range_max
    (invalid, counted by reason in that order; a finite positive beam may count as both
    short and beyond), or valid. A valid beam's point is mount + min(range, use_range) times
    its direction (cosines, sines): a hit within use_range, a free end beyond it.

    :returns: (counts (5,): nan, inf, non-positive, short, at or beyond range_max;
        hits (k, 2); free ends (m, 2)), both in beam order.
    """
    n = ranges.shape[0]
    counts = np.zeros(5, dtype=np.int64)
    kind = np.zeros(n, dtype=np.int8)  # 0 invalid, 1 hit, 2 free end
    n_hits = n_free = 0
    for i in range(n):
        r = ranges[i]
        if np.isnan(r):
            counts[0] += 1
            continue
        if np.isinf(r):
            counts[1] += 1
            continue
        if r <= 0.0:
            counts[2] += 1
            continue
        bad = False
        if r < low:
            counts[3] += 1
            bad = True
        if r >= range_max:
            counts[4] += 1
            bad = True
        if bad:
            continue
        if r > use_range:
            kind[i] = 2
            n_free += 1
        else:
            kind[i] = 1
            n_hits += 1
    hits = np.empty((n_hits, 2))
    free = np.empty((n_free, 2))
    h = f = 0
    for i in range(n):
        if kind[i] == 0:
            continue
        reach = min(ranges[i], use_range)
        x = mount_x + reach * cosines[i]
        y = mount_y + reach * sines[i]
        if kind[i] == 1:
            hits[h, 0] = x
            hits[h, 1] = y
            h += 1
        else:
            free[f, 0] = x
            free[f, 1] = y
            f += 1
    return counts, hits, free
