"""Leave-one-country-out: the network's recipe against the random forest, each country scored by models that
never saw it (issue #28, item 4; docs/model-selection.md).

For each country C of ``FOLDS``: train on every labelled file of the pool that is not from C, score every
file of C. The pool is the training and validation files of ``configs/multi-country-ft7.toml`` (their sources
and weights) and the score-only files (``SCORE_ONLY``: the ISPRS samples, whose intensity is their label, and
Den Oever, whose class 26 is a quay). A file is scored when its class source labels more than ground
(``ground``-source files train, never score).

- **network**: ``configs/multi-country.toml``'s recipe (fgnet-v0-multi's first stage: feature set v3, its
  augmentation, its learning rates) from scratch, for ``--epochs`` epochs (the shipped model had 60 + 24 on a
  smaller pool: a fold is a *shorter* run, so its scores are a floor for the recipe, not the shipped model's).
- **forest**: ``benchmarks/rf_baseline.py``'s features and forest (300k points, seed 0), the same files.

Scores as ``benchmarks/transfer.py`` (mIoU over the classes each file labels; the ISPRS samples as ground /
non-ground with intensity zeroed). A country's score is the mean of its files.

    nice -n 10 python benchmarks/loco.py --json benchmarks/results/loco.json --resume

``--folds FR NL`` restricts a run; each finished fold is written to the JSON at once (a stopped run keeps what
it measured, and ``--resume`` skips the folds the JSON already holds). A fold's training continues from its
``last.pt`` (in ``--runs``) when it was stopped part-way. 24 epochs, one torch thread: ~16 min a fold on a
quiet 2-core machine (an epoch ~40 s), several times that beside other work.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
SHARED = (ROOT.parent / "shared" / "data").resolve()

from rf_baseline import geometric_features  # noqa: E402
from transfer import OBJECT_CODE, file_scores, isprs_copy  # noqa: E402

from fgcloud.classes import ClassMap  # noqa: E402
from fgcloud.evaluation.metrics import confusion, evaluate_clouds  # noqa: E402
from fgcloud.io import open_cloud  # noqa: E402
from fgcloud.training.trainer import load_config, load_labelled, train  # noqa: E402

POOL_CONFIG = ROOT / "configs" / "multi-country-ft7.toml"
RECIPE_CONFIG = ROOT / "configs" / "multi-country.toml"
SCORE_ONLY = [(f"als/de/isprs/samp{n}-utm.laz", "isprs") for n in (11, 12, 21, 42, 53, 61)] + [
    ("als/nl/laserchicken/AHN3.laz", "ahn")]
FOLDS = ("US", "NL", "DK", "DE", "FR", "AU")  # the weakest countries of benchmarks/transfer.py first
#: country of a file by its path under als/ (the first match wins); MANIFEST.md's sources and CRSs
COUNTRY = [("als/ign/", "FR"), ("als/nl/", "NL"), ("als/de/", "DE"), ("als/us/", "US"), ("als/dk/", "DK"),
           ("als/au/", "AU"), ("als/ca/", "CA"), ("pdal/autzen", "US"), ("pdal/4_6_crop", "US"),
           ("forest/MixedConifer", "US"), ("forest/Megaplot", "US"), ("forest/Topography", "CA"),
           ("pdal/warsaw", "PL"), ("pdal/hexbin", "AF")]
TRAIN_POINTS = 300_000


def country(rel: str) -> str:
    for key, c in COUNTRY:
        if key in rel:
            return c
    raise KeyError(f"{rel}: no country (add it to COUNTRY)")


def pool() -> list[dict]:
    """Every file of the pool: rel (to shared/data), path, source, weight, country, trains, scores."""
    cfg = load_config(POOL_CONFIG)
    rows = []
    for p in (*cfg.train, *cfg.val):
        rel = str(Path(p).relative_to(SHARED))
        rows.append({"rel": rel, "path": p, "source": cfg.source(p), "weight": cfg.weights.get(p, 1.0),
                     "trains": True})
    rows += [{"rel": rel, "path": str(SHARED / rel), "source": s, "weight": 1.0, "trains": False}
             for rel, s in SCORE_ONLY]
    for r in rows:
        r["country"] = country(r["rel"])
        r["scores"] = r["source"] != "ground"
    return rows


def with_changes(recipe, items: list[str]):
    """The recipe with ``--set KEY=VALUE`` changes, each read as its setting's type."""
    return replace(recipe, **{k: type(getattr(recipe, k))(v) for k, v in (item.split("=", 1) for item in items)})


def fold_config(recipe, files: list[dict], epochs: int, out_dir: Path, threads: int):
    """The recipe's training settings on this fold's training files, no validation files."""
    paths = tuple(r["path"] for r in files)
    return replace(recipe, train=paths, val=(), sources={r["path"]: r["source"] for r in files},
                   weights={r["path"]: r["weight"] for r in files if r["weight"] != 1.0},
                   epochs=epochs, out_dir=str(out_dir), threads=threads, val_every=10**6)


def scored_path(row: dict, folder: Path) -> tuple[Path, str, bool]:
    """The file to score, its source and whether it is a ground / non-ground file (ISPRS copies)."""
    if row["source"] == "isprs":
        return isprs_copy(Path(row["path"]), folder), "asprs", True
    return Path(row["path"]), row["source"], False


class ForestFeatures:
    """rf_baseline.py's features of each file, computed once for every fold."""

    def __init__(self, recipe):
        self.cmap = ClassMap.from_dict(recipe.class_map)
        self.fs = recipe.model_overrides.get("feature_set", "v2")
        self.recipe = recipe
        self.cache: dict[tuple[str, bool], tuple[np.ndarray, np.ndarray]] = {}

    def get(self, path: str, source: str, training: bool):
        key = (path, training)
        if key not in self.cache:
            c = load_labelled(path, self.cmap, source=source, feature_set=self.fs, ground=self.recipe.ground,
                              ambiguous_ground_hag=self.recipe.ambiguous_ground_hag if training else 0.0)
            self.cache[key] = (geometric_features(c.block, feature_set=self.fs, hag=c.hag), c.labels)
        return self.cache[key]

    def fit(self, files: list[dict]):
        from sklearn.ensemble import RandomForestClassifier

        rng = np.random.default_rng(0)
        xs, ys = [], []
        for r in files:
            f, labels = self.get(r["path"], r["source"], True)
            ok = np.flatnonzero(labels >= 0)
            take = rng.choice(ok, min(len(ok), TRAIN_POINTS // len(files)), replace=False)
            xs.append(f[take])
            ys.append(labels[take])
        rf = RandomForestClassifier(n_estimators=100, max_depth=20, n_jobs=2, random_state=0)
        return rf.fit(np.concatenate(xs), np.concatenate(ys))


def score_rows(cm_of, held: list[dict], names, folder: Path, label: str) -> list[dict]:
    out = []
    for r in held:
        t1 = time.perf_counter()
        path, source, two_class = scored_path(r, folder)
        cm = cm_of(path, source)
        row = {"file": r["rel"], "source": r["source"], **file_scores(cm, names, two_class),
               "seconds": round(time.perf_counter() - t1, 1)}
        if "bridge" in row["per_class"]:
            b = list(names).index("bridge")
            row.update(bridge_iou=row["per_class"]["bridge"], bridge_points=int(cm[b].sum()),
                       bridge_predicted=int(cm[:, b].sum()))
        row["confusion"] = cm.tolist()
        out.append(row)
        print(f"    {label:8s} {Path(r['rel']).name:52s} {row['miou']:.3f}", flush=True)
    return out


def run_fold(c: str, rows: list[dict], recipe, forest: ForestFeatures, args, folder: Path) -> dict:
    from fgcloud.models.weights import load_model

    train_files = [r for r in rows if r["trains"] and r["country"] != c]
    held = [r for r in rows if r["country"] == c and r["scores"]]
    print(f"fold {c}: {len(train_files)} training files, {len(held)} scored", flush=True)
    t0 = time.perf_counter()
    rf = forest.fit(train_files)
    t_forest = time.perf_counter() - t0

    def rf_cm(path, source):
        f, labels = forest.get(str(path), source, False)
        return confusion(labels, rf.predict(f), len(forest.cmap.names))

    result = {"train_files": [r["rel"] for r in train_files], "recipe_changes": args.set,
              "forest": {"files": score_rows(rf_cm, held, forest.cmap.names, folder, "forest"),
                         "fit_seconds": round(t_forest, 1)}}
    out_dir = Path(args.runs) / c
    cfg = fold_config(recipe, train_files, args.epochs, out_dir, args.threads)
    t0 = time.perf_counter()
    if not (out_dir / "final.pt").exists():  # a fold stopped part-way continues from its last epoch, exactly
        resume = (out_dir / "last.pt").exists()
        train(cfg, resume=resume, force=not resume,
              log=lambda s: print("    " + s, flush=True) if args.verbose else None)
    t_train = time.perf_counter() - t0
    model, cmap, state = load_model(out_dir / "final.pt")
    ground = (state.get("inputs") or {}).get("ground")

    def net_cm(path, source):
        res = evaluate_clouds(model, cmap, [open_cloud(str(path))], sources=[source], ground=ground)
        return np.asarray(res["files"][0]["confusion"])

    result["network"] = {"files": score_rows(net_cm, held, cmap.names, folder, "network"),
                         "train_seconds": round(t_train, 1), "weights": str(out_dir / "final.pt")}
    for who in ("forest", "network"):
        result[who]["score"] = float(np.mean([f["miou"] for f in result[who]["files"]]))
    print(f"  fold {c}: network {result['network']['score']:.3f}, forest {result['forest']['score']:.3f} "
          f"(train {t_train:.0f} s)", flush=True)
    return result


def markdown(results: dict) -> str:
    folds = [c for c in FOLDS if c in results]
    out = ["| country (files scored) | network (LOCO) | forest (LOCO) |", "|---|---|---|"]
    for c in folds:
        r = results[c]
        out.append(f"| {c} ({len(r['network']['files'])}) | {r['network']['score']:.3f} | {r['forest']['score']:.3f} |")
    for who in ("network", "forest"):
        s = {c: results[c][who]["score"] for c in folds}
        if s:
            w = min(s, key=s.get)
            out.append(f"| {who}: worst / mean | {s[w]:.3f} ({w}) / {np.mean(list(s.values())):.3f} | |")
    out += ["", "| file | network | forest |", "|---|---|---|"]
    for c in folds:
        for n, f in zip(results[c]["network"]["files"], results[c]["forest"]["files"], strict=True):
            out.append(f"| `{n['file'].removeprefix('als/')}` | {n['miou']:.3f} | {f['miou']:.3f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folds", nargs="+", default=list(FOLDS), choices=FOLDS)
    ap.add_argument("--epochs", type=int, default=24)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--runs", default=str(ROOT / "runs" / "loco"))
    ap.add_argument("--json", type=Path)
    ap.add_argument("--resume", action="store_true", help="skip the folds the JSON already holds")
    ap.add_argument("--verbose", action="store_true", help="the training's own log lines")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="a recipe change to judge (training settings, e.g. intensity_drop=0.5; use its own --runs)")
    args = ap.parse_args()
    rows = pool()
    recipe = load_config(RECIPE_CONFIG)
    if args.set:
        recipe = with_changes(recipe, args.set)
        print(f"recipe changes: {args.set}", flush=True)
    forest = ForestFeatures(recipe)
    results = json.loads(args.json.read_text()) if args.resume and args.json and args.json.exists() else {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fgcloud-loco-") as tmp:
        for c in args.folds:
            if c in results:
                continue
            results[c] = run_fold(c, rows, recipe, forest, args, Path(tmp))
            if args.json:
                args.json.write_text(json.dumps(results, indent=1))
    results["_run"] = {"command": " ".join(sys.argv), "epochs": args.epochs, "recipe": str(RECIPE_CONFIG.name),
                       "recipe_changes": args.set,
                       "pool": str(POOL_CONFIG.name), "seconds": round(time.perf_counter() - t0, 1),
                       "object_code": OBJECT_CODE}
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    print(markdown({k: v for k, v in results.items() if k != "_run"}))


if __name__ == "__main__":
    main()
