"""fgcloud's eigen-feature kernel (``models.inputs._eigen_kernel``) beside pgeof, on the same k-NN of the same
3.3x10^5 real points (BCTS), in one run: time (median of 5) and how far pgeof's features are from ours.

    pip install pgeof && python experiments/eigen_features.py
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import laspy
import numpy as np
import pgeof

from fgcloud.models.inputs import _eigen_kernel
from fgcloud.spatial.knn import knn

BCTS = Path(__file__).resolve().parents[2] / "shared" / "data" / "bench" / "bcts" / "bcts_3.laz"


def main(points: int = 330_000, k: int = 16, repeat: int = 5) -> None:
    las = laspy.read(BCTS)
    xyz = np.stack([las.x, las.y, las.z], 1)[:points]
    xyz = xyz - xyz.min(0)
    _, nbr = knn(xyz, xyz, k)
    x64, x32 = np.ascontiguousarray(xyz, dtype=np.float64), np.ascontiguousarray(xyz, dtype=np.float32)
    flat = nbr.astype(np.uint32).ravel()
    ptr = (np.arange(len(xyz) + 1) * k).astype(np.uint32)
    runs = {"fgcloud": lambda: _eigen_kernel(x64, nbr), "pgeof": lambda: pgeof.compute_features(x32, flat, ptr)}
    times: dict[str, list[float]] = {name: [] for name in runs}
    out = {name: fn() for name, fn in runs.items()}  # compile / warm up
    for _ in range(repeat):
        for name, fn in runs.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    print({name: round(statistics.median(v), 4) for name, v in times.items()}, f"s for {len(xyz)} points, k = {k}")
    for j, name in enumerate(("linearity", "planarity", "scattering", "verticality")):
        diff = np.abs(out["fgcloud"][:, j] - out["pgeof"][:, j])
        print(f"{name}: |fgcloud - pgeof| median {np.median(diff):.3f}, max {diff.max():.3f}")


if __name__ == "__main__":
    main()
