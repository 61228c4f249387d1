"""Fitting the forest that ships inside a checkpoint beside the network (``fgcloud.models.forest``).

The forest reads what the network reads: ``models.inputs.prepare``'s features of each training file
(the checkpoint's feature set, k and DTM settings), drawn evenly from the files, labels as the
network's training reads them (``load_labelled``). scikit-learn fits it (the ``train`` extra); the
fitted trees are stored as arrays, and inference needs no scikit-learn.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fgcloud.classes import ClassMap
from fgcloud.errors import OptionError

#: the forest of docs/model-selection.md (session 15's rule, written before its runs; 32 trees since session 16's E32)
PARAMS = {"n_estimators": 32, "max_depth": 18, "min_samples_leaf": 10, "max_features": "sqrt", "random_state": 0}
POINTS = 300_000
WEIGHT = 0.5


def file_features(path: str, source: str, class_map: ClassMap, model_cfg, ground: dict | None,
                  ambiguous_ground_hag: float = 0.0,
                  unlabelled_vegetation_hag: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(features (n, F) float32, labels (n,)) of a labelled file: the inputs ``prepare`` gives the network
    for the whole file as one tile."""
    from fgcloud.models.inputs import intensity_scale, prepare
    from fgcloud.training.data import load_labelled

    c = load_labelled(path, class_map, source=source, feature_set=model_cfg.feature_set, ground=ground,
                      ambiguous_ground_hag=ambiguous_ground_hag, unlabelled_vegetation_hag=unlabelled_vegetation_hag)
    if len(c.block) == 0:
        return np.zeros((0, model_cfg.in_features), np.float32), np.zeros(0, np.int64)
    scale = intensity_scale(histogram=np.bincount(c.block["intensity"].astype(np.int64), minlength=65536))
    prepared = prepare(c.block, 1, model_cfg.k, model_cfg.ratio, feature_set=model_cfg.feature_set, scale=scale,
                       hag=c.hag)
    return prepared.features, np.asarray(c.labels, np.int64)


def even_draw(labels: list[np.ndarray], points: int, rng: np.random.Generator) -> list[np.ndarray]:
    """The shipped forest's draw: ``points`` labelled points spread evenly over the files (indices per file)."""
    out = []
    for lab in labels:
        ok = np.flatnonzero(lab >= 0)
        out.append(rng.choice(ok, min(len(ok), points // max(len(labels), 1)), replace=False))
    return out


def class_draw(labels: list[np.ndarray], points: int, rng: np.random.Generator, power: float,
               file_weights: list[float]) -> list[np.ndarray]:
    """Points drawn as the network's crop centres are (``training.data.CropSampler``, ``centres = "class"``):
    class k gets ``round(points * n_k**power / sum_j n_j**power)`` of them (all where it has fewer), each of its
    points with a probability proportional to its file's weight. Indices per file, sorted."""
    n_classes = max((int(lab.max()) + 1 for lab in labels if len(lab)), default=0)
    counts = np.zeros(n_classes, np.int64)
    for lab in labels:
        counts += np.bincount(lab[lab >= 0], minlength=n_classes)
    present = np.flatnonzero(counts)
    share = counts[present].astype(np.float64) ** power
    quota = dict(zip(present.tolist(), np.round(points * share / share.sum()).astype(np.int64).tolist(), strict=True))
    picked = [[] for _ in labels]
    for k, want in quota.items():
        where = [np.flatnonzero(lab == k) for lab in labels]
        owner = np.concatenate([np.full(len(ix), f) for f, ix in enumerate(where)])
        index = np.concatenate(where)
        p = np.asarray(file_weights, np.float64)[owner]
        take = rng.choice(len(index), min(want, len(index)), replace=False, p=p / p.sum())
        for f in range(len(labels)):
            picked[f].append(index[take[owner[take] == f]])
    return [np.sort(np.concatenate(ix)) if ix else np.zeros(0, np.int64) for ix in picked]


def fit_forest(samples: list[tuple[np.ndarray, np.ndarray]], classes: tuple[str, ...], feature_set: str,
               points: int = POINTS, seed: int = 0, params: dict | None = None, weight: float = WEIGHT,
               meta: dict | None = None, gate: bool = False, channel_dropout: dict | None = None,
               draw: dict | None = None):
    """A ``Forest`` fitted on ``points`` labelled points drawn evenly from each (features, labels) pair; ``gate``:
    the agreement gate (``models.forest.gated_weight``; not the shipped recipe, docs/model-selection.md).

    ``draw`` (``{"power": p, "weights": [one per sample]}``): the points drawn class first instead, as the
    network's crops are (``class_draw``; candidate EC of docs/model-selection.md, not the shipped recipe).

    ``channel_dropout`` (``{"single_return": p, "intensity_drop": q}``, a training config's own values): each drawn
    point is made single-return with probability p (return ratio 1, number of returns 1/5) and, independently,
    loses its intensity with probability q, as the network's crops do (``training.data.drop_channels``), so that
    the forest is not the one that breaks on a sensor without them."""
    try:
        from sklearn.ensemble import RandomForestClassifier
    except ImportError:
        raise OptionError("fitting a forest needs scikit-learn: pip install 'fgcloud[train]'") from None
    from fgcloud.models.forest import from_sklearn

    rng = np.random.default_rng(seed)
    labels = [lab for _, lab in samples]
    if draw:
        if len(draw["weights"]) != len(samples):
            raise OptionError(f"class draw: {len(draw['weights'])} file weights for {len(samples)} files")
        takes = class_draw(labels, points, rng, float(draw["power"]), draw["weights"])
    else:
        takes = even_draw(labels, points, rng)
    x = np.concatenate([features[take] for (features, _), take in zip(samples, takes, strict=True)])
    y = np.concatenate([lab[take] for lab, take in zip(labels, takes, strict=True)])
    if len(y) == 0:
        raise OptionError("no labelled point to fit the forest on")
    dropout = {k: float(v) for k, v in (channel_dropout or {}).items() if v}
    if dropout:
        x = drop_feature_channels(x, dropout, rng)
    rf = RandomForestClassifier(**{**PARAMS, **(params or {})}, n_jobs=-1).fit(x, y)
    info = {"params": {**PARAMS, **(params or {})}, "points": int(len(y)), "seed": seed,
            **({"channel_dropout": dropout} if dropout else {}),
            **({"draw": {"centres": "class", "power": float(draw["power"])}} if draw else {}), **(meta or {})}
    return from_sklearn(rf, classes, feature_set, weight, info, gate)


#: where the feature sets (``models.inputs.FEATURE_SETS``) keep the channels a sensor may not give
INTENSITY, RETURN_RATIO, NUM_RETURNS = 0, 1, 2


def drop_feature_channels(x: np.ndarray, dropout: dict, rng: np.random.Generator) -> np.ndarray:
    """A copy of the features ``x`` with ``training.data.drop_channels``'s dropout applied point by point: the
    features ``prepare`` computes for a single-return point (return ratio 1, number of returns 1/5) and for a point
    without intensity (0)."""
    from fgcloud.models.inputs import FEATURE_SETS

    assert all(FEATURE_SETS[s][:3] == ("intensity", "return_ratio", "num_returns") for s in FEATURE_SETS)
    unknown = set(dropout) - {"single_return", "intensity_drop"}
    if unknown:
        raise OptionError(f"channel dropout of {', '.join(sorted(unknown))}: only single_return and intensity_drop")
    x = x.copy()
    single = rng.random(len(x)) < dropout.get("single_return", 0.0)
    x[single, RETURN_RATIO] = 1.0
    x[single, NUM_RETURNS] = 1.0 / 5.0
    x[rng.random(len(x)) < dropout.get("intensity_drop", 0.0), INTENSITY] = 0.0
    return x


def attach_forest(cfg, weights: str, out: Path, force: bool = False, log: Callable[[str], None] | None = None,
                  channel_dropout: bool = False, gate: bool = False, class_draw: bool = False) -> dict:
    """Fit the forest on ``cfg``'s training files with the network of ``weights`` and write the checkpoint
    (the same network, the forest in its ``"forest"`` table) to ``out``, atomically. Returns a summary.
    ``channel_dropout``: with ``cfg``'s own ``single_return`` / ``intensity_drop`` (``fit_forest``); ``gate``: the
    agreement gate on; ``class_draw``: the points drawn class first with ``cfg``'s ``centres_power`` and file weights
    (``class_draw``)."""
    import torch  # noqa: F401 - the checkpoint's tensors

    from fgcloud.io.writer import _umask, check_target
    from fgcloud.models.weights import load_model, save_checkpoint

    if str(out) == "-":
        raise OptionError("-o -: a checkpoint is a binary file; give a file name")
    try:
        import sklearn  # noqa: F401 - before minutes of features, not after
    except ImportError:
        raise OptionError("fitting a forest needs scikit-learn: pip install 'fgcloud[train]'") from None
    if not cfg.train:
        raise OptionError("the config has no training files to fit the forest on")
    check_target(str(out), [], force, what="-o")
    model, class_map, state = load_model(weights)
    inputs = state.get("inputs") or {}
    ground = inputs.get("ground") or cfg.ground
    t0 = time.perf_counter()
    samples = []
    for path in cfg.train:
        samples.append(file_features(path, cfg.source(path), class_map, model.cfg, ground, cfg.ambiguous_ground_hag,
                                     cfg.unlabelled_vegetation_hag))
        if log:
            log(f"forest features: {Path(path).name} ({len(samples[-1][1]):,} points)")
    dropout = {"single_return": cfg.single_return, "intensity_drop": cfg.intensity_drop} if channel_dropout else None
    draw = {"power": cfg.centres_power, "weights": [cfg.weights.get(p, 1.0) for p in cfg.train]} if class_draw else None
    forest = fit_forest(samples, tuple(class_map.names), model.cfg.feature_set, gate=gate, channel_dropout=dropout,
                        draw=draw, meta={"trained_on": [str(Path(p).name) for p in cfg.train], "network": Path(weights).name})
    seconds = time.perf_counter() - t0
    meta = {k: v for k, v in state.items() if k not in ("format", "model", "config", "class_map", "optimizer", "forest")
            and not k.startswith("_")}
    save_checkpoint(out, model, class_map, meta, extra={"forest": forest.to_state()})
    os.chmod(out, 0o666 & ~_umask())  # a file to share, as fgcloud export writes (mkstemp's is 0600)
    summary = {"file": str(out), "trees": forest.n_trees, "nodes": int(len(forest.feature)), "seconds": round(seconds, 1),
               "points": forest.meta["points"]}
    if log:
        log(f"forest: {forest.n_trees} trees, {summary['nodes']:,} nodes, {seconds:.0f} s -> {out}")
    return summary
