"""The network's sampling chain: N -> N/r1 -> N/r2 -> ... with every index the layers need.

Computed on the CPU, outside the network, so a data pipeline can prepare tile k+1 while the
network runs tile k (paper Section III-C2). For each level l:

* ``neighbors[l]`` : (n_l, k) int64, the k nearest points of level l among level l (self first)
  — the neighbourhood of the FG-Conv at that level;
* ``sub[l]`` : (n_{l+1},) int64, positions in level l of the points kept for level l+1;
* ``pool[l]`` : (n_{l+1}, k) int64, the k nearest level-l points of each kept point (the
  neighbourhood the down-sampling step aggregates over);
* ``up[l]`` : (n_l,) int64, for each level-l point the nearest level-(l+1) point (nearest
  up-sampling in the decoder).

Down-sampling is IDS (inverse density, Gumbel top-k) by default, as in the paper's stages 1-4:
level 0 uses the filter's neighbour counts when given, deeper levels use the density implied by
the level's own k-NN distances (density ~ 1 / mean distance^2). ``random`` and ``fps`` are the
alternatives the paper compares.

**Noise never becomes context.** IDS keeps sparse points first, and isolated noise (multipath returns
20 m below the ground, birds, artefacts) is the sparsest thing in a tile: left in, 1% of such points
make 54% of level 3 and 78% of the bottleneck of a real IGN tile, and every shipped model then labels
the whole tile one class. The paper filters noise before sampling (Algorithm 1, then IDS); here the
points whose mean level-0 neighbour distance is an outlier of the tile (``isolated_points``), and any
``exclude``-d point (below the DTM), stay at level 0 only: they are labelled like every point, from
their own features and their nearest kept point's context, but are never kept for the levels above.
"""


from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from fgcloud.errors import OptionError
from fgcloud.signals import native
from fgcloud.spatial.gridknn import knn_self
from fgcloud.spatial.knn import knn
from fgcloud.spatial.sampling import fps_indices, gumbel, hash_uniform, select_top

CHAIN_METHODS = ("ids", "random", "fps")
#: a point is isolated when its mean level-0 neighbour distance is this many times the tile's median ...
ISOLATION_RATIO = 4.0
#: ... and this many robust standard deviations (1.4826 MAD) above it, in log distance
ISOLATION_SIGMAS = 4.0


@dataclass(frozen=True)
class Chain:
    """Points and indices of every level; see the module docstring. Level 0 is the input."""

    xyz: list[np.ndarray]
    neighbors: list[np.ndarray]
    sub: list[np.ndarray]
    pool: list[np.ndarray]
    up: list[np.ndarray]

    @property
    def sizes(self) -> list[int]:
        return [len(x) for x in self.xyz]


def nearest_kept(nbr: np.ndarray, sub: np.ndarray, kept: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """For each point, the position in ``sub`` of its nearest kept point. (n,) int64.

    ``nbr`` is the points' k-NN among themselves, sorted by distance: the first kept point of a
    row is the nearest kept point overall (any kept point outside the row is at least as far as
    the row's last). Rows with no kept point fall back to a 1-NN query among the kept points.
    """
    where = np.full(len(pts), -1, dtype=np.int64)
    where[sub] = np.arange(len(sub))
    up = _first_kept(np.ascontiguousarray(nbr, dtype=np.int64), where)  # -1: no kept point in the row
    miss = up < 0
    if miss.any():
        up[miss] = knn(kept, pts[miss], 1)[1][:, 0]
    return up


@njit(nogil=True, cache=True)
def _first_kept(nbr, where):  # pragma: no cover - compiled
    """For each row of ``nbr``, ``where`` of its first entry with ``where >= 0`` (-1 when none). (n,) int64."""
    n, k = nbr.shape
    out = np.full(n, -1, np.int64)
    for i in range(n):
        for j in range(k):
            w = where[nbr[i, j]]
            if w >= 0:
                out[i] = w
                break
    return out


def isolated_points(dist: np.ndarray) -> np.ndarray:
    """Points whose mean neighbour distance (``dist`` (n, k) sorted, self first) is far above the tile's:
    more than ISOLATION_RATIO times the median and ISOLATION_SIGMAS robust deviations in log distance. (n,) bool."""
    n, k = dist.shape
    if n < 8 or k < 2:
        return np.zeros(n, dtype=bool)
    log_d = np.log(np.maximum(dist[:, 1:].mean(axis=1, dtype=np.float64), 1e-6))
    med = np.median(log_d)
    spread = 1.4826 * np.median(np.abs(log_d - med))
    return log_d > med + max(np.log(ISOLATION_RATIO), ISOLATION_SIGMAS * spread)


@native
def build_chain(xyz: np.ndarray, ratios: tuple[int, ...] = (4, 4, 4, 4), k: int = 16, method: str = "ids",
                density: np.ndarray | None = None, seed: int = 0, ids: np.ndarray | None = None,
                exclude: np.ndarray | None = None, drop_isolated: bool = True) -> Chain:
    """Sampling chain of ``len(ratios)`` down-samplings of ``xyz`` (n, 3) float (tile-relative metres).

    ``ids`` (n,) are the points' global indices: a point's random key is a hash of its id, so it
    draws the same number whichever tile holds it (the default is the position in ``xyz``).
    ``exclude`` (n,) bool, and with ``drop_isolated`` the isolated points, are never kept beyond level 0
    (module docstring), unless fewer than the level's share of the points would be left.
    """
    if method not in CHAIN_METHODS:
        raise OptionError(f"sampling method must be one of {', '.join(CHAIN_METHODS)} (got {method!r})")
    if any(r < 1 for r in ratios):
        raise OptionError(f"sampling ratios must be >= 1 (got {ratios})")
    pts = np.ascontiguousarray(xyz, dtype=np.float32)
    levels, neighbors, subs, pools, ups = [pts], [], [], [], []
    ident = np.arange(len(pts), dtype=np.int64) if ids is None else np.asarray(ids, dtype=np.int64)
    for level, ratio in enumerate(ratios):
        dist, nbr = knn_self(pts, k)
        neighbors.append(nbr)
        m = max(1, len(pts) // ratio) if len(pts) else 0
        idx = ident
        # level 0 only: the points kept for level 1 come from the candidates (all but noise)
        cand = _candidates(dist, exclude, drop_isolated, m) if level == 0 else None
        if method == "random":
            keys = hash_uniform(idx + (level << 40), seed)
        elif method == "fps":
            keys = None
        elif level == 0 and density is not None:
            keys = -np.log1p(np.asarray(density, dtype=np.float64)) + gumbel(idx + (level << 40), seed)
        else:
            # inverse density ~ mean neighbour distance squared (self excluded)
            mean_d = dist[:, 1:].mean(axis=1, dtype=np.float64) if k > 1 else np.ones(len(pts))
            keys = 2.0 * np.log(np.maximum(mean_d, 1e-6)) + gumbel(idx + (level << 40), seed)
        if cand is None:
            sub = fps_indices(pts, m) if keys is None else select_top(keys, m)
        else:
            sub = cand[fps_indices(pts[cand], m) if keys is None else select_top(keys[cand], m)]
        nxt = pts[sub]
        ident = ident[sub]
        # A kept point is a level-l point, so its k nearest level-l points are its own row of the
        # level's k-NN; and a point's nearest kept point is the first kept one in its (sorted) row,
        # when the row holds one (all but ~(1 - 1/ratio)^k of the points): two queries saved.
        pool = nbr[sub]
        up = nearest_kept(nbr, sub, nxt, pts)
        subs.append(sub)
        pools.append(pool)
        ups.append(up)
        levels.append(nxt)
        pts = nxt
    neighbors.append(knn_self(pts, k)[1])
    return Chain(levels, neighbors, subs, pools, ups)


def _candidates(dist: np.ndarray, exclude: np.ndarray | None, drop_isolated: bool, m: int) -> np.ndarray | None:
    """Sorted positions of the level-0 points that may be kept for level 1, or None for all of them."""
    drop = isolated_points(dist) if drop_isolated else np.zeros(len(dist), dtype=bool)
    if exclude is not None:
        drop |= np.asarray(exclude, dtype=bool)
    if not drop.any() or len(drop) - int(drop.sum()) < m:
        return None
    return np.flatnonzero(~drop)
