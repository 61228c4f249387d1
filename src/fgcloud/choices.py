"""The choices users pick from, in one light module (no numpy, numba or torch): the library checks
its options against these, and the CLI offers exactly these."""

from __future__ import annotations

from enum import Enum


class Action(str, Enum):
    """What ``filter`` does with noise: remove it, classify it (7/18), or set the withheld flag."""

    remove = "remove"
    classify = "classify"
    withhold = "withhold"


class Statistic(str, Enum):
    """mu/sigma of ``filter`` over per-point mean distances, or over all pair distances (Eqs. 1-2)."""

    point = "point"
    pair = "pair"


class Method(str, Enum):
    """``sample`` methods."""

    ids = "ids"
    random = "random"
    voxel = "voxel"
    fps = "fps"


class GroundMethod(str, Enum):
    """How ``ground`` makes the DTM: SMRF (the default) or the cloth simulation filter."""

    smrf = "smrf"
    csf = "csf"


class VoxelMode(str, Enum):
    nearest = "nearest"
    first = "first"


class WriteMode(str, Enum):
    """Where ``segment`` writes its labels."""

    classification = "classification"
    extra_dim = "extra-dim"


class Device(str, Enum):
    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


class Backend(str, Enum):
    """Where the network runs (``fgcloud.inference.backends``)."""

    auto = "auto"
    torch = "torch"
    onnx = "onnx"


class ExportFormat(str, Enum):
    """``fgcloud export`` formats."""

    onnx = "onnx"
    torchscript = "torchscript"


class CatalogMode(str, Enum):
    """Several inputs: one output each with neighbours as context, or one merged output."""

    per_file = "per-file"
    merge = "merge"


def values(enum: type[Enum]) -> tuple[str, ...]:
    return tuple(m.value for m in enum)
