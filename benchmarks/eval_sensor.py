"""Scores of weights files on the validation files as other sensors would record them.

    python benchmarks/eval_sensor.py --weights W [W ...] [--config configs/multi-country.toml] [--json OUT]

Each validation file of the config is scored as it is and in four variants, written to a temporary
LAS file that keeps every other attribute:

- ``single``: every return is 1 of 1 (a single-return sensor, or a file whose returns were lost);
- ``no-intensity``: intensity 0 everywhere (a sensor or export without it);
- ``intensity-8bit``: intensity divided by 256 (a producer that stores 8-bit intensities in the 16-bit field);
- ``thin-10``: one point in ten kept, the first of each ten in file order (a tenth of the density).

The scores are mIoU over the classes each file has (``fgcloud evaluate``'s per-file figure), and the
vegetation IoU, the issue's figure for a simulated single-return sensor.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from fgcloud.evaluation.metrics import evaluate_clouds  # noqa: E402
from fgcloud.io import open_cloud  # noqa: E402
from fgcloud.models.weights import load_model  # noqa: E402
from fgcloud.training.trainer import load_config  # noqa: E402

VARIANTS = ("as-is", "single", "no-intensity", "intensity-8bit", "thin-10")


def variant(src: Path, kind: str, folder: Path) -> Path:
    """``src`` as ``kind`` records it, in ``folder`` (LAS; the original is never touched)."""
    if kind == "as-is":
        return src
    import laspy

    las = laspy.read(src)
    if kind == "single":
        las.return_number = np.ones(len(las.points), dtype=np.uint8)
        las.number_of_returns = np.ones(len(las.points), dtype=np.uint8)
    elif kind == "no-intensity":
        las.intensity = np.zeros(len(las.points), dtype=np.uint16)
    elif kind == "intensity-8bit":
        las.intensity = (np.asarray(las.intensity) // 256).astype(np.uint16)
    elif kind == "thin-10":
        las.points = las.points[np.arange(0, len(las.points), 10)]
    else:
        raise ValueError(kind)
    out = folder / f"{src.stem}.{kind}.las"
    las.write(out)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", nargs="+", required=True)
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "multi-country.toml",
                    help="the validation files and their class sources")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--only", nargs="+", help="validation files whose name contains one of these")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    cfg = load_config(args.config)
    models = {w: load_model(w) for w in args.weights}
    names = [Path(w).name for w in args.weights]
    # runs all end in final.pt: name them by their folder then
    label = {w: (Path(w).name if names.count(Path(w).name) == 1 else f"{Path(w).parent.name}/{Path(w).name}")
             for w in args.weights}
    rows = []
    with tempfile.TemporaryDirectory(prefix="fgcloud-sensor-") as tmp:
        for path in map(Path, cfg.val):
            if args.only and not any(o in path.name for o in args.only):
                continue
            if not path.exists():
                print(f"{path}: missing, skipped", file=sys.stderr)
                continue
            for kind in args.variants:
                file = variant(path, kind, Path(tmp))
                row = {"file": path.name, "variant": kind, "source": cfg.source(str(path))}
                for w, (model, cmap, state) in models.items():
                    t0 = time.perf_counter()
                    res = evaluate_clouds(model, cmap, [open_cloud(file)], sources=[row["source"]],
                                          ground=(state.get("inputs") or {}).get("ground"))
                    f = res["files"][0]
                    veg = f["per_class"].get("vegetation", {})
                    row[label[w]] = {"miou": f["miou"], "oa": f["oa"],
                                         "vegetation_iou": veg.get("iou") if veg.get("points") else math.nan,
                                         "seconds": round(time.perf_counter() - t0, 1)}
                rows.append(row)
                cells = "  ".join(f"{label[w]}: mIoU {row[label[w]]['miou']:.3f} "
                                  f"veg {row[label[w]]['vegetation_iou']:.3f}" for w in args.weights)
                print(f"{path.name:45s} {kind:15s} {cells}", flush=True)
                if file != path:
                    file.unlink()
    if args.json:  # strict JSON: a file without a class has null, not NaN
        rows = [{k: ({m: (None if isinstance(v, float) and math.isnan(v) else v) for m, v in c.items()}
                     if isinstance(c, dict) else c) for k, c in r.items()} for r in rows]
        args.json.write_text(json.dumps({"command": " ".join(sys.argv), "rows": rows}, indent=1, allow_nan=False))


if __name__ == "__main__":
    main()
