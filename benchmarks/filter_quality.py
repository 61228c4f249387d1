"""Noise-detection quality of fgcloud's filter beside Open3D's radius + statistical pair.

Two kinds of truth, on real files from ../shared/data:
  (a) real labelled noise: IGN class 65, ASPRS class 7 (St_Barth);
  (b) synthetic gross outliers injected into real tiles: isolated points uniform in the tile's
      box, and points floating 5-50 m above the surface (0.1% of the points each).
Prints a markdown table of precision / recall / rejected share per file and method.

    python benchmarks/filter_quality.py [--seed 0] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import laspy
import numpy as np

from fgcloud.filtering import FilterConfig, auto_radius, filter_array

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
FILES = {
    "St_Barth (class 7)": ("als/ign/St_Barth_RGAF09_UTM20N_IGN_1988_SB_subset_100m.laz", (7,)),
    "IGN 2021 cropped (class 65)": ("als/ign/test_semis_2021_0382_6565_LA93_IGN69_cropped.laz", (65,)),
    "IGN extra-bytes (class 65)": ("als/ign/las_with_several_extra_byte_bloc.laz", (65,)),
    "IGN 77055_627760 tile": ("als/ign/tiles_770500_6277500/test_data_77055_627760_LA93_IGN69.laz", ()),
    "bcts_1 forest": ("bench/bcts/bcts_1.laz", ()),
}


def surface_density(xy: np.ndarray) -> float:
    """Points per m² over occupied 2 m cells (the same idea as TiledCloud.surface_density)."""
    cells = np.unique(np.floor(xy / 2.0).astype(np.int64), axis=0)
    return len(xy) / (len(cells) * 4.0)


def inject(xyz: np.ndarray, rng: np.random.Generator, share: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """Append isolated and floating outliers; returns (all points, is_synthetic)."""
    n = max(int(len(xyz) * share), 5)
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    isolated = rng.uniform(lo, hi + [0, 0, 30], size=(n, 3))
    pick = rng.integers(0, len(xyz), n)
    floating = xyz[pick] + np.c_[rng.normal(0, 2, (n, 2)), rng.uniform(5, 50, n)]
    extra = np.concatenate([isolated, floating])
    return np.concatenate([xyz, extra]), np.r_[np.zeros(len(xyz), bool), np.ones(len(extra), bool)]


def fgcloud_noise(xyz: np.ndarray, cfg: FilterConfig) -> np.ndarray:
    codes, _, _ = filter_array(xyz, cfg)
    return codes != 0


def open3d_noise(xyz: np.ndarray, radius: float) -> np.ndarray:
    """Open3D radius outlier (nb_points=3 within r) then statistical (20 neighbours, 2 std)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    _, keep1 = pcd.remove_radius_outlier(nb_points=3, radius=radius)
    keep1 = np.asarray(keep1)
    sub = pcd.select_by_index(keep1)
    _, keep2 = sub.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    kept = np.zeros(len(xyz), bool)
    kept[keep1[np.asarray(keep2)]] = True
    return ~kept


def score(pred: np.ndarray, truth: np.ndarray) -> dict:
    tp = int((pred & truth).sum())
    return {
        "precision": tp / max(int(pred.sum()), 1),
        "recall": tp / max(int(truth.sum()), 1),
        "rejected_share": float(pred.mean()),
        "rejected": int(pred.sum()),
        "n_truth": int(truth.sum()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--no-open3d", action="store_true")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    rows = []
    for label, (rel, codes) in FILES.items():
        path = DATA / rel
        if not path.exists():
            print(f"skip {label}: {path} missing")
            continue
        las = laspy.read(path)
        xyz = np.stack([las.x, las.y, las.z], axis=1)
        xyz -= np.floor(xyz.min(axis=0))
        radius = auto_radius(surface_density(xyz[:, :2]))
        cfg = FilterConfig(radius=radius)
        cases = []
        if codes:
            cases.append(("real labelled noise", xyz, np.isin(las.classification, codes)))
        xyz_s, synth = inject(xyz, rng)
        cases.append(("synthetic gross outliers", xyz_s, synth))
        for case, pts, truth in cases:
            methods = {"fgcloud (two-sided)": lambda p: fgcloud_noise(p, cfg),
                       "fgcloud (--upper-only)": lambda p: fgcloud_noise(p, FilterConfig(radius=radius, two_sided=False))}
            if not args.no_open3d:
                methods["Open3D radius+statistical"] = lambda p: open3d_noise(p, radius)
            for name, fn in methods.items():
                t = time.perf_counter()
                pred = fn(pts)
                row = {"file": label, "truth": case, "method": name, "radius": radius,
                       "seconds": time.perf_counter() - t, **score(pred, truth)}
                rows.append(row)
    print("| file | truth (points) | method | r (m) | precision | recall | rejected | share |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['file']} | {r['truth']} ({r['n_truth']}) | {r['method']} | {r['radius']:.2f} | "
              f"{r['precision']:.3f} | {r['recall']:.3f} | {r['rejected']} | {100 * r['rejected_share']:.2f}% |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
