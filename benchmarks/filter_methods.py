"""Precision / recall / F1 of every ``filter --method`` on the labelled noise of ../shared/data, on injected
noise, and the share of clean ground / building / vegetation points each flags; then the ``auto`` rule of
docs/filter.md ("How auto was chosen") over every combination.

Composition is a union and no method's verdict depends on another's, so a combination's flags are the OR of
its methods' flags: each method runs once per file. ``paper`` uses the CLI defaults (auto radius); the others
``NoiseConfig()`` defaults. Coordinates are converted to metres (Autzen is in feet) and shifted by the floor
of the minimum, as the tiler does. Open3D is a peer where ``import open3d`` works.

    nice -n 5 python benchmarks/filter_methods.py --json benchmarks/results/filter_methods.json
    nice -n 5 python benchmarks/filter_methods.py --speed          # paper vs auto end to end, alternating
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
import time
from pathlib import Path

import laspy
import numpy as np

from fgcloud.filtering import FilterConfig, auto_radius, filter_array
from fgcloud.filtering.detectors import AUTO, METHODS, NoiseConfig, detect_array, is_noise
from fgcloud.filtering.inject import KINDS, inject_noise
from fgcloud.ground.dtm import occupied_density

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
REAL = {  # file -> the classes that are labelled noise
    "St_Barth": ("als/ign/St_Barth_RGAF09_UTM20N_IGN_1988_SB_subset_100m.laz", (7,)),
    "IGN 2021 cropped": ("als/ign/test_semis_2021_0382_6565_LA93_IGN69_cropped.laz", (65,)),
    "IGN extra-bytes": ("als/ign/las_with_several_extra_byte_bloc.laz", (65,)),
    "IGN crop_duplicate": ("io/crop_duplicate.laz", (65,)),
    "lidar-prod two bridges": ("als/ign/lidar-prod/prio4_two_bridges_with_probas.las", (65,)),
    "NRW sw400m": ("als/de/nrw/3dm_32_291_5744_1_nw_potree-merged_sw400m.laz", (18,)),
    "Denmark 6171_727": ("als/dk/1km_6171_727_decimated.las", (7, 18)),
}
INJECTED = {
    "St_Barth": "als/ign/St_Barth_RGAF09_UTM20N_IGN_1988_SB_subset_100m.laz",
    "IGN 2021 cropped": "als/ign/test_semis_2021_0382_6565_LA93_IGN69_cropped.laz",
    "IGN extra-bytes": "als/ign/las_with_several_extra_byte_bloc.laz",
    "IGN 77055_627760": "als/ign/tiles_770500_6277500/test_data_77055_627760_LA93_IGN69.laz",
    "BCTS bcts_1": "bench/bcts/bcts_1.laz",
    "AHN3 Delft": "als/nl/ahn3_cropped_1.laz",
    "Autzen (feet)": "als/pdal/autzen_class.las",
}
CLEAN_ONLY = {
    "au/house": "als/au/house.laz",
    "nl/ahn_2463_9714": "als/nl/ahn_2463_9714.laz",
    "us/lake": "als/us/lake.laz",
    "pdal/sample_c": "als/pdal/sample_c.las",
}
CLEAN = (2, 3, 4, 5, 6)


def load(rel: str) -> tuple[np.ndarray, np.ndarray]:
    """xyz in metres, shifted as the tiler shifts it, and the classes."""
    from fgcloud.io import open_cloud

    path = DATA / rel
    unit = open_cloud(path).crs.metres_per_unit or 1.0
    las = laspy.read(path)
    xyz = np.stack([las.x, las.y, las.z], axis=1) * unit
    return xyz - np.floor(xyz.min(axis=0)), np.asarray(las.classification)


def method_flags(xyz: np.ndarray, peers: bool) -> dict[str, np.ndarray]:
    """Each method's noise mask (and the peers'), with timings."""
    density = occupied_density(xyz[:, 0], xyz[:, 1])
    out = {}
    codes, _, _ = filter_array(xyz, FilterConfig(radius=auto_radius(density)))
    out["paper"] = codes != 0
    for m in METHODS[1:]:
        out[m] = is_noise(detect_array(xyz, NoiseConfig(methods=(m,)), density))
    if peers:
        out.update(open3d_flags(xyz, auto_radius(density)))
    return out


def open3d_flags(xyz: np.ndarray, radius: float) -> dict[str, np.ndarray]:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    _, keep = pcd.remove_radius_outlier(nb_points=3, radius=radius)
    radius_mask = np.ones(len(xyz), bool)
    radius_mask[np.asarray(keep)] = False
    _, keep = pcd.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    stat = np.ones(len(xyz), bool)
    stat[np.asarray(keep)] = False
    return {"open3d radius": radius_mask, "open3d statistical": stat}


def score(pred: np.ndarray, truth: np.ndarray) -> dict:
    tp = int((pred & truth).sum())
    p = tp / max(int(pred.sum()), 1)
    r = tp / max(int(truth.sum()), 1)
    return {"precision": p, "recall": r, "f1": 2 * p * r / (p + r) if p + r else 0.0, "flagged": int(pred.sum()),
            "truth": int(truth.sum()), "tp": tp}


def combos() -> list[tuple[str, ...]]:
    return [c for k in range(1, len(METHODS) + 1) for c in itertools.combinations(METHODS, k)]


def union(flags: dict[str, np.ndarray], combo: tuple[str, ...]) -> np.ndarray:
    out = np.zeros(len(next(iter(flags.values()))), bool)
    for m in combo:
        out |= flags[m]
    return out


def quality(peers: bool) -> dict:
    real, injected, clean = {}, {}, {}
    for name, (rel, codes) in REAL.items():
        xyz, cls = load(rel)
        flags = method_flags(xyz, peers)
        truth = np.isin(cls, codes)
        real[name] = {"n": len(xyz), "flags": flags, "truth": truth}
        print(f"real {name}: {len(xyz)} points, {int(truth.sum())} labelled", flush=True)
    for name, rel in INJECTED.items():
        xyz, cls = load(rel)
        inj = inject_noise(xyz, seed=0)
        flags = method_flags(inj.xyz, peers)
        injected[name] = {"n": len(xyz), "flags": flags, "truth": inj.truth, "kind": inj.kind}
        clean[name] = {"flags": {k: v[: len(xyz)] for k, v in flags.items()}, "clean": np.isin(cls, CLEAN)}
        print(f"injected {name}: {len(xyz)} + {int(inj.truth.sum())}", flush=True)
    for name, rel in CLEAN_ONLY.items():
        xyz, cls = load(rel)
        clean[name] = {"flags": method_flags(xyz, peers), "clean": np.isin(cls, CLEAN)}
    singles = list(METHODS) + (["open3d radius", "open3d statistical"] if peers else [])
    table = {"real": {}, "injected": {}, "clean": {}, "injected_by_kind": {}, "combos": []}
    for name, d in real.items():
        table["real"][name] = {m: score(d["flags"][m], d["truth"]) for m in singles}
        table["real"][name]["auto"] = score(union(d["flags"], AUTO), d["truth"])
    for name, d in injected.items():
        table["injected"][name] = {m: score(d["flags"][m], d["truth"]) for m in singles}
        table["injected"][name]["auto"] = score(union(d["flags"], AUTO), d["truth"])
        table["injected_by_kind"][name] = {m: {k: float(d["flags"][m][d["kind"] == i].mean()) for i, k in
                                               enumerate(KINDS)} for m in [*singles]}
    for name, d in clean.items():
        table["clean"][name] = {m: float(d["flags"][m][d["clean"]].mean()) for m in singles}
        table["clean"][name]["auto"] = float(union(d["flags"], AUTO)[d["clean"]].mean())
    for c in combos():  # the rule of docs/filter.md
        f_real = float(np.mean([score(union(d["flags"], c), d["truth"])["f1"] for d in real.values()]))
        f_inj = float(np.mean([score(union(d["flags"], c), d["truth"])["f1"] for d in injected.values()]))
        worst = max(float(union(d["flags"], c)[d["clean"]].mean()) for d in clean.values())
        table["combos"].append({"methods": list(c), "f1_real": f_real, "f1_injected": f_inj,
                                "score": 0.5 * f_real + 0.5 * f_inj, "worst_clean_share": worst,
                                "allowed": worst <= 0.005})
    allowed = [r for r in table["combos"] if r["allowed"]] or table["combos"]
    best = max(r["score"] for r in allowed)
    tied = [r for r in allowed if r["score"] >= best - 0.005]
    tied.sort(key=lambda r: (len(r["methods"]), [METHODS.index(m) for m in r["methods"]]))
    table["auto_rule_winner"] = tied[0]["methods"]
    table["auto_shipped"] = list(AUTO)
    return table


def render(table: dict) -> None:
    methods = list(next(iter(table["real"].values())).keys())
    for part in ("real", "injected"):
        print(f"\n### {part}: precision / recall (F1)\n")
        print("| file | truth | " + " | ".join(methods) + " |")
        print("|---|---|" + "---|" * len(methods))
        for name, row in table[part].items():
            t = next(iter(row.values()))["truth"]
            cells = [f"{r['precision']:.3f} / {r['recall']:.3f} ({r['f1']:.2f})" for r in row.values()]
            print(f"| {name} | {t} | " + " | ".join(cells) + " |")
    print("\n### injected, recall by kind (" + ", ".join(KINDS) + ")\n")
    for name, row in table["injected_by_kind"].items():
        print(f"- {name}: " + "; ".join(f"{m} " + "/".join(f"{v:.2f}" for v in r.values()) for m, r in row.items()))
    print("\n### clean ground / building / vegetation flagged (share of classes 2-6)\n")
    print("| file | " + " | ".join(methods) + " |")
    print("|---|" + "---|" * len(methods))
    for name, row in table["clean"].items():
        print(f"| {name} | " + " | ".join(f"{100 * v:.2f}%" for v in row.values()) + " |")
    print("\n### combinations (the auto rule)\n")
    print("| methods | mean F1 real | mean F1 injected | score | worst clean share | allowed |")
    print("|---|---|---|---|---|---|")
    for r in sorted(table["combos"], key=lambda r: -r["score"]):
        print(f"| {','.join(r['methods'])} | {r['f1_real']:.3f} | {r['f1_injected']:.3f} | {r['score']:.3f} | "
              f"{100 * r['worst_clean_share']:.2f}% | {'yes' if r['allowed'] else 'no'} |")
    print(f"\nrule winner: {','.join(table['auto_rule_winner'])}; shipped auto: {','.join(table['auto_shipped'])}")


def speed(rounds: int, rel: str) -> dict:
    """``run_filter`` end to end (read, tile, filter, write; the CLI defaults otherwise) with --method paper
    and with --method auto on the same file, alternating, ``rounds`` times each."""
    from fgcloud.filtering import Action, FilterRun, run_filter
    from fgcloud.io import open_cloud

    runs: dict[str, list[float]] = {"paper": [], "auto": []}
    stages: dict[str, list[dict]] = {"paper": [], "auto": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            for name, methods in (("paper", ("paper",)), ("auto", AUTO)) if r % 2 == 0 else \
                    (("auto", AUTO), ("paper", ("paper",))):
                run = FilterRun(action=Action.classify, force=True, tmp_dir=tmp, noise=NoiseConfig(methods=methods))
                t = time.perf_counter()
                rep = run_filter([open_cloud(DATA / rel)], str(Path(tmp) / "o.laz"), None, run, radius_auto=True,
                                 base_cfg={})
                runs[name].append(time.perf_counter() - t)
                stages[name].append(rep.timings)
    med = {k: float(np.median(v)) for k, v in runs.items()}
    return {"file": rel, "rounds": rounds, "seconds": runs, "median_s": med, "ratio_auto_to_paper":
            med["auto"] / med["paper"], "timings": stages}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--speed", action="store_true")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--speed-file", default="bench/bcts/bcts_1.laz")
    args = ap.parse_args()
    if args.speed:
        result = speed(args.rounds, args.speed_file)
        print(json.dumps({k: v for k, v in result.items() if k != "timings"}, indent=1))
    else:
        try:
            import open3d  # noqa: F401

            peers = True
        except ImportError:
            peers = False
            print("open3d: not importable here (no peer rows)")
        result = quality(peers)
        render(result)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
