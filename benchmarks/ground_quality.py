"""Ground classification on every labelled ALS file: fgcloud's SMRF beside CSF (lidR's defaults).

    python benchmarks/ground_quality.py [--out benchmarks/results/ground_quality.json] [--only sample_c,0292]
    python benchmarks/ground_quality.py --no-csf --dtm-change   # also the DTM without the plateau rule

``--dtm-change`` computes each DTM a second time with ``plateaus=0`` (``ground/plateaus.py``) and reports the
mean and largest absolute change of the DTM at the file's points, and the cells the rule took for roofs.

Ground IoU with truth = ASPRS class 2 against the classes that are surely not bare earth (3, 4, 5, 6,
17: vegetation, buildings, bridges); in the ISPRS filter-test samples (``de/isprs``) against their class 0
(object), with their mean printed apart. Points of ambiguous classes are not scored: 1 (unclassified; in
AHN it holds vegetation, in St_Barth / lake / Topography ground-level points too), 0, 9 (water: ground
for a DTM, not for the labels), noise (7, 18, 65) and user codes. Both methods see the same points in
metres (feet converted); the SMRF cell comes from the cloud's occupied-cell density, as in
``fgcloud ground``. CSF: the maintained ``cloth-simulation-filter`` package (``pip install
cloth-simulation-filter``), lidR's ``csf()`` defaults (rigidness 1, 500 iterations, time step 0.65,
class threshold 0.5 m, no slope smoothing) with the cloth resolution lidR's 0.5 m, or the SMRF cell
when coarser (a 0.5 m cloth over a 1 km2 tile of 1 pt/m2 takes many minutes and is no better).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from fgcloud.ground import GroundConfig  # noqa: E402
from fgcloud.ground.dtm import dtm_of_points, occupied_density  # noqa: E402
from fgcloud.io import open_cloud  # noqa: E402
from fgcloud.tiling.tiled import metric_factors  # noqa: E402

SHARED = REPO.parent / "shared" / "data" / "als"
NOT_GROUND = (3, 4, 5, 6, 17)
#: the ISPRS filter-test samples label objects 0 (MANIFEST): scored too, and their mean given apart, so that the
#: mean over the other files stays comparable with earlier runs
ISPRS = "de/isprs/"


def load(path: Path):
    cloud = open_cloud(path)
    f = metric_factors(cloud)
    parts = [(np.asarray(r.x) * f[0], np.asarray(r.y) * f[0], np.asarray(r.z) * f[1], np.asarray(r.classification),
              np.asarray(r.return_number), np.asarray(r.number_of_returns)) for r in cloud.chunks()]
    x, y, z, cls, rn, nr = (np.concatenate(a) for a in zip(*parts, strict=True))
    last = (rn >= nr) | (rn == 0) | (nr == 0)
    return x - np.floor(x.min()), y - np.floor(y.min()), z, cls, last


def scores(pred: np.ndarray, cls: np.ndarray, not_ground: tuple[int, ...] = NOT_GROUND) -> dict:
    truth = cls == 2
    scored = truth | np.isin(cls, not_ground)
    tp = int((pred & truth & scored).sum())
    fp = int((pred & ~truth & scored).sum())
    fn = int((~pred & truth & scored).sum())
    return {"iou": tp / max(tp + fp + fn, 1), "precision": tp / max(tp + fp, 1), "recall": tp / max(tp + fn, 1),
            "scored": int(scored.sum())}


def csf_ground(x, y, z, resolution: float = 0.5) -> np.ndarray:
    import CSF

    csf = CSF.CSF()
    csf.params.bSloopSmooth = False
    csf.params.cloth_resolution = resolution
    csf.params.rigidness = 1
    csf.params.interations = 500
    csf.params.time_step = 0.65
    csf.params.class_threshold = 0.5
    csf.setPointCloud(np.c_[x, y, z].astype(np.float64))
    ground, off = CSF.VecInt(), CSF.VecInt()
    csf.do_filtering(ground, off, False)
    out = np.zeros(len(x), dtype=bool)
    out[np.asarray(ground, dtype=np.int64)] = True
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None)
    parser.add_argument("--no-csf", action="store_true")
    files = [p for p in sorted(SHARED.rglob("*.la[sz]")) if "manually_classified" not in p.name]
    rows = []
    parser.add_argument("--set", default="", help="GroundConfig overrides, e.g. 'window=30,slope=0.2'")
    parser.add_argument("--only", default="", help="comma-separated parts of file names: score only those")
    parser.add_argument("--dtm-change", action="store_true", help="also the DTM without the plateau rule")
    parser.add_argument("--csf-raster", action="store_true",
                        help="also `fgcloud ground --method csf` (CSF on the DTM's minimum surface, one cell a particle)")
    args = parser.parse_args()
    if args.only:
        files = [p for p in files if any(part in str(p) for part in args.only.split(","))]
    cfg = GroundConfig(**{k: float(v) for k, v in (kv.split("=") for kv in args.set.split(",") if kv)})
    for path in files:
        x, y, z, cls, last = load(path)
        isprs = ISPRS in path.as_posix()
        not_ground = (0,) if isprs else NOT_GROUND
        if not (cls == 2).any() or not np.isin(cls, not_ground).any():
            continue
        t = time.perf_counter()
        density = occupied_density(x, y)
        dtm = dtm_of_points(x, y, z, cfg, density=density)
        ours = dtm.is_ground(x, y, z, cfg) & last  # as fgcloud ground: a non-last return is never ground
        row = {"file": str(path.relative_to(SHARED)), "points": len(x), "density": density, "cell": dtm.cell,
               "smrf": {**scores(ours, cls, not_ground), "seconds": time.perf_counter() - t},
               "plateau_cells": dtm.plateaus, **({"labels": "isprs: 0 = object"} if isprs else {})}
        if args.dtm_change:
            flat = dtm_of_points(x, y, z, replace(cfg, plateaus=False), density=density)
            change = np.abs(dtm.at(x, y)[0] - flat.at(x, y)[0])
            row["dtm_change"] = {"mean": float(change.mean()), "max": float(change.max()),
                                 "ground_iou_without": scores(flat.is_ground(x, y, z, cfg) & last, cls, not_ground)["iou"]}
        if not args.no_csf:
            t = time.perf_counter()
            ground = csf_ground(x, y, z, max(0.5, dtm.cell))
            row["csf"] = {**scores(ground, cls, not_ground), "seconds": time.perf_counter() - t, "resolution": max(0.5, dtm.cell)}
        if args.csf_raster:
            t = time.perf_counter()
            raster = dtm_of_points(x, y, z, replace(cfg, method="csf"), density=density)
            row["csf_raster"] = {**scores(raster.is_ground(x, y, z, cfg) & last, cls, not_ground),
                                 "seconds": time.perf_counter() - t}
        rows.append(row)
        csf = f"CSF {row['csf']['iou']:.3f} ({row['csf']['seconds']:.1f} s)" if "csf" in row else ""
        change = (f"  roofs {dtm.plateaus} cells, DTM change mean {row['dtm_change']['mean']:.3f} m "
                  f"(IoU without {row['dtm_change']['ground_iou_without']:.3f})" if args.dtm_change else "")
        print(f"{row['file'][:58]:58s} {density:6.1f} pt/m2 cell {dtm.cell:3.1f}  SMRF {row['smrf']['iou']:.3f} "
              f"(P {row['smrf']['precision']:.3f} R {row['smrf']['recall']:.3f}, {row['smrf']['seconds']:.1f} s)  {csf}"
              f"{change}" + (f"  csf raster {row['csf_raster']['iou']:.3f}" if "csf_raster" in row else ""), flush=True)
    for method in ("smrf", "csf", "csf_raster"):
        for name, keep in (("", lambda r: "labels" not in r), ("ISPRS samples: ", lambda r: "labels" in r)):
            values = [r[method]["iou"] for r in rows if method in r and keep(r)]
            if values:
                print(f"{name}{method}: mean ground IoU {np.mean(values):.3f}, median {np.median(values):.3f} "
                      f"over {len(values)} files")
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
