"""AdaBN on the validation files: does recomputing BatchNorm statistics on each file (no labels) help transfer?

    python experiments/adabn.py WEIGHTS CONFIG [NAME_PART]

For each validation file of CONFIG (or those whose path contains NAME_PART): its mIoU with the stored
statistics, then with every BatchNorm's statistics recomputed over one inference pass of that file (the
torch layer, BatchNorm in train mode with a cumulative average), one JSON line each. Session 11, with
fgnet-v0-multi: lower on four of the five files it was run on, +0.001 on the fifth
(experiments/results/compare/session11_adabn.jsonl; weights/README.md, training runs).
"""

from __future__ import annotations

import copy
import json
import sys
from pathlib import Path

import torch

from fgcloud.evaluation.metrics import evaluate_clouds
from fgcloud.io import open_clouds
from fgcloud.models.weights import load_model
from fgcloud.nn.layers import FGConv
from fgcloud.training.trainer import load_config


def file_miou(model, cmap, path: str, source: str, ground) -> dict:
    with open_clouds([path]) as clouds:
        return evaluate_clouds(model, cmap, clouds, sources=[source], ground=ground)["files"][0]


def adapted(model, cmap, path: str, source: str, ground):
    """A copy of ``model`` whose BatchNorm statistics are those of ``path``'s inference pass."""
    m = copy.deepcopy(model)
    norms = [mod for mod in m.modules() if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm)]
    for mod in norms:
        mod.reset_running_stats()
        mod.momentum = None  # a cumulative average over the pass
        mod.train()
    FGConv.fused = False  # the torch layer, whose BatchNorm modules see the batches
    try:
        file_miou(m, cmap, path, source, ground)
    finally:
        FGConv.fused = True
    m.eval()
    assert all(int(mod.num_batches_tracked) > 0 for mod in norms)
    return m


def main() -> None:
    weights, config = sys.argv[1], Path(sys.argv[2])
    part = sys.argv[3] if len(sys.argv) > 3 else ""
    cfg = load_config(config)
    model, cmap, state = load_model(weights)
    ground = (state.get("inputs") or {}).get("ground")
    for path in (p for p in cfg.val if part in p):
        source = cfg.source(path)
        base = file_miou(model, cmap, path, source, ground)["miou"]
        after = file_miou(adapted(model, cmap, path, source, ground), cmap, path, source, ground)
        print(json.dumps({"file": Path(path).name, "base": round(base, 4), "adabn": round(after["miou"], 4),
                          "per_class": {k: round(v["iou"], 3) for k, v in after["per_class"].items()
                                        if v["points"]}}), flush=True)


if __name__ == "__main__":
    main()
