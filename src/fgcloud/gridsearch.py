"""Compiled radius queries on a column grid: the filter's statistics and IDS's density counts.

Airborne LiDAR is close to a 2.5-D surface, so points are bucketed into square **columns** of
side ``cell >= r`` in x-y and sorted by z inside each column. A query visits its own column and
the eight around it, skips a column whose x-y rectangle is farther than the current search bound,
and scans only the z-slice of the column that the bound allows (a binary search). The bound
starts at r and shrinks to the k-th nearest distance once k neighbours are held, so a query
touches a few dozen candidates instead of every point of a 3r x 3r x 3r block.

Exactness and tiling independence:

* The decision "j is a neighbour of i" is ``d2 <= r*r`` with ``d2 = (dx*dx + dy*dy) + dz*dz``
  in float32 on coordinates already shifted by the cloud's global origin, so it is
  bit-identical whichever tile evaluates it. The column pruning is done in float64 with a small
  safety margin; it can only skip candidates that certainly fail the float32 test.
* When more than k points lie within r, the k kept are the smallest by ``(d2, z)``: a fixed
  order on the values that enter the statistics, so the sums do not depend on which of several
  tied points the scan met first. Sums run over the kept neighbours in that order, in float64.

The kernels run in parallel over queries (numba ``prange``); the number of threads follows
``numba.set_num_threads``. Calls are serialised by a lock, because numba's fallback threading
layer (workqueue) must not be entered from two Python threads at once.
"""

from __future__ import annotations

import math
import threading

import numpy as np
from numba import njit, prange

_LOCK = threading.Lock()
#: columns a grid may have per point before the cell is widened (bounds memory on sparse tiles)
_MAX_COLUMNS_PER_POINT = 4
#: columns across one radius: a finer grid scans fewer candidates outside the search sphere
CELLS_PER_RADIUS = 1


@njit(cache=True)
def _build(pts, cell):  # pragma: no cover - compiled
    m = pts.shape[0]
    x0 = pts[0, 0]
    y0 = pts[0, 1]
    x1 = x0
    y1 = y0
    for i in range(m):
        x0 = min(x0, pts[i, 0])
        x1 = max(x1, pts[i, 0])
        y0 = min(y0, pts[i, 1])
        y1 = max(y1, pts[i, 1])
    x0 = np.float64(x0)
    y0 = np.float64(y0)
    nx = int(math.floor((np.float64(x1) - x0) / cell)) + 1
    ny = int(math.floor((np.float64(y1) - y0) / cell)) + 1
    col = np.empty(m, np.int64)
    counts = np.zeros(nx * ny + 1, np.int64)
    for i in range(m):
        ix = min(int(math.floor((np.float64(pts[i, 0]) - x0) / cell)), nx - 1)
        iy = min(int(math.floor((np.float64(pts[i, 1]) - y0) / cell)), ny - 1)
        c = ix * ny + iy
        col[i] = c
        counts[c + 1] += 1
    for c in range(nx * ny):
        counts[c + 1] += counts[c]
    start = counts.copy()
    order = np.empty(m, np.int64)
    fill = counts[:-1].copy()
    for i in range(m):
        c = col[i]
        order[fill[c]] = i
        fill[c] += 1
    # sort each column by z (insertion sort: columns hold tens of points)
    for c in range(nx * ny):
        a = start[c]
        b = start[c + 1]
        for p in range(a + 1, b):
            v = order[p]
            zv = pts[v, 2]
            q = p - 1
            while q >= a and pts[order[q], 2] > zv:
                order[q + 1] = order[q]
                q -= 1
            order[q + 1] = v
    xs = np.empty(m, np.float32)
    ys = np.empty(m, np.float32)
    zs = np.empty(m, np.float32)
    for p in range(m):
        v = order[p]
        xs[p] = pts[v, 0]
        ys[p] = pts[v, 1]
        zs[p] = pts[v, 2]
    return order, start, xs, ys, zs, x0, y0, nx, ny


@njit(cache=True)
def _lower(zs, a, b, z):  # pragma: no cover - compiled
    """First position in zs[a:b] with zs >= z."""
    while a < b:
        h = (a + b) >> 1
        if zs[h] < z:
            a = h + 1
        else:
            b = h
    return a


@njit(cache=True)
def _rect_gap2(q, lo, hi):  # pragma: no cover - compiled
    if q < lo:
        return (lo - q) * (lo - q)
    if q > hi:
        return (q - hi) * (q - hi)
    return 0.0


@njit(cache=True)
def _window(cx, cy, fx, fy, fz, bound, margin, cell, start, zs, x0, y0, nx, ny):  # pragma: no cover
    """(first, end, z limit) of the candidates of column (cx, cy) within ``bound`` (squared) of
    the query, or an empty range when the column is outside the grid or beyond the bound."""
    if cx < 0 or cy < 0 or cx >= nx or cy >= ny:
        return 0, 0, 0.0
    gx = _rect_gap2(fx, x0 + cx * cell, x0 + (cx + 1) * cell)
    gy = _rect_gap2(fy, y0 + cy * cell, y0 + (cy + 1) * cell)
    gap = max(math.sqrt(gx + gy) - margin, 0.0)
    if gap * gap > bound:
        return 0, 0, 0.0
    c = cx * ny + cy
    a = start[c]
    b = start[c + 1]
    half = math.sqrt(max(bound - gap * gap, 0.0)) + margin
    return _lower(zs, a, b, fz - half), b, fz + half


@njit(parallel=True, cache=True)
def _stats_kernel(pts, n, k, r, cell, offx, offy, order, start, xs, ys, zs, x0, y0, nx, ny):  # pragma: no cover
    count = np.zeros(n, np.int32)
    s1 = np.zeros(n, np.float64)
    s2 = np.zeros(n, np.float64)
    sz = np.zeros(n, np.float64)
    m = pts.shape[0]
    r2 = np.float32(r) * np.float32(r)
    margin = 1e-6 * (cell + 1.0)
    n_chunks = (m + 1023) // 1024
    for ch in prange(n_chunks):
        bd = np.empty(k, np.float32)
        bz = np.empty(k, np.float32)
        prev_kth = -1.0  # k-th neighbour distance of the previous query, -1 when it had fewer than k
        px = py = pz = 0.0
        for me in range(ch * 1024, min(m, (ch + 1) * 1024)):
            i = order[me]
            if i >= n:
                continue
            qx = xs[me]
            qy = ys[me]
            qz = zs[me]
            fx = np.float64(qx)
            fy = np.float64(qy)
            fz = np.float64(qz)
            ix = min(int(math.floor((fx - x0) / cell)), nx - 1)
            iy = min(int(math.floor((fy - y0) / cell)), ny - 1)
            cnt = 0
            bound = np.float64(r2)
            if prev_kth >= 0.0:
                # the previous query's k neighbours and the previous query itself (k + 1 points,
                # at most one of them this query) lie within prev_kth + |q - q'| of this query
                seed = prev_kth + math.sqrt((fx - px) ** 2 + (fy - py) ** 2 + (fz - pz) ** 2) + margin
                bound = min(bound, seed * seed)
            px = fx
            py = fy
            pz = fz
            for t in range(offx.shape[0]):
                p, b, hi = _window(ix + offx[t], iy + offy[t], fx, fy, fz, bound, margin, cell, start, zs, x0, y0, nx, ny)
                while p < b:
                    zp = zs[p]
                    if np.float64(zp) > hi:
                        break
                    if p != me:
                        ex = xs[p] - qx
                        ey = ys[p] - qy
                        ez = zp - qz
                        d2 = (ex * ex + ey * ey) + ez * ez
                        if d2 <= r2:
                            if cnt < k:
                                q = cnt
                                cnt += 1
                            elif d2 < bd[k - 1] or (d2 == bd[k - 1] and zp < bz[k - 1]):
                                q = k - 1
                            else:
                                q = -1
                            if q >= 0:
                                while q > 0 and (bd[q - 1] > d2 or (bd[q - 1] == d2 and bz[q - 1] > zp)):
                                    bd[q] = bd[q - 1]
                                    bz[q] = bz[q - 1]
                                    q -= 1
                                bd[q] = d2
                                bz[q] = zp
                                if cnt == k:
                                    bound = np.float64(bd[k - 1])
                    p += 1
            a1 = 0.0
            a2 = 0.0
            az = 0.0
            for q in range(cnt):
                d = np.float64(np.float32(math.sqrt(bd[q])))
                a1 += d
                a2 += d * d
                az += np.float64(bz[q])
            prev_kth = math.sqrt(np.float64(bd[k - 1])) if cnt == k else -1.0
            count[i] = cnt
            s1[i] = a1
            s2[i] = a2
            sz[i] = az
    return count, s1, s2, sz


@njit(parallel=True, cache=True)
def _count_kernel(pts, n, k, r, cell, offx, offy, order, start, xs, ys, zs, x0, y0, nx, ny):  # pragma: no cover
    count = np.zeros(n, np.int32)
    m = pts.shape[0]
    r2 = np.float32(r) * np.float32(r)
    margin = 1e-6 * (cell + 1.0)
    bound = np.float64(r2)
    n_chunks = (m + 1023) // 1024
    for ch in prange(n_chunks):
        for me in range(ch * 1024, min(m, (ch + 1) * 1024)):
            i = order[me]
            if i >= n:
                continue
            qx = xs[me]
            qy = ys[me]
            qz = zs[me]
            fx = np.float64(qx)
            fy = np.float64(qy)
            fz = np.float64(qz)
            ix = min(int(math.floor((fx - x0) / cell)), nx - 1)
            iy = min(int(math.floor((fy - y0) / cell)), ny - 1)
            cnt = 0
            for t in range(offx.shape[0]):
                if cnt >= k:
                    break
                p, b, hi = _window(ix + offx[t], iy + offy[t], fx, fy, fz, bound, margin, cell, start, zs, x0, y0, nx, ny)
                while p < b and np.float64(zs[p]) <= hi and cnt < k:
                    if p != me:
                        ex = xs[p] - qx
                        ey = ys[p] - qy
                        ez = zs[p] - qz
                        if (ex * ex + ey * ey) + ez * ez <= r2:
                            cnt += 1
                    p += 1
            count[i] = cnt
    return count


def _offsets(steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Column offsets of a (2s+1)^2 window, nearest first (so the search bound shrinks early)."""
    o = np.arange(-steps, steps + 1)
    ox, oy = (a.ravel() for a in np.meshgrid(o, o, indexing="ij"))
    gap = np.maximum(np.abs(ox) - 1, 0) ** 2 + np.maximum(np.abs(oy) - 1, 0) ** 2
    rank = np.lexsort((oy, ox, np.abs(ox) + np.abs(oy), gap))
    return np.ascontiguousarray(ox[rank], np.int64), np.ascontiguousarray(oy[rank], np.int64)


def _grid(data: np.ndarray, radius: float, steps: int = CELLS_PER_RADIUS):
    """(cell, offsets x, offsets y, grid arrays...) for a search of ``radius`` over ``data``."""
    m = len(data)
    lo, hi = data[:, :2].min(axis=0).astype(np.float64), data[:, :2].max(axis=0).astype(np.float64)
    area = float(np.prod(hi - lo + radius))
    cell = float(radius) / steps
    wide = math.sqrt(area / (_MAX_COLUMNS_PER_POINT * m))
    if wide > cell:  # sparse tile: fewer, wider columns (any cell >= r / steps keeps the window exact)
        steps = max(1, math.floor(float(radius) / wide))
        cell = max(wide, float(radius) / steps)
    offx, offy = _offsets(steps)
    return (cell, offx, offy, *_build(data, cell))


def radius_stats(data: np.ndarray, n: int, k: int, radius: float) -> tuple[np.ndarray, ...]:
    """Statistics of the up to ``k`` nearest neighbours within ``radius`` of ``data[:n]``.

    data : (m, 3) float32, searched points; the queries are its first ``n`` rows, and each
        query's own row is excluded (an exact duplicate at distance 0 is a neighbour).

    Returns ``(count int32, sum of distances, sum of squared distances, sum of neighbour z)``,
    each of shape (n,), the sums in float64 (distances are float32 square roots of float32 d2).
    """
    data = np.ascontiguousarray(data, dtype=np.float32)
    if n == 0 or len(data) == 0:
        z = np.zeros(n, np.float64)
        return np.zeros(n, np.int32), z, z.copy(), z.copy()
    grid = _grid(data, radius)
    with _LOCK:
        return _stats_kernel(data, n, int(k), float(radius), *grid)


def radius_count(data: np.ndarray, k: int, radius: float, n: int | None = None) -> np.ndarray:
    """Neighbours within ``radius`` of ``data[:n]`` among ``data``, itself excluded, capped at ``k``.

    A query stops as soon as it has found ``k``. (n,) int32.
    """
    data = np.ascontiguousarray(data, dtype=np.float32)
    n = len(data) if n is None else n
    if n == 0 or len(data) == 0:
        return np.zeros(n, np.int32)
    grid = _grid(data, radius)
    with _LOCK:
        return _count_kernel(data, n, int(k), float(radius), *grid)
