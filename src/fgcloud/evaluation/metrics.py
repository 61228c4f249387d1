"""Confusion matrix, overall accuracy and IoU; evaluating a model on labelled files.

``ScoreStage`` is a scoring stage of the runner (``runner.pipeline``) with no point output: the network's tiles
as ``segment`` runs them (``predict_tiles``) in ``run``, each point's class in a disk-backed column, then the
points streamed in order through ``apply``, which compares them with the file's own classes mapped through the
model's class map (points whose code the map ignores do not count). So a file's memory is bounded as every
command's is. ``evaluate_clouds`` runs it over each file on its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fgcloud.classes import ClassMap
from fgcloud.columns import scatter
from fgcloud.errors import FgcloudError
from fgcloud.inference.predict import Predictor, predict_tiles
from fgcloud.runner.pipeline import PipelineOptions, Stage, StageContext, StageReport, run_stage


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


@dataclass
class ScoreReport(StageReport):
    """One file's scores (``scores``) with its name, class codes and surface density."""

    file: str = ""
    source: str = "asprs"
    density: float = 0.0
    cm: np.ndarray | None = None  # (n, n) int64, the file's confusion matrix
    names: tuple[str, ...] = field(default_factory=tuple)
    bridges: dict | None = None  # the deck rule's figures (None: not asked for)
    fallback: dict | None = None  # what inference.fallback did when the first labels failed the guard
    sparse: dict | None = None  # rule R: the forest alone labelled this sparse file (Predictor.sparse)

    def stage_dict(self) -> dict:
        out = {"file": self.file, "source": self.source, "density": self.density, **scores(self.cm, self.names)}
        if self.bridges is not None:
            out["bridges"] = self.bridges
        if self.sparse is not None:
            out["forest_alone"] = self.sparse
        if self.fallback is not None:
            out["fallback"] = self.fallback
        return out


class ScoreStage(Stage):
    """The model's classes against a file's own, as a stage that writes no points.

    ``predictor`` is shared by the files of one evaluation (``inference.predict.Predictor``, the network and the
    checkpoint's forest); ``source`` names the file's class codes (``fgcloud.classes.SOURCE_CODES``); ``halo``
    the metres of context of every tile, as ``segment --halo``.
    """

    name = "evaluate"

    def __init__(self, predictor: Predictor, source: str = "asprs", *, halo: float = 10.0, workers: int = 1,
                 bridges: bool = False, fallback: bool = True) -> None:
        self.predictor = predictor
        self.bridges = bridges
        self.fallback = fallback  # as segment: implausible labels made again (inference.fallback)
        self.halo_m = halo
        self.workers = workers
        names = tuple(predictor.class_map.names)
        self.cmap = predictor.class_map.for_source(source)
        self.rep = ScoreReport(source=source, cm=np.zeros((len(names), len(names)), np.int64), names=names)

    def halo(self) -> float | None:
        return self.halo_m

    def max_halo(self, density: float) -> float | None:
        return self.halo_m

    def setup(self, ctx: StageContext) -> None:
        from fgcloud.inference.predict import sparse_warning

        self.predictor.attach(ctx.tiled)
        self.rep.file = ", ".join(c.name for c in ctx.tiled.clouds)
        self.rep.density = ctx.tiled.surface_density()
        self.rep.sparse = self.predictor.sparse
        if sparse_warning(self.predictor):  # as segment says it: the scores are of the forest's labels
            ctx.tiled.clouds[0].warnings.append(sparse_warning(self.predictor))

    def run(self, ctx: StageContext) -> None:
        n = len(self.rep.names)
        # one byte a point, on disk in the run's work folder: a file larger than memory is scored too
        dtype = np.uint8 if n < 255 else np.uint16
        self.unpredicted = np.iinfo(dtype).max
        def label(suffix: str):
            pred = ctx.columns.add(f"evaluate_pred{suffix}", dtype, fill=self.unpredicted)
            for index, probs in predict_tiles(self.predictor, ctx.tiled.tiles, workers=self.workers):
                scatter(index, (pred, probs.argmax(axis=1)))
                ctx.columns.release()
            return pred

        from fgcloud.inference.fallback import label_with_fallback, warning_of

        self.pred, self.rep.fallback = label_with_fallback(self.predictor, label, self.fallback)
        if warning_of(self.rep.fallback):  # on stderr, as segment says it: the scores are of those labels
            ctx.tiled.clouds[0].warnings.append(f"{self.rep.file}: {warning_of(self.rep.fallback)}")
        if self.bridges:  # as segment --bridges writes them
            from fgcloud.inference.bridges import mark_bridges

            self.rep.bridges = mark_bridges(ctx.tiled, self.pred, self.rep.names, self.predictor.cloud_dtm(ctx.tiled))

    def apply(self, start: int, records, header):
        part = np.asarray(self.pred[start : start + len(records)], dtype=np.int64)
        missed = int((part == self.unpredicted).sum())
        if missed:  # a point no tile predicted must not score as class 0
            raise FgcloudError(f"{self.rep.file}: internal error: {missed} points were not predicted; please report it")
        self.rep.cm += confusion(self.cmap.to_model(np.asarray(records.classification)), part, len(self.rep.names))
        return records

    def report(self) -> dict:
        return {"stage": self.name, **self.rep.stage_dict()}


def evaluate_clouds(model, class_map: ClassMap, clouds, *, sources=None, ground: dict | None = None,
                    tile_points: int = 500_000, halo: float = 10.0, device: str = "cpu", workers: int = 1,
                    forest=None, bridges: bool = False, fallback: bool = True, domain: dict | None = None,
                    sparse_forest: bool = False) -> dict:
    """Scores of ``model`` on labelled ``clouds`` (each file on its own): pooled over all files, and
    per file (``files``: each file's scores over the classes it has).

    ``sources`` names each file's class codes (``fgcloud.classes.SOURCE_CODES``; default asprs);
    ``ground`` the model's SMRF parameters (feature sets with the height above the DTM); ``forest`` the
    checkpoint's forest (``models.forest``), averaged with the network as ``segment`` does; ``fallback``: labels
    the collapse guard finds implausible are made again, as ``segment`` makes them; ``domain`` (the checkpoint's
    ``inputs.domain``) with ``sparse_forest``: rule R, the forest alone on a cloud sparser than half the lowest
    density the network trained on, as ``segment`` without ``--forest-weight``. Each file is a run of
    ``ScoreStage`` over the runner, with no point output.
    """
    n = len(class_map.names)
    cm = np.zeros((n, n), dtype=np.int64)
    predictor = Predictor(model, class_map, device, ground=dict(ground or {}), forest=forest, domain=dict(domain or {}),
                          sparse_forest=sparse_forest)
    files = []
    for i, cloud in enumerate(clouds):
        stage = ScoreStage(predictor, sources[i] if sources else "asprs", halo=halo, workers=workers, bridges=bridges,
                           fallback=fallback)
        run_stage(stage, [cloud], None, PipelineOptions(tile_points=tile_points))
        cm += stage.rep.cm
        files.append(stage.rep.stage_dict())
    return {**scores(cm, class_map.names), "files": files}
