"""From points to network inputs, on the CPU: features, the sampling chain, per-level labels.

``prepare`` is what the streaming engine's worker threads run for tile k+1 while the network runs
tile k; its result is plain numpy, turned into tensors by ``to_tensors`` on the compute device.

Two feature sets; a model's config names the one it was trained with (``feature_set``).

``v1`` (the session-1 weights), per point, computed from the tile alone:
  intensity      intensity / (95th percentile of the tile's intensity + 1), clipped to [0, 4]
  return_ratio   return_number / number_of_returns (1 when unknown)
  num_returns    number_of_returns / 5, clipped to [0, 1.4]
  hag            height above the lowest point of its 10 m grid cell, / 10 m (a ground proxy)
  z              (z - 1st percentile of the tile's z) / 50 m

``v2`` (default for new models): nothing depends on the tile's extent, so a core point gets the
same features whatever the tiling (given a halo >= 10 m):
  intensity      intensity / (95th percentile of the *file's* intensity + 1), clipped to [0, 4]
  return_ratio, num_returns, hag   as v1 (the 10 m cells are aligned to the cloud origin)
  linearity, planarity, scattering, verticality   eigen-features of the point's level-0 k-NN
                 ((l1-l2)/l1, (l2-l3)/l1, l3/l1, 1 - |n_z|), what the classical baselines rely on
  z_range        max - min z of the k-NN, / 1 m, clipped to [0, 4] (roughness: low vegetation)
  above_nbr_min  z - min z of the k-NN, / 1 m, clipped to [0, 4]
``v3`` (the multi-country configs, ``fgnet-v0-multi``): as v2, but ``hag`` is the height above the cloud's DTM (SMRF on one
raster per cloud, ``fgcloud.ground``), / 10 m, clipped to [-1, 6]: the 10 m cell minimum fails on
slopes and under roofs wider than a cell. The DTM is the same for every tile, so the feature does
not depend on the tiling either.
Coordinates enter the network as neighbour offsets only (translation invariant).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from fgcloud.models.chain import build_chain
from fgcloud.signals import native

FEATURES = ("intensity", "return_ratio", "num_returns", "hag", "z")
FEATURE_SETS = {
    "v1": FEATURES,
    "v2": ("intensity", "return_ratio", "num_returns", "hag", "linearity", "planarity", "scattering",
           "verticality", "z_range", "above_nbr_min"),
    "v3": ("intensity", "return_ratio", "num_returns", "hag", "linearity", "planarity", "scattering",
           "verticality", "z_range", "above_nbr_min"),
}
#: the intensity's column in every feature set (what training's intensity dropout sets to 0)
INTENSITY_COLUMN = 0
assert all(names[INTENSITY_COLUMN] == "intensity" for names in FEATURE_SETS.values())
#: feature sets whose ``hag`` is the height above the DTM (``prepare(..., hag=...)``)
DTM_FEATURE_SETS = ("v3",)
HAG_CELL = 10.0
#: metres below the DTM from which a point is low noise to the sampling chain (SMRF's low_noise is 2 m)
LOW_NOISE_DEPTH = 3.0


def intensity_scale(intensity: np.ndarray | None = None, histogram: np.ndarray | None = None) -> float:
    """95th percentile + 1 of a file's intensities, from the values or a 65536-bin histogram."""
    if histogram is not None:
        total = histogram.sum()
        if total == 0:
            return 1.0
        return float(np.searchsorted(np.cumsum(histogram), 0.95 * total)) + 1.0
    if intensity is None or len(intensity) == 0:
        return 1.0
    return float(np.percentile(intensity, 95)) + 1.0


def point_features(block: np.ndarray, feature_set: str = "v1", neighbors: np.ndarray | None = None,
                   scale: float | None = None, hag: np.ndarray | None = None) -> np.ndarray:
    """(n, F) float32 features of a BLOCK_DTYPE array (see the module docstring).

    ``v2``/``v3`` need the level-0 k-NN (``neighbors``, (n, k), self first) and take the file's
    intensity ``scale`` (the tile's own when None); ``v3`` the height above the DTM (``hag``, (n,)
    metres).
    """
    n = len(block)
    names = FEATURE_SETS[feature_set]
    out = np.zeros((n, len(names)), dtype=np.float32)
    if n == 0:
        return out
    inten = block["intensity"].astype(np.float32)
    if feature_set == "v1" or scale is None:
        scale = np.percentile(inten, 95) + 1.0
    out[:, 0] = np.clip(inten / scale, 0, 4)
    rn = block["return_number"].astype(np.float32)
    nr = block["number_of_returns"].astype(np.float32)
    out[:, 1] = np.where(nr > 0, rn / np.maximum(nr, 1), 1.0)
    out[:, 2] = np.clip(nr / 5.0, 0, 1.4)
    z = block["z"].astype(np.float64)
    if feature_set in DTM_FEATURE_SETS:
        if hag is None:
            raise ValueError(f"feature set {feature_set} needs the height above the DTM")
        out[:, 3] = np.clip(np.asarray(hag, np.float32) / HAG_CELL, -1.0, 6.0)
        if neighbors is None:
            raise ValueError(f"feature set {feature_set} needs the level-0 neighbours")
        out[:, 4:] = _eigen_features(block, neighbors)
        return out
    cx = np.floor(block["x"] / HAG_CELL).astype(np.int64)
    cy = np.floor(block["y"] / HAG_CELL).astype(np.int64)
    key = (cx - cx.min()) * (cy.max() - cy.min() + 1) + (cy - cy.min())
    if key.max() >= 4 * n:  # a sparse spread of cells (outliers far away): number the occupied ones
        key = np.unique(key, return_inverse=True)[1].reshape(-1)
    zmin = _cell_min(key, z, int(key.max()) + 1)
    out[:, 3] = ((z - zmin[key]) / HAG_CELL).astype(np.float32)
    if feature_set == "v1":
        out[:, 4] = ((z - np.percentile(z, 1)) / 50.0).astype(np.float32)
        return out
    if neighbors is None:
        raise ValueError("feature set v2 needs the level-0 neighbours")
    out[:, 4:] = _eigen_features(block, neighbors)
    return out


@njit(nogil=True, cache=True)
def _cell_min(key, z, cells):  # pragma: no cover - compiled
    """The minimum of ``z`` in each cell of ``key`` (cells without points: inf). (cells,) float64."""
    out = np.full(cells, np.inf)
    for i in range(len(key)):
        if z[i] < out[key[i]]:
            out[key[i]] = z[i]
    return out


@native
def _eigen_features(block: np.ndarray, neighbors: np.ndarray) -> np.ndarray:
    """(n, 6) linearity, planarity, scattering, verticality, z range, height above the k-NN's min."""
    xyz = np.ascontiguousarray(np.stack([block["x"], block["y"], block["z"]], axis=1), dtype=np.float64)
    return _eigen_kernel(xyz, np.ascontiguousarray(neighbors, dtype=np.int64))


@njit(parallel=True, cache=True)
def _eigen_kernel(xyz, nbr):  # pragma: no cover - compiled
    """Covariance of each point's k-NN and its eigen-decomposition in closed form (Smith 1961).

    The eigenvalues l1 >= l2 >= l3 come from the trigonometric solution of the symmetric 3 x 3
    characteristic polynomial; the normal (eigenvector of l3) is the largest cross product of two
    rows of C - l3 I. Degenerate neighbourhoods (all points equal: C = 0) give ratios 0 and
    verticality 1, as numpy's eigh does.
    """
    n, k = nbr.shape
    out = np.empty((n, 6), np.float32)
    for i in prange(n):
        mx = my = mz = 0.0
        zmin = np.inf
        zmax = -np.inf
        for j in range(k):
            p = nbr[i, j]
            mx += xyz[p, 0]
            my += xyz[p, 1]
            mz += xyz[p, 2]
            zmin = min(zmin, xyz[p, 2])
            zmax = max(zmax, xyz[p, 2])
        mx /= k
        my /= k
        mz /= k
        a00 = a01 = a02 = a11 = a12 = a22 = 0.0
        for j in range(k):
            p = nbr[i, j]
            dx = xyz[p, 0] - mx
            dy = xyz[p, 1] - my
            dz = xyz[p, 2] - mz
            a00 += dx * dx
            a01 += dx * dy
            a02 += dx * dz
            a11 += dy * dy
            a12 += dy * dz
            a22 += dz * dz
        a00 /= k
        a01 /= k
        a02 /= k
        a11 /= k
        a12 /= k
        a22 /= k
        q = (a00 + a11 + a22) / 3.0
        p1 = a01 * a01 + a02 * a02 + a12 * a12
        p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
        pp = math.sqrt(p2 / 6.0)
        if pp < 1e-30:
            l1 = l2 = l3 = q
        else:
            b00, b11, b22 = (a00 - q) / pp, (a11 - q) / pp, (a22 - q) / pp
            b01, b02, b12 = a01 / pp, a02 / pp, a12 / pp
            r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
            r = min(max(r, -1.0), 1.0)
            phi = math.acos(r) / 3.0
            l1 = q + 2.0 * pp * math.cos(phi)
            l3 = q + 2.0 * pp * math.cos(phi + 2.0 * math.pi / 3.0)
            l2 = 3.0 * q - l1 - l3
        l1 = max(l1, 0.0)
        l2 = max(l2, 0.0)
        l3 = max(l3, 0.0)
        # normal: eigenvector of the smallest eigenvalue
        r0x, r0y, r0z = a00 - l3, a01, a02
        r1x, r1y, r1z = a01, a11 - l3, a12
        r2x, r2y, r2z = a02, a12, a22 - l3
        best = 0.0
        nz = 0.0
        for c in range(3):
            if c == 0:
                cx, cy, cz = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
            elif c == 1:
                cx, cy, cz = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
            else:
                cx, cy, cz = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
            norm2 = cx * cx + cy * cy + cz * cz
            if norm2 > best:
                best = norm2
                nz = cz / math.sqrt(norm2)
        den = max(l1, 1e-12)
        out[i, 0] = (l1 - l2) / den
        out[i, 1] = (l2 - l3) / den
        out[i, 2] = l3 / den
        out[i, 3] = 1.0 - abs(nz)
        out[i, 4] = min(max(zmax - zmin, 0.0), 4.0)
        out[i, 5] = min(max(xyz[i, 2] - zmin, 0.0), 4.0)
    return out


@dataclass
class Prepared:
    """One tile ready for the network (numpy). Level 0 is the tile's points in their order."""

    xyz: list[np.ndarray]
    neighbors: list[np.ndarray]
    pool: list[np.ndarray]
    up: list[np.ndarray]
    sub: list[np.ndarray]
    radius: list[float]
    features: np.ndarray
    labels: list[np.ndarray] | None = None
    #: set by ``merge_tiles``: per level, the offsets of each tile's points (tiles + 1,), and each
    #: point's own tile radius; the network then keeps GSS and attention within a tile
    tile_offsets: list[np.ndarray] | None = None
    radius_points: list[np.ndarray] | None = None
    #: the checkpoint forest's class probabilities of the tile's core points (``Predictor.prepare_tile``)
    forest_probs: np.ndarray | None = None
    #: the core points' height above the DTM and whether each is a last return, when ``Predictor.tally`` counts
    #: the collapse guard's evidence as the tiles run (``inference.fallback``)
    core_evidence: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def n_points(self) -> int:
        return len(self.xyz[0])


def prepare(block: np.ndarray, stages: int, k: int, ratio: int, labels: np.ndarray | None = None,
            seed: int = 0, method: str = "ids", feature_set: str = "v2", scale: float | None = None,
            hag: np.ndarray | None = None) -> Prepared:
    """Features, the IDS chain of ``stages - 1`` down-samplings and per-level labels of a tile.

    ``hag`` ((n,) metres above the DTM) is needed by the DTM feature sets (``DTM_FEATURE_SETS``).
    """
    xyz = np.stack([block["x"], block["y"], block["z"]], axis=1)
    xyz = (xyz - xyz.min(axis=0)).astype(np.float32) if len(xyz) else xyz.astype(np.float32)
    # points far below the DTM (low noise) are labelled but never context (models.chain's docstring)
    below = None if hag is None else np.asarray(hag) < -LOW_NOISE_DEPTH
    chain = build_chain(xyz, ratios=(ratio,) * (stages - 1), k=k, method=method, seed=seed, ids=block["index"],
                        exclude=below)
    radius = []
    for lvl, nbr in enumerate(chain.neighbors):
        pts = chain.xyz[lvl]
        far = np.linalg.norm(pts[nbr[:, -1]] - pts, axis=1) if len(pts) else np.ones(1)
        radius.append(float(max(np.median(far), 1e-3)))
    per_level = None
    if labels is not None:
        per_level = [np.asarray(labels, dtype=np.int64)]
        for sub in chain.sub:
            per_level.append(per_level[-1][sub])
    return Prepared(chain.xyz, chain.neighbors[:stages], chain.pool, chain.up, chain.sub, radius[:stages],
                    point_features(block, feature_set, chain.neighbors[0], scale, hag), per_level)


def to_tensors(p: Prepared, device: str = "cpu") -> dict:
    import torch

    def t(a, dtype=None):
        return torch.as_tensor(a, dtype=dtype, device=device)

    out = {
        "xyz": [t(x, torch.float32) for x in p.xyz],
        "neighbors": [t(n, torch.long) for n in p.neighbors],
        "pool": [t(x, torch.long) for x in p.pool],
        "up": [t(x, torch.long) for x in p.up],
        "radius": p.radius,
        "features": t(p.features, torch.float32),
        "labels": [t(x, torch.long) for x in p.labels] if p.labels is not None else None,
    }
    if p.tile_offsets is not None:
        out["tile_offsets"] = [torch.as_tensor(o) for o in p.tile_offsets]  # stays on the CPU (slicing)
        out["radius"] = [t(r, torch.float32) for r in p.radius_points]
    return out


def merge_tiles(parts: list[Prepared]) -> Prepared:
    """Several tiles as one network input that gives each tile the output it gets alone.

    Per-point layers do not mix points; the tile-wide parts (each level's radius, GSS, global
    attention, scene head) are kept per tile through ``tile_offsets`` and ``radius_points``.
    A GPU runs one large batch faster than several small ones.
    """
    merged = merge(parts)
    levels = len(parts[0].xyz)
    merged.tile_offsets = [np.cumsum([0] + [len(p.xyz[lvl]) for p in parts]) for lvl in range(levels)]
    merged.radius_points = [
        np.concatenate([np.full(len(p.xyz[lvl]), p.radius[lvl], np.float32) for p in parts])
        for lvl in range(len(parts[0].radius))
    ]
    return merged


def merge(parts: list[Prepared]) -> Prepared:
    """Several prepared crops as one input (indices offset per level): a batch for BatchNorm.

    The per-level point sets are concatenated, so GSS and the global attention see the crops'
    bottleneck points together; per-point layers are unaffected.
    """
    if len(parts) == 1:
        return parts[0]
    levels = len(parts[0].xyz)
    off = [np.cumsum([0] + [len(p.xyz[lvl]) for p in parts[:-1]]) for lvl in range(levels)]

    def cat_idx(get, lvl_of_values):
        return [np.concatenate([get(p)[lvl] + off[lvl_of_values(lvl)][i] for i, p in enumerate(parts)])
                for lvl in range(len(get(parts[0])))]

    return Prepared(
        xyz=[np.concatenate([p.xyz[lvl] for p in parts]) for lvl in range(levels)],
        neighbors=cat_idx(lambda p: p.neighbors, lambda lvl: lvl),
        pool=cat_idx(lambda p: p.pool, lambda lvl: lvl),
        up=cat_idx(lambda p: p.up, lambda lvl: lvl + 1),
        sub=cat_idx(lambda p: p.sub, lambda lvl: lvl),
        radius=[float(np.mean([p.radius[lvl] for p in parts])) for lvl in range(len(parts[0].radius))],
        features=np.concatenate([p.features for p in parts]),
        labels=[np.concatenate([p.labels[lvl] for p in parts]) for lvl in range(levels)]
        if parts[0].labels is not None else None,
    )
