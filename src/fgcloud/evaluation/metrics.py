"""Confusion matrix, overall accuracy and IoU; evaluating a model on labelled files.

``evaluate_clouds`` runs the files through the same tiled inference path as ``segment``
(``TiledCloud`` + ``predict_tiles``) and compares with the files' ASPRS classes mapped through the
model's class map; points whose code the map ignores do not count.
"""

from __future__ import annotations

import numpy as np

from fgcloud.classes import ClassMap
from fgcloud.errors import FgcloudError


def confusion(truth: np.ndarray, pred: np.ndarray, n: int) -> np.ndarray:
    """(n, n) int64, rows = truth, columns = prediction; truth < 0 is ignored."""
    ok = truth >= 0
    return np.bincount(truth[ok] * n + pred[ok], minlength=n * n).reshape(n, n)


def scores(cm: np.ndarray, names: tuple[str, ...] | list[str]) -> dict:
    """OA, mIoU over classes present in the truth, per-class IoU/precision/recall."""
    tp = np.diag(cm).astype(np.float64)
    truth = cm.sum(axis=1).astype(np.float64)
    pred = cm.sum(axis=0).astype(np.float64)
    union = truth + pred - tp
    present = truth > 0
    iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
    per_class = {
        name: {"iou": float(iou[i]) if present[i] else None, "precision": float(tp[i] / pred[i]) if pred[i] else None,
               "recall": float(tp[i] / truth[i]) if truth[i] else None, "points": int(truth[i])}
        for i, name in enumerate(names)
    }
    total = cm.sum()
    return {"oa": float(tp.sum() / total) if total else float("nan"),
            "miou": float(np.nanmean(iou[present])) if present.any() else float("nan"),
            "per_class": per_class, "confusion": cm.tolist(), "classes": list(names), "points": int(total)}


def evaluate_clouds(model, class_map: ClassMap, clouds, *, sources=None, ground: dict | None = None,
                    tile_points: int = 500_000, halo: float = 10.0, device: str = "cpu", workers: int = 1,
                    forest=None) -> dict:
    """Scores of ``model`` on labelled ``clouds`` (each file on its own): pooled over all files, and
    per file (``files``: each file's scores over the classes it has).

    ``sources`` names each file's class codes (``fgcloud.classes.SOURCE_CODES``; default asprs);
    ``ground`` the model's SMRF parameters (feature sets with the height above the DTM); ``forest`` the
    checkpoint's forest (``models.forest``), averaged with the network as ``segment`` does.
    """
    from fgcloud.inference.predict import Predictor, predict_tiles
    from fgcloud.tiling.tiled import TiledCloud
    from fgcloud.workdir import WorkFolder

    n = len(class_map.names)
    cm = np.zeros((n, n), dtype=np.int64)
    predictor = Predictor(model, class_map, device, ground=dict(ground or {}), forest=forest)
    files = []
    for i, cloud in enumerate(clouds):
        source = sources[i] if sources else "asprs"
        cmap = class_map.for_source(source)
        with WorkFolder() as folder, TiledCloud.build([cloud], folder, tile_points=tile_points, halo=halo) as tiled:
            predictor.attach(tiled)
            # one byte a point, on disk in the run's work folder: a file larger than memory is scored too
            dtype = np.uint8 if n < 255 else np.uint16
            unpredicted = np.iinfo(dtype).max
            pred = np.lib.format.open_memmap(folder / "pred.npy", mode="w+", dtype=dtype, shape=(max(tiled.n_points, 1),))
            pred[:] = unpredicted
            for index, probs in predict_tiles(predictor, tiled.tiles, workers=workers):
                pred[index] = probs.argmax(axis=1)
            file_cm = np.zeros((n, n), dtype=np.int64)
            for start, records in (tiled.stores[0].chunks(1 << 20) if tiled.n_points else ()):
                part = np.asarray(pred[start : start + len(records)], dtype=np.int64)
                if (part == unpredicted).any():  # a point no tile predicted must not score as class 0
                    raise FgcloudError(f"{cloud.name}: internal error: {int((part == unpredicted).sum())} points "
                                       "were not predicted; please report it")
                file_cm += confusion(cmap.to_model(np.asarray(records.classification)), part, n)
            del pred
            cm += file_cm
            files.append({"file": cloud.name, "source": source, "density": tiled.surface_density(),
                          **scores(file_cm, class_map.names)})
    return {**scores(cm, class_map.names), "files": files}
