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


def radius_knn(data: np.ndarray, queries: np.ndarray, k: int, radius: float, *, exclude_self: bool) -> Neighbours:
    """The up to ``k`` nearest points of ``data`` within ``radius`` of each query point.

    Parameters
    ----------
    data : (m, 3) float32, the searched points.
    queries : (n, 3) float32.
    exclude_self : if True, the queries are ``data[:n]`` and each query's own point (at distance
        0, first in the result) is dropped from its neighbours.
    """
    from pykdtree.kdtree import KDTree

    if k < 1:
        raise ValueError("k must be at least 1")
    n = len(queries)
    if n == 0 or len(data) == 0:
        return Neighbours(
            np.full((n, k), np.inf, np.float32), np.full((n, k), -1, np.int64), np.zeros(n, np.int32)
        )
    kk = k + 1 if exclude_self else k
    tree = KDTree(data, leafsize=16)
    # pykdtree returns (n,) arrays when k == 1
    distance, index = tree.query(queries, k=kk, distance_upper_bound=np.float32(radius))
    distance = np.asarray(distance, dtype=np.float32).reshape(n, kk)
    index = np.asarray(index).reshape(n, kk).astype(np.int64)
    if exclude_self:
        distance, index = _drop_self(distance, index, n)
    missing = ~np.isfinite(distance)
    index[missing] = -1
    count = (~missing).sum(axis=1).astype(np.int32)
    return Neighbours(distance, index, count)


def _drop_self(distance: np.ndarray, index: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Remove each query's own point from its row (usually column 0; duplicates may swap it)."""
    own = index == np.arange(n)[:, None]
    has_own = own.any(axis=1)
    # rows where the query itself was not returned (it always is at distance 0, unless more
    # than k+1 exact duplicates tie): drop the farthest column instead
    own[~has_own, -1] = True
    first_own = own & (np.cumsum(own, axis=1) == 1)
    keep = ~first_own
    k = distance.shape[1] - 1
    return distance[keep].reshape(-1, k), index[keep].reshape(-1, k)
