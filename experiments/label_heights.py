"""Is "ground" the same thing in every training source? Heights of the labels above each file's DTM.

    python experiments/label_heights.py [--config experiments/configs/multi-country-ft3.toml]

For each training and validation file of the config: its ground-labelled points, the share of them 0.15-0.5 m
above the file's SMRF DTM, its vegetation points below 0.5 m, and the share of ground among the labelled points
of the 0.15-0.5 m band. Files whose codes have no low vegetation (AHN, ground-filter outputs, LAStools'
1/2/5/6) call most of that band ground; IGN labels much of it low vegetation (class 3).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from fgcloud.classes import ClassMap  # noqa: E402
from fgcloud.training.trainer import load_config, load_labelled  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=REPO / "experiments" / "configs" / "multi-country-ft3.toml")
    args = ap.parse_args()
    cfg = load_config(args.config)
    cmap = ClassMap.from_dict(cfg.class_map)
    g_id, v_id = cmap.names.index("ground"), cmap.names.index("vegetation")
    print(f"{'file':58s} {'role':5s} {'source':6s} {'ground':>8s} {'0.15-0.5m':>9s} {'veg<0.5m':>8s} "
          f"{'band: ground share':>18s}")
    for role, files in (("train", cfg.train), ("val", cfg.val)):
        for p in files:
            c = load_labelled(p, cmap, source=cfg.source(p), feature_set="v3", ground=cfg.ground)
            g, v, h = c.labels == g_id, c.labels == v_id, c.hag
            band = (h > 0.15) & (h < 0.5) & (c.labels >= 0)
            name = p.split("als/")[-1]
            print(f"{name[-58:]:58s} {role:5s} {cfg.source(p):6s} {int(g.sum()):8d} "
                  f"{(g & (h > 0.15) & (h < 0.5)).sum() / max(g.sum(), 1):9.1%} {int((v & (h < 0.5)).sum()):8d} "
                  f"{(g & band).sum() / max(band.sum(), 1):9.1%} of {int(band.sum())}", flush=True)


if __name__ == "__main__":
    main()
