"""Neighbour search: the k nearest points within a radius, with pykdtree.

A radius query is run as a k-NN query capped by ``distance_upper_bound``: on this kind of data it
is about 4x faster than a ball query, and it bounds memory at ``k`` neighbours a point. The cap
is the one deviation from the paper's ball query: a point with more than ``k`` neighbours within
``r`` sees only its ``k`` nearest (the count saturates at ``k``).

Coordinates are searched in float32 *after* subtracting one origin shared by every tile of a
cloud, so a point's coordinates, and thus every distance, are bit-identical whichever tile it is
searched from: results do not depend on the tiling.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Neighbours:
    """The result of a capped radius query.

    Attributes
    ----------
    distance : (n, k) float32, sorted ascending; ``inf`` where fewer than k neighbours lie in r.
    index : (n, k) int64 into the searched points; ``-1`` where there is no neighbour.
    count : (n,) int32, neighbours found within r (at most k).
    """

    distance: np.ndarray
    index: np.ndarray
    count: np.ndarray


def as_search_coords(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Stack block coordinates into a contiguous (n, 3) float32 array for the tree."""
    return np.ascontiguousarray(np.stack([x, y, z], axis=1), dtype=np.float32)


def _spatial_order(data: np.ndarray, cell: float) -> np.ndarray:
    """A permutation that groups points by grid cell (row-major), for cache-friendly queries."""
    g = np.floor((data - data.min(axis=0)) / cell).astype(np.int64)
    span = g.max(axis=0) + 1
    return np.argsort((g[:, 0] * span[1] + g[:, 1]) * span[2] + g[:, 2], kind="stable")


def radius_knn(data: np.ndarray, queries: np.ndarray, k: int, radius: float, *, exclude_self: bool) -> Neighbours:
    """The up to ``k`` nearest points of ``data`` within ``radius`` of each query point.

    Parameters
    ----------
    data : (m, 3) float32, the searched points.
    queries : (n, 3) float32.
    exclude_self : if True, the queries are ``data[:n]`` and each query's own point is dropped
        from its neighbours. The nearest hit is always at distance 0 (the point itself, or an
        exact duplicate of it, which has the same coordinates), so dropping the first column
        gives the same distances and neighbour coordinates either way.

    Queries run in a spatially sorted order (2-3x fewer cache misses than scan order on ALS
    tiles); results come back in the order of ``queries``.
    """
    from pykdtree.kdtree import KDTree

    if k < 1:
        raise ValueError("k must be at least 1")
    n, m = len(queries), len(data)
    if n == 0 or m == 0:
        return Neighbours(
            np.full((n, k), np.inf, np.float32), np.full((n, k), -1, np.int64), np.zeros(n, np.int32)
        )
    kk = k + 1 if exclude_self else k
    order = _spatial_order(data, max(float(radius), 1e-6) * 2)
    tree = KDTree(np.ascontiguousarray(data[order]), leafsize=16)
    q_order = order[order < n] if exclude_self else _spatial_order(queries, max(float(radius), 1e-6) * 2)
    distance, index = tree.query(np.ascontiguousarray(queries[q_order]), k=kk, distance_upper_bound=np.float32(radius))
    distance = np.asarray(distance, dtype=np.float32).reshape(n, kk)
    index = np.asarray(index).reshape(n, kk)
    if exclude_self:
        distance, index = distance[:, 1:], index[:, 1:]
    found = index < m  # pykdtree marks missing neighbours with index m and distance inf
    out_index = np.where(found, order[np.minimum(index, m - 1)], -1)
    out_dist = np.where(found, distance, np.float32(np.inf))
    back = np.empty(n, dtype=np.int64)
    back[q_order] = np.arange(n)
    return Neighbours(out_dist[back], out_index[back], found.sum(axis=1, dtype=np.int32)[back])


def radius_count(data: np.ndarray, k: int, radius: float) -> np.ndarray:
    """Neighbours of each point of ``data`` within ``radius``, itself excluded, capped at ``k``.

    The density query of inverse-density sampling: counts only, so no index is remapped. (m,) int32.
    """
    from pykdtree.kdtree import KDTree

    m = len(data)
    if m == 0:
        return np.zeros(0, np.int32)
    order = _spatial_order(data, max(float(radius), 1e-6) * 2)
    sorted_pts = np.ascontiguousarray(data[order])
    tree = KDTree(sorted_pts, leafsize=16)
    distance, _ = tree.query(sorted_pts, k=min(k + 1, m), distance_upper_bound=np.float32(radius))
    count = np.isfinite(np.asarray(distance).reshape(m, -1)).sum(axis=1, dtype=np.int32) - 1
    out = np.empty(m, dtype=np.int32)
    out[order] = count
    return out
