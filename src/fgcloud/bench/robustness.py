"""One cell of the robustness matrix (issue #28): a model on a labelled file, clean or perturbed, and the
criteria every shipped model must meet on it.

A cell is the file's mIoU over the classes it has, and its largest predicted class: the share of the scored
points the model gives that class, beside the share the truth gives it. The criteria:

- no collapse: no class above ``max_share`` (95%) of the points where the truth has below ``truth_below``
  (70%) of it;
- no large loss: a perturbed file keeps at least ``keep`` (half) of the model's clean-file mIoU.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fgcloud.bench.perturb import Perturbed, perturb
from fgcloud.errors import FgcloudError


@dataclass(frozen=True)
class Criteria:
    max_share: float = 0.95
    truth_below: float = 0.70
    keep: float = 0.5


def shares(file_result: dict) -> dict:
    """The largest predicted class of one file's scores (``evaluate_clouds(...)["files"][i]``)."""
    cm = np.asarray(file_result["confusion"], dtype=np.int64)  # (classes, classes): rows truth, columns prediction
    total = max(int(cm.sum()), 1)
    top = int(cm.sum(axis=0).argmax())
    return {"top_class": file_result["classes"][top], "top_share": float(cm[:, top].sum() / total),
            "truth_share_of_top": float(cm[top].sum() / total)}


def violations(cell: dict, clean_miou: float | None, criteria: Criteria = Criteria()) -> list[str]:
    """What ``cell`` (``miou``, ``top_class``, ``top_share``, ``truth_share_of_top``) breaks, one line each."""
    out = []
    if cell["top_share"] > criteria.max_share and cell["truth_share_of_top"] < criteria.truth_below:
        out.append(f"collapse: {cell['top_share']:.1%} {cell['top_class']} where the truth has "
                   f"{cell['truth_share_of_top']:.1%}")
    if clean_miou is not None and not cell["miou"] >= criteria.keep * clean_miou:  # NaN fails too
        out.append(f"mIoU {cell['miou']:.3f} below {criteria.keep:g} x the clean {clean_miou:.3f}")
    return out


def write_scored(p: Perturbed, path: Path, class_map, source: str) -> Path:
    """Write ``p.las`` to ``path``, checking that no point outside ``p.scored`` would be scored."""
    codes = np.asarray(p.las.classification)
    if (class_map.for_source(source).to_model(codes[~p.scored]) >= 0).any():
        raise FgcloudError(f"{path.name}: points outside the truth carry a code the {source} class map scores")
    p.las.write(path)
    return path


def score_cell(loaded, las, source: str, perturbation: str | None, *, seed: int = 0,
               clean_miou: float | None = None, criteria: Criteria = Criteria(), device: str = "cpu",
               bridges: bool = False) -> dict:
    """One cell: ``loaded`` (``load_model``'s (model, class_map, state)) on ``las`` (a laspy.LasData) as
    ``perturbation`` records it (None: clean), with the file's ``source`` class codes; ``bridges``: with the
    deck rule, as ``segment --bridges``."""
    from fgcloud.evaluation.metrics import evaluate_clouds
    from fgcloud.io import open_cloud
    from fgcloud.models.forest import forest_of

    model, cmap, state = loaded
    forest = forest_of(state, "the weights", tuple(cmap.names), model.cfg.feature_set)  # as segment runs it
    p = perturb(las, perturbation, seed) if perturbation else None
    with tempfile.TemporaryDirectory(prefix="fgcloud-robust-") as tmp:
        path = Path(tmp) / f"{perturbation or 'clean'}.las"
        if p is None:
            las.write(path)
        else:
            write_scored(p, path, cmap, source)
        res = evaluate_clouds(model, cmap, [open_cloud(path)], sources=[source],
                              ground=(state.get("inputs") or {}).get("ground"), device=device, forest=forest,
                              bridges=bridges, domain=(state.get("inputs") or {}).get("domain"), sparse_forest=True)
    f = res["files"][0]
    cell = {"perturbation": perturbation or "clean", "miou": f["miou"], **shares(f), "points": f["points"],
            "per_class_iou": {k: v["iou"] for k, v in f["per_class"].items() if v["iou"] is not None}}
    cell["clean_miou"] = cell["miou"] if clean_miou is None else clean_miou
    cell["violations"] = violations(cell, clean_miou, criteria)
    return cell
