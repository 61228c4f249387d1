"""The benchmarks' evaluation rules, as data and one function.

A :class:`Protocol` names the dataset (its class table in ``fgcloud.datasets``, which is also the
class source files are read with), the classes its score averages over, the metrics it reports and the
split it is scored on. :func:`score` applies it to a confusion matrix (rows truth, columns prediction,
over a model's class names, as ``evaluate_clouds`` returns it):

- points whose true class is not one of the protocol's classes (the dataset's unlabeled class) do not
  count; a point of a protocol class predicted as any other class of the model is an error;
- IoU_c = TP / (TP + FP + FN); mIoU is the mean over the protocol's classes. A class with no true and no
  predicted point has no IoU: it is left out of the mean and listed in ``missing`` (on a benchmark's full
  split every class is present; on a subset the mean is then not the benchmark's number);
- OA = correct / counted points; mAcc (S3DIS) = mean over classes of TP / (TP + FN).

``fgcloud evaluate --protocol NAME`` reads files with the protocol's class source and adds
``score(...)`` to its report.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

from fgcloud.datasets import table
from fgcloud.errors import OptionError, RegistryError


@dataclass(frozen=True)
class Protocol:
    name: str
    dataset: str  # table in fgcloud.datasets, and class source of the files
    metrics: tuple[str, ...]  # the first is the benchmark's headline number
    split: str  # what is scored (files below the documented dataset root)
    reference: str

    @property
    def classes(self) -> tuple[str, ...]:
        return tuple(c.name for c in table(self.dataset).scored)


PROTOCOLS: dict[str, Protocol] = {p.name: p for p in (
    Protocol("semantickitti", "semantickitti", ("miou", "oa"),
             "validation: sequence 08 (the test sequences 11-21 are scored by the benchmark server)",
             "semantic-kitti-api evaluate_semantics.py: IoU over the 19 classes, label 0 (unlabeled) ignored"),
    Protocol("s3dis-area5", "s3dis", ("miou", "oa", "macc"), "Area 5, every room (trained on Areas 1-4 and 6)",
             "mIoU and OA over the 13 classes of Area 5, as PointNet, KPConv and RandLA-Net report it"),
    Protocol("semantic3d", "semantic3d", ("miou", "oa"),
             "reduced-8 (4 test scans, scored by semantic3d.net); locally: the 2 validation scans",
             "semantic3d.net: IoU and OA over the 8 classes, label 0 (unlabeled) ignored"),
    Protocol("npm3d", "npm3d", ("miou", "oa"),
             "test: ajaccio_2, ajaccio_57, dijon_9 (scored by npm3d.fr); locally: Lille1_2",
             "NPM3D benchmark: mIoU over the 9 classes, 0 (unclassified) ignored"),
    Protocol("toronto3d", "toronto3d", ("miou", "oa"), "test: L002 (trained on L001, L003, L004)",
             "Tan et al. 2020: OA and mIoU over the 8 classes, 0 (unclassified) ignored"),
    Protocol("dales", "dales", ("miou", "oa"), "test: the 11 test tiles (trained on the 29 training tiles)",
             "Varney et al. 2020: OA and mIoU over the 8 classes, 0 (unknown) ignored"),
)}


#: the names ``fgcloud evaluate --protocol`` takes
ProtocolName = Enum("ProtocolName", {name: name for name in PROTOCOLS}, type=str)  # type: ignore[misc]


def protocol(name: str) -> Protocol:
    if name not in PROTOCOLS:
        raise RegistryError(f"unknown protocol {name!r}; valid: {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name]


def check_classes(proto: Protocol, names: Sequence[str]) -> None:
    """Refuse a model that does not predict every class the protocol scores (before any point is read)."""
    lacking = [c for c in proto.classes if c not in names]
    if lacking:
        raise OptionError(f"--protocol {proto.name}: the model's classes ({', '.join(names)}) lack "
                          f"{', '.join(lacking)}; it needs a model trained on the {table(proto.dataset).title} "
                          "classes (configs/paper/)")


def score(proto: Protocol, confusion: np.ndarray, names: Sequence[str]) -> dict:
    """The protocol's metrics from ``confusion`` ((n, n), rows truth, columns prediction, over ``names``)."""
    cm = np.asarray(confusion, dtype=np.int64)
    names = list(names)
    check_classes(proto, names)
    idx = np.array([names.index(c) for c in proto.classes])
    rows = cm[idx]  # [n_protocol, n_model]: every prediction of a protocol class's points
    tp = rows[:, idx].diagonal().astype(np.float64)
    truth = rows.sum(axis=1).astype(np.float64)  # TP + FN
    predicted = cm[idx][:, idx].sum(axis=0).astype(np.float64)  # TP + FP, among counted points
    union = truth + predicted - tp
    iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
    acc = np.where(truth > 0, tp / np.maximum(truth, 1), np.nan)
    total = truth.sum()
    values = {"miou": float(np.nanmean(iou)) if (union > 0).any() else None,
              "oa": float(tp.sum() / total) if total else None,
              "macc": float(np.nanmean(acc)) if (truth > 0).any() else None}
    return {"protocol": proto.name, "dataset": proto.dataset, "split": proto.split,
            **{m: values[m] for m in proto.metrics},
            "per_class": {c: (float(v) if v == v else None) for c, v in zip(proto.classes, iou, strict=True)},
            "missing": [c for c, u in zip(proto.classes, union, strict=True) if u == 0],
            "points": int(total)}


def apply(proto: Protocol, result: dict) -> dict:
    """``score`` of an ``evaluate_clouds`` result (its ``confusion`` and ``classes``)."""
    return score(proto, np.asarray(result["confusion"]), result["classes"])
