"""The chain's self k-NN: ``spatial.gridknn.knn_self`` beside pykdtree (``spatial.knn.knn``), same points, one run.

    python benchmarks/knn.py > benchmarks/results/knn.json

For each file, its first 5x10^5 points (tile-relative float32, as ``prepare`` hands them on) and every fourth of
them (level 1 of the chain): seconds for k = 16, median of --repeat, and the grid's figure at several
``POINTS_PER_COLUMN``. Distances are checked equal to pykdtree's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import laspy
import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
FILES = ("bench/bcts/bcts_1.laz", "als/ign/test_semis_2023_0292_6833_LA93_IGN69.laz",
         "als/us/hawaii_5QKB020880_crop300m.laz", "als/nl/ahn_2386_9702.laz")


def median_time(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main() -> None:
    from fgcloud.spatial import gridknn
    from fgcloud.spatial.knn import knn

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--points", type=int, default=500_000)
    ap.add_argument("--columns", default="8,16,32,64", help="POINTS_PER_COLUMN values to time")
    args = ap.parse_args()
    default = gridknn.POINTS_PER_COLUMN
    gridknn.knn_self(np.random.default_rng(0).random((5000, 3)).astype(np.float32), 16)  # compile / load
    rows = []
    for rel in FILES:
        las = laspy.read(DATA / rel)
        n = min(args.points, len(las.x))
        xyz = np.stack([np.asarray(las.x)[:n], np.asarray(las.y)[:n], np.asarray(las.z)[:n]], axis=1)
        xyz = np.ascontiguousarray((xyz - xyz.min(axis=0)).astype(np.float32))
        for level, pts in (("0", xyz), ("1", np.ascontiguousarray(xyz[::4]))):
            row = {"file": rel, "level": level, "points": len(pts),
                   "pykdtree_s": median_time(lambda p=pts: knn(p, p, 16), args.repeat), "grid_s": {}}
            for ppc in (int(c) for c in args.columns.split(",")):
                gridknn.POINTS_PER_COLUMN = ppc
                row["grid_s"][ppc] = median_time(lambda p=pts: gridknn.knn_self(p, 16), args.repeat)
            gridknn.POINTS_PER_COLUMN = default
            row["equal_distances"] = bool((gridknn.knn_self(pts, 16)[0] == knn(pts, pts, 16)[0]).all())
            row["ratio_at_default"] = row["pykdtree_s"] / row["grid_s"][default]
            rows.append(row)
            print(f"{rel} level {level} {len(pts)} pts: pykdtree {row['pykdtree_s']:.3f} s, grid "
                  + ", ".join(f"{c}: {t:.3f}" for c, t in row["grid_s"].items())
                  + f" s; {row['ratio_at_default']:.1f}x at {default}", file=sys.stderr)
    print(json.dumps({"repeat": args.repeat, "default_points_per_column": default, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
