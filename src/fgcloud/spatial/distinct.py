"""Exact duplicates of a point set, grouped: what every neighbour search needs for clouds of identical points.

A grid cannot split a stack of identical points and a k-d tree cannot either (pykdtree's leaf holds the whole
stack): a query beside a stack of c points scans all c, so 10^5 identical points cost 10^10 distance tests. The
searches run on the distinct points instead, each standing for its copies.
"""

from __future__ import annotations

import numpy as np


def distinct_rows(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Groups of rows of ``pts`` (n, d) with the same bits (so -0.0 and 0.0 are two points, NaN rows compare).

    Returns ``(first (u,) int64, inverse (n,) int64, count (u,) int64)``: the lowest row of each group, each
    row's group and each group's size. Groups are in lexicographic order of their bits.
    """
    pts = np.ascontiguousarray(pts)
    n = len(pts)
    if n == 0:
        return np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.int64)
    bits = pts.view(np.uint32 if pts.dtype.itemsize == 4 else np.uint64).reshape(n, -1)
    order = np.lexsort(bits.T[::-1])  # stable: a group's rows stay in index order
    sorted_bits = bits[order]
    new = np.empty(n, bool)
    new[0] = True
    np.any(sorted_bits[1:] != sorted_bits[:-1], axis=1, out=new[1:])
    group = np.cumsum(new) - 1
    inverse = np.empty(n, np.int64)
    inverse[order] = group
    return order[new], inverse, np.bincount(group).astype(np.int64)


def members(inverse: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows of each group, in index order: ``rows[start[g]:start[g + 1]]`` for group g."""
    start = np.zeros(len(count) + 1, np.int64)
    np.cumsum(count, out=start[1:])
    return np.argsort(inverse, kind="stable"), start
