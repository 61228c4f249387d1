"""k nearest neighbours (pykdtree, multithreaded C++): the network's sampling chain and lookups."""

from __future__ import annotations

import numpy as np
from numba import njit

from fgcloud.signals import checkpoint, native_section
from fgcloud.spatial.distinct import distinct_rows, members

#: queries per pykdtree call: a stop signal waits for one block at most
BLOCK = 1 << 16
#: below this many points duplicates are not looked for (a stack of them costs little)
MIN_POINTS = 4096
#: duplicate pairs per point above which the tree holds the distinct points only: pykdtree cannot split a
#: stack of identical points, and a query beside a stack of c scans all c (10^5 identical points: 95 s)
DUPLICATE_PAIRS_PER_POINT = 32


def knn(data: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """k nearest neighbours (unbounded). Returns (distance (n, k) float32, index (n, k) int64).

    With fewer than k points, missing columns repeat the farthest found neighbour, so every
    index is valid for gathers. Of several points at the same distance an arbitrary one is kept (exact
    duplicates: the lowest indices).
    """
    data = np.ascontiguousarray(data, dtype=np.float32)
    queries = np.ascontiguousarray(queries, dtype=np.float32)
    if len(data) >= MIN_POINTS:
        first, inverse, count = _duplicate_groups(data)
        if first is not None:
            return _knn_distinct(data, queries, k, first, inverse, count)
    return _query(data, queries, k)


def _query(data: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    from pykdtree.kdtree import KDTree

    kk = min(k, len(data))
    tree = KDTree(data, leafsize=16)
    d = np.empty((len(queries), kk), np.float32)
    i = np.empty((len(queries), kk), np.int64)
    with native_section():
        for lo in range(0, len(queries), BLOCK):
            dd, ii = tree.query(queries[lo : lo + BLOCK], k=kk)
            d[lo : lo + BLOCK] = np.asarray(dd, dtype=np.float32).reshape(-1, kk)
            i[lo : lo + BLOCK] = np.asarray(ii, dtype=np.int64).reshape(-1, kk)
            checkpoint()
    if kk < k:
        pad = k - kk
        d = np.concatenate([d, np.repeat(d[:, -1:], pad, axis=1)], axis=1)
        i = np.concatenate([i, np.repeat(i[:, -1:], pad, axis=1)], axis=1)
    return d, i


def _duplicate_groups(data: np.ndarray):
    """``distinct_rows(data)`` when its duplicates are many (see DUPLICATE_PAIRS_PER_POINT), else Nones."""
    first, inverse, count = distinct_rows(data)
    if int((count * (count - 1)).sum()) <= DUPLICATE_PAIRS_PER_POINT * len(data):
        return None, None, None
    return first, inverse, count


def _knn_distinct(data, queries, k, first, inverse, count):
    """``knn`` on a tree of the distinct points: each query's k nearest distinct points, each expanded into
    its copies (lowest index first) until k are held."""
    dist, near = _query(np.ascontiguousarray(data[first]), queries, min(k, len(first)))
    rows, start = members(inverse, count)
    return _expand(dist, near, rows, start, k)


@njit(nogil=True, cache=True)
def _expand(dist, near, rows, start, k):  # pragma: no cover - compiled
    n, kk = near.shape
    out_d = np.empty((n, k), np.float32)
    out_i = np.empty((n, k), np.int64)
    for q in range(n):
        held = 0
        for j in range(kk):
            g = near[q, j]
            if j > 0 and g == near[q, j - 1]:  # a padded column
                break
            for p in range(start[g], start[g + 1]):
                if held == k:
                    break
                out_d[q, held] = dist[q, j]
                out_i[q, held] = rows[p]
                held += 1
            if held == k:
                break
        for t in range(held, k):
            out_d[q, t] = out_d[q, held - 1]
            out_i[q, t] = out_i[q, held - 1]
    return out_d, out_i
