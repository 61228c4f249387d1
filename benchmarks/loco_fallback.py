"""Candidate P on the leave-one-country-out folds: the collapse guard labels an implausible file again
(docs/model-selection.md, "P": the rule was written before this ran).

For each fold of ``--loco`` (the fold's network, and E′32's forest fitted on the fold's training files, as
``loco_forest.py --trees 32 --channel-dropout`` fits it), every held-out file is labelled by E′32; when
``inference.plausibility.judge`` finds the labels implausible, again with the network reading no intensity, then
by the forest alone, keeping the first plausible labels (else E′32's). Scores as ``loco_forest.py``. ``P`` is the
ladder of session 23; ``P3`` adds the third rung of "L3" (the forest alone reading no intensity, ``F_noint``).
``P3R`` adds rule "R": a file under half the lowest density the fold's network trained on is labelled by the forest
alone (``F``). ``--weight W`` mixes E and E_noint with the forest's share W instead of the forest's own (candidate "W").

    nice -n 5 python benchmarks/loco_fallback.py --loco benchmarks/results/loco_s21.json \\
        --json benchmarks/results/loco_fallback_s23.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from loco import FOLDS, RECIPE_CONFIG, pool, scored_path, with_changes  # noqa: E402
from loco_forest import BothPredictor, cached_features  # noqa: E402
from transfer import file_scores  # noqa: E402

from fgcloud.evaluation.metrics import confusion  # noqa: E402
from fgcloud.ground.stage import last_return  # noqa: E402
from fgcloud.inference.plausibility import Tally, judge  # noqa: E402
from fgcloud.inference.predict import predict_tiles  # noqa: E402
from fgcloud.io import open_cloud  # noqa: E402
from fgcloud.training.forest import fit_forest  # noqa: E402
from fgcloud.training.trainer import load_config  # noqa: E402


def labelled_both_ways(with_int: BothPredictor, without: BothPredictor, row: dict, names, folder: Path):
    """Per point: E′32's network and forest probabilities, the network's and the forest's without intensity, the
    truth, the height above the DTM and whether it is a last return (the guard's evidence)."""
    from fgcloud.tiling.tiled import TiledCloud
    from fgcloud.workdir import WorkFolder

    path, source, two_class = scored_path(row, folder)
    n = len(names)
    cmap = with_int.class_map.for_source(source)
    with WorkFolder() as work, TiledCloud.build([open_cloud(str(path))], work, tile_points=500_000, halo=10.0) as tiled:
        with_int.attach(tiled)
        without.attach(tiled)
        both = np.zeros((tiled.n_points, 2 * n), np.float32)
        noint = np.zeros((tiled.n_points, 2 * n), np.float32)
        for index, probs in predict_tiles(with_int, tiled.tiles):
            both[index] = probs
        for index, probs in predict_tiles(without, tiled.tiles):
            noint[index] = probs
        hag = np.zeros(tiled.n_points, np.float32)
        last = np.zeros(tiled.n_points, bool)
        for tile in tiled.tiles:
            core, _ = tile.load()
            hag[core["index"]] = with_int.dtm.height(core["x"], core["y"], core["z"])
            last[core["index"]] = last_return(core)
        truth = np.concatenate([cmap.to_model(np.asarray(r.classification)) for _, r in tiled.stores[0].chunks(1 << 20)])
        density = tiled.surface_density()
    return both, noint, truth, hag, last, two_class, density


def plausible(pred, hag, last, names) -> bool:
    tally = Tally(tuple(names))
    tally.add(pred, hag, last)
    return bool(judge(tally)["plausible"])


def main() -> None:
    from fgcloud.models.weights import load_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loco", type=Path, default=ROOT / "benchmarks" / "results" / "loco_s21.json")
    ap.add_argument("--folds", nargs="+", default=None, choices=FOLDS)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "fgcloud-forest-features")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--weight", type=float, default=None,
                    help="the forest's share in E and E_noint (default: the fitted forest's, 0.5); candidate W")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    loco = json.loads(args.loco.read_text())
    rows = {r["rel"]: r for r in pool()}
    base = load_config(RECIPE_CONFIG)
    run_changes = (loco.get("_run") or {}).get("recipe_changes") or []
    results = json.loads(args.json.read_text()) if args.json and args.json.exists() else {}
    folds = [c for c in (args.folds or FOLDS) if c in loco and "network" in loco[c]]
    with tempfile.TemporaryDirectory(prefix="fgcloud-loco-fallback-") as tmp:
        for c in folds:
            recipe = with_changes(base, loco[c].get("recipe_changes", run_changes))
            model, class_map, state = load_model(loco[c]["network"]["weights"])
            ground = (state.get("inputs") or {}).get("ground") or recipe.ground
            samples = [cached_features(rows[rel], class_map, model.cfg, ground, recipe.ambiguous_ground_hag, args.cache,
                                       recipe.unlabelled_vegetation_hag) for rel in loco[c]["train_files"]]
            dropout = {"single_return": recipe.single_return, "intensity_drop": recipe.intensity_drop}
            forest = fit_forest(samples, tuple(class_map.names), model.cfg.feature_set,
                                channel_dropout=dropout).first_trees(32)
            with_int = BothPredictor(model, class_map, "cpu", ground=dict(ground or {}), forest=forest)
            without = BothPredictor(model, class_map, "cpu", ground=dict(ground or {}),
                                    forest=dataclasses.replace(forest, network_without=("intensity",),
                                                           forest_without=("intensity",)))
            names = class_map.names
            n = len(names)
            lowest = ((state.get("inputs") or {}).get("domain") or {}).get("density", [0.0])[0]
            files = []
            for f, table_rf in zip(loco[c]["network"]["files"], loco[c]["forest"]["files"], strict=True):
                both, noint, truth, hag, last, two, density = labelled_both_ways(with_int, without, rows[f["file"]],
                                                                                     names, Path(tmp))
                w = forest.weight if args.weight is None else args.weight
                labels = {"E": ((1 - w) * both[:, :n] + w * both[:, n:]).argmax(1),
                          "E_noint": ((1 - w) * noint[:, :n] + w * both[:, n:]).argmax(1),
                          "F": both[:, n:].argmax(1), "F_noint": noint[:, n:].argmax(1)}
                verdicts = {k: plausible(v, hag, last, names) for k, v in labels.items()}
                kept = "E" if verdicts["E"] else next((k for k in ("E_noint", "F") if verdicts[k]), "E")
                kept3 = "E" if verdicts["E"] else next((k for k in ("E_noint", "F", "F_noint") if verdicts[k]), "E")
                s = {"file": f["file"], "kept": kept, "kept3": kept3, "plausible": verdicts,
                     "table_forest": table_rf["miou"]}
                for k, v in labels.items():
                    s[k] = file_scores(confusion(truth, v, n), names, two)["miou"]
                s["P"], s["P3"] = s[kept], s[kept3]
                # rule R: a file under half the lowest density the fold's network trained on goes to the forest alone
                s["density"], s["sparse"] = density, bool(density < lowest / 2)
                s["P3R"] = s["F"] if s["sparse"] else s["P3"]
                files.append(s)
                print(f"  {c} {Path(f['file']).name:50s} E {s['E']:.3f}  P {s['P']:.3f} (kept {kept})  P3 {s['P3']:.3f}"
                      f" (kept {kept3}; plausible "
                      + ", ".join(f"{k} {'y' if v else 'n'}" for k, v in verdicts.items())
                      + f")  E_noint {s['E_noint']:.3f}  F {s['F']:.3f}  F_noint {s['F_noint']:.3f}"
                      f"  forest(table) {s['table_forest']:.3f}",
                      flush=True)
            fold = {"files": files, "fired": sum(not f["plausible"]["E"] for f in files)}
            for k in ("E", "P", "P3", "P3R", "E_noint", "F", "F_noint", "table_forest"):
                fold[k] = float(np.mean([f[k] for f in files]))
            results[c] = fold
            print(f"fold {c}: " + ", ".join(f"{k} {fold[k]:.3f}" for k in ("E", "P", "P3", "P3R", "E_noint", "F",
                                                                          "F_noint", "table_forest"))
                  + f"; the guard fired on {fold['fired']} of {len(files)} files", flush=True)
            if args.json:
                args.json.write_text(json.dumps(results, indent=1))
    done = [c for c in FOLDS if c in results]
    results["_summary"] = {k: {"worst": min(results[c][k] for c in done), "mean": float(np.mean([results[c][k] for c in done]))}
                           for k in ("E", "P", "P3", "P3R", "table_forest")}
    results["_summary"]["command"] = " ".join(sys.argv)
    results["_summary"]["weight"] = args.weight
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    print(json.dumps(results["_summary"], indent=1))


if __name__ == "__main__":
    main()
