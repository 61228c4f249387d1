"""The deck rule (``fgcloud.inference.bridges``) off and on, file by file (docs/model-selection.md, "Bridges by a
deck rule": the rule and what it must meet were written before this ran).

One pass of the model per file (``segment``'s inference path, as ``fgcloud evaluate``), scored twice: the
predictions as the model leaves them, and after the deck rule. Files: every labelled file of the LOCO pool
that scores (``benchmarks/loco.py``: the ISPRS samples with their label-carrying intensity zeroed, as
ground / non-ground) and ``io/crop_duplicate.laz`` (IGN codes, 140 bridge points). Per file: mIoU and the
building and bridge IoU off and on, the points the rule made bridge, and of those how many the file labels
bridge.

    nice -n 5 python benchmarks/bridges.py --json benchmarks/results/bridges.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from loco import pool, scored_path  # noqa: E402
from transfer import SHARED, file_scores  # noqa: E402

from fgcloud.evaluation.metrics import ScoreStage, confusion  # noqa: E402
from fgcloud.inference.bridges import mark_bridges  # noqa: E402
from fgcloud.inference.predict import Predictor  # noqa: E402
from fgcloud.io import open_cloud  # noqa: E402
from fgcloud.models.forest import forest_of  # noqa: E402
from fgcloud.models.pretrained import DEFAULT, resolve_weights  # noqa: E402
from fgcloud.models.weights import load_model  # noqa: E402
from fgcloud.runner.pipeline import PipelineOptions, run_stage  # noqa: E402

EXTRA = [{"rel": "io/crop_duplicate.laz", "path": str(SHARED / "io" / "crop_duplicate.laz"), "source": "ign",
          "country": "FR", "scores": True}]


class OffOnStage(ScoreStage):
    """``ScoreStage`` with two confusion matrices: before the deck rule (``cm_off``) and after (``rep.cm``)."""

    dump: Path | None = None

    def run(self, ctx) -> None:
        self.bridges = False
        super().run(ctx)
        self.before = np.array(self.pred)  # small files: the whole column in memory
        self.rep.bridges = mark_bridges(ctx.tiled, self.pred, self.rep.names, self.predictor.cloud_dtm(ctx.tiled))
        self.cm_off = np.zeros_like(self.rep.cm)
        self.labelled_bridge = 0
        self.truth = np.zeros(len(self.before), dtype=np.int64)
        if self.dump is not None:  # metres, as the rule sees them, for work on the rule without the model
            n, dtm = len(self.before), self.predictor.cloud_dtm(ctx.tiled)
            self.xyzh = np.zeros((n, 4))
            for tile in ctx.tiled.tiles:
                core, _ = tile.load()
                self.xyzh[core["index"]] = np.c_[core["x"], core["y"], core["z"],
                                                 dtm.height(core["x"], core["y"], core["z"])]

    def apply(self, start, records, header):
        truth = self.cmap.to_model(np.asarray(records.classification))
        before = self.before[start : start + len(records)].astype(np.int64)
        self.cm_off += confusion(truth, before, len(self.rep.names))
        after = np.asarray(self.pred[start : start + len(records)], dtype=np.int64)
        self.truth[start : start + len(records)] = truth
        bridge = self.rep.names.index("bridge")
        self.labelled_bridge += int(((after == bridge) & (before != bridge) & (truth == bridge)).sum())
        return super().apply(start, records, header)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=DEFAULT)
    ap.add_argument("--only", nargs="+", help="files whose path contains one of these")
    ap.add_argument("--dump", type=Path, help="a folder for each file's points, heights, truth and predictions (.npz)")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "bridges.json")
    args = ap.parse_args()
    model, cmap, state = load_model(resolve_weights(args.weights))
    forest = forest_of(state, args.weights, tuple(cmap.names), model.cfg.feature_set)
    predictor = Predictor(model, cmap, "cpu", ground=dict((state.get("inputs") or {}).get("ground") or {}),
                          forest=forest)
    names = tuple(cmap.names)
    rows, started = [], time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fgcloud-bridges-") as tmp:
        for row in [r for r in pool() if r["scores"]] + EXTRA:
            if args.only and not any(o in row["rel"] for o in args.only):
                continue
            path, source, two_class = scored_path(row, Path(tmp))
            stage = OffOnStage(predictor, source)
            stage.dump = args.dump
            run_stage(stage, [open_cloud(str(path))], None, PipelineOptions(tile_points=500_000))
            if args.dump is not None:
                args.dump.mkdir(parents=True, exist_ok=True)
                np.savez(args.dump / f"{Path(row['rel']).stem}.npz", xyzh=stage.xyzh, truth=stage.truth,
                         pred=stage.before, names=np.array(names), source=source, two_class=two_class,
                         density=stage.rep.density)
            off, on = (file_scores(cm, names, two_class) for cm in (stage.cm_off, stage.rep.cm))
            b = names.index("bridge")
            out = {"file": row["rel"], "source": source, "country": row["country"],
                   "labelled_bridge": int(stage.rep.cm[b].sum()), "made_bridge": stage.rep.bridges["points"],
                   "made_bridge_labelled_bridge": stage.labelled_bridge, "cell_m": stage.rep.bridges.get("cell_m"),
                   "miou_off": off["miou"], "miou_on": on["miou"]}
            for cls in ("building", "bridge"):
                out[f"{cls}_iou_off"] = off["per_class"].get(cls)
                out[f"{cls}_iou_on"] = on["per_class"].get(cls)
            rows.append(out)
            print(f"{Path(row['rel']).name[:44]:44s} bridge pts {out['labelled_bridge']:6d} made {out['made_bridge']:6d} "
                  f"(right {out['made_bridge_labelled_bridge']:5d})  mIoU {off['miou']:.4f} -> {on['miou']:.4f}  "
                  f"building {out['building_iou_off'] or 0:.4f} -> {out['building_iou_on'] or 0:.4f}  "
                  f"bridge {out['bridge_iou_off'] or 0:.3f} -> {out['bridge_iou_on'] or 0:.3f}", flush=True)
    args.json.write_text(json.dumps({"weights": args.weights, "files": rows,
                                     "seconds": round(time.perf_counter() - started)}, indent=1) + "\n")


if __name__ == "__main__":
    main()
