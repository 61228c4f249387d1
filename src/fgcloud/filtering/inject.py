"""Synthetic noise of the kinds real ALS has, injected into a real cloud (for tests and benchmarks).

Kinds (``KINDS``), each placed against the cloud's own DTM (``fgcloud.ground.dtm.dtm_of_points``) and its
top surface (the highest point of the 10 m cell):

* ``low``: single points 1-30 m under the ground (multipath, a laser hitting through glass or water);
* ``high``: single points 10-60 m above the top surface (birds, clouds, atmospheric returns);
* ``cluster_low``: clusters of 20-200 points 3-30 m under the ground (IGN class 65 reflections);
* ``cluster_high``: clusters of 20-200 points 15-60 m above the top surface.

Clusters are Gaussian blobs, 0.5-2 m across in x-y and 0.3 m in z. Deterministic for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgcloud.ground.dtm import GroundConfig, dtm_of_points, occupied_density

KINDS = ("low", "high", "cluster_low", "cluster_high")


@dataclass(frozen=True)
class Injected:
    """xyz : (n + m, 3) float64, the cloud then the injected points; kind : (n + m,) int8, -1 for a real
    point, else the index in ``KINDS``."""

    xyz: np.ndarray
    kind: np.ndarray

    @property
    def truth(self) -> np.ndarray:
        return self.kind >= 0


def _top_surface(x, y, z, cell: float = 10.0):
    i = np.floor((x - x.min()) / cell).astype(np.int64)
    j = np.floor((y - y.min()) / cell).astype(np.int64)
    ny = int(j.max()) + 1
    top = np.full((int(i.max()) + 1) * ny, -np.inf)
    np.maximum.at(top, i * ny + j, z)

    def at(px, py):
        a = np.clip(np.floor((px - x.min()) / cell).astype(np.int64), 0, int(i.max()))
        b = np.clip(np.floor((py - y.min()) / cell).astype(np.int64), 0, ny - 1)
        return top[a * ny + b]

    return at


def inject_noise(xyz: np.ndarray, seed: int = 0, share: float = 0.0005, clusters: int = 4,
                 kinds: tuple[str, ...] = KINDS) -> Injected:
    """Append noise to ``xyz`` ((n, 3) float64 metres): ``share`` * n single points of each single kind
    (at least 5), and ``clusters`` clusters of each cluster kind, at x-y positions of real points."""
    xyz = np.asarray(xyz, np.float64)
    rng = np.random.default_rng(seed)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    dtm = dtm_of_points(x, y, z, GroundConfig(), occupied_density(x, y))
    top = _top_surface(x, y, z)
    parts, labels = [xyz], [np.full(len(xyz), -1, np.int8)]
    n_single = max(int(len(xyz) * share), 5)
    for kind in kinds:
        if kind not in KINDS:
            raise ValueError(f"unknown noise kind {kind!r}; use {', '.join(KINDS)}")
        k = KINDS.index(kind)
        if kind in ("low", "high"):
            p = xyz[rng.integers(0, len(xyz), n_single)]
            px, py = p[:, 0] + rng.normal(0, 0.5, n_single), p[:, 1] + rng.normal(0, 0.5, n_single)
            if kind == "low":
                pz = dtm.at(px, py)[0] - rng.uniform(1.0, 30.0, n_single)
            else:
                pz = top(px, py) + rng.uniform(10.0, 60.0, n_single)
            pts = np.c_[px, py, pz]
        else:
            blobs = []
            for _ in range(clusters):
                m = int(rng.integers(20, 201))
                c = xyz[rng.integers(0, len(xyz))]
                spread = rng.uniform(0.5, 2.0)
                bx, by = c[0] + rng.normal(0, spread, m), c[1] + rng.normal(0, spread, m)
                if kind == "cluster_low":
                    centre = dtm.at(np.array([c[0]]), np.array([c[1]]))[0][0] - rng.uniform(3.0, 30.0)
                else:
                    centre = top(np.array([c[0]]), np.array([c[1]]))[0] + rng.uniform(15.0, 60.0)
                blobs.append(np.c_[bx, by, centre + rng.normal(0, 0.3, m)])
            pts = np.concatenate(blobs)
        parts.append(pts)
        labels.append(np.full(len(pts), k, np.int8))
    return Injected(np.concatenate(parts), np.concatenate(labels))


def inject_in_box(xyz: np.ndarray, seed: int = 0) -> np.ndarray:
    """The cloud with ``inject_noise``'s points that fall inside its own xy box (a catalog's file keeps its box:
    a point injected past it would be another file's). xyz : (n, 3) float64 map coordinates; returns (n + m', 3)."""
    o = np.floor(xyz.min(axis=0))
    inj = inject_noise(xyz - o, seed=seed)
    lo, hi = xyz.min(axis=0) - o, xyz.max(axis=0) - o
    inside = (inj.kind < 0) | ((inj.xyz[:, :2] >= lo[:2]) & (inj.xyz[:, :2] <= hi[:2])).all(axis=1)
    return inj.xyz[inside] + o


def write_like(path, xyz: np.ndarray, template) -> None:
    """Points (n, 3 map coordinates) as a LAS 1.4 file with the template file's point format and scales, class 1."""
    import laspy

    las = laspy.read(template)
    header = laspy.LasHeader(point_format=las.header.point_format.id, version="1.4")
    header.scales = las.header.scales
    header.offsets = np.floor(xyz.min(axis=0))
    out = laspy.LasData(header)
    out.x, out.y, out.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    out.classification = np.ones(len(xyz), np.uint8)
    out.write(path)
