"""``fgcloud stats``: one streaming pass over a file, memory bounded whatever its size.

Density is measured by the caller's estimator (``density``: the CLI passes the tiler's,
``tiling.tiled.histogram_density`` on the tiler's grid, which lives above this layer), fed every point's
xy in metres (through the CRS units) in the same pass: one figure for stats, ``segment``'s domain
warning and the model cards. Exact duplicates (same integer X, Y, Z) are counted
through hash buckets spilled to disk (at least 16, and one per 2^19 points of the header's count), so they
need memory proportional to a bucket only: about 25 MB whatever the file size.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from fgcloud.classes import class_name
from fgcloud.io import PointCloud, provenance

DUPLICATE_BUCKETS = 16
BUCKET_POINTS = 2**19
MAX_BUCKETS = 16384


@dataclass
class _Range:
    lo: float = math.inf
    hi: float = -math.inf
    seen: bool = False

    def update(self, values: np.ndarray) -> None:
        if values.size == 0:
            return
        finite = values[np.isfinite(values)] if values.dtype.kind == "f" else values
        if finite.size:
            self.lo = min(self.lo, float(finite.min()))
            self.hi = max(self.hi, float(finite.max()))
            self.seen = True

    def to_list(self) -> list[float] | None:
        return [self.lo, self.hi] if self.seen else None


class DensityEstimate(Protocol):
    """What ``file_stats`` feeds a density estimator: the points' xy in metres, chunk by chunk."""

    def add(self, x: np.ndarray, y: np.ndarray) -> None: ...

    def value(self) -> float: ...


def _open_files_allowed(wanted: int) -> int:
    """``wanted`` bucket files, raising this process's soft limit on open files towards its hard limit when
    needed (the soft limit is often 1,024); fewer buckets, each larger, when the hard limit is lower."""
    import resource

    spare = 64  # the interpreter's own files, the input, the work folder's lock
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if wanted + spare > soft:
        target = wanted + spare if hard == resource.RLIM_INFINITY else min(wanted + spare, hard)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):
            pass
    return max(1, min(wanted, soft - spare))


class _Duplicates:
    """Counts points whose integer X/Y/Z repeat an earlier point's, via on-disk hash buckets."""

    def __init__(self, workdir: Path, point_count: int) -> None:
        n_buckets = _open_files_allowed(min(MAX_BUCKETS, max(DUPLICATE_BUCKETS, -(-point_count // BUCKET_POINTS))))
        self.paths = [workdir / f"dup_{b:04d}.bin" for b in range(n_buckets)]
        self.files = [open(p, "wb") for p in self.paths]

    def add(self, X: np.ndarray, Y: np.ndarray, Z: np.ndarray) -> None:
        xyz = np.empty((len(X), 3), dtype=np.int32)
        xyz[:, 0], xyz[:, 1], xyz[:, 2] = X, Y, Z
        h = (X.astype(np.uint64) * np.uint64(73856093)) ^ (Y.astype(np.uint64) * np.uint64(19349663)) ^ (
            Z.astype(np.uint64) * np.uint64(83492791)
        )
        bucket = (h % np.uint64(len(self.files))).astype(np.int64)
        xyz = xyz[np.argsort(bucket, kind="stable")]
        ends = np.cumsum(np.bincount(bucket, minlength=len(self.files)))
        for f, start, end in zip(self.files, ends - np.diff(ends, prepend=0), ends, strict=True):
            if end > start:
                f.write(xyz[start:end].tobytes())

    def count(self) -> int:
        for f in self.files:
            f.close()
        dup = 0
        for p in self.paths:
            rows = np.fromfile(p, dtype=np.int32).reshape(-1, 3)
            if len(rows):
                # two sort keys (X|Y packed in 64 bits, Z) are much faster than np.unique(axis=0)
                xy = (rows[:, 0].astype(np.int64) << 32) | (rows[:, 1].astype(np.int64) & 0xFFFFFFFF)
                order = np.lexsort((rows[:, 2], xy))
                xy, z = xy[order], rows[order, 2]
                dup += int(((xy[1:] == xy[:-1]) & (z[1:] == z[:-1])).sum())
            p.unlink()
        return dup


def file_stats(cloud: PointCloud, *, duplicates: bool = True, chunk_points: int = 1_000_000,
               density: Callable[[np.ndarray, np.ndarray], DensityEstimate] | None = None) -> dict:
    """Statistics of one file, in one streaming pass. See the module docstring for conventions.

    density : made with the header's xy box in metres, ``(mins (2,), maxs (2,))``, and fed the points; None
        leaves ``density`` null (``density_note``: "not measured")."""
    h = cloud.header
    crs = cloud.crs
    dims = list(h.point_format.dimension_names)
    # every Extra Bytes VLR's dimensions: laspy reads the first VLR's only (IGN writes two), and names the bytes
    # it leaves 'ExtraBytes', as it names bytes no VLR describes
    extra = cloud.layout.extra_names()
    if cloud.layout.extra_bytes > cloud.layout.described_extra_bytes:
        extra.append("ExtraBytes")
    has_rgb = "red" in dims
    classes = np.zeros(256, dtype=np.int64)
    returns = np.zeros(16, dtype=np.int64)
    mins = np.full(3, np.inf)
    maxs = np.full(3, -np.inf)
    ranges = {name: _Range() for name in ("intensity", "gps_time", "red", "green", "blue") if name in dims}
    metres = crs.metres_per_unit
    occupied = None
    if metres and density is not None:
        occupied = density(np.asarray(h.mins[:2], float) * metres, np.asarray(h.maxs[:2], float) * metres)
    n = 0
    from fgcloud.workdir import WorkFolder

    with WorkFolder() as tmp:
        dup = _Duplicates(Path(tmp), cloud.point_count) if duplicates else None
        for chunk in cloud.chunks(chunk_points):
            n += len(chunk)
            x, y, z = np.asarray(chunk.x), np.asarray(chunk.y), np.asarray(chunk.z)
            mins = np.minimum(mins, [x.min(), y.min(), z.min()])
            maxs = np.maximum(maxs, [x.max(), y.max(), z.max()])
            classes += np.bincount(np.asarray(chunk.classification, dtype=np.int64), minlength=256)[:256]
            returns += np.bincount(np.asarray(chunk.return_number, dtype=np.int64), minlength=16)[:16]
            for name, r in ranges.items():
                r.update(np.asarray(chunk[name]))
            if occupied is not None:
                occupied.add(x * metres, y * metres)
            if dup is not None:
                dup.add(np.asarray(chunk.X), np.asarray(chunk.Y), np.asarray(chunk.Z))
        n_dup = dup.count() if dup is not None else None
    measured = occupied.value() if occupied is not None and n else None
    return {
        "file": cloud.name,
        "format": cloud.format + (" (COPC)" if cloud.is_copc else ""),
        "version": str(h.version),
        "point_format": h.point_format.id,
        "points": n,
        "header_points": cloud.point_count,
        "bounds": {"min": mins.tolist() if n else None, "max": maxs.tolist() if n else None},
        "scales": [float(s) for s in h.scales],
        "offsets": [float(o) for o in h.offsets],
        "crs": {
            "name": crs.name,
            "epsg": crs.epsg,
            "unit": crs.unit,
            "metres_per_unit": crs.metres_per_unit,
            "problem": crs.problem,
        },
        "density": measured,
        "density_note": _density_note(measured, n, metres),
        "classes": {str(c): int(v) for c, v in enumerate(classes) if v},
        "class_names": {str(c): class_name(c) for c, v in enumerate(classes) if v},
        "returns": {str(r): int(v) for r, v in enumerate(returns) if v},
        "ranges": {name: r.to_list() for name, r in ranges.items()},
        "has_rgb": has_rgb,
        "extra_dims": extra,
        "vlrs": len(h.vlrs),
        "evlrs": len(h.evlrs or []),
        "duplicates": n_dup,
        "generating_software": str(h.generating_software),
        "provenance": provenance.find(list(h.vlrs) + list(h.evlrs or [])),  # fgcloud's VLR (io/provenance.py)
    }


def _density_note(measured: float | None, n: int, metres: float | None) -> str | None:
    """Why ``density`` is null, if it is."""
    if measured is not None:
        return None
    if not n:
        return "no points"
    return "coordinates in degrees" if not metres else "not measured"
