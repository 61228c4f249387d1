"""From points to network inputs, on the CPU: features, the sampling chain, per-level labels.

``prepare`` is what the streaming engine's worker threads run for tile k+1 while the network runs
tile k; its result is plain numpy, turned into tensors by ``to_tensors`` on the compute device.

Features (``FEATURES``), per point, computed from the tile alone:
  intensity      intensity / (95th percentile of the tile's intensity + 1), clipped to [0, 4]
  return_ratio   return_number / number_of_returns (1 when unknown)
  num_returns    number_of_returns / 5, clipped to [0, 1.4]
  hag            height above the lowest point of its 10 m grid cell, / 10 m (a ground proxy)
  z              (z - 1st percentile of the tile's z) / 50 m
Coordinates enter the network as neighbour offsets only (translation invariant).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgcloud.sampling.chain import build_chain

FEATURES = ("intensity", "return_ratio", "num_returns", "hag", "z")
HAG_CELL = 10.0


def point_features(block: np.ndarray) -> np.ndarray:
    """(n, 5) float32 features of a BLOCK_DTYPE array (see the module docstring)."""
    n = len(block)
    out = np.zeros((n, len(FEATURES)), dtype=np.float32)
    if n == 0:
        return out
    inten = block["intensity"].astype(np.float32)
    out[:, 0] = np.clip(inten / (np.percentile(inten, 95) + 1.0), 0, 4)
    rn = block["return_number"].astype(np.float32)
    nr = block["number_of_returns"].astype(np.float32)
    out[:, 1] = np.where(nr > 0, rn / np.maximum(nr, 1), 1.0)
    out[:, 2] = np.clip(nr / 5.0, 0, 1.4)
    z = block["z"].astype(np.float64)
    cx = np.floor(block["x"] / HAG_CELL).astype(np.int64)
    cy = np.floor(block["y"] / HAG_CELL).astype(np.int64)
    key = (cx - cx.min()) * (cy.max() - cy.min() + 1) + (cy - cy.min())
    _, inv = np.unique(key, return_inverse=True)
    zmin = np.full(inv.max() + 1, np.inf)
    np.minimum.at(zmin, inv, z)
    out[:, 3] = ((z - zmin[inv]) / HAG_CELL).astype(np.float32)
    out[:, 4] = ((z - np.percentile(z, 1)) / 50.0).astype(np.float32)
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

    @property
    def n_points(self) -> int:
        return len(self.xyz[0])


def prepare(block: np.ndarray, stages: int, k: int, ratio: int, labels: np.ndarray | None = None,
            seed: int = 0, method: str = "ids") -> Prepared:
    """Features, the IDS chain of ``stages - 1`` down-samplings and per-level labels of a tile."""
    xyz = np.stack([block["x"], block["y"], block["z"]], axis=1)
    xyz = (xyz - xyz.min(axis=0)).astype(np.float32) if len(xyz) else xyz.astype(np.float32)
    chain = build_chain(xyz, ratios=(ratio,) * (stages - 1), k=k, method=method, seed=seed)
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
                    point_features(block), per_level)


def to_tensors(p: Prepared, device: str = "cpu") -> dict:
    import torch

    def t(a, dtype=None):
        return torch.as_tensor(a, dtype=dtype, device=device)

    return {
        "xyz": [t(x, torch.float32) for x in p.xyz],
        "neighbors": [t(n, torch.long) for n in p.neighbors],
        "pool": [t(x, torch.long) for x in p.pool],
        "up": [t(x, torch.long) for x in p.up],
        "radius": p.radius,
        "features": t(p.features, torch.float32),
        "labels": [t(x, torch.long) for x in p.labels] if p.labels is not None else None,
    }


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
