"""The robustness matrix of issue #28: every shipped model x validation file x (clean + each perturbation).

    nice -n 5 python benchmarks/robustness.py [--models NAME ...] [--config configs/multi-country-ft2.toml]
        [--perturbations NAME ...] [--only TEXT ...] [--seed 0] [--json benchmarks/results/robustness.json]

The perturbations are ``fgcloud.bench.perturb``'s (z + 500 m, US survey feet, x0.1 and x3 density, single
return, 8-bit and absent intensity, 25% overlap flags, 1% low and 0.1% high far noise). Each cell is the
file's mIoU over the classes it has (``evaluate_clouds``, the model's own SMRF parameters), the largest
predicted class with the truth's share of it, and the criteria it breaks (``fgcloud.bench.robustness``):
> 95% of one class where the truth has < 70%, or less than half the clean-file mIoU. The JSON is rewritten
after every cell, so an interrupted run keeps what it measured; a summary table ends the run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import laspy

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from fgcloud.bench.perturb import PERTURBATIONS  # noqa: E402
from fgcloud.bench.robustness import score_cell  # noqa: E402
from fgcloud.models.pretrained import PRETRAINED, resolve_weights  # noqa: E402
from fgcloud.models.weights import load_model  # noqa: E402
from fgcloud.training.trainer import load_config  # noqa: E402


def _strict(value):
    """NaN -> None, recursively (strict JSON)."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_strict(v) for v in value]
    return value


def summary(cells: list[dict], models: list[str], perturbations: list[str]) -> list[str]:
    """Per model x perturbation: mean mIoU over files, the worst file, the number of violations."""
    lines = [f"{'model':18s} {'perturbation':12s} {'mean mIoU':>9s} {'worst':>6s}  {'worst file':40s} violations"]
    for m in models:
        for p in ["clean", *perturbations]:
            row = [c for c in cells if c["model"] == m and c["perturbation"] == p]
            if not row:
                continue
            scored = [c for c in row if c["miou"] is not None and not math.isnan(c["miou"])]
            mean = sum(c["miou"] for c in scored) / max(len(scored), 1)
            worst = min(scored, key=lambda c: c["miou"]) if scored else None
            bad = sum(bool(c["violations"]) for c in row)
            lines.append(f"{m:18s} {p:12s} {mean:9.3f} {worst['miou'] if worst else float('nan'):6.3f}  "
                         f"{(worst['file'] if worst else ''):40.40s} {bad}/{len(row)}")
    return lines


def write(args, cells: list[dict], started: float, table: list[str] | None = None) -> None:
    """The JSON so far (rewritten after every cell)."""
    config = args.config.resolve()
    doc = {"command": " ".join(sys.argv), "config": str(config.relative_to(REPO) if config.is_relative_to(REPO)
                                                        else config),
           "seed": args.seed, "bridges": args.bridges, "seconds": round(time.perf_counter() - started),
           "criteria": "no class > 95% where the truth has < 70%; perturbed mIoU >= 0.5 x clean",
           "summary": table, "cells": cells}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(_strict(doc), indent=1, allow_nan=False))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=list(PRETRAINED),
                    help="shipped models' names, or checkpoint files (a candidate before it ships)")
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "multi-country-ft2.toml",
                    help="its validation files and their class sources")
    ap.add_argument("--perturbations", nargs="+", default=list(PERTURBATIONS), choices=list(PERTURBATIONS))
    ap.add_argument("--only", nargs="+", help="validation files whose name contains one of these")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bridges", action="store_true", help="the deck rule on, as segment --bridges (rule B)")
    ap.add_argument("--json", type=Path, default=REPO / "benchmarks" / "results" / "robustness.json")
    args = ap.parse_args()
    cfg = load_config(args.config)
    loaded = {m: load_model(resolve_weights(m)) for m in args.models}
    cells: list[dict] = []
    started = time.perf_counter()
    for path in map(Path, cfg.val):
        if args.only and not any(o in path.name for o in args.only):
            continue
        if not path.exists():
            print(f"{path}: missing, skipped", file=sys.stderr)
            continue
        las, source = laspy.read(path), cfg.source(str(path))
        clean: dict[str, float] = {}
        for perturbation in [None, *args.perturbations]:
            for m in args.models:
                t0 = time.perf_counter()
                cell = score_cell(loaded[m], las, source, perturbation, seed=args.seed, clean_miou=clean.get(m),
                                  bridges=args.bridges)
                clean.setdefault(m, cell["miou"])
                cell = {"model": m, "file": path.name, "source": source, **cell,
                        "seconds": round(time.perf_counter() - t0, 1)}
                cells.append(cell)
                print(f"{m:18s} {path.name:45.45s} {cell['perturbation']:10s} mIoU {cell['miou']:.3f} "
                      f"(clean {cell['clean_miou']:.3f}) top {cell['top_class']} {cell['top_share']:.1%} "
                      f"(truth {cell['truth_share_of_top']:.1%}) {cell['seconds']:.0f}s"
                      + (f"  VIOLATION: {'; '.join(cell['violations'])}" if cell["violations"] else ""), flush=True)
                write(args, cells, started)
    table = summary(cells, args.models, args.perturbations)
    write(args, cells, started, table)
    print()
    print("\n".join(table))
    bad = [c for c in cells if c["violations"]]
    print(f"\n{len(bad)} of {len(cells)} cells break a criterion; {time.perf_counter() - started:.0f} s")
    for c in bad:
        print(f"  {c['model']} {c['file']} {c['perturbation']}: {'; '.join(c['violations'])}")


if __name__ == "__main__":
    main()
