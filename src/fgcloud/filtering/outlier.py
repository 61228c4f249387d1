"""The paper's radius + Gaussian noise and outlier filter (Algorithm 1), on arrays.

Reading of the paper (Section III-A, Algorithm 1, Eqs. 1-2), written out in docs/filter.md:

* For each point p_i, the neighbours within radius r (capped at the ``k`` nearest, ties broken
  by z) give the count N^r_i and the distances d_ij (the point itself excluded; a neighbour is
  a point with float32 squared distance <= r^2).
* Test 1 (isolation): N^r_i <= Omega  ->  noise.
* Test 2 (Gaussian): for the other points, d_i = mean_j d_ij. With ``statistic="point"``
  (default) mu and sigma are the mean and standard deviation of d_i over all non-isolated
  points of the whole input; with ``statistic="pair"`` they are Eqs. 1-2 taken literally, the
  mean and standard deviation over every pair distance d_ij. A point is noise if
  d_i > mu + m sigma, or (two-sided, the paper's default) d_i < mu - m sigma.

The work splits in two so that it can run tile by tile: ``local_statistics`` needs only a tile's
core points and their halo (of width r); ``GaussianModel.fit`` needs sums over the whole input,
accumulated in a fixed order; ``classify`` is per point.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numba import njit, prange

from fgcloud.choices import Statistic, values
from fgcloud.errors import OptionError
from fgcloud.signals import native
from fgcloud.spatial.gridsearch import floor_origin, radius_stats, search_coords

#: codes of ``classify``
KEPT, ISOLATED, GAUSSIAN = 0, 1, 2
STATISTICS = values(Statistic)


@dataclass(frozen=True)
class FilterConfig:
    """Parameters of Algorithm 1.

    radius : r, metres.
    min_neighbors : Omega; a point with at most this many neighbours within r is isolated.
    sigma : m, the width of the confidence interval in standard deviations.
    k : cap on neighbours per point (the k nearest within r).
    two_sided : reject d_i below mu - m sigma too (the paper); False is the usual one-sided test.
    statistic : ``point`` or ``pair`` (see the module docstring).
    """

    radius: float = 1.0
    min_neighbors: int = 2
    sigma: float = 4.0
    k: int = 16
    two_sided: bool = True
    statistic: str = "point"

    def __post_init__(self) -> None:
        if not (self.radius > 0 and math.isfinite(self.radius)):
            raise OptionError(f"--radius must be a positive number of metres (got {self.radius})")
        if self.k < 1:
            raise OptionError(f"--k must be at least 1 (got {self.k})")
        if not 0 <= self.min_neighbors < self.k:
            raise OptionError(f"--min-neighbors must be in [0, k) = [0, {self.k}) (got {self.min_neighbors})")
        if not self.sigma > 0:
            raise OptionError(f"--sigma must be positive (got {self.sigma})")
        if self.statistic not in STATISTICS:
            raise OptionError(f"--statistic must be one of {', '.join(STATISTICS)} (got {self.statistic!r})")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class LocalStats:
    """Per-point results of the neighbour query, for the query points.

    count : (n,) int32, N^r (at most k).
    mean_distance : (n,) float64, d_i (NaN where count is 0).
    sum_sq : (n,) float64, sum_j d_ij^2 (for the ``pair`` statistic).
    dz : (n,) float32, z_i minus the mean z of its neighbours (NaN where count is 0).
    """

    count: np.ndarray
    mean_distance: np.ndarray
    sum_sq: np.ndarray
    dz: np.ndarray


@native
def local_statistics(core_xyz: np.ndarray, halo_xyz: np.ndarray, cfg: FilterConfig,
                     origin: np.ndarray | None = None) -> LocalStats:
    """Neighbour counts and distances of the core points, searched among core + halo.

    core_xyz, halo_xyz : (n, 3), (h, 3) float64 metres (or tuples of x, y, z columns), relative to
        the cloud origin (or to be shifted by ``origin`` first: the shift and the float32 rounding
        happen in one pass, ``fgcloud.spatial.gridsearch.search_coords``).
    One compiled pass (``fgcloud.spatial.gridsearch.radius_stats``) gives the count, the sums of the
    distances and of their squares, and the sum of the neighbours' z; nothing of size n x k is
    materialised.
    """
    n = len(core_xyz[0]) if isinstance(core_xyz, tuple) else len(core_xyz)
    data = search_coords(core_xyz, halo_xyz, origin)
    count, s1, s2, sz = radius_stats(data, n, cfg.k, cfg.radius)
    if cfg.statistic != "pair":
        s2 = np.zeros(n)
    mean, dz = _mean_and_dz(count, s1, sz, data[:, 2])
    return LocalStats(count, mean, s2, dz)


@njit(parallel=True, cache=True)
def _mean_and_dz(count, s1, sz, z):  # pragma: no cover - compiled
    """s1 / count and float32(z - sz / count) per point (NaN where count is 0), in one pass."""
    n = count.shape[0]
    mean = np.empty(n, np.float64)
    dz = np.empty(n, np.float32)
    for i in prange(n):
        if count[i] == 0:
            mean[i] = np.nan
            dz[i] = np.nan
        else:
            mean[i] = s1[i] / count[i]
            dz[i] = np.float32(np.float64(z[i]) - sz[i] / count[i])
    return mean, dz


@dataclass(frozen=True)
class GaussianModel:
    """mu and sigma of the distance distribution over the whole input, and the thresholds."""

    mu: float
    sigma: float
    lower: float
    upper: float
    n_samples: int

    @classmethod
    def from_sums(cls, n: float, s1: float, s2: float, cfg: FilterConfig) -> GaussianModel:
        """From the count, sum and sum of squares of the modelled distances."""
        if n == 0:
            return cls(math.nan, math.nan, -math.inf, math.inf, 0)
        mu = s1 / n
        sigma = math.sqrt(max(s2 / n - mu * mu, 0.0))
        lower = mu - cfg.sigma * sigma if cfg.two_sided else -math.inf
        return cls(mu, sigma, lower, mu + cfg.sigma * sigma, int(n))

    def to_dict(self) -> dict:
        return {"mu": self.mu, "sigma": self.sigma, "lower": self.lower, "upper": self.upper, "n": self.n_samples}


def partial_sums(count: np.ndarray, mean: np.ndarray, sum_sq: np.ndarray, cfg: FilterConfig) -> np.ndarray:
    """(n, sum, sum of squares) of the modelled distances over non-isolated points. Shape (3,)."""
    ok = count > cfg.min_neighbors
    if cfg.statistic == "point":
        m = mean[ok]
        return np.array([m.size, m.sum(), (m * m).sum()], dtype=np.float64)
    c = count[ok].astype(np.float64)
    return np.array([c.sum(), (mean[ok] * c).sum(), sum_sq[ok].sum()], dtype=np.float64)


def fit_model(count: np.ndarray, mean: np.ndarray, sum_sq: np.ndarray, cfg: FilterConfig,
              chunk: int = 1 << 20) -> GaussianModel:
    """mu and sigma over the whole input, from per-point arrays (in memory or disk-backed).

    The sums run over fixed chunks of the global index and are combined with ``math.fsum``,
    so the model is bit-identical whatever the tiling that produced the arrays.
    """
    from fgcloud.tiling.engine import release_pages

    parts = []
    for s in range(0, len(count), chunk):
        parts.append(partial_sums(np.asarray(count[s : s + chunk]), np.asarray(mean[s : s + chunk]),
                                  np.asarray(sum_sq[s : s + chunk]), cfg))
        for column in (count, mean, sum_sq):
            release_pages(column)
    if not parts:
        return GaussianModel.from_sums(0, 0.0, 0.0, cfg)
    n, s1, s2 = (math.fsum(p[i] for p in parts) for i in range(3))
    return GaussianModel.from_sums(n, s1, s2, cfg)


def classify(count: np.ndarray, mean: np.ndarray, model: GaussianModel, cfg: FilterConfig) -> np.ndarray:
    """KEPT / ISOLATED / GAUSSIAN per point. Shape (n,) uint8."""
    out = np.full(len(count), KEPT, dtype=np.uint8)
    isolated = count <= cfg.min_neighbors
    with np.errstate(invalid="ignore"):
        gaussian = ~isolated & ((mean > model.upper) | (mean < model.lower))
    out[isolated] = ISOLATED
    out[gaussian] = GAUSSIAN
    return out


def filter_array(xyz: np.ndarray, cfg: FilterConfig) -> tuple[np.ndarray, GaussianModel, LocalStats]:
    """Whole-cloud reference: Algorithm 1 on one in-memory array. xyz : (n, 3) float64 metres.

    Coordinates are shifted by their floored minimum before the float32 search (absolute
    map coordinates such as 6.3e6 m would lose decimetres in float32); the tiled path shifts by
    the cloud origin, which is the same floor of the minimum over the header bounds.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    stats = local_statistics(xyz, np.empty((0, 3)), cfg, origin=floor_origin(xyz))
    model = fit_model(stats.count, stats.mean_distance, stats.sum_sq, cfg)
    return classify(stats.count, stats.mean_distance, model, cfg), model, stats
