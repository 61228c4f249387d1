"""Seams of a per-file catalog: labels of the six adjacent IGN tiles, per file with the neighbours as
context, against the same six merged into one cloud, and against each file run alone.

    python benchmarks/catalog_seams.py [--weights W] [--out benchmarks/results/catalog_seams.json]

Agreement is per point (same class written); "border" points lie within 1 m of their file's box edge.

With ``--filter METHODS`` (e.g. ``elm,dtm``; a comma list runs each method alone) it counts instead the points
whose ``fgcloud filter --method M`` class differs per file vs merged (docs/filter.md, "Exactness across a
catalog's files"): on the IGN grid with noise injected in each file (``--inject``, as the tests do), or on a
real file cut into ``--parts`` x ``--parts`` adjacent tiles (``--cut FILE``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import laspy
import numpy as np

from fgcloud.filtering.inject import inject_in_box, write_like

REPO = Path(__file__).resolve().parents[1]
GRID = REPO.parent / "shared" / "data" / "als" / "ign" / "tiles_770500_6277500"


def fg(*args) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "fgcloud", *map(str, args)], check=True, cwd=REPO)
    return time.perf_counter() - t


def catalog_files(folder: Path, cut: Path | None, parts: int, inject: bool) -> list[Path]:
    """The catalog's files in ``folder``: the IGN grid (noise injected inside each box with ``inject``, seed = the
    file's rank), or ``cut`` split into parts x parts tiles."""
    if cut is not None:
        las = laspy.read(cut)
        xyz = np.stack([las.x, las.y, las.z], axis=1)
        lo, hi = np.floor(xyz.min(axis=0)), np.ceil(xyz.max(axis=0))
        step = np.ceil((hi - lo)[:2] / parts)
        ij = np.minimum(((xyz[:, :2] - lo[:2]) // step).astype(int), parts - 1)
        for i in range(parts):
            for j in range(parts):
                m = (ij[:, 0] == i) & (ij[:, 1] == j)
                if m.any():
                    write_like(folder / f"tile_{i}_{j}.las", xyz[m], cut)
        return sorted(folder.glob("tile_*.las"))
    for k, p in enumerate(sorted(GRID.glob("*.laz"))):
        las = laspy.read(p)
        xyz = np.stack([las.x, las.y, las.z], axis=1)
        write_like(folder / p.name, inject_in_box(xyz, seed=k) if inject else xyz, p)
    return sorted(folder.glob("*.laz"))


def filter_seams(methods: str, cut: Path | None, parts: int, inject: bool) -> dict:
    """Per method: points, noise points merged, points whose class differs per file vs merged."""
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "src").mkdir()
        files = catalog_files(tmp / "src", cut, parts, inject)
        for method in methods.split(","):
            per, merged = tmp / f"per_{method}", tmp / f"merged_{method}.laz"
            per.mkdir()
            fg("filter", "-q", *files, "-o", per, "--catalog", "per-file", "--method", method)
            fg("filter", "-q", *files, "-o", merged, "--catalog", "merge", "--method", method)
            a = np.concatenate([np.asarray(laspy.read(per / f.name).classification) for f in files])
            b = np.asarray(laspy.read(merged).classification)
            res[method] = {"points": int(len(a)), "noise_merged": int((b != 1).sum()), "differ": int((a != b).sum())}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--filter", default=None, help="methods: per-file vs merged filter classes instead of segment")
    ap.add_argument("--inject", action="store_true", help="--filter on the IGN grid: inject noise in each file")
    ap.add_argument("--cut", type=Path, default=None, help="--filter on this real file cut into adjacent tiles")
    ap.add_argument("--parts", type=int, default=2)
    args = ap.parse_args()
    if args.filter:
        res = filter_seams(args.filter, args.cut, args.parts, args.inject)
        print(json.dumps(res, indent=1))
        if args.out:
            Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
        return
    tiles = sorted(GRID.glob("*.laz"))
    w = ["--weights", args.weights] if args.weights else []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        times = {"per_file": fg("segment", "-q", *tiles, "-o", tmp / "cat", *w),
                 "merged": fg("segment", "-q", *tiles, "-o", tmp / "merged.laz", "--catalog", "merge", *w)}
        t = time.perf_counter()
        for p in tiles:
            fg("segment", "-q", p, "-o", tmp / f"alone_{p.name}", *w)
        times["alone"] = time.perf_counter() - t
        merged = np.asarray(laspy.read(tmp / "merged.laz").classification)
        cat, alone, truth, border = [], [], [], []
        for p in tiles:
            las = laspy.read(p)
            x, y = np.asarray(las.x), np.asarray(las.y)
            edge = np.minimum.reduce([x - x.min(), x.max() - x, y - y.min(), y.max() - y]) < 1.0
            border.append(edge)
            truth.append(np.asarray(las.classification))
            cat.append(np.asarray(laspy.read(tmp / "cat" / p.name).classification))
            alone.append(np.asarray(laspy.read(tmp / f"alone_{p.name}").classification))
        cat, alone, truth, border = map(np.concatenate, (cat, alone, truth, border))

        def agree(a, b, mask):
            return float((a[mask] == b[mask]).mean())

        res = {"points": int(len(merged)), "border_points": int(border.sum()), "seconds": times}
        for name, labels in (("per_file", cat), ("alone", alone)):
            res[name] = {"vs_merged": agree(labels, merged, np.ones_like(border)),
                         "vs_merged_border": agree(labels, merged, border),
                         "vs_merged_inside": agree(labels, merged, ~border)}
        scored = np.isin(truth, (2, 3, 4, 5, 6))
        for name, labels in (("merged", merged), ("per_file", cat), ("alone", alone)):
            veg = lambda c: np.where(np.isin(c, (3, 4, 5)), 5, c)  # noqa: E731
            res.setdefault("errors_near_border", {})[name] = 1 - agree(veg(labels), veg(truth), border & scored)
    print(json.dumps(res, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
