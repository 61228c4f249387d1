"""Samplers on arrays: inverse-density (IDS), random, voxel and farthest-point sampling.

Randomness never comes from a global generator: each point's random number is a hash of its
*global index* and the seed (splitmix64), so a point draws the same number whichever tile, chunk
or worker handles it. Weighted sampling without replacement is Gumbel top-k (equivalently
Efraimidis-Spirakis): key_i = log w_i + G_i, keep the m largest keys; for IDS w_i = 1 / (N^r_i + 1)
where N^r_i is the neighbour count of the filter's ball query (the point itself counted once, so
an isolated point has weight 1, the largest).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from fgcloud.errors import OptionError
from fgcloud.spatial.distinct import distinct_rows
from fgcloud.spatial.gridsearch import radius_count, search_coords

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def hash_uniform(index: np.ndarray, seed: int) -> np.ndarray:
    """A uniform number in (0, 1) per global index, from splitmix64(index, seed). Shape (n,) float64."""
    with np.errstate(over="ignore"):
        z = np.asarray(index, dtype=np.uint64) * _GOLDEN + np.uint64(seed & 0xFFFFFFFFFFFFFFFF) * np.uint64(
            0xBF58476D1CE4E5B9
        )
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return ((z >> np.uint64(11)).astype(np.float64) + 0.5) * (1.0 / (1 << 53))


def gumbel(index: np.ndarray, seed: int) -> np.ndarray:
    """Standard Gumbel noise per global index (deterministic). Shape (n,) float64."""
    return -np.log(-np.log(hash_uniform(index, seed)))


def random_keys(index: np.ndarray, seed: int) -> np.ndarray:
    """Keys for uniform sampling without replacement: keep the largest."""
    return hash_uniform(index, seed)


def ids_keys(index: np.ndarray, density: np.ndarray, seed: int) -> np.ndarray:
    """Gumbel top-k keys for inverse-density sampling: log(1 / (N^r + 1)) + Gumbel."""
    return -np.log1p(np.asarray(density, dtype=np.float64)) + gumbel(index, seed)


def local_density(xyz: np.ndarray, halo_xyz: np.ndarray, radius: float, k: int) -> np.ndarray:
    """N^r: neighbours within ``radius`` (capped at ``k``) of each point of ``xyz``. (n,) int32."""
    data = search_coords(xyz, halo_xyz)
    return radius_count(data, k, radius, n=len(xyz))


@dataclass(frozen=True)
class Threshold:
    """Keep keys > ``value``, and the first ``ties`` keys == ``value`` in index order."""

    value: float
    ties: int

    def select(self, keys: np.ndarray, ties_left: int) -> tuple[np.ndarray, int]:
        """Mask for a chunk of keys (in index order) and the tie budget left after it."""
        keep = keys > self.value
        if ties_left > 0:
            eq = np.flatnonzero(keys == self.value)[:ties_left]
            keep[eq] = True
            ties_left -= len(eq)
        return keep, ties_left


ALL = Threshold(-np.inf, 0)


def top_m_threshold(keys: np.ndarray, m: int, chunk: int = 1 << 20, bins: int = 1 << 16) -> Threshold:
    """The threshold keeping exactly the ``m`` largest of ``keys`` (ties broken by lowest index).

    ``keys`` may be a disk-backed array larger than RAM: two streaming passes (a histogram, then
    the keys of the one bin holding the m-th largest) need memory for one bin only.
    """
    from fgcloud.columns import release_pages

    n = len(keys)
    if m >= n:
        return ALL
    if m <= 0:
        return Threshold(np.inf, 0)
    lo, hi = np.inf, -np.inf
    for s in range(0, n, chunk):
        part = np.asarray(keys[s : s + chunk])
        lo, hi = min(lo, float(part.min())), max(hi, float(part.max()))
        release_pages(keys)
    if lo == hi:
        return Threshold(lo, m)
    edges = np.linspace(lo, hi, bins + 1)
    counts = np.zeros(bins, dtype=np.int64)
    for s in range(0, n, chunk):
        b = np.clip(np.searchsorted(edges, np.asarray(keys[s : s + chunk]), side="right") - 1, 0, bins - 1)
        counts += np.bincount(b, minlength=bins)
        release_pages(keys)
    above = np.cumsum(counts[::-1])[::-1]  # above[b] = keys in bins >= b
    b = int(np.flatnonzero(above >= m)[-1])
    n_higher = int(above[b + 1]) if b + 1 < bins else 0
    in_bin = []
    for s in range(0, n, chunk):
        part = np.asarray(keys[s : s + chunk])
        bb = np.clip(np.searchsorted(edges, part, side="right") - 1, 0, bins - 1)
        in_bin.append(part[bb == b])
        release_pages(keys)
    values = np.sort(np.concatenate(in_bin))[::-1]
    value = float(values[m - n_higher - 1])
    greater = n_higher + int((values > value).sum())
    return Threshold(value, m - greater)


def select_top(keys: np.ndarray, m: int) -> np.ndarray:
    """Indices (sorted) of the ``m`` largest keys of an in-memory array, ties by lowest index."""
    keys = np.asarray(keys)
    n = len(keys)
    if m >= n:
        return np.arange(n)
    if m <= 0:
        return np.empty(0, dtype=np.int64)
    # same rule as top_m_threshold (largest keys, ties to the lowest index), via argpartition
    value = keys[np.argpartition(keys, n - m)[n - m]]
    greater = np.flatnonzero(keys > value)
    equal = np.flatnonzero(keys == value)[: m - len(greater)]
    return np.sort(np.concatenate([greater, equal]))


VOXEL_MODES = ("nearest", "first")


def voxel_winners(xyz: np.ndarray, index: np.ndarray, size: float, mode: str = "nearest",
                  origin: np.ndarray | None = None) -> np.ndarray:
    """Positions (into ``xyz``) of one point per occupied voxel of side ``size``.

    ``nearest``: the point nearest the voxel centre; ``first``: the lowest global index. Ties go
    to the lowest global index, so the winner of a voxel does not depend on which points of
    other voxels are present. Voxels are aligned on multiples of ``size`` of ``xyz + origin`` (the
    coordinates' own origin when None): with the cloud's origin, on the CRS's own coordinates, so that
    two files of a catalog, or a file and its merge with others, share one grid.
    """
    if mode not in VOXEL_MODES:
        raise OptionError(f"--voxel-mode must be one of {', '.join(VOXEL_MODES)} (got {mode!r})")
    if len(xyz) == 0:
        return np.empty(0, dtype=np.int64)
    if origin is not None:
        xyz = xyz + np.asarray(origin, np.float64)
    cell = np.floor(xyz / size).astype(np.int64)
    if mode == "nearest":
        score = ((xyz - (cell + 0.5) * size) ** 2).sum(axis=1)
    else:
        score = np.zeros(len(xyz))
    cmin = cell.min(axis=0)
    c = cell - cmin
    span = c.max(axis=0) + 1
    key = (c[:, 0] * span[1] + c[:, 1]) * span[2] + c[:, 2]
    order = np.lexsort((index, score, key))
    k = key[order]
    first = np.r_[True, k[1:] != k[:-1]]
    return np.sort(order[first])


def fps_indices(xyz: np.ndarray, m: int, start: int = 0, workdir: str | os.PathLike[str] | None = None) -> np.ndarray:
    """Farthest point sampling of ``m`` of ``xyz`` (n, 3) with fpsample's bucket KD-line algorithm, from point
    ``start``: (m,) int64 positions, sorted.

    With ``workdir`` (the run's work folder) a long call runs in a child process that a stop signal kills
    (``fgcloud.spatial.fps``); without it, in this process (the network's sampling chain: many short calls)."""
    from fgcloud.spatial.fps import bucket_fps, killable_bucket_fps

    n = len(xyz)
    if m >= n:
        return np.arange(n)
    if m <= 0:
        return np.empty(0, dtype=np.int64)
    pts = np.ascontiguousarray(xyz, dtype=np.float32)
    first, inverse, count = distinct_rows(pts)
    if len(first) <= m:
        return _fps_of_few_positions(first, inverse, m, start)
    # the bucket tree needs 2**h <= n
    height = max(1, min(5 if n > 10_000 else 3, int(np.log2(n))))
    if workdir is None:
        return bucket_fps(pts, m, height, start)
    return killable_bucket_fps(pts, m, height, start, workdir)


def _fps_of_few_positions(first: np.ndarray, inverse: np.ndarray, m: int, start: int) -> np.ndarray:
    """FPS where the points stand on at most ``m`` distinct positions: farthest-point sampling takes every
    position once (each untaken one is farther than 0), then only points at distance 0 are left, all tied.
    The tie goes to the lowest indices. fpsample's bucket tree cannot split a stack of identical points and
    spends minutes on 10^6 of them."""
    chosen = first.copy()
    chosen[inverse[start]] = start
    rest = np.ones(len(inverse), bool)
    rest[chosen] = False
    extra = np.flatnonzero(rest)[: m - len(chosen)]
    return np.sort(np.concatenate([chosen, extra]))
