"""From a dataset's columns to LAS 1.4 point records: the one place every converter writes through.

A converter yields :class:`Chunk` s (coordinates, raw label ids, colour, intensity, extra columns) under a
:class:`Schema` fixed before the first point; :func:`write_las` turns them into point format 6 (7 with
colour) records and streams them through fgcloud's atomic writer (``io.writer.OutputSet``: a failed or
interrupted conversion leaves neither an output nor a temporary file).

What every output holds:

- x, y, z at ``Schema.scale`` (an int32 per axis: a coordinate is within ``scale / 2`` of its input);
- ``classification``: the class of the point's label through the dataset's table (``tables.py``);
- ``label`` (and ``instance`` where the dataset has one): the original ids, unchanged;
- one return of one (the datasets do not record returns), RGB x 257, intensity in 16 bits;
- a Classification Lookup VLR (LASF_Spec 0: code -> class name) and a Text Area Description VLR
  (LASF_Spec 3) holding, as JSON, the dataset, the input files and the code -> id -> name table.
"""

from __future__ import annotations

import copy
import datetime
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import laspy
import numpy as np

from fgcloud import __version__
from fgcloud.datasets import NEVER_CLASSIFIED, DatasetTable
from fgcloud.errors import InputError
from fgcloud.io.laswriter import AddedDimension
from fgcloud.io.layout import MAX_COORDINATE, layout_from_laspy
from fgcloud.io.writer import OutputHeader, OutputSet

_INT32 = 2**31 - 1
#: coordinates whose magnitude stays within this many scaled units are stored with offset 0
_NO_OFFSET = 2**30


@dataclass(frozen=True)
class Schema:
    """What a converted file holds besides x, y, z; fixed before its first point is written.

    ``extra`` are further extra dimensions (KITTI's ``remission``, a PLY file's other properties);
    ``label`` and ``instance`` are added by the schema itself.
    """

    table: DatasetTable
    scale: float
    rgb: bool = False
    intensity: bool = False
    gps_time: bool = False
    labelled: bool = True
    instance_dtype: str | None = None
    extra: tuple[AddedDimension, ...] = ()

    @property
    def point_format(self) -> int:
        return 7 if self.rgb else 6

    def dimensions(self) -> tuple[AddedDimension, ...]:
        dims = []
        if self.labelled:
            dims.append(AddedDimension("label", self.table.label_dtype, f"{self.table.title} label id"))
        if self.labelled and self.instance_dtype:
            dims.append(AddedDimension("instance", self.instance_dtype, f"{self.table.title} instance id"))
        return (*dims, *self.extra)


@dataclass
class Chunk:
    """Consecutive points of one input. Shapes: xyz (n, 3) float64 metres; labels (raw dataset ids),
    instance, intensity (uint16), gps_time (n,); rgb (n, 3) uint16 (LAS 16-bit); extra: name -> (n,).

    ``unit`` and ``first`` say where the chunk starts in its input, for messages: the index of its first
    point (0-based), or of its first line or row (1-based in messages; rows do not count blank lines).
    ``label_file`` and ``label_at`` do the same for the labels when they come from another file.
    """

    xyz: np.ndarray
    labels: np.ndarray | None = None
    instance: np.ndarray | None = None
    rgb: np.ndarray | None = None
    intensity: np.ndarray | None = None
    gps_time: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    label_file: str = ""
    first: int = 0
    unit: str = "point"  # "point", "line" or "row"
    label_at: tuple[str, int] | None = None  # (unit, first) of the labels in label_file, if not the points
    #: the file these points were read from when it is not the source's own name (an S3DIS room's annotation file)
    points_file: str = ""

    def where(self, i: int, labels: bool = False) -> str:
        unit, first = self.label_at if labels and self.label_at else (self.unit, self.first)
        return f"point {first + i:,}" if unit == "point" else f"{unit} {first + i + 1:,}"


def label_lut(table: DatasetTable) -> np.ndarray:
    """(max raw id + 1,) int16: the LAS code of every raw label id, -1 where the id is not the dataset's."""
    lut = np.full(max(table.raw_names) + 1, -1, dtype=np.int16)
    for raw in table.raw_names:
        lut[raw] = table.code_of_raw(raw)
    return lut


def classify(table: DatasetTable, lut: np.ndarray, chunk: Chunk) -> np.ndarray:
    """(n,) uint8 LAS codes of the chunk's labels; an id that is not an integer of the table is an
    InputError naming the label file and the line or point."""
    ids = chunk.labels
    if ids.dtype.kind == "f":
        bad = np.flatnonzero(~np.isfinite(ids) | (ids != np.round(ids)))
        if len(bad):
            raise InputError(f"{chunk.label_file}: {chunk.where(int(bad[0]), True)}: label {float(ids[bad[0]]):g} is "
                             f"not an integer {table.title} class id")
    ids = ids.astype(np.int64)
    inside = (ids >= 0) & (ids < len(lut))
    codes = np.where(inside, lut[np.clip(ids, 0, len(lut) - 1)], -1)
    bad = np.flatnonzero(codes < 0)
    if len(bad):
        known = ", ".join(str(k) for k in sorted(table.raw_names))
        raise InputError(f"{chunk.label_file}: {chunk.where(int(bad[0]), True)}: label {int(ids[bad[0]])} is not a "
                         f"{table.title} class id (valid: {known})")
    return codes.astype(np.uint8)


def lookup_vlr(table: DatasetTable) -> laspy.VLR:
    """LAS 1.4 Classification Lookup (LASF_Spec 0): 256 x {uint8 class, char[15] description}."""
    data = bytearray(256 * 16)
    for code in range(256):
        data[code * 16] = code
    for cls in table.classes:
        data[cls.code * 16 + 1 : cls.code * 16 + 16] = cls.name.encode("ascii")[:15].ljust(15, b"\0")
    return laspy.VLR("LASF_Spec", 0, "Classification Lookup", bytes(data))


def description_vlr(table: DatasetTable, sources: list[str], notes: dict) -> laspy.VLR:
    """LAS 1.4 Text Area Description (LASF_Spec 3): what the file was converted from, as JSON."""
    text = json.dumps({
        "converted_by": f"fgcloud {__version__} convert", "dataset": table.name, "title": table.title,
        "sources": sources,
        "classes": {str(c.code): {"id": c.id, "name": c.name, "scored": c.id != table.unlabeled}
                    for c in table.classes},
        "raw_labels": {str(k): v for k, v in table.raw_names.items()} if table.raw_names else {},
        "unlabelled_points_code": NEVER_CLASSIFIED, **notes,
    }, ensure_ascii=True, sort_keys=True)
    return laspy.VLR("LASF_Spec", 3, "fgcloud convert", text.encode("ascii") + b"\0")


def output_header(schema: Schema, offsets: np.ndarray, sources: list[str], created: datetime.date,
                  notes: dict | None = None) -> OutputHeader:
    """The LAS 1.4 header (and raw layout) of a converted file."""
    base = laspy.LasHeader(point_format=schema.point_format, version="1.4")
    base.scales = np.full(3, schema.scale)
    base.offsets = offsets
    base.system_identifier = f"fgcloud convert {schema.table.name}"[:32]
    base.generating_software = f"fgcloud {__version__}"[:32]
    base.creation_date = created
    base.global_encoding.wkt = True  # LAS 1.4 R15: required for point formats 6-10 (no CRS is written)
    base.vlrs.append(lookup_vlr(schema.table))
    base.vlrs.append(description_vlr(schema.table, sources, notes or {}))
    layout = layout_from_laspy(base)
    dims = schema.dimensions()
    header = copy.deepcopy(base)
    if dims:
        header.add_extra_dims([laspy.ExtraBytesParams(name=d.name, type=d.dtype, description=d.description[:31])
                               for d in dims])
    return OutputHeader(layout, header, dims)


def choose_offsets(xyz: np.ndarray, scale: float) -> np.ndarray:
    """0 where the first chunk's coordinates fit well within int32 at ``scale``, else its minimum rounded
    down to a kilometre (UTM coordinates: Toronto-3D, DALES)."""
    if len(xyz) == 0:
        return np.zeros(3)
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    big = np.maximum(np.abs(lo), np.abs(hi)) / scale > _NO_OFFSET
    return np.where(big, np.floor(lo / 1000.0) * 1000.0, 0.0)


def check_storable(chunk: Chunk, offsets: np.ndarray, scale: float, name: str) -> None:
    """Offsets a LAS file can carry and fgcloud reads back: every reader refuses a header whose scaled
    integers reach past ``MAX_COORDINATE`` (x = 1e30 once made a LAZ no command would open)."""
    if not np.isfinite(chunk.xyz).all():
        return  # ``to_records`` names the NaN or infinite coordinate
    reach = np.abs(offsets) + scale * 2**31
    for axis in np.flatnonzero(~(reach <= MAX_COORDINATE)):
        bad = int(np.argmax(np.abs(chunk.xyz[:, axis])))
        raise InputError(f"{chunk.points_file or name}: {chunk.where(bad)}: {'xyz'[axis]} = {chunk.xyz[bad, axis]:g} "
                         f"cannot be stored: LAS coordinates at scale {scale:g} reach at most about "
                         f"{MAX_COORDINATE - scale * 2**31:.6g} from 0")


def to_records(chunk: Chunk, schema: Schema, out: OutputHeader, codes: np.ndarray | None,
               name: str) -> laspy.ScaleAwarePointRecord:
    """The chunk as point records of ``out``'s format."""
    n = len(chunk.xyz)
    rec = laspy.ScaleAwarePointRecord.zeros(n, header=out.header)
    scales, offsets = out.header.scales, out.header.offsets
    if not np.isfinite(chunk.xyz).all():
        bad = int(np.flatnonzero(~np.isfinite(chunk.xyz).all(axis=1))[0])
        raise InputError(f"{chunk.points_file or name}: {chunk.where(bad)}: coordinate is NaN or infinite")
    ints = np.round((chunk.xyz - offsets) / scales)
    if (np.abs(ints) > _INT32).any():
        # the offsets come from the first chunk, an outlier in it included: name the point farthest from the
        # chunk's median, not the first one that no longer fits
        bad = int(np.argmax(np.abs(chunk.xyz - np.median(chunk.xyz, axis=0)).max(axis=1)))
        raise InputError(f"{chunk.points_file or name}: {chunk.where(bad)}: coordinates {chunk.xyz[bad].tolist()} are "
                         "too far from the "
                         f"file's first points for LAS integers at scale {schema.scale:g}")
    rec.X, rec.Y, rec.Z = (ints[:, k].astype(np.int32) for k in range(3))
    rec.return_number = np.ones(n, np.uint8)  # the datasets record no returns: one return of one
    rec.number_of_returns = np.ones(n, np.uint8)
    rec.classification = codes if codes is not None else np.full(n, NEVER_CLASSIFIED, np.uint8)
    if schema.rgb:
        rec.red, rec.green, rec.blue = chunk.rgb[:, 0], chunk.rgb[:, 1], chunk.rgb[:, 2]
    if schema.intensity:
        rec.intensity = chunk.intensity
    if schema.gps_time:
        rec.gps_time = chunk.gps_time
    if schema.labelled:
        rec["label"] = chunk.labels.astype(schema.table.label_dtype)
        if schema.instance_dtype:
            rec["instance"] = chunk.instance.astype(schema.instance_dtype)
    for dim in schema.extra:
        rec[dim.name] = chunk.extra[dim.name]
    return rec


@dataclass
class Written:
    points: int
    classes: dict[int, int]  # LAS code -> points


def write_las(target: str | Path, schema: Schema, chunks: Iterable[Chunk], *, name: str, sources: list[str],
              created: datetime.date, force: bool = False, notes: dict | None = None) -> Written:
    """Stream ``chunks`` into a LAS/LAZ 1.4 file at ``target`` (LAZ for ``.laz``), committed only when every
    chunk converted; an empty input is an InputError (no output)."""
    lut = label_lut(schema.table) if schema.labelled else None
    counts = np.zeros(256, dtype=np.int64)
    total = 0
    iterator: Iterator[Chunk] = iter(chunks)
    first = next(iterator, None)
    if first is None or len(first.xyz) == 0:
        raise InputError(f"{name}: no points")
    offsets = choose_offsets(first.xyz, schema.scale)
    check_storable(first, offsets, schema.scale, name)
    out = output_header(schema, offsets, sources, created, notes)
    with OutputSet(force) as outputs:
        sink = outputs.open(target, out, "laz" if str(target).lower().endswith(".laz") else "las")
        for chunk in _chain(first, iterator):
            if len(chunk.xyz) == 0:
                continue
            codes = classify(schema.table, lut, chunk) if lut is not None else None
            sink.write_points(to_records(chunk, schema, out, codes, name))
            counts += np.bincount(codes if codes is not None else np.zeros(0, np.uint8), minlength=256)[:256]
            total += len(chunk.xyz)
    return Written(total, {int(c): int(k) for c, k in enumerate(counts) if k})


def _chain(first: Chunk, rest: Iterator[Chunk]) -> Iterator[Chunk]:
    yield first
    yield from rest


@dataclass(frozen=True)
class IntensityMap:
    """Raw intensity -> LAS uint16: ``round((v - lo) / (hi - lo) * 65535)``, clipped to 0..65535.

    ``lo = 0, hi = 65535`` keeps 16-bit integers as they are; ``hi - lo = 65535 / 16`` is an exact x16 (the
    12-bit Semantic3D intensities).
    """

    lo: float = 0.0
    hi: float = 65535.0

    def apply(self, values: np.ndarray) -> np.ndarray:
        f = np.nan_to_num(np.asarray(values, dtype=np.float64), nan=self.lo, posinf=self.hi, neginf=self.lo)
        return np.clip(np.round((f - self.lo) / (self.hi - self.lo) * 65535.0), 0, 65535).astype(np.uint16)

    def exact(self, values: np.ndarray) -> bool:
        """Whether the uint16 values give ``values`` back (inverting the map) bit for bit in their type."""
        v = np.asarray(values)
        back = self.apply(v).astype(np.float64) / 65535.0 * (self.hi - self.lo) + self.lo
        return bool(np.array_equal(back.astype(v.dtype), v))


def intensity_map(lo: float, hi: float, integer: bool) -> IntensityMap:
    """The map for a whole column of values within [lo, hi]: 16-bit integers unchanged; values in [0, 1]
    (remission) x 65535; anything else linearly from [lo, hi] (monotone: the order survives, and the
    caller keeps the raw values as an extra dimension)."""
    if integer and lo >= 0 and hi <= 65535:
        return IntensityMap()
    if 0.0 <= lo and hi <= 1.0:
        return IntensityMap(0.0, 1.0)
    return IntensityMap(lo, hi if hi > lo else lo + 1.0)


def file_date(path: Path) -> datetime.date:
    """The LAS creation date of a converted file: its input's modification day (UTC), so the same input
    gives the same bytes on any day."""
    return datetime.datetime.fromtimestamp(path.stat().st_mtime, tz=datetime.timezone.utc).date()


def u16_rgb(rgb: np.ndarray, name: str, chunk: Chunk) -> np.ndarray:
    """8-bit colour columns (n, 3) as LAS 16-bit (x 257, exact); anything but integers 0..255 is an InputError."""
    bad = np.flatnonzero(((rgb < 0) | (rgb > 255) | (rgb != np.round(rgb))).any(axis=1))
    if len(bad):
        raise InputError(f"{name}: {chunk.where(int(bad[0]))}: colour {rgb[bad[0]].tolist()} is not three integers "
                         "in 0..255")
    return rgb.astype(np.uint16) * np.uint16(257)
