"""NPM3D, Toronto-3D and DALES: PLY files whose points carry a class property.

Which property holds what (names matched without case; the first present wins):

| dataset | label | instance | intensity | GPS time | colour |
|---|---|---|---|---|---|
| npm3d | ``class`` | | ``reflectance`` | | |
| toronto3d | ``scalar_Label`` | | ``scalar_Intensity`` | ``scalar_GPSTime`` | ``red green blue`` |
| dales | ``sem_class``, ``class`` | ``ins_class`` | ``intensity`` | | |

Every other property is kept as an extra dimension of its own type (``scalar_ScanAngleRank``, NPM3D's
original-point coordinates, ...); one whose name the output already uses gets a ``ply_`` prefix. The
element read is ``vertex``, else the first element with x, y and z (DALES Objects calls it ``testing``).
A file without the label property (a test split) is converted unlabelled.

Intensity: integers within 0..65535 are LAS intensity as they are; anything else (floats, negative values)
is mapped linearly from the file's [min, max] into 16 bits (values in [0, 1] by x 65535), and the raw
property is kept as an extra dimension. Binary PLY is read through a memory map, one chunk at a time;
ascii PLY is parsed whole by plyfile (the three datasets ship binary files).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import laspy
import numpy as np

from fgcloud.convert.points import Chunk, IntensityMap, Schema, intensity_map, u16_rgb
from fgcloud.datasets import table
from fgcloud.errors import InputError
from fgcloud.io.laswriter import AddedDimension
from fgcloud.io.ply import _parse as parse_ply

SCALE = 1e-4
MAX_NAME = 32  # an extra-bytes struct's name field
#: names the output uses itself (with LAS's own dimension names): a PLY property of that name gets a prefix
RESERVED = ("label", "instance")


@dataclass(frozen=True)
class PlyLayout:
    label: tuple[str, ...]
    instance: tuple[str, ...] = ()
    intensity: tuple[str, ...] = ("intensity", "reflectance", "scalar_intensity")
    gps_time: tuple[str, ...] = ("gps_time", "gpstime", "scalar_gpstime")


LAYOUTS = {
    "npm3d": PlyLayout(label=("class",)),
    "toronto3d": PlyLayout(label=("scalar_label",)),
    "dales": PlyLayout(label=("sem_class", "class"), instance=("ins_class",)),
}


@dataclass
class _Plan:
    """Which PLY property goes where (filled by ``PlyCloud.schema``)."""

    xyz: tuple[str, str, str]
    label: str | None = None
    instance: str | None = None
    intensity: str | None = None
    intensity_map: IntensityMap | None = None
    gps_time: str | None = None
    rgb: tuple[str, str, str] | None = None
    extra: dict[str, str] = field(default_factory=dict)  # output name -> property


@dataclass
class PlyCloud:
    path: Path
    dataset: str
    relative: PurePosixPath = PurePosixPath()
    name: str = ""
    files: list[Path] = field(default_factory=list)
    _plan: _Plan | None = None

    def __post_init__(self) -> None:
        self.name = str(self.path)
        self.files = [self.path]
        self.relative = PurePosixPath(self.path.stem)

    def _vertices(self) -> np.ndarray:
        """The points' structured array (a memory map for binary files)."""
        ply, _ = parse_ply(self.path, self.name)
        elements = [e for e in ply.elements if e.name == "vertex"] or \
            [e for e in ply.elements if {"x", "y", "z"} <= {p.name.lower() for p in e.properties}]
        if not elements:
            raise InputError(f"{self.name}: no PLY element with x, y and z properties")
        data = elements[0].data
        if any(data.dtype[n].subdtype is not None or data.dtype[n].kind not in "iuf" for n in data.dtype.names):
            raise InputError(f"{self.name}: PLY element {elements[0].name!r} has list or non-numeric properties")
        return data

    def schema(self) -> Schema:
        if self.path.stat().st_size == 0:
            raise InputError(f"{self.name}: empty file (0 bytes)")
        data = self._vertices()
        if len(data) == 0:
            raise InputError(f"{self.name}: no points")
        layout = LAYOUTS[self.dataset]
        props = {n.lower(): n for n in data.dtype.names}
        if not {"x", "y", "z"} <= set(props):
            raise InputError(f"{self.name}: no x, y, z properties")
        plan = _Plan(xyz=(props["x"], props["y"], props["z"]))
        plan.label = next((props[n] for n in layout.label if n in props), None)
        plan.instance = next((props[n] for n in layout.instance if n in props), None) if plan.label else None
        plan.gps_time = next((props[n] for n in layout.gps_time if n in props), None)
        if all(c in props for c in ("red", "green", "blue")):
            plan.rgb = (props["red"], props["green"], props["blue"])
        plan.intensity = next((props[n] for n in layout.intensity if n in props), None)
        extra: list[AddedDimension] = []
        if plan.intensity:
            plan.intensity_map, exact = _intensity_plan(data, plan.intensity)
            if not exact:
                plan.extra[plan.intensity] = plan.intensity
        used = {*plan.xyz, plan.label, plan.instance, plan.gps_time, plan.intensity, *(plan.rgb or ())}
        for prop in data.dtype.names:
            if prop not in used:
                plan.extra[prop] = prop
        taken = {*RESERVED, *(n.lower() for n in laspy.PointFormat(7).dimension_names)}
        for out_name, prop in list(plan.extra.items()):
            new = f"ply_{prop}" if prop.lower() in taken else prop
            if len(new) > MAX_NAME or not new.isascii():
                raise InputError(f"{self.name}: PLY property {prop!r} cannot name a LAS extra dimension (at most "
                                 f"{MAX_NAME} ASCII characters)")
            del plan.extra[out_name]
            plan.extra[new] = prop
            extra.append(AddedDimension(new, data.dtype[prop].newbyteorder("<").str.lstrip("<|"),
                                        f"PLY property {prop}"[:31]))
        self._plan = plan
        inst = data.dtype[plan.instance] if plan.instance else None
        return Schema(table(self.dataset), SCALE, rgb=plan.rgb is not None, intensity=plan.intensity is not None,
                      gps_time=plan.gps_time is not None, labelled=plan.label is not None,
                      instance_dtype=("u4" if inst.itemsize > 2 or inst.kind == "f" else "u2") if inst else None,
                      extra=tuple(extra))

    def chunks(self, size: int) -> Iterator[Chunk]:
        plan = self._plan
        if plan is None:
            self.schema()
            plan = self._plan
        data = self._vertices()
        for start in range(0, len(data), size):
            part = data[start : start + size]
            xyz = np.stack([np.asarray(part[c], dtype=np.float64) for c in plan.xyz], axis=1)
            chunk = Chunk(xyz=xyz, first=start, label_file=self.name)
            if plan.label:
                chunk.labels = np.asarray(part[plan.label])
            if plan.instance:
                chunk.instance = _instance_ids(np.asarray(part[plan.instance]), self.name, chunk)
            if plan.intensity:
                chunk.intensity = plan.intensity_map.apply(np.asarray(part[plan.intensity]))
            if plan.gps_time:
                chunk.gps_time = np.asarray(part[plan.gps_time], dtype=np.float64)
            if plan.rgb:
                chunk.rgb = _rgb(np.stack([np.asarray(part[c]) for c in plan.rgb], axis=1), self.name, chunk)
            chunk.extra = {out: np.asarray(part[prop]) for out, prop in plan.extra.items()}
            yield chunk


def _intensity_plan(data: np.ndarray, prop: str, step: int = 1 << 22) -> tuple[IntensityMap, bool]:
    """The intensity map of a whole column (one pass in chunks over the memory map), and whether it is exact
    (the raw column then needs no copy)."""
    lo, hi = np.inf, -np.inf
    for start in range(0, len(data), step):
        v = np.asarray(data[prop][start : start + step], dtype=np.float64)
        v = v[np.isfinite(v)]
        if len(v):
            lo, hi = min(lo, float(v.min())), max(hi, float(v.max()))
    if lo > hi:
        lo, hi = 0.0, 1.0
    integer = data.dtype[prop].kind in "iu"
    mapping = intensity_map(lo, hi, integer)
    return mapping, integer and mapping == IntensityMap()


def _rgb(rgb: np.ndarray, name: str, chunk: Chunk) -> np.ndarray:
    if rgb.dtype.kind == "u" and rgb.dtype.itemsize == 2:
        return rgb.astype(np.uint16)  # already 16-bit
    return u16_rgb(rgb.astype(np.float64), name, chunk)


def _instance_ids(values: np.ndarray, name: str, chunk: Chunk) -> np.ndarray:
    f = values.astype(np.float64)
    bad = np.flatnonzero((f < 0) | (f != np.round(f)) | (f >= 2**32))
    if len(bad):
        raise InputError(f"{name}: {chunk.where(int(bad[0]))}: instance id {values[bad[0]].item()!r} is not an integer "
                         "in 0..2^32-1")
    return values.astype(np.uint32)


def finder(dataset: str):
    """``find`` for one of the PLY datasets."""

    def find(paths: list[Path]) -> list[PlyCloud]:
        clouds: list[PlyCloud] = []
        for p in paths:
            if p.is_dir():
                found = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() == ".ply")
                if not found:
                    raise InputError(f"{p}: no .ply files in it")
                clouds += [PlyCloud(f, dataset) for f in found]
            elif p.is_file():
                if p.suffix.lower() != ".ply":
                    raise InputError(f"{p}: not a PLY file (.ply)")
                clouds.append(PlyCloud(p, dataset))
            else:
                raise InputError(f"{p}: no such file or folder")
        return clouds

    return find
