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

For k <= 16 (the filter's default is 16) the k nearest are kept in a sorted vector of 16 keys
``bits(d2) << 32 | zkey`` updated branch-free per candidate (``fgcloud.spatial._llvm.scan_insert``);
the generic kernel with a scalar insertion handles larger k and gives the same results. A query
of the vector kernel visits the three rows of columns around it; in each row the z-windows of
adjacent columns that touch in memory are scanned as one range.

The kernels run in parallel over queries (numba ``prange``); the number of threads follows
``numba.set_num_threads``. Calls are serialised by a lock, because numba's fallback threading
layer (workqueue) must not be entered from two Python threads at once.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
from numba import njit, prange

from fgcloud.signals import checkpoint, native
from fgcloud.spatial._llvm import LANES, bits_f32, f32_bits, scan_insert
from fgcloud.spatial.distinct import distinct_rows
from fgcloud.spatial.grid import build, column_of, grid_shape, lower, window, zkey_inverse

_LOCK = threading.Lock()
#: columns a grid may have per point before the cell is widened (bounds memory on sparse tiles)
_MAX_COLUMNS_PER_POINT = 4
#: columns across one radius: a finer grid scans fewer candidates outside the search sphere
CELLS_PER_RADIUS = 1


@njit(parallel=True, cache=True)
def _ranges(pts):  # pragma: no cover - compiled
    """(d, 2) float64: the minimum and maximum of each column of the (m, d) array pts (m >= 1)."""
    m, d = pts.shape
    n_chunks = (m + 65535) // 65536
    part = np.empty((n_chunks, d, 2), np.float64)
    for ch in prange(n_chunks):
        for j in range(d):
            part[ch, j, 0] = pts[ch * 65536, j]
            part[ch, j, 1] = pts[ch * 65536, j]
        for i in range(ch * 65536, min(m, (ch + 1) * 65536)):
            for j in range(d):
                part[ch, j, 0] = min(part[ch, j, 0], pts[i, j])
                part[ch, j, 1] = max(part[ch, j, 1], pts[i, j])
    out = np.empty((d, 2), np.float64)
    for j in range(d):
        out[j, 0] = part[:, j, 0].min()
        out[j, 1] = part[:, j, 1].max()
    return out


@njit(cache=True)
def _query(xs, ys, zs, me):  # pragma: no cover - compiled
    """The float32 coordinates of stored point ``me`` and their float64 copies (for the pruning)."""
    return xs[me], ys[me], zs[me], np.float64(xs[me]), np.float64(ys[me]), np.float64(zs[me])


@njit(cache=True)
def _beyond(ox, oy, cell, margin, bound):  # pragma: no cover - compiled
    """True when every column from offset (ox, oy) on (``_offsets`` sorts them by this gap) lies beyond
    ``bound`` (squared) of any query of the centre column: the rest of a fine grid's window can be skipped."""
    gx = max(abs(ox) - 1, 0)
    gy = max(abs(oy) - 1, 0)
    lower = math.sqrt(np.float64(gx * gx + gy * gy)) * cell * (1.0 - 1e-9) - 2.0 * margin
    return lower > 0.0 and lower * lower > bound


@njit(cache=True)
def _stats_setup(r, cell):  # pragma: no cover - compiled
    """r^2 in float32 and the pruning margin of a stats kernel."""
    return np.float32(r) * np.float32(r), 1e-6 * (cell + 1.0)


@njit(parallel=True, cache=True)
def _stats_kernel(lo, hi, count, s1, s2, sz, n, k, r, cell, offx, offy, order, start, xs, ys, zs, zkey, x0, y0,
                  nx, ny):  # pragma: no cover
    r2, margin = _stats_setup(r, cell)
    n_chunks = (hi - lo + 1023) // 1024
    for ch in prange(n_chunks):
        bd = np.empty(k, np.float32)
        bz = np.empty(k, np.float32)
        prev_kth = -1.0  # k-th neighbour distance of the previous query, -1 when it had fewer than k
        px = py = pz = 0.0
        for me in range(lo + ch * 1024, min(hi, lo + (ch + 1) * 1024)):
            i = order[me]
            if i >= n:
                continue
            qx, qy, qz, fx, fy, fz = _query(xs, ys, zs, me)
            ix, iy = column_of(fx, fy, cell, x0, y0, nx, ny)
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
                if _beyond(offx[t], offy[t], cell, margin, bound):
                    break
                p, b, zmax = window(ix + offx[t], iy + offy[t], fx, fy, fz, bound, margin, cell, start, zs, x0, y0, nx, ny)
                while p < b:
                    zp = zs[p]
                    if np.float64(zp) > zmax:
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


@njit(parallel=True, cache=True)
def _stats_kernel_counted(lo, hi, count, s1, s2, sz, n, k, r, cell, offx, offy, order, start, xs, ys, zs, zkey, x0,
                          y0, nx, ny, mult):  # pragma: no cover
    """``_stats_kernel`` on distinct points that stand for ``mult`` points each (``radius_stats`` on a
    cloud of many exact duplicates): a candidate enters the k best as many times as it has copies, the
    query's own point one time fewer. The same k values, so the same sums, as on the duplicated cloud."""
    r2, margin = _stats_setup(r, cell)
    n_chunks = (hi - lo + 1023) // 1024
    for ch in prange(n_chunks):
        bd = np.empty(k, np.float32)
        bz = np.empty(k, np.float32)
        for me in range(lo + ch * 1024, min(hi, lo + (ch + 1) * 1024)):
            i = order[me]
            if i >= n:
                continue
            qx, qy, qz, fx, fy, fz = _query(xs, ys, zs, me)
            ix, iy = column_of(fx, fy, cell, x0, y0, nx, ny)
            cnt = 0
            bound = np.float64(r2)
            for t in range(offx.shape[0]):
                if _beyond(offx[t], offy[t], cell, margin, bound):
                    break
                p, b, zmax = window(ix + offx[t], iy + offy[t], fx, fy, fz, bound, margin, cell, start, zs, x0, y0,
                                     nx, ny)
                while p < b:
                    zp = zs[p]
                    if np.float64(zp) > zmax:
                        break
                    ex = xs[p] - qx
                    ey = ys[p] - qy
                    ez = zp - qz
                    d2 = (ex * ex + ey * ey) + ez * ez
                    copies = min(mult[order[p]] - (1 if p == me else 0), k)
                    if d2 <= r2:
                        for _ in range(copies):
                            if cnt < k:
                                q = cnt
                                cnt += 1
                            elif d2 < bd[k - 1] or (d2 == bd[k - 1] and zp < bz[k - 1]):
                                q = k - 1
                            else:
                                break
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
            count[i] = cnt
            s1[i] = a1
            s2[i] = a2
            sz[i] = az


@njit(cache=True)
def _z_ties(start, zs):  # pragma: no cover - compiled
    """Pairs of points of one column with the same z: the work a z-window cannot prune (exact duplicates,
    a flat roof in very fine columns). Sum over runs of equal z of L * (L - 1)."""
    total = 0
    for c in range(start.shape[0] - 1):
        p = start[c]
        b = start[c + 1]
        while p < b:
            q = p + 1
            while q < b and zs[q] == zs[p]:
                q += 1
            total += (q - p) * (q - p - 1)
            p = q
    return total


#: adjacent column windows of a row closer than this many points are scanned as one range
_MERGE_GAP = 4
#: in a column of more than _DENSE_COLUMN points (a wall, a trunk, a very dense scan) a query
#: first scans the _SEED_HALF points either side of itself (its nearest in z), so that the bound
#: is tight before any wide window
_DENSE_COLUMN = 48
_SEED_HALF = 16


@njit(parallel=True, cache=True)
def _stats_kernel_vec(lo, hi, count, s1, s2, sz, n, k, r, cell, offx, offy, order, start, xs, ys, zs, zkey, x0,
                      y0, nx, ny):  # pragma: no cover
    """``_stats_kernel`` for k <= LANES on a grid of cells >= r, with the vector buffer.

    Columns are visited row by row (dx = 0, -1, +1), each row's three columns (dy = -1, 0, +1)
    lying next to each other in memory. A column is skipped when its x-y rectangle is beyond the
    current bound; otherwise its z-window ``[first, end)`` comes from pointers kept from the
    previous query of the same column (queries run in storage order: by column, then by z), so
    it moves a step or two instead of a binary search.
    """
    r2, margin = _stats_setup(r, cell)
    sentinel = (np.uint64(f32_bits(r2)) + np.uint64(1)) << np.uint64(32)
    n_chunks = (hi - lo + 1023) // 1024
    for ch in prange(n_chunks):
        keys = np.empty(LANES, np.uint64)
        wlo = np.full(9, -1, np.int64)
        wup = np.full(9, -1, np.int64)
        gx = np.zeros(3)
        gy = np.zeros(3)
        last = -1
        ix = iy = 0
        for me in range(lo + ch * 1024, min(hi, lo + (ch + 1) * 1024)):
            i = order[me]
            if i >= n:
                continue
            qx, qy, qz, fx, fy, fz = _query(xs, ys, zs, me)
            if not (start[last] <= me < start[last + 1]) or last < 0:
                ix, iy = column_of(fx, fy, cell, x0, y0, nx, ny)
                last = ix * ny + iy
                for t in range(9):
                    wlo[t] = -1
                    wup[t] = -1
            keys[:] = sentinel
            bound = np.float64(r2)
            c0 = ix * ny + iy
            dense = start[c0 + 1] - start[c0] > _DENSE_COLUMN
            near_a = max(start[c0], me - _SEED_HALF)
            near_b = min(start[c0 + 1], me + _SEED_HALF + 1)
            if dense:
                scan_insert(keys, xs, ys, zs, zkey, near_a, near_b, me, qx, qy, qz)
                if keys[k - 1] < sentinel:
                    bound = min(bound, np.float64(bits_f32(np.uint32(keys[k - 1] >> np.uint64(32)))))
            xl = x0 + ix * cell
            yl = y0 + iy * cell
            gx[1] = max(fx - xl - margin, 0.0)
            gx[2] = max(xl + cell - fx - margin, 0.0)
            gy[0] = max(fy - yl - margin, 0.0)
            gy[2] = max(yl + cell - fy - margin, 0.0)
            for row in range(3):
                cx = ix + (0 if row == 0 else (-1 if row == 1 else 1))
                gx2 = gx[row] * gx[row]
                if cx < 0 or cx >= nx or gx2 > bound:
                    continue
                first = -1
                end = -1
                for dy in range(3):
                    cy = iy + dy - 1
                    g2 = gx2 + gy[dy] * gy[dy]
                    if cy < 0 or cy >= ny or g2 > bound:
                        continue
                    c = cx * ny + cy
                    a = start[c]
                    b = start[c + 1]
                    if a == b:
                        continue
                    half = math.sqrt(bound - g2) + margin
                    zlo = fz - half
                    zhi = fz + half
                    t = row * 3 + dy
                    p = wlo[t]
                    if p < 0:
                        p = lower(zs, a, b, zlo)
                    else:
                        while p > a and np.float64(zs[p - 1]) >= zlo:
                            p -= 1
                        while p < b and np.float64(zs[p]) < zlo:
                            p += 1
                    wlo[t] = p
                    e = max(wup[t], p)
                    while e > p and np.float64(zs[e - 1]) > zhi:
                        e -= 1
                    while e < b and np.float64(zs[e]) <= zhi:
                        e += 1
                    wup[t] = e
                    if t == 1 and dense:  # the own column: what the first scan did not cover, unmerged
                        if first >= 0:
                            scan_insert(keys, xs, ys, zs, zkey, first, end, me, qx, qy, qz)
                            first = -1
                        if p < near_a:
                            scan_insert(keys, xs, ys, zs, zkey, p, near_a, me, qx, qy, qz)
                        if e > near_b:
                            scan_insert(keys, xs, ys, zs, zkey, max(p, near_b), e, me, qx, qy, qz)
                        continue
                    if e == p:
                        continue
                    if first >= 0 and p - end <= _MERGE_GAP:
                        end = e
                        continue
                    if first >= 0:
                        scan_insert(keys, xs, ys, zs, zkey, first, end, me, qx, qy, qz)
                    first = p
                    end = e
                if first >= 0:
                    scan_insert(keys, xs, ys, zs, zkey, first, end, me, qx, qy, qz)
                    if keys[k - 1] < sentinel:
                        bound = min(bound, np.float64(bits_f32(np.uint32(keys[k - 1] >> np.uint64(32)))))
            a1 = 0.0
            a2 = 0.0
            az = 0.0
            cnt = 0
            for q in range(k):
                key = keys[q]
                if key >= sentinel:
                    break
                d = np.float64(np.float32(math.sqrt(bits_f32(np.uint32(key >> np.uint64(32))))))
                a1 += d
                a2 += d * d
                az += np.float64(zkey_inverse(np.uint32(key & np.uint64(0xFFFFFFFF))))
                cnt += 1
            count[i] = cnt
            s1[i] = a1
            s2[i] = a2
            sz[i] = az


@njit(parallel=True, cache=True)
def _count_kernel(lo, hi, count, n, k, r, cell, offx, offy, order, start, xs, ys, zs, zkey, x0, y0, nx,
                  ny):  # pragma: no cover
    r2, margin = _stats_setup(r, cell)
    bound = np.float64(r2)
    n_chunks = (hi - lo + 1023) // 1024
    for ch in prange(n_chunks):
        for me in range(lo + ch * 1024, min(hi, lo + (ch + 1) * 1024)):
            i = order[me]
            if i >= n:
                continue
            qx, qy, qz, fx, fy, fz = _query(xs, ys, zs, me)
            ix, iy = column_of(fx, fy, cell, x0, y0, nx, ny)
            cnt = 0
            for t in range(offx.shape[0]):
                if cnt >= k or _beyond(offx[t], offy[t], cell, margin, bound):
                    break
                p, b, zmax = window(ix + offx[t], iy + offy[t], fx, fy, fz, bound, margin, cell, start, zs, x0, y0, nx, ny)
                while p < b and np.float64(zs[p]) <= zmax and cnt < k:
                    if p != me:
                        ex = xs[p] - qx
                        ey = ys[p] - qy
                        ez = zs[p] - qz
                        if (ex * ex + ey * ey) + ez * ez <= r2:
                            cnt += 1
                    p += 1
            count[i] = cnt


def _offsets(steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Column offsets of a (2s+1)^2 window, nearest first (so the search bound shrinks early)."""
    o = np.arange(-steps, steps + 1)
    ox, oy = (a.ravel() for a in np.meshgrid(o, o, indexing="ij"))
    gap = np.maximum(np.abs(ox) - 1, 0) ** 2 + np.maximum(np.abs(oy) - 1, 0) ** 2
    rank = np.lexsort((oy, ox, np.abs(ox) + np.abs(oy), gap))
    return np.ascontiguousarray(ox[rank], np.int64), np.ascontiguousarray(oy[rank], np.int64)


def _grid(data: np.ndarray, radius: float, steps: int = CELLS_PER_RADIUS):
    """(cell, offsets x, offsets y, order, start, xs, ys, zs, zkey, x0, y0, nx, ny) for a search
    of ``radius`` over ``data``."""
    m = len(data)
    (x0, x1), (y0, y1) = _ranges(data)[:2]
    area = (x1 - x0 + radius) * (y1 - y0 + radius)
    cell = float(radius) / steps
    wide = math.sqrt(area / (_MAX_COLUMNS_PER_POINT * m))
    if wide > cell:  # sparse tile: fewer, wider columns (any cell >= r / steps keeps the window exact)
        steps = max(1, math.floor(float(radius) / wide))
        cell = max(wide, float(radius) / steps)
    offx, offy = _offsets(steps)
    nx, ny = grid_shape(x0, y0, x1, y1, cell)
    return (cell, offx, offy, *build(data, cell, x0, y0, nx, ny), x0, y0, nx, ny)


@njit(parallel=True, cache=True)
def _fill_f32(values, origin, out, row0, j):  # pragma: no cover - compiled
    for i in prange(values.shape[0]):
        out[row0 + i, j] = np.float32(values[i] - origin)


@native
def floor_origin(xyz: np.ndarray) -> np.ndarray:
    """The floored per-axis minimum of (n, 3) float64 points (zeros when there are none)."""
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    return np.floor(_ranges(xyz)[:, 0]) if len(xyz) else np.zeros(3)


@native
def search_coords(core, halo=None, origin: np.ndarray | None = None) -> np.ndarray:
    """``core`` then ``halo`` minus ``origin``, as one contiguous (n + h, 3) float32 array: the
    coordinates every kernel here searches.

    core, halo : (n, 3) float64 metres, or three (n,) columns x, y, z (e.g. fields of a tile's
        record array, so that no (n, 3) copy is made first).
    Each value is the float64 difference rounded once to float32, exactly as
    ``(xyz - origin).astype(np.float32)``.
    """
    parts = [_columns(core)] + ([] if halo is None else [_columns(halo)])
    origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    out = np.empty((sum(len(p[0]) for p in parts), 3), np.float32)
    row = 0
    for cols in parts:
        for j in range(3):
            _fill_f32(cols[j], float(origin[j]), out, row, j)
        row += len(cols[0])
    return out


def _columns(xyz) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if isinstance(xyz, tuple | list):
        return tuple(np.asarray(c, dtype=np.float64) for c in xyz)
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    return xyz[:, 0], xyz[:, 1], xyz[:, 2]

#: queries per kernel call: from BLOCK_MIN, doubled while a call takes under half of BLOCK_S seconds and halved
#: above it, so that a stop signal waits for about BLOCK_S at most (``fgcloud.signals.checkpoint``) while a
#: parallel kernel's launch (15 ms on a loaded machine) stays a small part of the work
BLOCK_MIN = 4096
BLOCK_MAX = 1 << 20
BLOCK_S = 0.25
#: duplicate pairs per point above which the search runs on the distinct points, each counted with its copies:
#: k exact duplicates at distance 0 leave nothing for the bound to prune, and a query would scan them all
DUPLICATE_PAIRS_PER_POINT = 64
#: pairs of points of equal z per point in the columns of cells >= r above which a finer grid is searched,
#: with ``FINE_POINTS_PER_COLUMN`` points per column, and at most ``MAX_STEPS`` columns across r
TIED_PAIRS_PER_POINT = 256
FINE_POINTS_PER_COLUMN = 16
MAX_STEPS = 128


def _blocks(kernel, m: int, *args) -> None:
    """``kernel(lo, hi, *args)`` over storage positions [0, m) in blocks (see BLOCK_S), stoppable between them.
    The kernels are exact per query, so the blocks do not change a result."""
    lo, size = 0, BLOCK_MIN
    while lo < m:
        hi = min(m, lo + size)
        t = time.perf_counter()
        with _LOCK:
            kernel(lo, hi, *args)
        took = time.perf_counter() - t
        checkpoint()
        lo = hi
        if took < BLOCK_S / 2:
            size = min(2 * size, BLOCK_MAX)
        elif took > BLOCK_S:
            size = max(size // 2, BLOCK_MIN)


@native
def radius_stats(data: np.ndarray, n: int, k: int, radius: float) -> tuple[np.ndarray, ...]:
    """Statistics of the up to ``k`` nearest neighbours within ``radius`` of ``data[:n]``.

    data : (m, 3) float32, searched points; the queries are its first ``n`` rows, and each
        query's own row is excluded (an exact duplicate at distance 0 is a neighbour).

    Returns ``(count int32, sum of distances, sum of squared distances, sum of neighbour z)``,
    each of shape (n,), the sums in float64 (distances are float32 square roots of float32 d2).
    Exact duplicates cost nothing extra: where they are many, the distinct points are searched,
    each standing for its copies (``_stats_kernel_counted``), with the same results.
    """
    data = np.ascontiguousarray(data, dtype=np.float32)
    out = np.zeros(n, np.int32), np.zeros(n), np.zeros(n), np.zeros(n)
    if n == 0 or len(data) == 0:
        return out
    grid, ties = _coarse_grid(data, radius)
    distinct = _distinct_if_duplicated(data, n, ties)
    if distinct is not None:
        udata, mult, inverse, nq = distinct
        part = np.zeros(nq, np.int32), np.zeros(nq), np.zeros(nq), np.zeros(nq)
        _blocks(_stats_kernel_counted, len(udata), *part, nq, int(k), float(radius), *_search_grid(udata, radius),
                mult)
        return tuple(column[inverse] for column in part)
    grid = _finer(data, radius, grid, ties)
    # the vector kernel needs the 3 x 3 window of a grid with cells >= radius
    kernel = _stats_kernel_vec if k <= LANES and len(grid[1]) == 9 else _stats_kernel
    _blocks(kernel, len(data), *out, n, int(k), float(radius), *grid)
    return out


@native
def radius_count(data: np.ndarray, k: int, radius: float, n: int | None = None) -> np.ndarray:
    """Neighbours within ``radius`` of ``data[:n]`` among ``data``, itself excluded, capped at ``k``.

    A query stops as soon as it has found ``k``. (n,) int32.
    """
    data = np.ascontiguousarray(data, dtype=np.float32)
    n = len(data) if n is None else n
    count = np.zeros(n, np.int32)
    if n == 0 or len(data) == 0:
        return count
    _blocks(_count_kernel, len(data), count, n, int(k), float(radius), *_search_grid(data, radius))
    return count


def _search_grid(data: np.ndarray, radius: float):
    """The grid to search ``data`` on: ``_finer`` than the grid of cells >= r where that one's columns hold
    many points of one z."""
    return _finer(data, radius, *_coarse_grid(data, radius))


def _coarse_grid(data: np.ndarray, radius: float):
    """(the grid of cells >= r, pairs of points of equal z in its columns)."""
    grid = _grid(data, radius)
    return grid, _z_ties(grid[4], grid[7])


def _finer(data: np.ndarray, radius: float, grid, ties: int):
    """``grid``, or where its columns hold many points of one z (a flat roof scanned at 10^5 points per m2: the
    z-window prunes nothing and every query scanned the whole column), a grid of cells sized for
    ``FINE_POINTS_PER_COLUMN`` points, whose window stops at the first ring of columns beyond the current
    bound (``_beyond``)."""
    m = len(data)
    if ties <= TIED_PAIRS_PER_POINT * m:
        return grid
    occupied = np.count_nonzero(np.diff(grid[4])) * grid[0] ** 2
    fine = math.sqrt(occupied * FINE_POINTS_PER_COLUMN / m)
    steps = min(int(float(radius) / fine) if fine > 0 else MAX_STEPS, MAX_STEPS)
    return grid if steps <= 1 else _grid(data, radius, steps)


def _distinct_if_duplicated(data: np.ndarray, n: int, ties: int):
    """(distinct points, copies of each, distinct point of each query, distinct points holding a query) when
    exact duplicates are many enough to cost more than their removal, else None.

    Only looked for when the grid's columns hold many points of equal z (``ties``, from ``_z_ties``); the
    distinct points are ordered so that those holding a query come first (they are the kernel's queries)."""
    m = len(data)
    if ties <= DUPLICATE_PAIRS_PER_POINT * m:
        return None
    first, inverse, mult = distinct_rows(data)
    if int((mult * (mult - 1)).sum()) <= DUPLICATE_PAIRS_PER_POINT * m:
        return None
    holds = np.zeros(len(first), bool)
    holds[inverse[:n]] = True
    rank = np.empty(len(first), np.int64)
    nq = int(holds.sum())
    rank[holds] = np.arange(nq)
    rank[~holds] = np.arange(nq, len(first))
    where = np.empty(len(first), np.int64)
    where[rank] = np.arange(len(first))
    return (np.ascontiguousarray(data[first[where]]), np.ascontiguousarray(mult[where]), rank[inverse[:n]], nq)
