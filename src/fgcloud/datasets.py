"""Every dataset's class table in one place: label ids and names as the dataset's papers use them, and
the LAS classification code each class is written with.

Codes. An ASPRS code (LAS 1.4 R15, Table 17) where one means the same thing: 2 ground, 3 low vegetation,
5 high vegetation (for "vegetation" of any height), 6 building, 11 road surface, 14 wire conductor.
Otherwise a user code (64-255) from the dataset's own block of 20, ``block + class id``: SemanticKITTI
100-119, S3DIS 120-139, Semantic3D 140-159, NPM3D 160-179, Toronto-3D 180-199, DALES 200-219. So no two
datasets share a user code, and none collides with the IGN user codes 64-67 that ``fgcloud stats``
names. The dataset's own "no class" label (unlabeled, unclassified, unknown) is ASPRS 1 (unclassified);
a file converted without labels is written with 0 (never classified). Within one dataset the codes are
distinct, so ``classification`` alone gives the class back (the converted file's ``label`` dimension
keeps the original id bit for bit).

This module is plain data (no numpy): ``fgcloud.classes`` can register the tables as class sources
(``source_codes``) without importing the converters.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum

from fgcloud.errors import RegistryError

UNCLASSIFIED = 1  # ASPRS: processed, in no class
NEVER_CLASSIFIED = 0  # ASPRS: no label at all


@dataclass(frozen=True)
class DatasetClass:
    """One class of a dataset's benchmark (for SemanticKITTI: a class of its learning map)."""

    id: int
    name: str
    code: int  # the LAS classification code written for it


@dataclass(frozen=True)
class DatasetTable:
    """A dataset's label ids, class names and LAS codes.

    ``classes[i].id == i``. ``raw_names`` lists every id a label file may hold; ``learning_map`` sends a raw
    id to its class (the identity except for SemanticKITTI, whose 34 raw ids map onto 19 classes plus
    unlabeled). ``unlabeled`` is the class that is never scored (None: every class is scored).
    """

    name: str
    title: str
    classes: tuple[DatasetClass, ...]
    unlabeled: int | None
    label_dtype: str  # numpy type of the ``label`` extra dimension
    reference: str
    raw_names: Mapping[int, str] = field(default_factory=dict)
    learning_map: Mapping[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.raw_names:  # labels are the class ids themselves
            object.__setattr__(self, "raw_names", {c.id: c.name for c in self.classes})
            object.__setattr__(self, "learning_map", {c.id: c.id for c in self.classes})
        codes = [c.code for c in self.classes]
        if len(set(codes)) != len(codes) or any(c.id != i for i, c in enumerate(self.classes)):
            raise ValueError(f"{self.name}: class ids must be 0..n-1 and codes distinct")

    @property
    def scored(self) -> tuple[DatasetClass, ...]:
        """The classes a benchmark scores (every class but ``unlabeled``), in id order."""
        return tuple(c for c in self.classes if c.id != self.unlabeled)

    def code_of_raw(self, raw: int) -> int:
        return self.classes[self.learning_map[raw]].code

    def source_codes(self) -> dict[int, str]:
        """LAS code -> class name over the scored classes (``fgcloud.classes.SOURCE_CODES`` form)."""
        return {c.code: c.name for c in self.scored}

    def class_map(self) -> dict:
        """The scored classes as a ``ClassMap.from_dict`` dict (a config's ``[classes]`` table)."""
        return {"names": [c.name for c in self.scored],
                "codes": {str(c.code): i for i, c in enumerate(self.scored)},
                "write_codes": [c.code for c in self.scored]}


def _classes(names: list[str], asprs: dict[str, int], block: int, unlabeled: str | None = None) -> tuple:
    """Classes in id order: the ASPRS code where ``asprs`` names one, else ``block + id``."""
    out = []
    for i, name in enumerate(names):
        code = UNCLASSIFIED if name == unlabeled else asprs.get(name, block + i)
        out.append(DatasetClass(i, name, code))
    return tuple(out)


# SemanticKITTI: semantic-kitti-api config/semantic-kitti.yaml (labels, learning_map, learning_map_inv)
_KITTI_RAW = {
    0: "unlabeled", 1: "outlier", 10: "car", 11: "bicycle", 13: "bus", 15: "motorcycle", 16: "on-rails",
    18: "truck", 20: "other-vehicle", 30: "person", 31: "bicyclist", 32: "motorcyclist", 40: "road",
    44: "parking", 48: "sidewalk", 49: "other-ground", 50: "building", 51: "fence", 52: "other-structure",
    60: "lane-marking", 70: "vegetation", 71: "trunk", 72: "terrain", 80: "pole", 81: "traffic-sign",
    99: "other-object", 252: "moving-car", 253: "moving-bicyclist", 254: "moving-person",
    255: "moving-motorcyclist", 256: "moving-on-rails", 257: "moving-bus", 258: "moving-truck",
    259: "moving-other-vehicle",
}
_KITTI_LEARNING = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8, 40: 9, 44: 10, 48: 11,
    49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17, 80: 18, 81: 19, 99: 0, 252: 1, 253: 7,
    254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5,
}
_KITTI_CLASSES = ["unlabeled", "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
                  "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence", "vegetation",
                  "trunk", "terrain", "pole", "traffic-sign"]

TABLES: dict[str, DatasetTable] = {
    "semantickitti": DatasetTable(
        "semantickitti", "SemanticKITTI",
        _classes(_KITTI_CLASSES, {"road": 11, "building": 6, "vegetation": 5, "terrain": 2}, 100, "unlabeled"),
        unlabeled=0, label_dtype="u2", raw_names=_KITTI_RAW, learning_map=_KITTI_LEARNING,
        reference="Behley et al., ICCV 2019; semantic-kitti-api config/semantic-kitti.yaml"),
    # S3DIS: the 13 classes of Armeni et al. (CVPR 2016), in the order of PointNet's meta/class_names.txt
    "s3dis": DatasetTable(
        "s3dis", "S3DIS",
        _classes(["ceiling", "floor", "wall", "beam", "column", "window", "door", "table", "chair", "sofa",
                  "bookcase", "board", "clutter"], {}, 120),
        unlabeled=None, label_dtype="u1",
        reference="Armeni et al., CVPR 2016; charlesq34/pointnet sem_seg/meta/class_names.txt"),
    "semantic3d": DatasetTable(
        "semantic3d", "Semantic3D",
        _classes(["unlabeled", "man-made terrain", "natural terrain", "high vegetation", "low vegetation",
                  "buildings", "hard scape", "scanning artefacts", "cars"],
                 {"man-made terrain": 11, "natural terrain": 2, "high vegetation": 5, "low vegetation": 3,
                  "buildings": 6}, 140, "unlabeled"),
        unlabeled=0, label_dtype="u1", reference="Hackel et al., ISPRS Annals 2017 (semantic3d.net)"),
    # NPM3D benchmark (Paris-Lille-3D, 10 classes): "pole" = pole, road sign, traffic light; "bollard" = bollard,
    # small pole; "natural" = natural, vegetation
    "npm3d": DatasetTable(
        "npm3d", "NPM3D",
        _classes(["unclassified", "ground", "building", "pole", "bollard", "trash can", "barrier", "pedestrian",
                  "car", "natural"], {"ground": 2, "building": 6, "natural": 5}, 160, "unclassified"),
        unlabeled=0, label_dtype="u1", reference="Roynard et al., IJRR 2018 (npm3d.fr benchmark, 10 classes)"),
    "toronto3d": DatasetTable(
        "toronto3d", "Toronto-3D",
        _classes(["unclassified", "road", "road marking", "natural", "building", "utility line", "pole", "car",
                  "fence"], {"road": 11, "natural": 5, "building": 6, "utility line": 14}, 180, "unclassified"),
        unlabeled=0, label_dtype="u1", reference="Tan et al., CVPRW 2020; WeikaiTan/Toronto-3D README"),
    "dales": DatasetTable(
        "dales", "DALES",
        _classes(["unknown", "ground", "vegetation", "cars", "trucks", "power lines", "fences", "poles",
                  "buildings"], {"ground": 2, "vegetation": 5, "power lines": 14, "buildings": 6}, 200, "unknown"),
        unlabeled=0, label_dtype="u1", reference="Varney et al., CVPRW 2020 (DALES)"),
}

#: the datasets ``fgcloud convert --from`` reads
Dataset = Enum("Dataset", {name: name for name in TABLES}, type=str)  # type: ignore[misc]


def table(name: str) -> DatasetTable:
    if name not in TABLES:
        raise RegistryError(f"unknown dataset {name!r}; valid: {', '.join(TABLES)}")
    return TABLES[name]


def source_codes() -> dict[str, dict[int, str]]:
    """Every dataset as a class source: name -> {LAS code: class name} (``fgcloud.classes.SOURCE_CODES``)."""
    return {name: t.source_codes() for name, t in TABLES.items()}
