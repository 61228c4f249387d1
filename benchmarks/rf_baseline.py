"""The classical baseline users already have: a random forest on per-point geometric features.

Same training and validation files, class sources and class map as a model's recipe (the
config), the same training points per file. Features per point, from its 16 nearest neighbours
(eigenvalues l1 >= l2 >= l3 of the local covariance): linearity (l1-l2)/l1, planarity (l2-l3)/l1,
scattering l3/l1, verticality 1 - |n_z| (n the normal), the neighbourhood's z range, intensity
(per-file 95th-percentile normalised), return number / number of returns, number of returns, and
the height the recipe's feature set uses (above the lowest point of its 10 m cell for v1/v2, above
the SMRF DTM for v3). Scores per validation file (mIoU over the classes each file has) and pooled.
scikit-learn is a benchmark dependency only (`pip install scikit-learn`).

    python benchmarks/rf_baseline.py [--config configs/multi-country.toml] [--train-points 300000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from pykdtree.kdtree import KDTree

from fgcloud.classes import ClassMap
from fgcloud.evaluation.metrics import confusion, scores
from fgcloud.models.inputs import point_features
from fgcloud.training.trainer import load_config, load_labelled


def geometric_features(block: np.ndarray, k: int = 16, feature_set: str = "v2", hag=None) -> np.ndarray:
    xyz = np.stack([block["x"], block["y"], block["z"]], axis=1)
    _, idx = KDTree(np.ascontiguousarray(xyz)).query(np.ascontiguousarray(xyz), k=k)
    nb = xyz[np.asarray(idx, dtype=np.int64)]  # (n, k, 3)
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred) / k
    evals, evecs = np.linalg.eigh(cov)  # ascending
    l3, l2, l1 = (np.maximum(evals[:, i], 1e-12) for i in range(3))
    normal_z = np.abs(evecs[:, 2, 0])
    # intensity, return ratio, number of returns, height (above the 10 m cell minimum, or the DTM for v3)
    base = point_features(block, feature_set, np.asarray(idx, dtype=np.int64), hag=hag)
    zr = nb[:, :, 2].max(axis=1) - nb[:, :, 2].min(axis=1)
    return np.c_[(l1 - l2) / l1, (l2 - l3) / l1, l3 / l1, 1 - normal_z, zr, base[:, :4]].astype(np.float32)


def main() -> None:
    from sklearn.ensemble import RandomForestClassifier

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=Path(__file__).resolve().parents[1] / "configs" / "ign-aerial.toml")
    ap.add_argument("--train-points", type=int, default=300_000)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    cfg = load_config(args.config)
    cmap = ClassMap.from_dict(cfg.class_map)
    fs = cfg.model_overrides.get("feature_set", "v2")
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    xs, ys = [], []

    def load(path, training=False):
        """Training files as the network's training reads them; validation files with every label, as
        ``fgcloud evaluate`` scores them."""
        return load_labelled(path, cmap, source=cfg.source(path), feature_set=fs, ground=cfg.ground,
                             ambiguous_ground_hag=cfg.ambiguous_ground_hag if training else 0.0)

    for path in cfg.train:
        c = load(path, training=True)
        f = geometric_features(c.block, feature_set=fs, hag=c.hag)
        ok = np.flatnonzero(c.labels >= 0)
        take = rng.choice(ok, min(len(ok), args.train_points // len(cfg.train)), replace=False)
        xs.append(f[take])
        ys.append(c.labels[take])
    rf = RandomForestClassifier(n_estimators=100, max_depth=20, n_jobs=2, random_state=0)
    rf.fit(np.concatenate(xs), np.concatenate(ys))
    t_train = time.perf_counter() - t0
    n = len(cmap.names)
    cm = np.zeros((n, n), dtype=np.int64)
    t0 = time.perf_counter()
    files = []
    for path in cfg.val:
        c = load(path)
        file_cm = confusion(c.labels, rf.predict(geometric_features(c.block, feature_set=fs, hag=c.hag)), n)
        cm += file_cm
        files.append({"file": path, "source": cfg.source(path), **scores(file_cm, cmap.names)})
        print(f"{Path(path).name:45s} mIoU {files[-1]['miou']:.3f}", flush=True)
    res = scores(cm, cmap.names)
    res.update({"train_seconds": t_train, "predict_seconds": time.perf_counter() - t0, "val": list(cfg.val),
                "files": files, "mean_file_miou": float(np.mean([f["miou"] for f in files]))})
    print(json.dumps({k: v for k, v in res.items() if k not in ("confusion", "files")}, indent=1))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
