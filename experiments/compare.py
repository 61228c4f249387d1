"""The model card's comparison runs, at one short training budget, reproducibly.

    python experiments/compare.py [RUN ...]      # default: all; logs in experiments/results/compare/

Runs (each 4 epochs x 50 steps x 4 crops of 8,192 points, experiments/configs/ign-aerial-short.toml):
  v0, v1            FG-Net-v0 (global attention) vs v1 (none), 100% of the labels
  lf10, lf01        v0 on 10% / 1% of the labels (--label-fraction)
  autzen_ft         the shipped weights fine-tuned on Autzen's west half (lr 1e-3), validated on the east half
  autzen_scratch    the same split from scratch (lr 2e-3)

Autzen (`../shared/data/als/pdal/autzen_class.las`, feet) is split at its median x into two LAS files
under runs/autzen/ (adjacent halves of one survey).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHORT = REPO / "experiments" / "configs" / "ign-aerial-short.toml"
OUT = REPO / "experiments" / "results" / "compare"
RUNS = REPO / "runs"
AUTZEN = REPO.parent / "shared" / "data" / "als" / "pdal" / "autzen_class.las"


def autzen_halves() -> tuple[Path, Path]:
    west, east = RUNS / "autzen" / "west.las", RUNS / "autzen" / "east.las"
    if not west.exists() or not east.exists():
        west.parent.mkdir(parents=True, exist_ok=True)
        las = laspy.read(AUTZEN)
        cut = np.median(las.x)
        for path, keep in ((west, las.x < cut), (east, las.x >= cut)):
            part = laspy.LasData(las.header)
            part.points = las.points[np.asarray(keep)]
            part.write(path)
    return west, east


def config(name: str, model: str = "fgnet-v0", lr: float | None = None,
           data: tuple[Path, Path] | None = None) -> Path:
    text = SHORT.read_text().replace('"../../../shared/data', f'"{REPO.parent / "shared" / "data"}')
    text = text.replace('name = "fgnet-v0"', f'name = "{model}"')
    text = text.replace('out_dir = "../../runs/short-v0"', f'out_dir = "{RUNS / ("compare-" + name)}"')
    if lr is not None:
        text = text.replace("lr = 0.002\n", f"lr = {lr}\n")
    if data is not None:
        start, end = text.index("[data]"), text.index("[model]")
        text = text[:start] + f'[data]\ntrain = ["{data[0]}"]\nval = ["{data[1]}"]\n\n' + text[end:]
    path = RUNS / "compare" / f"{name}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def runs() -> dict[str, list[str]]:
    west_east = autzen_halves() if AUTZEN.exists() else None
    out = {
        "v0": ["--config", str(config("v0"))],
        "v1": ["--config", str(config("v1", model="fgnet-v1"))],
        "lf10": ["--config", str(config("lf10")), "--label-fraction", "0.1"],
        "lf01": ["--config", str(config("lf01")), "--label-fraction", "0.01"],
    }
    if west_east:
        out["autzen_ft"] = ["--config", str(config("autzen_ft", lr=0.001, data=west_east)),
                            "--init", str(REPO / "src" / "fgcloud" / "weights" / "fgnet-v0-ign.pt")]
        out["autzen_scratch"] = ["--config", str(config("autzen_scratch", data=west_east))]
    return out


def main() -> None:
    todo = runs()
    names = sys.argv[1:] or list(todo)
    OUT.mkdir(parents=True, exist_ok=True)
    fgcloud = shutil.which("fgcloud") or "fgcloud"
    for name in names:
        with open(OUT / f"{name}.log", "w") as log:
            subprocess.run([fgcloud, "train", *todo[name]], stdout=log, stderr=subprocess.STDOUT, check=True)
        print(name, (OUT / f"{name}.log").read_text().strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    main()
