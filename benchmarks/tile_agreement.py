"""Segmentation with two tile sizes: share of points with the same label, and where they differ.

    python benchmarks/tile_agreement.py FILE [--tiles 500000 150000] [--weights W]

Reports the agreement, and the disagreement rate for points within 10 m of a tile border of
either run vs the rest (if the halo works, borders are not worse than the interior).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import laspy
import numpy as np

from fgcloud.inference.segment import SegmentRun, run_segment
from fgcloud.io import open_cloud
from fgcloud.tiling.tiled import TiledCloud, workdir_for


def border_distance(path: Path, tile_points: int) -> np.ndarray:
    """xy distance of every point to the border of its tile's core rectangle (inf on outer edges)."""
    tiled = TiledCloud.build([open_cloud(path)], workdir_for(None), tile_points=tile_points, halo=0.0)
    dist = np.full(tiled.n_points, np.inf)
    for t in tiled.tiles:
        core, _ = t.load()
        xmin, xmax, ymin, ymax = t.bounds
        d = np.min(np.abs(np.stack([core["x"] - xmin, xmax - core["x"], core["y"] - ymin, ymax - core["y"]])), axis=0)
        dist[core["index"]] = d
    tiled.cleanup()
    return dist


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file", type=Path)
    ap.add_argument("--tiles", type=int, nargs=2, default=[500_000, 150_000])
    ap.add_argument("--weights")
    args = ap.parse_args()
    preds = []
    with tempfile.TemporaryDirectory() as tmp:
        for tp in args.tiles:
            out = Path(tmp) / f"s{tp}.laz"
            rep = run_segment([open_cloud(args.file)], str(out),
                              SegmentRun(weights=args.weights, device="cpu", tile_points=tp, write="extra-dim"))
            preds.append((np.asarray(laspy.read(out)["pred_class"]), rep.tiles))
    same = preds[0][0] == preds[1][0]
    near = np.minimum(border_distance(args.file, args.tiles[0]), border_distance(args.file, args.tiles[1])) < 10.0
    res = {"file": str(args.file), "points": int(len(same)), "tiles": [p[1] for p in preds],
           "tile_points": args.tiles, "agreement": float(same.mean()),
           "disagreement_near_borders": float((~same[near]).mean()) if near.any() else None,
           "disagreement_interior": float((~same[~near]).mean()) if (~near).any() else None,
           "points_near_borders": int(near.sum())}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
