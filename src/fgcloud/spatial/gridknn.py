"""Compiled k nearest neighbours of a point set among itself, on the column grid of ``gridsearch``.

The network's sampling chain needs, at every level, each point's k nearest points of the same
level (unbounded: no radius). A k-d tree (pykdtree) answers that in ~1.1 us a point here (2 threads);
this kernel in 0.4-0.5 us by using what ALS data is, a 2.5-D surface: the points are
bucketed into square x-y columns sized for ``POINTS_PER_COLUMN`` points each and sorted by z in
each column (the column grid of ``grid``). A query scans rings of columns around its own, outwards; in
each column only the z-slice that the current k-th distance allows (a binary search); it stops
when the k-th distance is no farther than the nearest column not yet scanned. Queries run in the
grid's order, and each starts from a bound given by the previous one's k-th distance. Where the
points see columns far fuller than planned (a dense patch in a large, mostly empty box), the grid is re-cut
once for the patch, and where that grid would be too large the k-d tree answers instead (on the distinct points
where exact duplicates are what crowds the columns: ``knn.knn``).

For k <= 16 the k best are held in the vector buffer of ``_llvm.scan_insert`` keyed by
(squared float32 distance, position in the grid's order); larger k take a scalar insertion keyed
by (distance, index). The result is a k-d tree's up to ties: of several points at the same
distance, a fixed one is kept (a k-d tree keeps an arbitrary one). Distances are float32, as
pykdtree's, and equal to them (tests/spatial/test_gridknn.py).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fgcloud._threads import split
from fgcloud.spatial._llvm import LANES, bits_f32, scan_insert
from fgcloud.spatial.grid import column_keys, column_of, column_starts, grid_shape, lower, rect_gap2, upper, window

#: points per column the grid is sized for, over the bounding box. Level-0 k = 16 of 5x10^5 points, median of 3
#: (s): BCTS 0.43 / 0.31 / 0.26 / 0.32 at 8 / 16 / 32 / 64, pykdtree 0.54; IGN 2.9x10^5 points 0.11 at 8-32, 0.13
#: at 64, pykdtree 0.33; Hawaii forest 0.29 / 0.23 / 0.24 / 0.27, pykdtree 0.68 (benchmarks/knn.py)
POINTS_PER_COLUMN = 32
#: below this many points the k-d tree is used (building a grid costs more than it saves)
MIN_POINTS = 2048
#: a grid whose points see columns this many times fuller than planned is re-cut once, then left to the k-d tree
CROWDED = 8
#: columns a grid may have per point (memory of the column starts)
MAX_COLUMNS_PER_POINT = 4
#: coordinate extents from which float32 differences may overflow: the k-d tree
MAX_EXTENT = 1e18


def knn_self(pts: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """k nearest neighbours of every row of ``pts`` (n, 3) among ``pts`` (self included, first unless
    duplicated). Returns (distance (n, k) float32, index (n, k) int64), rows sorted by (distance, index).

    With fewer than k points, missing columns repeat the farthest found neighbour (as ``knn.knn``).
    """
    from fgcloud.spatial.knn import knn

    pts = np.ascontiguousarray(pts, dtype=np.float32)
    n = len(pts)
    if n < max(MIN_POINTS, 4 * k) or not np.isfinite(pts).all():
        return knn(pts, pts, k)
    lo, hi = pts.min(axis=0).astype(np.float64), pts.max(axis=0).astype(np.float64)
    if (hi - lo).max() > MAX_EXTENT:  # differences would overflow float32
        return knn(pts, pts, k)
    x0, y0 = float(lo[0]), float(lo[1])
    wx, wy = float(hi[0]) - x0, float(hi[1]) - y0
    cell = math.sqrt(max(wx * wy, 1e-12) * POINTS_PER_COLUMN / n)
    # the area of the bounding box overstates the covered one; a line of points (wx or wy ~ 0) still
    # gets columns of ~POINTS_PER_COLUMN points along it
    cell = max(cell, max(wx, wy) * POINTS_PER_COLUMN / n, 1e-6)
    for attempt in range(2):
        nx, ny = grid_shape(x0, y0, float(hi[0]), float(hi[1]), cell)
        if nx * ny > MAX_COLUMNS_PER_POINT * n:
            return knn(pts, pts, k)
        order, start = _columns(pts, cell, x0, y0, nx, ny)
        # the column size a point sees, on average: ~POINTS_PER_COLUMN where the points cover the box; a dense
        # patch in a large, mostly empty box (a roof in sparse ground) lands in a few columns, where a query would
        # scan thousands of candidates (and flat ones the z-slice cannot prune): cells sized for the patch, or
        # the k-d tree when that grid would be too large
        seen = float((np.diff(start).astype(np.float64) ** 2).sum()) / n
        if seen <= CROWDED * POINTS_PER_COLUMN:
            break
        if attempt == 1:
            return knn(pts, pts, k)  # exact duplicates go to its tree of the distinct points
        cell *= math.sqrt(POINTS_PER_COLUMN / seen)
    xs, ys, zs = (np.ascontiguousarray(pts[order, j]) for j in range(3))
    dist = np.empty((n, k), np.float32)
    idx = np.empty((n, k), np.int64)
    kernel = _knn_kernel_vec if k <= LANES else _knn_kernel
    split(kernel, n, k, cell, order, start, xs, ys, zs, x0, y0, nx, ny, dist, idx)
    return dist, idx


def _columns(pts: np.ndarray, cell: float, x0: float, y0: float, nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """The grid's order (points by column, then z) and each column's first position ((nx * ny + 1,))."""
    col = column_keys(pts, cell, x0, y0, nx, ny)
    bits = pts[:, 2].view(np.uint32)
    zkey = np.where(bits >> np.uint32(31), ~bits, bits | np.uint32(0x80000000))  # orders as z does (grid.zkey)
    # ties of (column, z) in the order this sort leaves them: that order decides which of several tied
    # neighbours the vector kernel keeps, so it stays as it was
    order = np.argsort((col.astype(np.uint64) << np.uint64(32)) | zkey.astype(np.uint64))
    return order, column_starts(col, nx * ny)


@njit(inline="always", cache=True)
def _query_setup(p, order, xs, ys, zs, cell, x0, y0, nx, ny, prev_kth, px, py, pz, margin):  # pragma: no cover
    """The query at grid position p: its index, float32 and float64 coordinates, column, and first bound.

    The previous query's k neighbours lie within prev_kth + |q - prev| of this one: a first bound (widened for
    float32 rounding), so the scan skips far candidates from the start (inf when there is none).
    """
    qx, qy, qz = xs[p], ys[p], zs[p]
    fx, fy, fz = np.float64(qx), np.float64(qy), np.float64(qz)
    cx, cy = column_of(fx, fy, cell, x0, y0, nx, ny)
    start_bound = np.inf
    if prev_kth >= 0.0:
        reach = (prev_kth + math.sqrt((fx - px) ** 2 + (fy - py) ** 2 + (fz - pz) ** 2)) * (1.0 + 1e-5) + margin
        start_bound = reach * reach
    return order[p], qx, qy, qz, fx, fy, fz, cx, cy, start_bound


@njit(nogil=True, cache=True)
def _knn_kernel(lo, hi, k, cell, order, start, xs, ys, zs, x0, y0, nx, ny, dist, idx):  # pragma: no cover - compiled
    """Queries at grid positions lo..hi (rows of ``dist`` / ``idx`` by point index): the scalar insertion."""
    margin = 1e-6 * (cell + 1.0)
    bd = np.empty(k, np.float32)
    bi = np.empty(k, np.int64)
    prev_kth = -1.0  # k-th neighbour distance of the previous query
    px = py = pz = 0.0
    for p in range(lo, hi):  # queries in column order: neighbours share columns
        me, qx, qy, qz, fx, fy, fz, cx, cy, start_bound = _query_setup(p, order, xs, ys, zs, cell, x0, y0, nx, ny,
                                                                       prev_kth, px, py, pz, margin)
        for _attempt in range(2):
            held = 0
            ring = 0
            while True:
                bound = start_bound if held < k else np.float64(bd[k - 1])
                for ix in range(cx - ring, cx + ring + 1):
                    step = 1 if ix == cx - ring or ix == cx + ring else 2 * ring
                    for iy in range(cy - ring, cy + ring + 1, max(step, 1)):
                        a, b, zmax = window(ix, iy, fx, fy, fz, bound, margin, cell, start, zs, x0, y0, nx, ny)
                        for q in range(a, b):
                            if zs[q] > zmax:
                                break
                            dx = xs[q] - qx
                            dy = ys[q] - qy
                            dz = zs[q] - qz
                            d2 = (dx * dx + dy * dy) + dz * dz
                            j = order[q]
                            if held < k:
                                if d2 > start_bound:
                                    continue
                            elif d2 > bd[k - 1] or (d2 == bd[k - 1] and j > bi[k - 1]):
                                continue
                            t = held if held < k else k - 1
                            while t > 0 and (bd[t - 1] > d2 or (bd[t - 1] == d2 and bi[t - 1] > j)):
                                bd[t] = bd[t - 1]
                                bi[t] = bi[t - 1]
                                t -= 1
                            bd[t] = d2
                            bi[t] = j
                            if held < k:
                                held += 1
                        if held == k:
                            bound = np.float64(bd[k - 1])
                # every point not scanned lies outside the square of columns cx +- ring, cy +- ring
                if cx - ring <= 0 and cy - ring <= 0 and cx + ring >= nx - 1 and cy + ring >= ny - 1:
                    break
                if held == k:
                    gap = min(fx - (x0 + (cx - ring) * cell), x0 + (cx + ring + 1) * cell - fx,
                              fy - (y0 + (cy - ring) * cell), y0 + (cy + ring + 1) * cell - fy) - margin
                    if gap > 0 and gap * gap > np.float64(bd[k - 1]):
                        break
                ring += 1
            if held == k or start_bound == np.inf:
                break
            start_bound = np.inf  # the first bound was too tight (rounding): scan again without it
        for t in range(held, k):  # fewer than k points in all
            bd[t] = bd[held - 1]
            bi[t] = bi[held - 1]
        prev_kth = math.sqrt(np.float64(bd[k - 1])) if held == k else -1.0
        px, py, pz = fx, fy, fz
        for t in range(k):
            dist[me, t] = math.sqrt(bd[t])
            idx[me, t] = bi[t]


@njit(nogil=True, cache=True)
def _knn_kernel_vec(lo, hi, k, cell, order, start, xs, ys, zs, x0, y0, nx, ny, dist, idx):  # pragma: no cover
    """``_knn_kernel`` for k <= LANES with the vector buffer of ``_llvm.scan_insert``: keys
    ``bits(d2) << 32 | storage position``, so ties go to the lower position in the grid's order."""
    margin = 1e-6 * (cell + 1.0)
    pos = np.arange(len(order)).astype(np.uint32)
    empty = np.uint64(0xFFFFFFFFFFFFFFFF)
    keys = np.empty(LANES, np.uint64)
    prev_kth = -1.0
    px = py = pz = 0.0
    for p in range(lo, hi):
        me, qx, qy, qz, fx, fy, fz, cx, cy, start_bound = _query_setup(p, order, xs, ys, zs, cell, x0, y0, nx, ny,
                                                                       prev_kth, px, py, pz, margin)
        for _attempt in range(2):
            keys[:] = empty
            bound = start_bound
            ring = 0
            while True:
                for ix in range(cx - ring, cx + ring + 1):
                    if ix < 0 or ix >= nx:
                        continue
                    gx = rect_gap2(fx, x0 + ix * cell, x0 + (ix + 1) * cell)
                    step = 1 if ix == cx - ring or ix == cx + ring else 2 * ring
                    for iy in range(cy - ring, cy + ring + 1, max(step, 1)):
                        if iy < 0 or iy >= ny:
                            continue
                        g2 = gx + rect_gap2(fy, y0 + iy * cell, y0 + (iy + 1) * cell)
                        gap = max(math.sqrt(g2) - margin, 0.0)
                        if gap * gap > bound:
                            continue
                        c = ix * ny + iy
                        a = start[c]
                        b = start[c + 1]
                        if a == b:
                            continue
                        if bound < np.inf:
                            half = math.sqrt(max(bound - gap * gap, 0.0)) + margin
                            e = upper(zs, a, b, fz + half)
                            a = lower(zs, a, e, fz - half)
                            b = e
                        scan_insert(keys, xs, ys, zs, pos, a, b, -1, qx, qy, qz)
                        if keys[k - 1] != empty:
                            bound = min(bound, np.float64(bits_f32(np.uint32(keys[k - 1] >> np.uint64(32)))))
                if cx - ring <= 0 and cy - ring <= 0 and cx + ring >= nx - 1 and cy + ring >= ny - 1:
                    break
                if keys[k - 1] != empty:
                    gap = min(fx - (x0 + (cx - ring) * cell), x0 + (cx + ring + 1) * cell - fx,
                              fy - (y0 + (cy - ring) * cell), y0 + (cy + ring + 1) * cell - fy) - margin
                    if gap > 0 and gap * gap > bound:
                        break
                ring += 1
            if keys[k - 1] != empty or start_bound == np.inf:
                break
            start_bound = np.inf  # the first bound was too tight (rounding): scan again without it
        held = k
        while keys[held - 1] == empty:
            held -= 1
        for t in range(k):
            key = keys[min(t, held - 1)]
            dist[me, t] = math.sqrt(bits_f32(np.uint32(key >> np.uint64(32))))
            idx[me, t] = order[np.int64(key & np.uint64(0xFFFFFFFF))]
        prev_kth = np.float64(dist[me, k - 1]) if held == k else -1.0
        px, py, pz = fx, fy, fz
