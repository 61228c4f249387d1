"""The per-country transfer table that docs/model-selection.md's rule judges (issue #28, item 4).

Candidates: the shipped models (``fgcloud.models.pretrained.PRETRAINED``) and the floor, the random forest of
``benchmarks/rf_baseline.py`` (its features, trained here on ``configs/multi-country.toml``'s training files,
its sources and its feature set, the same 300k points and seed as ``rf_baseline.py --config
configs/multi-country.toml``). Files: the 7 validation files of ``configs/multi-country-ft2.toml`` and the
files added to ``../shared/data/als`` on 2026-12-20 (``NEW`` below, with their class sources). A file a
candidate trained on (its checkpoint's ``training_data``; the forest's config) is left out for that
candidate, and its row says so.

Scores: per-file mIoU over the classes each file labels (``evaluate_clouds``, as ``fgcloud evaluate
--source S --json``; the forest's predictions are scored with the same ``confusion``/``scores``). A
country's score is the mean of its files.

The ISPRS samples (``de/isprs/samp*``) label ground (2) and object (0), and their intensity *is* the label
(1 on objects). Each is copied to a temporary folder with intensity 0 and code 0 rewritten as 6, a
placeholder: it only gives object points a non-ground row in the confusion matrix. The file's score is
the mean of two IoUs computed from that matrix, **ground** (object points predicted ground are its false
positives) and **non-ground** (every predicted class but ground counts as non-ground), so that
calling everything ground or nothing ground cannot score well. ``nonground_recall`` (the share of
object points not predicted ground) is reported beside it.

    nice -n 5 python benchmarks/transfer.py --json benchmarks/results/transfer.json

(7-10 min on the shared 2-core CPU, about 4 of them training the forest). ``--candidates`` and ``--files``
(substrings of the file paths) restrict a run for a quick check. The JSON holds one entry per candidate
(``files``, ``left_out``, ``countries``, ``worst_country``, ``mean_over_countries``) and ``_run`` (the
command, the time, the rule's choice and why).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import laspy
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
SHARED = (ROOT.parent / "shared" / "data").resolve()

from rf_baseline import geometric_features  # noqa: E402

from fgcloud.classes import ClassMap  # noqa: E402
from fgcloud.evaluation.metrics import confusion, evaluate_clouds, scores  # noqa: E402
from fgcloud.io import open_cloud  # noqa: E402
from fgcloud.models.forest import forest_of  # noqa: E402
from fgcloud.models.pretrained import PRETRAINED, resolve_weights  # noqa: E402
from fgcloud.models.weights import load_model  # noqa: E402
from fgcloud.training.trainer import load_config, load_labelled  # noqa: E402

VAL_CONFIG = ROOT / "configs" / "multi-country-ft2.toml"
FOREST_CONFIG = ROOT / "configs" / "multi-country.toml"
FOREST = "random-forest"
#: the files no one had used before 2026-12-20, with their class sources: NRW's 1/20/26/18 and IGN's 65/201
#: are codes no source maps (ignored); AHN 1 is ignored and 26 (civil structure) read as bridge
NEW = [("als/de/nrw/3dm_32_291_5744_1_nw_potree-merged_sw400m.laz", "asprs")] + [
    (f"als/de/isprs/samp{n}-utm.laz", "isprs") for n in (11, 12, 21, 42, 53, 61)] + [
    ("als/nl/laserchicken/AHN3.laz", "ahn"), ("als/nl/laserfarm/C_41CZ2_3_valid.LAZ", "ahn"),
    ("als/ign/lidar-prod/prio4_bridge_with_probas.las", "ign"),
    ("als/ign/lidar-prod/prio4_two_bridges_with_probas.las", "ign")]
COUNTRY = {"ign": "FR", "nl": "NL", "de": "DE", "us": "US", "dk": "DK", "au": "AU", "pdal/autzen_class.las": "US"}
OBJECT_CODE = 6  # the ISPRS copies' placeholder for "object": any code the map reads as a class but ground
#: earlier figures of the same files (before commit 6ba1590), where a results file has them
OLD = {"fgnet-v0-ign-dtm": ["eval_val_ign_dtm.json"],
       "fgnet-v0-ign": ["eval_mc_shipped_ign.json", "eval_mc_shipped_ahn.json", "eval_mc_shipped_asprs.json"],
       "fgnet-v0-multi": ["eval_mc_ft_final_ign.json", "eval_mc_ft_final_ahn.json", "eval_mc_ft_final_asprs.json"],
       FOREST: ["rf_baseline_multicountry.json"]}


def country(rel: str) -> str:
    """FR/NL/DE/US/DK/AU of a path relative to ``shared/data`` (``als/<folder>/...``)."""
    tail = rel.split("/", 1)[1]
    return COUNTRY.get(tail) or COUNTRY[tail.split("/", 1)[0]]


def files_to_score() -> list[tuple[str, str]]:
    """(path relative to shared/data, class source): the validation files, then ``NEW``."""
    cfg = load_config(VAL_CONFIG)
    return [(str(Path(p).relative_to(SHARED)), cfg.source(p)) for p in cfg.val] + NEW


def isprs_copy(path: Path, folder: Path) -> Path:
    """The ISPRS sample with its label-carrying intensity zeroed and object (0) as ``OBJECT_CODE``."""
    las = laspy.read(path)
    las.intensity = np.zeros(len(las.points), np.uint16)
    cls = np.asarray(las.classification)
    las.classification = np.where(cls == 0, OBJECT_CODE, cls).astype(np.uint8)
    out = folder / path.name
    las.write(out)
    return out


def file_scores(cm: np.ndarray, names: tuple[str, ...], two_class: bool) -> dict:
    """mIoU over the labelled classes; for a ground / non-ground file the mean of the two IoUs."""
    res = scores(cm, names)
    out = {"miou": res["miou"], "oa": res["oa"], "points": res["points"],
           "per_class": {k: v["iou"] for k, v in res["per_class"].items() if v["iou"] is not None}}
    if two_class:
        g = names.index("ground")
        other = [i for i in range(len(names)) if i != g]
        tp = cm[np.ix_(other, other)].sum()
        fn, fp = cm[other, g].sum(), cm[g, other].sum()
        ground_iou = res["per_class"]["ground"]["iou"]
        nonground_iou = float(tp / max(tp + fn + fp, 1))
        out.update(miou=float(np.mean([ground_iou, nonground_iou])),
                   per_class={"ground": ground_iou, "non-ground": nonground_iou},
                   nonground_recall=float(tp / max(tp + fn, 1)))
    return out


def train_forest():
    """rf_baseline.py's forest on configs/multi-country.toml (its training loop, same points and seed)."""
    from sklearn.ensemble import RandomForestClassifier

    cfg = load_config(FOREST_CONFIG)
    cmap = ClassMap.from_dict(cfg.class_map)
    fs = cfg.model_overrides.get("feature_set", "v2")
    rng = np.random.default_rng(0)
    xs, ys = [], []
    for path in cfg.train:
        c = load_labelled(path, cmap, source=cfg.source(path), feature_set=fs, ground=cfg.ground,
                          ambiguous_ground_hag=cfg.ambiguous_ground_hag)
        f = geometric_features(c.block, feature_set=fs, hag=c.hag)
        ok = np.flatnonzero(c.labels >= 0)
        take = rng.choice(ok, min(len(ok), 300_000 // len(cfg.train)), replace=False)
        xs.append(f[take])
        ys.append(c.labels[take])
    rf = RandomForestClassifier(n_estimators=100, max_depth=20, n_jobs=2, random_state=0)
    rf.fit(np.concatenate(xs), np.concatenate(ys))
    return rf, cmap, cfg, {str(Path(p).resolve()) for p in cfg.train}


class Candidate:
    """One model to score: ``cm(path, source)`` is its confusion matrix on a labelled file."""

    def __init__(self, name: str):
        self.name = name
        if name == FOREST:
            self.rf, self.cmap, self.cfg, self.trained = train_forest()
            self.fs = self.cfg.model_overrides.get("feature_set", "v2")
        else:
            self.model, self.cmap, state = load_model(resolve_weights(name))
            self.ground = (state.get("inputs") or {}).get("ground")
            self.domain = (state.get("inputs") or {}).get("domain")  # rule R, as segment runs it
            self.forest = forest_of(state, name, tuple(self.cmap.names), self.model.cfg.feature_set)
            self.trained = {str(Path(d["file"]).resolve()) for d in state["training_data"]}
            self.trained |= {str(Path(p).resolve()) for p in state.get("train_config", {}).get("train", [])}

    def cm(self, path: Path, source: str) -> np.ndarray:
        if self.name == FOREST:
            c = load_labelled(str(path), self.cmap, source=source, feature_set=self.fs, ground=self.cfg.ground)
            pred = self.rf.predict(geometric_features(c.block, feature_set=self.fs, hag=c.hag))
            return confusion(c.labels, pred, len(self.cmap.names))
        res = evaluate_clouds(self.model, self.cmap, [open_cloud(str(path))], sources=[source], ground=self.ground,
                              forest=self.forest, domain=self.domain, sparse_forest=True)
        return np.asarray(res["files"][0]["confusion"])


def old_figures(name: str) -> dict[str, float]:
    """Earlier per-file mIoU by file name, from the results files in ``OLD``."""
    out = {}
    for fname in OLD.get(name, []):
        d = json.loads((ROOT / "benchmarks" / "results" / fname).read_text())
        for entry in [d] + [v for v in d.values() if isinstance(v, dict)]:
            for f in entry.get("files", []) if isinstance(entry, dict) else []:
                out.setdefault(Path(f["file"]).name, f["miou"])
    return out


def score_candidate(name: str, files: list[tuple[str, str]], folder: Path) -> dict:
    t0 = time.perf_counter()
    cand = Candidate(name)
    setup = time.perf_counter() - t0
    old = old_figures(name)
    rows = []
    for rel, source in files:
        path = SHARED / rel
        row = {"file": rel, "country": country(rel), "source": source}
        if str(path.resolve()) in cand.trained:
            rows.append({**row, "skipped": "trained on"})
            continue
        t1 = time.perf_counter()
        two_class = source == "isprs"
        if two_class:  # scored through the copy's asprs codes: ground 2, object OBJECT_CODE
            path, source = isprs_copy(path, folder), "asprs"
            row["scoring"] = "mean of ground IoU and non-ground IoU (intensity zeroed)"
        cm = cand.cm(path, source)
        row.update(file_scores(cm, cand.cmap.names, two_class), seconds=round(time.perf_counter() - t1, 1))
        if "bridge" in row["per_class"]:
            b = cand.cmap.names.index("bridge")
            row.update(bridge_iou=row["per_class"]["bridge"], bridge_points=int(cm[b].sum()),
                       bridge_predicted=int(cm[:, b].sum()))  # of the points the file labels
        row["confusion"] = cm.tolist()  # rows: truth, columns: prediction, in the candidate's class order
        if Path(rel).name in old:
            row["old_miou"] = old[Path(rel).name]
        rows.append(row)
        print(f"  {name:18s} {Path(rel).name:52s} {row['miou']:.3f}  ({row['seconds']:.0f} s)", flush=True)
    countries = {}
    for c in dict.fromkeys(r["country"] for r in rows):
        got = [r["miou"] for r in rows if r["country"] == c and "miou" in r]
        if got:
            countries[c] = float(np.mean(got))
    worst = min(countries, key=countries.get)
    return {"files": rows, "left_out": [r["file"] for r in rows if "skipped" in r], "countries": countries,
            "worst_country": worst, "worst_country_score": countries[worst],
            "mean_over_countries": float(np.mean(list(countries.values()))),
            "seconds": round(time.perf_counter() - t0, 1), "setup_seconds": round(setup, 1)}


def select(results: dict) -> tuple[str | None, list[str]]:
    """docs/model-selection.md, rules 4-5: not below the forest on any country; then the best worst-country
    score, ties within 0.01 to the better mean over countries. Returns (choice, reasons)."""
    floor = results[FOREST]["countries"]
    why, eligible = [], []
    shipped = [n for n in results if n != FOREST]
    for n in shipped:
        below = [c for c, s in results[n]["countries"].items() if c in floor and s < floor[c]]
        if below:
            why.append(f"{n}: not eligible, below the forest on " + ", ".join(
                f"{c} ({results[n]['countries'][c]:.3f} < {floor[c]:.3f})" for c in below))
        else:
            eligible.append(n)
            why.append(f"{n}: eligible (at or above the forest on every country)")
    pool = eligible or shipped
    if not eligible:
        why.append("no candidate is eligible: rule 5 falls back to the best worst-country score, and the card "
                   "and README must say it loses to the forest and where")
    best = max(results[n]["worst_country_score"] for n in pool)
    tied = [n for n in pool if results[n]["worst_country_score"] >= best - 0.01]
    choice = max(tied, key=lambda n: results[n]["mean_over_countries"])
    why.append(f"best worst-country score {best:.3f}; within 0.01 of it: {', '.join(tied)}; "
               f"chosen by the better mean over countries: {choice} "
               f"({results[choice]['mean_over_countries']:.3f})" if len(tied) > 1 else
               f"best worst-country score: {choice} ({best:.3f}, {results[choice]['worst_country']})")
    return choice, why


def markdown(results: dict) -> str:
    names = list(results)
    fmt = lambda r: "trained on" if "skipped" in r else f"{r['miou']:.3f}"  # noqa: E731
    rows = {}
    for n in names:
        for r in results[n]["files"]:
            rows.setdefault(r["file"], {"country": r["country"]})[n] = r
    out = ["| file | country | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for f, cells in rows.items():
        out.append(f"| `{f.removeprefix('als/')}` | {cells['country']} | "
                   + " | ".join(fmt(cells[n]) if n in cells else "-" for n in names) + " |")
    out += ["", "| country | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for c in dict.fromkeys(c for n in names for c in results[n]["countries"]):
        out.append(f"| {c} | " + " | ".join(f"{results[n]['countries'].get(c, float('nan')):.3f}" for n in names) + " |")
    out.append("| **worst country** | " + " | ".join(
        f"{results[n]['worst_country_score']:.3f} ({results[n]['worst_country']})" for n in names) + " |")
    out.append("| **mean over countries** | " + " | ".join(f"{results[n]['mean_over_countries']:.3f}" for n in names) + " |")
    bridges = [f for f, cells in rows.items() if any("bridge_iou" in cells.get(n, {}) for n in names)]
    if bridges:
        out += ["", "Bridge IoU (points predicted bridge / labelled bridge):", "", "| file | " + " | ".join(names) + " |",
                "|---|" + "---|" * len(names)]
        for f in bridges:
            out.append(f"| `{f.removeprefix('als/')}` | " + " | ".join(
                f"{rows[f][n]['bridge_iou']:.3f} ({rows[f][n]['bridge_predicted']}/{rows[f][n]['bridge_points']})"
                if "bridge_iou" in rows[f].get(n, {}) else "-" for n in names) + " |")
    olds = [(f, n) for f, cells in rows.items() for n in names if "old_miou" in cells.get(n, {})]
    if olds:
        out += ["", "Before commit 6ba1590 (old figures from benchmarks/results) -> now:", "",
                "| file | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for f in dict.fromkeys(f for f, _ in olds):
            out.append(f"| `{f.removeprefix('als/')}` | " + " | ".join(
                f"{rows[f][n]['old_miou']:.3f} -> {rows[f][n]['miou']:.3f}" if "old_miou" in rows[f].get(n, {})
                else "-" for n in names) + " |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--candidates", nargs="+", default=[*PRETRAINED, FOREST])
    ap.add_argument("--files", nargs="+", help="only the files whose path contains one of these")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    files = [f for f in files_to_score() if not args.files or any(s in f[0] for s in args.files)]
    t0 = time.perf_counter()
    results = {}
    with tempfile.TemporaryDirectory(prefix="fgcloud-transfer-") as tmp:
        for name in args.candidates:
            results[name] = score_candidate(name, files, Path(tmp))
            if args.json:  # after each candidate: a stopped run keeps what it measured
                args.json.write_text(json.dumps(results, indent=1))
    print(markdown(results))
    report = {"seconds": round(time.perf_counter() - t0, 1), "command": " ".join(sys.argv)}
    if FOREST in results and len(results) > 1:
        choice, why = select(results)
        print("\nSelection (docs/model-selection.md):\n- " + "\n- ".join(why) + f"\n=> {choice}")
        report.update(selected=choice, why=why)
    if args.json:
        args.json.write_text(json.dumps({**results, "_run": report}, indent=1))
    print(f"\n{report['seconds']:.0f} s")


if __name__ == "__main__":
    main()
