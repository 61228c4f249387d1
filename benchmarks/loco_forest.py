"""The network with the shipped forest beside it, on the leave-one-country-out folds (docs/model-selection.md,
"The network with a forest beside it": the rule was written before this ran).

For each fold that ``benchmarks/loco.py`` finished (``benchmarks/results/loco.json``): the fold's network
(``runs/loco/C/final.pt``), and the shipped form of the forest (``fgcloud.training.forest``: on the
network's own inputs) fitted on the fold's training files. Every held-out file is scored three ways from one
pass of ``fgcloud``'s inference path: **N** the network alone (it must reproduce loco.json's network score),
**F** the forest alone, **E** the mean of the two (``Forest.weight`` 0.5) — what ``segment`` writes with a
checkpoint that holds a forest; **G** the agreement gate (``models.forest.gated_weight``, per tile: the rule
written before it ran is in docs/model-selection.md, "The agreement gate"). Beside them, loco.json's forest (``rf_baseline.py``'s), the floor.

    nice -n 5 python benchmarks/loco_forest.py --json benchmarks/results/loco_forest.json

Training-file features are cached in ``--cache`` (one .npz per file and DTM setting): the folds share them.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from loco import FOLDS, RECIPE_CONFIG, pool, scored_path, with_changes  # noqa: E402
from transfer import file_scores  # noqa: E402

from fgcloud.evaluation.metrics import confusion  # noqa: E402
from fgcloud.inference.predict import Predictor, predict_tiles  # noqa: E402
from fgcloud.io import open_cloud  # noqa: E402
from fgcloud.models.forest import gated_weight  # noqa: E402
from fgcloud.training.forest import file_features, fit_forest  # noqa: E402
from fgcloud.training.trainer import load_config  # noqa: E402

CANDIDATES = ("N", "F", "E", "G")


class BothPredictor(Predictor):
    """The network's and the forest's probabilities side by side ((n, 2C)), instead of their mean."""

    def _blend(self, probs, prepared):
        return np.concatenate([probs, prepared.forest_probs[: len(probs)]], axis=1)


def cached_features(row: dict, class_map, model_cfg, ground: dict, ambiguous: float, cache: Path,
                    trees: float = 0.0):
    key = hashlib.sha256(json.dumps([row["rel"], row["source"], ground, ambiguous, model_cfg.k,
                                     model_cfg.feature_set] + ([trees] if trees else [])).encode()).hexdigest()[:16]
    f = cache / f"{Path(row['rel']).stem}-{key}.npz"
    if f.exists():
        d = np.load(f)
        return d["x"], d["y"]
    x, y = file_features(row["path"], row["source"], class_map, model_cfg, ground, ambiguous, trees)
    np.savez(f, x=x, y=y)
    return x, y


def score_file(predictor: Predictor, row: dict, names, folder: Path) -> dict:
    """N, F and E scores of one held-out file (its whole cloud, tiled as ``evaluate`` tiles it)."""
    from fgcloud.tiling.tiled import TiledCloud
    from fgcloud.workdir import WorkFolder

    path, source, two_class = scored_path(row, folder)
    cloud = open_cloud(str(path))
    n = len(names)
    cmap = predictor.class_map.for_source(source)
    with WorkFolder() as work, TiledCloud.build([cloud], work, tile_points=500_000, halo=10.0) as tiled:
        predictor.attach(tiled)
        both = np.zeros((tiled.n_points, 2 * n), np.float32)
        seen = np.zeros(tiled.n_points, bool)
        gate = np.zeros(tiled.n_points, np.float32)  # G: the forest's share of each point's tile
        for index, probs in predict_tiles(predictor, tiled.tiles):
            both[index] = probs
            seen[index] = True
            gate[index] = gated_weight(probs[:, :n], probs[:, n:], predictor.forest.weight)
        truth = np.concatenate([cmap.to_model(np.asarray(r.classification)) for _, r in tiled.stores[0].chunks(1 << 20)])
    assert seen.all(), f"{row['rel']}: points not predicted"
    w = predictor.forest.weight
    g = gate[:, None]
    preds = {"N": both[:, :n].argmax(1), "F": both[:, n:].argmax(1), "E": ((1 - w) * both[:, :n] + w * both[:, n:]).argmax(1),
             "G": ((1 - g) * both[:, :n] + g * both[:, n:]).argmax(1)}
    out = {"file": row["rel"], "G_weight": float(gate.mean())}
    for c, p in preds.items():
        cm = confusion(truth, p, n)
        out[c] = file_scores(cm, names, two_class)["miou"]
        if "bridge" in names and cm[list(names).index("bridge")].sum():
            b = list(names).index("bridge")
            out[f"{c}_bridge_iou"] = float(cm[b, b] / max(cm[b].sum() + cm[:, b].sum() - cm[b, b], 1))
    return out


def main() -> None:
    from fgcloud.models.weights import load_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loco", type=Path, default=ROOT / "benchmarks" / "results" / "loco.json")
    ap.add_argument("--folds", nargs="+", default=None, choices=FOLDS)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "fgcloud-forest-features")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--trees", type=int, default=None, help="keep the forest's first TREES trees (E32: 32)")
    ap.add_argument("--channel-dropout", action="store_true",
                    help="fit the forest with the recipe config's single_return / intensity_drop (F', E', G')")
    ap.add_argument("--class-draw", action="store_true",
                    help="draw the forest's points class first, as the network's crops (EC, GC')")
    ap.add_argument("--network-no-intensity", action="store_true",
                    help="the network reads every tile without intensity, the forest with it (candidate I)")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    loco = json.loads(args.loco.read_text())
    rows = {r["rel"]: r for r in pool()}
    base = load_config(RECIPE_CONFIG)
    run_changes = (loco.get("_run") or {}).get("recipe_changes") or []  # the folds' --set: labels, dropout
    results = json.loads(args.json.read_text()) if args.json and args.json.exists() else {}
    folds = [c for c in (args.folds or FOLDS) if c in loco and "network" in loco[c]]
    with tempfile.TemporaryDirectory(prefix="fgcloud-loco-forest-") as tmp:
        for c in folds:
            t0 = time.perf_counter()
            recipe = with_changes(base, loco[c].get("recipe_changes", run_changes))
            model, class_map, state = load_model(loco[c]["network"]["weights"])
            ground = (state.get("inputs") or {}).get("ground") or recipe.ground
            samples = [cached_features(rows[rel], class_map, model.cfg, ground, recipe.ambiguous_ground_hag, args.cache,
                                       recipe.unlabelled_vegetation_hag) for rel in loco[c]["train_files"]]
            dropout = {"single_return": recipe.single_return, "intensity_drop": recipe.intensity_drop} \
                if args.channel_dropout else None
            draw = {"power": recipe.centres_power, "weights": [rows[rel]["weight"] for rel in loco[c]["train_files"]]} \
                if args.class_draw else None
            forest = fit_forest(samples, tuple(class_map.names), model.cfg.feature_set, channel_dropout=dropout,
                                draw=draw)
            if args.trees:
                forest = forest.first_trees(args.trees)
            if args.network_no_intensity:
                forest = dataclasses.replace(forest, network_without=("intensity",))
            t_fit = time.perf_counter() - t0
            predictor = BothPredictor(model, class_map, "cpu", ground=dict(ground or {}), forest=forest)
            held = [rows[f["file"]] for f in loco[c]["network"]["files"]]
            files = []
            for r, table_net, table_rf in zip(held, loco[c]["network"]["files"], loco[c]["forest"]["files"], strict=True):
                s = score_file(predictor, r, class_map.names, Path(tmp))
                s.update(table_network=table_net["miou"], table_forest=table_rf["miou"])
                files.append(s)
                print(f"  {c} {Path(r['rel']).name:50s} N {s['N']:.3f} (table {s['table_network']:.3f})  "
                      f"F {s['F']:.3f}  E {s['E']:.3f}  G {s['G']:.3f} (w {s['G_weight']:.2f})  forest(table) {s['table_forest']:.3f}", flush=True)
            fold = {"files": files, "fit_seconds": round(t_fit, 1), "nodes": int(len(forest.feature))}
            for k in (*CANDIDATES, "table_network", "table_forest"):
                fold[k] = float(np.mean([f[k] for f in files]))
            results[c] = fold
            print(f"fold {c}: " + ", ".join(f"{k} {fold[k]:.3f}" for k in (*CANDIDATES, "table_forest")), flush=True)
            if args.json:
                args.json.write_text(json.dumps(results, indent=1))
    done = [c for c in FOLDS if c in results]
    summary = {}
    for k in CANDIDATES:
        s = {c: results[c][k] for c in done}
        eligible = all(results[c][k] >= results[c]["table_forest"] for c in done)
        summary[k] = {"worst": min(s.values()), "worst_fold": min(s, key=s.get), "mean": float(np.mean(list(s.values()))),
                      "eligible": eligible}
    results["_summary"] = {"folds": done, "candidates": summary, "command": " ".join(sys.argv)}
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    print(json.dumps(results["_summary"], indent=1))


if __name__ == "__main__":
    main()
