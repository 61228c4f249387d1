"""The column grid that the radius search (``gridsearch``) and the k nearest neighbours (``gridknn``) search on.

Airborne LiDAR is close to a 2.5-D surface, so points are bucketed into square x-y **columns** of side ``cell``
from the corner (x0, y0), ``nx`` columns along x and ``ny`` along y, column ``ix * ny + iy``, and stored column
by column, by z inside each column. Here: which column a point falls in (``column_of``, in float64 so that every
caller puts a point in the same column), the columns' first positions (``column_starts``), the z keys that order
like the floats, and the z-window of one column that a squared search bound allows (``window``).

The two searches store a column's points of equal z in different orders (``build``: by input position;
``gridknn``: as its sort leaves them), which decides which of several tied neighbours is kept; each keeps its own.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from fgcloud.spatial._llvm import bits_f32, f32_bits


def grid_shape(x0: float, y0: float, x1: float, y1: float, cell: float) -> tuple[int, int]:
    """(nx, ny): the columns of side ``cell`` that cover [x0, x1] x [y0, y1]."""
    return int(math.floor((x1 - x0) / cell)) + 1, int(math.floor((y1 - y0) / cell)) + 1


@njit(inline="always", cache=True)
def column_of(fx, fy, cell, x0, y0, nx, ny):  # pragma: no cover - compiled
    """(ix, iy): the column of the float64 point (fx, fy); the last row and column hold the upper edge."""
    return min(int(math.floor((fx - x0) / cell)), nx - 1), min(int(math.floor((fy - y0) / cell)), ny - 1)


@njit(parallel=True, cache=True)
def column_keys(pts, cell, x0, y0, nx, ny):  # pragma: no cover - compiled
    """(m,) int64: the column ``ix * ny + iy`` of each row of the (m, >= 2) float32 array ``pts``."""
    m = pts.shape[0]
    col = np.empty(m, np.int64)
    for i in prange(m):
        ix, iy = column_of(np.float64(pts[i, 0]), np.float64(pts[i, 1]), cell, x0, y0, nx, ny)
        col[i] = ix * ny + iy
    return col


@njit(cache=True)
def column_starts(col, n_columns):  # pragma: no cover - compiled
    """(n_columns + 1,) int64: the first storage position of each column (the last entry is the point count)."""
    start = np.zeros(n_columns + 1, np.int64)
    for i in range(col.shape[0]):
        start[col[i] + 1] += 1
    for c in range(n_columns):
        start[c + 1] += start[c]
    return start


@njit(cache=True)
def zkey(z):  # pragma: no cover - compiled
    """An order-preserving uint32 image of a float32 (negative values reversed below positive, -0 below +0)."""
    b = f32_bits(z)
    return ~b if b >> np.uint32(31) else b | np.uint32(0x80000000)


@njit(cache=True)
def zkey_inverse(key):  # pragma: no cover - compiled
    b = np.uint32(key)
    return bits_f32(b ^ np.uint32(0x80000000) if b >> np.uint32(31) else ~b)


@njit(parallel=True, cache=True)
def build(pts, cell, x0, y0, nx, ny):  # pragma: no cover - compiled
    """(order, start, xs, ys, zs, zkey) of the (m, 3) float32 points ``pts`` on the grid: ``order`` (m,) int64
    the input row at each storage position (by column, then z, ties by input row), ``start`` the columns' first
    positions, xs / ys / zs (m,) float32 the stored coordinates and zkey (m,) uint32 their z keys."""
    m = pts.shape[0]
    col = column_keys(pts, cell, x0, y0, nx, ny)
    start = column_starts(col, nx * ny)
    order = np.empty(m, np.int64)
    fill = start[:-1].copy()
    for i in range(m):
        c = col[i]
        order[fill[c]] = i
        fill[c] += 1
    zs = np.empty(m, np.float32)
    for p in prange(m):
        zs[p] = pts[order[p], 2]
    # sort each column by z, stably (insertion sort: columns hold tens of points; merge sort for
    # the tall ones, walls or very dense scans)
    n_cols = nx * ny
    n_chunks = (n_cols + 1023) // 1024
    for ch in prange(n_chunks):
        for c in range(ch * 1024, min(n_cols, (ch + 1) * 1024)):
            a = start[c]
            if start[c + 1] - a > 64:
                o = np.argsort(zs[a : start[c + 1]], kind="mergesort")
                order[a : start[c + 1]] = order[a : start[c + 1]][o]
                zs[a : start[c + 1]] = zs[a : start[c + 1]][o]
                continue
            for p in range(a + 1, start[c + 1]):
                v = order[p]
                zv = zs[p]
                q = p - 1
                while q >= a and zs[q] > zv:
                    order[q + 1] = order[q]
                    zs[q + 1] = zs[q]
                    q -= 1
                order[q + 1] = v
                zs[q + 1] = zv
    xs = np.empty(m, np.float32)
    ys = np.empty(m, np.float32)
    keys = np.empty(m, np.uint32)
    for p in prange(m):
        v = order[p]
        xs[p] = pts[v, 0]
        ys[p] = pts[v, 1]
        keys[p] = zkey(zs[p])
    return order, start, xs, ys, zs, keys


@njit(cache=True)
def lower(zs, a, b, z):  # pragma: no cover - compiled
    """First position in zs[a:b] with zs >= z."""
    while a < b:
        h = (a + b) >> 1
        if zs[h] < z:
            a = h + 1
        else:
            b = h
    return a


@njit(cache=True)
def upper(zs, a, b, z):  # pragma: no cover - compiled
    """First position in zs[a:b] with zs > z."""
    while a < b:
        h = (a + b) >> 1
        if zs[h] <= z:
            a = h + 1
        else:
            b = h
    return a


@njit(cache=True)
def rect_gap2(q, lo, hi):  # pragma: no cover - compiled
    """The squared distance from q to the interval [lo, hi]."""
    if q < lo:
        return (lo - q) * (lo - q)
    if q > hi:
        return (q - hi) * (q - hi)
    return 0.0


@njit(cache=True)
def window(cx, cy, fx, fy, fz, bound, margin, cell, start, zs, x0, y0, nx, ny):  # pragma: no cover
    """(first, end, z limit) of the candidates of column (cx, cy) within ``bound`` (squared) of
    the query, or an empty range when the column is outside the grid or beyond the bound."""
    if cx < 0 or cy < 0 or cx >= nx or cy >= ny:
        return 0, 0, 0.0
    gx = rect_gap2(fx, x0 + cx * cell, x0 + (cx + 1) * cell)
    gy = rect_gap2(fy, y0 + cy * cell, y0 + (cy + 1) * cell)
    gap = max(math.sqrt(gx + gy) - margin, 0.0)
    if gap * gap > bound:
        return 0, 0, 0.0
    c = cx * ny + cy
    a = start[c]
    b = start[c + 1]
    half = math.sqrt(max(bound - gap * gap, 0.0)) + margin
    return lower(zs, a, b, fz - half), b, fz + half
