"""Scores of one or more weights files on every labelled ALS file of ../shared/data, file by file.

    python experiments/eval_density.py [--weights W ...] [--json OUT]

For each file: its density (points per m² over occupied cells, as the tiling computes it), OA,
IoU of ground / vegetation / building (NaN where the file has none) and their mean over the
classes the file has. The shipped model was trained on 8-35 pt/m² IGN tiles; most files below
are sparser or from other surveys, which is what this table is for.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from fgcloud.evaluation.metrics import evaluate_clouds
from fgcloud.io import open_cloud
from fgcloud.models.weights import load_model
from fgcloud.tiling.tiled import TiledCloud, workdir_for

ALS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "als"
SHIPPED = Path(__file__).resolve().parents[1] / "src" / "fgcloud" / "weights" / "fgnet-v0-ign.pt"
FILES = [
    ("validation 77060_627755", "ign/tiles_770500_6277500/test_data_77060_627755_LA93_IGN69.laz"),
    ("validation 77060_627760", "ign/tiles_770500_6277500/test_data_77060_627760_LA93_IGN69.laz"),
    ("myria3d toy tile", "ign/870000_6618000.subset.50mx100m.las"),
    ("St_Barth", "ign/St_Barth_RGAF09_UTM20N_IGN_1988_SB_subset_100m.laz"),
    ("IGN 2023 (thinned)", "ign/test_semis_2023_0292_6833_LA93_IGN69.laz"),
    ("IGN 2022 (thinned)", "ign/Semis_2022_0906_6665_LA93_IGN69_ok.laz"),
    ("IGN 2021 (thinned, cropped)", "ign/test_semis_2021_0382_6565_LA93_IGN69_cropped.laz"),
    ("Autzen", "pdal/autzen_class.las"),
    ("sample_c", "pdal/sample_c.las"),
    ("warsaw_small", "pdal/warsaw_small.las"),
    ("mvk-thin", "pdal/mvk-thin.las"),
]
CLASSES = ("ground", "vegetation", "building")


def density(path: Path) -> float:
    with TiledCloud([open_cloud(path)], workdir_for(None)) as tiled:
        tiled.decode()
        return tiled.surface_density()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", nargs="+", default=[str(SHIPPED)])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    rows = []
    for name, rel in FILES:
        path = ALS / rel
        if not path.exists():
            continue
        row = {"file": name, "path": rel, "density": round(density(path), 2)}
        for w in args.weights:
            model, cmap, _ = load_model(w)
            res = evaluate_clouds(model, cmap, [open_cloud(path)])
            iou = {c: res["per_class"][c]["iou"] if res["per_class"][c]["points"] else math.nan for c in CLASSES}
            present = [v for v in iou.values() if not math.isnan(v)]
            row[Path(w).name] = {"oa": res["oa"], "iou": iou, "miou": sum(present) / len(present)}
        rows.append(row)
        cells = "  ".join(f"{Path(w).name}: mIoU {row[Path(w).name]['miou']:.3f} OA {row[Path(w).name]['oa']:.3f} "
                          + "/".join(f"{v:.2f}" for v in row[Path(w).name]["iou"].values()) for w in args.weights)
        print(f"{name:30s} {row['density']:6.1f} pt/m²  {cells}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
