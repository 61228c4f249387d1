"""PLY as a point source and a point sink, mapped onto LAS point records.

Inside fgcloud every point is a LAS point record, so a PLY file is turned into one on reading:
x/y/z become the scaled integer coordinates (1 mm, or the scale fgcloud wrote into the file's
comments), the usual properties map onto LAS dimensions (intensity, red/green/blue, a label such
as ``class``/``label``/``scalar_Classification`` onto classification) and every other property
becomes an extra dimension, so nothing is dropped. Writing does the reverse: binary little-endian
with one property per LAS dimension, plus comments that let a later read restore the exact LAS
scale, offset and point format.

Headers are parsed leniently: trailing spaces on header lines (PDAL's ``simple_text.ply``) are
stripped before plyfile sees them. PLY files are read whole (binary ones through a memory map).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import BinaryIO

import laspy
import numpy as np

from fgcloud.errors import InputError

_LABEL_NAMES = ("classification", "class", "label", "scalar_classification", "scalar_label")
_INTENSITY_NAMES = ("intensity", "scalar_intensity")
_COMMENT = "fgcloud"
_COUNT_WIDTH = 20  # fixed-width vertex count, patched when the writer closes


def _read_header_bytes(f: BinaryIO, path: Path) -> bytes:
    head = b""
    while b"end_header" not in head:
        block = f.read(4096)
        if not block:
            raise InputError(f"{path}: not a valid PLY file (no 'end_header' line)")
        head += block
        if len(head) > 1 << 20:
            raise InputError(f"{path}: PLY header larger than 1 MiB")
    return head


def _parse(path: Path):  # -> plyfile.PlyData
    import plyfile

    with open(path, "rb") as f:
        head = _read_header_bytes(f, path)
    end = head.index(b"end_header")
    eol = head.index(b"\n", end) + 1 if b"\n" in head[end:] else len(head)
    lines = head[:eol].split(b"\n")
    clean = b"\n".join(line.rstrip(b" \t\r") for line in lines)
    try:
        if clean == head[:eol]:
            return plyfile.PlyData.read(str(path), mmap="r")
        with open(path, "rb") as f:
            body = f.read()[eol:]
        return plyfile.PlyData.read(io.BytesIO(clean + body))
    except (plyfile.PlyParseError, plyfile.PlyHeaderParseError, ValueError, IndexError) as exc:
        raise InputError(f"{path}: not a valid PLY file ({exc})") from None


def _comment_values(comments: list[str], key: str) -> list[float] | None:
    for c in comments:
        parts = c.split()
        if len(parts) >= 2 and parts[0] == _COMMENT and parts[1] == key:
            return [float(v) for v in parts[2:]]
    return None


def _to_u16(values: np.ndarray) -> np.ndarray:
    """Colour/intensity to LAS's 16-bit range: 8-bit ×257, floats in [0, 1] ×65535."""
    if values.dtype == np.uint8:
        return values.astype(np.uint16) * 257
    if values.dtype.kind == "f" and np.nanmax(values, initial=0.0) <= 1.0:
        return np.round(values * 65535).astype(np.uint16)
    return np.clip(values, 0, 65535).astype(np.uint16)


def read_ply(path: Path) -> tuple[laspy.LasHeader, laspy.ScaleAwarePointRecord]:
    """Read a PLY file into a LAS 1.4 header and one point record holding every vertex.

    Returns
    -------
    header : laspy.LasHeader
        Point format 6 (7 with RGB, or the format fgcloud wrote), scale 1 mm unless stored.
    points : laspy.ScaleAwarePointRecord of len(vertex)
    """
    ply = _parse(path)
    if "vertex" not in [e.name for e in ply.elements]:
        raise InputError(f"{path}: PLY file has no 'vertex' element")
    vertex = ply["vertex"].data
    props = {name.lower(): name for name in vertex.dtype.names}
    for axis in "xyz":
        if axis not in props:
            raise InputError(f"{path}: PLY vertex element has no '{axis}' property")
    xyz = np.stack([np.asarray(vertex[props[a]], dtype=np.float64) for a in "xyz"], axis=1)
    if not np.isfinite(xyz).all():
        bad = int((~np.isfinite(xyz)).any(axis=1).sum())
        raise InputError(f"{path}: {bad} points have NaN or infinite coordinates")

    stored_fmt = _comment_values(ply.comments, "point_format")
    has_rgb = all(c in props for c in ("red", "green", "blue"))
    fmt_id = int(stored_fmt[0]) if stored_fmt else (7 if has_rgb else 6)
    header = laspy.LasHeader(point_format=fmt_id, version="1.4")
    standard = set(header.point_format.dimension_names) - {"X", "Y", "Z"}
    used = {props[a] for a in "xyz"}
    extra: list[tuple[str, np.ndarray]] = []
    for name in vertex.dtype.names:
        if name in used or name.lower() in standard or name.lower() in _LABEL_NAMES + _INTENSITY_NAMES:
            continue
        extra.append((name, np.asarray(vertex[name])))
    if extra:
        header.add_extra_dims([laspy.ExtraBytesParams(name=n, type=v.dtype.str) for n, v in extra])

    scale = _comment_values(ply.comments, "las_scale") or [0.001] * 3
    offset = _comment_values(ply.comments, "las_offset")
    if offset is None:
        offset = list(np.floor(xyz.min(axis=0))) if len(xyz) else [0.0] * 3
    header.scales = np.array(scale)
    header.offsets = np.array(offset)
    span = (xyz.max(axis=0) - np.array(offset)) / np.array(scale) if len(xyz) else np.zeros(3)
    if (span > 2**31 - 1).any():
        raise InputError(f"{path}: coordinates span too far for LAS integers at scale {scale}")

    points = laspy.ScaleAwarePointRecord.zeros(len(vertex), header=header)
    points.x, points.y, points.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    for name in vertex.dtype.names:
        low = name.lower()
        values = np.asarray(vertex[name])
        if low in standard:
            target = points[low]
            points[low] = _to_u16(values) if low in ("red", "green", "blue") and values.dtype != np.uint16 else values.astype(target.dtype)
        elif low in _INTENSITY_NAMES:
            points["intensity"] = _to_u16(values)
        elif low in _LABEL_NAMES:
            points["classification"] = np.clip(values, 0, 255).astype(np.uint8)
    for name, values in extra:
        points[name] = values
    return header, points


class PlyWriter:
    """Streams LAS point records into a binary little-endian PLY file.

    The vertex count is written as a fixed-width field and patched on ``close``, so the writer
    needs a seekable destination (fgcloud always writes to a temporary file first).
    """

    def __init__(self, dest: BinaryIO, header: laspy.LasHeader) -> None:
        self._dest = dest
        self._header = header
        self._count = 0
        self._fields: list[tuple[str, str, np.dtype]] = []  # (ply name, laspy dim, dtype)
        for dim in header.point_format.dimensions:
            if dim.name in ("X", "Y", "Z"):
                continue
            dtype = np.dtype(dim.dtype) if dim.dtype is not None else np.dtype(np.uint8)
            if dim.num_elements > 1:
                for k in range(dim.num_elements):
                    self._fields.append((f"{dim.name}_{k}", dim.name, np.dtype(dtype.base)))
            else:
                self._fields.append((dim.name, dim.name, np.dtype(dtype.base if dtype.subdtype else dtype)))
        self._dtype = np.dtype(
            [("x", "<f8"), ("y", "<f8"), ("z", "<f8")] + [(p, t.newbyteorder("<")) for p, _, t in self._fields]
        )
        self._write_header()

    def _write_header(self) -> None:
        h = self._header
        lines = [
            "ply",
            "format binary_little_endian 1.0",
            f"comment {_COMMENT} point_format {h.point_format.id}",
            f"comment {_COMMENT} las_scale {' '.join(repr(float(s)) for s in h.scales)}",
            f"comment {_COMMENT} las_offset {' '.join(repr(float(o)) for o in h.offsets)}",
        ]
        head = "\n".join(lines) + "\n"
        self._count_pos = len(head.encode()) + len("element vertex ")
        head += f"element vertex {0:0{_COUNT_WIDTH}d}\n"
        ply_types = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
                     "f4": "float", "f8": "double", "i8": "int", "u8": "uint"}
        for name, dt in [("x", "f8"), ("y", "f8"), ("z", "f8")] + [(p, t.str[1:]) for p, _, t in self._fields]:
            if dt in ("i8", "u8"):
                raise InputError(f"dimension {name!r}: 64-bit integers cannot be stored in PLY")
            head += f"property {ply_types[dt]} {name}\n"
        head += "end_header\n"
        self._dest.write(head.encode())

    def write_points(self, points: laspy.ScaleAwarePointRecord) -> None:
        out = np.empty(len(points), dtype=self._dtype)
        out["x"], out["y"], out["z"] = points.x, points.y, points.z
        for ply_name, dim, _ in self._fields:
            values = np.asarray(points[dim])
            if values.ndim == 2:
                values = values[:, int(ply_name.rsplit("_", 1)[1])]
            out[ply_name] = values
        self._dest.write(out.tobytes())
        self._count += len(points)

    def close(self) -> None:
        end = self._dest.tell()
        self._dest.seek(self._count_pos)
        self._dest.write(f"{self._count:0{_COUNT_WIDTH}d}".encode())
        self._dest.seek(end)
