"""PLY as a point source and a point sink, mapped onto LAS point records.

Inside fgcloud every point is a LAS point record, so a PLY file is turned into one on reading:
x/y/z become the scaled integer coordinates (1 mm, or the scale fgcloud wrote into the file's
comments), the usual properties map onto LAS dimensions (intensity, red/green/blue, a label such
as ``class``/``label``/``scalar_Classification`` onto classification) where every value fits, and
every other property becomes an extra dimension with its values unchanged (``ply_NAME`` where its
name is a LAS field's), so nothing is dropped or altered. Writing does the reverse: binary
little-endian with one property per LAS dimension, plus comments that let a later read restore the
exact LAS scale, offset and point format, the stored values of scaled extra dimensions (written as
their true values, ``comment fgcloud scaled NAME TYPE SCALE OFFSET``), and the input's CRS
(``comment fgcloud crs_wkt WKT``, one ASCII line with escapes past ASCII, ``io.crs.crs_line``, when
the LAS header has one that pyproj reads): PLY has no CRS of its own, so this is fgcloud's convention,
and a PLY read back becomes a LAS with that CRS (GeoTIFF keys, or a WKT VLR for a CRS without an EPSG
code: ``io.crs.attach_crs``). The comments are claims: each is checked against the data before it is used.

Headers are parsed leniently: trailing spaces on header lines (PDAL's ``simple_text.ply``) are
stripped before plyfile sees them. PLY files are read whole (binary ones through a memory map).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import laspy
import numpy as np
from laspy.point.dims import OLD_LASPY_NAMES  # names laspy maps onto its own fields: not free for extra dims

from fgcloud.errors import InputError, OutputError
from fgcloud.io import provenance
from fgcloud.io.crs import attach_crs, crs_from_line, crs_line

_LABEL_NAMES = ("classification", "class", "label", "scalar_classification", "scalar_label")
_INTENSITY_NAMES = ("intensity", "scalar_intensity")
_COMMENT = "fgcloud"
_COUNT_WIDTH = 20  # fixed-width vertex count, patched when the writer closes
MAX_EXTRA_DIMS = 341  # 192-byte structs in one VLR of at most 65,535 bytes
_SCALED_TYPES = ("u1", "i1", "u2", "i2", "u4", "i4", "f4", "f8")  # LAS extra types a PLY double can carry exactly
_WITH_RGB = {0: 2, 1: 3, 4: 5, 6: 7, 9: 10}  # the point format that adds colour, and nothing else but NIR to 9
_WITHOUT_RGB = {2: 0, 3: 1, 5: 4, 7: 6, 8: 6, 10: 9}


def _read_header_bytes(f: BinaryIO, name: str) -> bytes:
    head = b""
    while b"end_header" not in head:
        block = f.read(4096)
        if not block:
            raise InputError(f"{name}: not a valid PLY file (no 'end_header' line)")
        head += block
        if len(head) > 1 << 20:
            raise InputError(f"{name}: PLY header larger than 1 MiB")
    return head


def check_stream_header(head: bytes, stream: BinaryIO, name: str) -> bytes:
    """A PLY stream's header, read from ``stream`` after its first bytes ``head`` and checked before the
    stream is copied to disk (``ply`` and then zeros must not fill it): the bytes read, to be written first."""
    class _Joined:
        def __init__(self):
            self.first = head

        def read(self, n: int) -> bytes:
            if self.first:
                out, self.first = self.first, b""
                return out + stream.read(max(n - len(out), 0))
            return stream.read(n)

    data = _read_header_bytes(_Joined(), name)
    lines = data[: data.index(b"end_header")].split(b"\n")
    if lines[0].strip() != b"ply" or not any(line.split()[:1] == [b"format"] for line in lines):
        raise InputError(f"{name}: not a valid PLY header (a 'ply' line, then a 'format' line)")
    if not any(line.split()[:2] == [b"element", b"vertex"] for line in lines):
        raise InputError(f"{name}: not a point cloud: its PLY header has no 'element vertex' line")
    return data


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _check_counts(lines: list[bytes], body_bytes: int, name: str) -> list[tuple[str, int]]:
    """Every element's count against the bytes the file has for it; returns (element, count).

    A 300-byte file declaring a billion faces must be refused before any reader allocates for
    them: in a binary file each row needs its fixed size (a list at least its count byte), in an
    ascii file at least two bytes ("0\n").
    """
    binary = any(line.split()[:2] == [b"format", b"binary_little_endian"] or
                 line.split()[:2] == [b"format", b"binary_big_endian"] for line in lines)
    elements: list[list] = []  # [name, count, min row bytes]
    for line in lines:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == b"element":
            if len(parts) != 3 or not parts[2].isdigit():
                raise InputError(f"{name}: not a valid PLY file (bad element line {line.decode('latin-1')!r})")
            elements.append([parts[1].decode("latin-1"), int(parts[2]), 0])
        elif parts[0] == b"property" and elements:
            if len(parts) >= 3 and parts[1] == b"list":
                elements[-1][2] += _PLY_SIZES.get(parts[2].decode("latin-1"), 1)
            elif len(parts) >= 3:
                elements[-1][2] += _PLY_SIZES.get(parts[1].decode("latin-1"), 1)
    need = 0
    for label, count, row in elements:
        need += count * (row if binary else 2)
        if need > body_bytes:
            raise InputError(f"{name}: PLY header declares {count:,} {label} elements; the file has only "
                             f"{body_bytes:,} bytes of data (truncated or corrupt)")
    return [(label, count) for label, count, _ in elements]


def _header_lines(path: Path, name: str) -> tuple[list[bytes], int]:
    """The header's lines (through ``end_header``'s) and the body's first byte."""
    with open(path, "rb") as f:
        head = _read_header_bytes(f, name)
    end = head.index(b"end_header")
    eol = head.index(b"\n", end) + 1 if b"\n" in head[end:] else len(head)
    return head[:eol].split(b"\n"), eol


def _unread_note(lines: list[bytes], path: Path, eol: int, name: str) -> list[str]:
    """A note when the body holds more than its elements declare (a count not updated): plyfile reads the
    declared rows and ignores the rest, as every PLY reader does, so the user must hear of them. ASCII: lines
    past the declared rows; binary: bytes past them, when no element has a list (else rows have no fixed size)."""
    binary = any(line.split()[:1] == [b"format"] and line.split()[1:2] != [b"ascii"] for line in lines)
    rows, row_bytes, lists = 0, 0, False
    for parts in (line.split() for line in lines):
        if parts[:1] == [b"element"] and len(parts) == 3:
            count = int(parts[2])
            rows += count
            current = count
        elif parts[:1] == [b"property"] and len(parts) >= 3 and rows:
            lists |= parts[1] == b"list"
            row_bytes += current * _PLY_SIZES.get(parts[1].decode("latin-1"), 1)
    if binary:
        extra = path.stat().st_size - eol - row_bytes
        return [f"{name}: {extra:,} byte{'s' * (extra != 1)} after the {rows:,} rows its header declares not read "
                "(a count not updated?)"] if extra > 0 and not lists else []
    with open(path, "rb") as f:
        f.seek(eol)
        extra = sum(1 for line in f if line.strip()) - rows
    return [f"{name}: {extra:,} line{'s' * (extra != 1)} after the {rows:,} rows its header declares not read "
            "(a count not updated?)"] if extra > 0 else []


def _parse(path: Path, name: str):  # -> (plyfile.PlyData, [(element, count)])
    import plyfile

    lines, eol = _header_lines(path, name)
    head = b"\n".join(lines)
    elements = _check_counts(lines, path.stat().st_size - eol, name)
    clean = b"\n".join(line.rstrip(b" \t\r") for line in lines)
    try:
        if clean == head[:eol]:
            return plyfile.PlyData.read(str(path), mmap="r"), elements
        with open(path, "rb") as f:
            body = f.read()[eol:]
        return plyfile.PlyData.read(io.BytesIO(clean + body)), elements
    except (plyfile.PlyParseError, plyfile.PlyHeaderParseError, ValueError, IndexError, TypeError,
            KeyError, EOFError, OverflowError, MemoryError) as exc:
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{name}: not a valid PLY file ({message})") from None


def _crs_wkt(header: laspy.LasHeader) -> str | None:
    """The header's CRS as one ASCII line of WKT 2 (``io.crs.crs_line``), or None when it has none pyproj reads."""
    try:
        crs = header.parse_crs()
    except Exception:  # an unreadable CRS stays unreadable: nothing to carry
        return None
    if crs is None:
        return None
    wkt = crs_line(crs)
    return wkt if wkt and len(wkt) < 60_000 else None


def _comment_crs(comments: list[str]):
    """The CRS of fgcloud's ``comment fgcloud crs_wkt`` line (pyproj), or None."""
    for c in comments:
        parts = c.split(maxsplit=2)
        if len(parts) == 3 and parts[0] == _COMMENT and parts[1] == "crs_wkt":
            return crs_from_line(parts[2])
    return None


@dataclass(frozen=True)
class _Scaled:
    """``comment fgcloud scaled NAME TYPE SCALE OFFSET``: property NAME holds the true values
    ``stored * SCALE + OFFSET`` (float64, so that other tools read them too) of a LAS extra dimension
    stored as TYPE."""

    dtype: np.dtype
    scale: float
    offset: float


@dataclass(frozen=True)
class _Claims:
    """What fgcloud's comment lines claim about a PLY file; each claim is checked against the data."""

    point_format: int | None = None
    scale: tuple[float, ...] | None = None
    offset: tuple[float, ...] | None = None
    scaled: dict[str, _Scaled] = field(default_factory=dict)


def _numbers(line: str, values: list[str], count: int, name: str, positive: bool = False) -> tuple[float, ...]:
    try:
        numbers = tuple(float(v) for v in values)
    except ValueError:
        numbers = ()
    if len(numbers) != count or not np.isfinite(numbers).all() or (positive and min(numbers) <= 0):
        need = f"{count} finite{' positive' if positive else ''} number{'s' if count > 1 else ''}"
        raise InputError(f"{name}: comment {line!r} should give {need}; fix or remove it")
    return numbers


def _claims(comments: list[str], name: str) -> _Claims:
    """fgcloud's comment lines, parsed; a malformed or repeated one is an error (it was written by
    fgcloud or imitates it, so guessing what it meant could only give a wrong answer)."""
    found: dict[str, tuple[float, ...]] = {}
    scaled: dict[str, _Scaled] = {}
    for line in comments:
        parts = line.split()
        if len(parts) < 2 or parts[0] != _COMMENT:
            continue
        key, values = parts[1], parts[2:]
        if key in found or (key == "scaled" and values and values[0] in scaled):
            raise InputError(f"{name}: comment {line!r} repeats an earlier one; remove one of them")
        if key == "point_format":
            found[key] = _numbers(line, values, 1, name)
            if found[key][0] not in range(11):
                raise InputError(f"{name}: comment {line!r} names no LAS point format (0 to 10); fix or remove it")
        elif key in ("las_scale", "las_offset"):
            found[key] = _numbers(line, values, 3, name, positive=key == "las_scale")
        elif key == "scaled":
            if len(values) != 4 or values[1] not in _SCALED_TYPES:
                raise InputError(f"{name}: comment {line!r} should read 'fgcloud scaled NAME TYPE SCALE OFFSET' "
                                 f"with TYPE one of {', '.join(_SCALED_TYPES)}; fix or remove it")
            scale, offset = _numbers(line, values[2:], 2, name)
            if scale == 0:
                raise InputError(f"{name}: comment {line!r} gives a scale of 0; fix or remove it")
            scaled[values[0]] = _Scaled(np.dtype(values[1]), scale, offset)
    fmt = found.get("point_format")
    return _Claims(int(fmt[0]) if fmt else None, found.get("las_scale"), found.get("las_offset"), scaled)


def _to_u16(values: np.ndarray) -> np.ndarray | None:
    """Colour/intensity in LAS's 16-bit range, or None if that would change a value.

    8-bit values are scaled x257 (``char`` colours, as VCG/CloudCompare write them, are read as
    their unsigned byte); 16-bit and other integers within 0..65535 are kept; floats in [0, 1]
    are scaled x65535. Anything else stays an extra dimension, untouched.
    """
    if values.dtype.itemsize == 1 and values.dtype.kind in "iu":
        return values.view(np.uint8).astype(np.uint16) * 257
    if values.dtype.kind in "iu":
        if len(values) == 0 or (int(values.min()) >= 0 and int(values.max()) <= 65535):
            return values.astype(np.uint16)
        return None
    if values.dtype.kind == "f" and np.isfinite(values).all() and (len(values) == 0 or
                                                                   (values.min() >= 0 and values.max() <= 1)):
        return np.round(values * 65535).astype(np.uint16)
    return None


def _to_class(values: np.ndarray) -> np.ndarray | None:
    """A label property as LAS classification codes, or None unless every value is an integer in 0..255."""
    if not _fit_mask(values, 0, 255).all():
        return None
    return values.astype(np.uint8)


def _fit_mask(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(N,) bool: which values are integers in lo..hi (NaN and infinities are not)."""
    if values.dtype.kind not in "iuf":
        return np.zeros(len(values), dtype=bool)
    with np.errstate(invalid="ignore"):
        ok = (values >= lo) & (values <= hi)
        if values.dtype.kind == "f":
            ok &= np.isfinite(values) & (values == np.round(values))
    return ok


def _field_mask(values: np.ndarray, info) -> np.ndarray:
    """(N,) bool: which values a LAS standard dimension holds exactly (bit fields included)."""
    if info.kind.name == "FloatingPoint":
        if values.dtype.kind not in "iuf":
            return np.zeros(len(values), dtype=bool)
        with np.errstate(over="ignore", invalid="ignore"):
            return values.astype(info.dtype) == values  # NaN is never equal: it stays an extra dimension
    if info.dtype is not None and info.dtype.kind in "iu":
        limits = np.iinfo(info.dtype)
        return _fit_mask(values, limits.min, limits.max)
    return _fit_mask(values, 0, 255 if info.num_bits >= 8 else 2**info.num_bits - 1)  # a bit field


def _point_format(claimed: int | None, colour: bool, name: str, notes: list[str]) -> int:
    """The point format: the one fgcloud's comment names, with colour exactly when the file has LAS colour."""
    if claimed is None:
        return 7 if colour else 6
    if ("red" in laspy.PointFormat(claimed).dimension_names) == colour:
        return claimed
    fmt = _WITH_RGB[claimed] if colour else _WITHOUT_RGB[claimed]
    has = "has red/green/blue" if colour else "has no LAS colour"
    notes.append(f"{name}: its comment names point format {claimed}, but the file {has}: read as point format {fmt}")
    return fmt


@dataclass
class _Mapping:
    """Where a PLY file's vertex properties go in a LAS point record."""

    fmt: laspy.PointFormat
    standard: dict[str, np.ndarray]  # LAS dimension -> its values
    extra: list[tuple[laspy.ExtraBytesParams, np.ndarray]]  # an extra dimension, its stored values
    notes: list[str]


def _map_properties(vertex: np.ndarray, props: dict[str, str], claims: _Claims, name: str) -> _Mapping:
    """Each property onto a LAS field whose values it keeps exactly, else an extra dimension."""
    notes: list[str] = []
    standard: dict[str, np.ndarray] = {}
    used = {props[a] for a in "xyz"}
    rgb = [props.get(c) for c in ("red", "green", "blue")]
    if all(rgb):
        colours = [_to_u16(np.asarray(vertex[c])) for c in rgb]
        if all(c is not None for c in colours):
            standard.update(zip(("red", "green", "blue"), colours, strict=True))
            used.update(rgb)
        else:
            notes.append(f"{name}: red/green/blue are not 8-bit, 16-bit or [0, 1] values; kept as "
                         "extra dimensions, not as LAS colour")
    fmt = laspy.PointFormat(_point_format(claims.point_format, "red" in standard, name, notes))
    misfits: dict[str, str] = {}  # PLY property -> the LAS dimension it does not fit
    for names, dim, convert in ((_INTENSITY_NAMES, "intensity", _to_u16), (_LABEL_NAMES, "classification", _to_class)):
        prop = next((props[n] for n in names if n in props), None)
        if prop is not None:
            values = convert(np.asarray(vertex[prop]))
            if values is not None and _field_mask(values, fmt.dimension_by_name(dim)).all():
                standard[dim] = values
                used.add(prop)
            else:
                misfits[prop] = dim
    own = {d.lower() for d in fmt.dimension_names}
    for prop in vertex.dtype.names:
        dim = prop.lower()
        if prop in used or prop in misfits or dim not in own or dim in standard:
            continue
        values = np.asarray(vertex[prop])
        if _field_mask(values, fmt.dimension_by_name(dim)).all():
            standard[dim] = values
            used.add(prop)
        else:
            misfits[prop] = dim
    extra = _extra_dimensions(vertex, [p for p in vertex.dtype.names if p not in used], fmt, misfits, claims,
                              name, notes)
    return _Mapping(fmt, standard, extra, notes)


def _extra_dimensions(vertex: np.ndarray, names: list[str], fmt: laspy.PointFormat, misfits: dict[str, str],
                      claims: _Claims, name: str, notes: list[str]) -> list[tuple[laspy.ExtraBytesParams, np.ndarray]]:
    """The extra dimensions of the properties ``names``, each with its own values unchanged.

    A property named like one of the point format's own fields (its values did not fit it) gets a
    ``ply_`` prefix, as many times as it takes to clash with no other property either.
    """
    own = {n.lower() for n in fmt.dimension_names} | {n.lower() for n in fmt.dtype().names} | set(OLD_LASPY_NAMES)
    taken = own | {p.lower() for p in vertex.dtype.names}
    extra: list[tuple[laspy.ExtraBytesParams, np.ndarray]] = []
    for prop in names:
        values = np.asarray(vertex[prop])
        values = values.astype(values.dtype.newbyteorder("<"))
        las_name = prop
        while las_name.lower() in own or (las_name != prop and las_name.lower() in taken):
            las_name = "ply_" + las_name
        taken.add(las_name.lower())
        if prop in misfits:
            dim = misfits[prop]
            info = fmt.dimension_by_name(dim)
            mask = _fit_mask(values, 0, 65535) if dim == "intensity" else _field_mask(values, info)
            first = values[int(np.argmin(mask))].item()
            notes.append(f"{name}: property {prop!r} does not fit LAS {dim} (a value {first!r}); kept as extra "
                         f"dimension {las_name!r} ({values.dtype.name}), LAS {dim} left 0")
        elif las_name != prop:
            notes.append(f"{name}: property {prop!r} is named like a LAS field; kept as extra dimension {las_name!r}")
        claim = claims.scaled.get(prop)
        stored = _stored(values, claim) if claim is not None else None
        if claim is not None and stored is None:
            notes.append(f"{name}: property {prop!r} is not on the grid of its comment 'fgcloud scaled' "
                         f"({claim.dtype.name} x {claim.scale!r} + {claim.offset!r}); kept as {values.dtype.name} values")
        if stored is None:
            extra.append((laspy.ExtraBytesParams(name=las_name, type=values.dtype.str), values))
        else:
            extra.append((laspy.ExtraBytesParams(name=las_name, type=claim.dtype.str, scales=np.array([claim.scale]),
                                                 offsets=np.array([claim.offset])), stored))
    for prop in sorted(set(claims.scaled) - set(names)):
        notes.append(f"{name}: comment 'fgcloud scaled {prop} ...' names no extra property; ignored")
    return extra


def _stored(values: np.ndarray, claim: _Scaled) -> np.ndarray | None:
    """(N,) claim.dtype: the stored values of a scaled extra dimension whose true values are ``values``,
    or None unless each one lies on the claim's grid, in its type's range, so that the LAS dimension
    reads back exactly ``values``."""
    if values.dtype != np.float64 or not np.isfinite(values).all():
        return None
    stored = (values - claim.offset) / claim.scale
    if claim.dtype.kind in "iu":
        limits = np.iinfo(claim.dtype)
        stored = np.round(stored)
        if len(stored) and (stored.min() < limits.min or stored.max() > limits.max):
            return None
    with np.errstate(over="ignore", invalid="ignore"):
        stored = stored.astype(claim.dtype)
    return stored if np.array_equal(stored.astype(np.float64) * claim.scale + claim.offset, values) else None


def _grid(xyz: np.ndarray, claims: _Claims, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The LAS scale (3,), offset (3,) and stored integers (N, 3) int32 of the coordinates ``xyz`` (N, 3).

    1 mm and the floor of the minimum, or the scale and offset fgcloud's comments claim: those are
    used only if every coordinate lies on their grid (as in every PLY fgcloud writes), since a scale
    of 1000 in a comment would otherwise turn every coordinate into 0 without a word.
    """
    scale = np.array(claims.scale or (0.001,) * 3)
    if claims.offset is not None:
        offset = np.array(claims.offset)
    else:
        offset = np.floor(xyz.min(axis=0)) if len(xyz) else np.zeros(3)
    stored = np.round((xyz - offset) / scale)  # [N, 3]
    if len(xyz) and (stored.min() < -2**31 or stored.max() > 2**31 - 1):
        raise InputError(f"{name}: coordinates span too far for LAS integers at scale {scale.tolist()}")
    if claims.scale is not None or claims.offset is not None:
        back = stored * scale + offset
        off = np.abs(back - xyz) > 4 * np.spacing(np.abs(xyz) + np.abs(offset))  # float round-off only
        if off.any():
            i, axis = np.argwhere(off)[0]
            raise InputError(f"{name}: its comments fgcloud las_scale {scale.tolist()} / las_offset "
                             f"{offset.tolist()} do not fit the coordinates: {'xyz'[axis]} = {float(xyz[i, axis])!r} "
                             f"(vertex {i}) would become {float(back[i, axis])!r}; fix or remove those comments")
    return scale, offset, stored.astype(np.int32)


def _rounding_note(vertex, props: dict, xyz: np.ndarray, stored: np.ndarray, header, name: str) -> list[str]:
    """A warning when the LAS grid moves coordinates by more than their own precision (a float32 at 10^5 m is
    coarser than 1 mm, and nothing is lost; a float32 of a few metres, or a double, is finer). ``xyz`` (N, 3)."""
    if not len(xyz):
        return []
    back = stored * header.scales + header.offsets  # (N, 3), what the points become
    moved = np.abs(back - xyz)
    own = np.stack([np.spacing(np.abs(np.asarray(vertex[props[a]]))).astype(np.float64)
                    if np.asarray(vertex[props[a]]).dtype.kind == "f" else np.zeros(len(xyz)) for a in "xyz"], axis=1)
    lost = moved > np.maximum(own, 4 * np.spacing(np.abs(xyz) + np.abs(header.offsets)))  # beyond float round-off
    if not lost.any():
        return []
    n = int(lost.any(axis=1).sum())
    grid = "1 mm grid" if np.all(header.scales == 0.001) else f"grid of {', '.join(f'{s:g}' for s in header.scales)}"
    return [f"{name}: x/y/z rounded to LAS integers on a {grid}: {n:,} point{'s' if n > 1 else ''} moved, by up to "
            f"{float(moved.max()):.2g} (the file holds finer coordinates)"]


def read_ply(path: Path, name: str | None = None) -> tuple[laspy.LasHeader, laspy.ScaleAwarePointRecord, list[str]]:
    """Read a PLY file into a LAS 1.4 header and one point record holding every vertex.

    Returns
    -------
    header : laspy.LasHeader
        Point format 6 (7 with RGB, or the format fgcloud wrote), scale 1 mm unless stored.
    points : laspy.ScaleAwarePointRecord of len(vertex)
    notes : list[str]
        Warnings for the user: elements other than vertices (faces) ignored, properties kept as
        extra dimensions because mapping them onto LAS fields would change their values.
    """
    name = name or str(path)
    ply, elements = _parse(path, name)
    if "vertex" not in [e.name for e in ply.elements]:
        raise InputError(f"{name}: PLY file has no 'vertex' element")
    notes = [f"{name}: {count:,} {label} elements ignored (fgcloud reads the vertices only)"
             for label, count in elements if label != "vertex" and count]
    lines, eol = _header_lines(path, name)
    notes += _unread_note(lines, path, eol, name)
    vertex = ply["vertex"].data
    seen: dict[str, str] = {}
    for n in vertex.dtype.names:
        if n.lower() in seen:  # LAS dimension names are matched without case (PDAL, laspy users)
            raise InputError(f"{name}: PLY properties {seen[n.lower()]!r} and {n!r} differ only in case; as LAS "
                             "dimensions they would be one: rename one of them")
        seen[n.lower()] = n
    props = seen
    for axis in "xyz":
        if axis not in props:
            raise InputError(f"{name}: PLY vertex element has no '{axis}' property")
    try:
        xyz = np.stack([np.asarray(vertex[props[a]], dtype=np.float64) for a in "xyz"], axis=1)
    except (ValueError, TypeError):
        raise InputError(f"{name}: PLY x/y/z properties are not numbers") from None
    if not np.isfinite(xyz).all():
        bad = int((~np.isfinite(xyz)).any(axis=1).sum())
        raise InputError(f"{name}: {bad} points have NaN or infinite coordinates")

    claims = _claims(ply.comments, name)
    mapping = _map_properties(vertex, props, claims, name)
    notes += mapping.notes
    header = laspy.LasHeader(point_format=mapping.fmt.id, version="1.4")
    if len(mapping.extra) > MAX_EXTRA_DIMS:
        raise InputError(f"{name}: {len(mapping.extra):,} PLY properties beyond LAS's own fields; an Extra Bytes VLR "
                         f"describes at most {MAX_EXTRA_DIMS}")
    if mapping.extra:
        try:
            header.add_extra_dims([params for params, _ in mapping.extra])
        except Exception as exc:  # laspy: a name too long, or a type LAS cannot describe
            raise InputError(f"{name}: PLY properties cannot become LAS extra dimensions ({exc})") from None
    header.scales, header.offsets, stored = _grid(xyz, claims, name)
    notes += _rounding_note(vertex, props, xyz, stored, header, name)
    crs = _comment_crs(ply.comments)
    if crs is not None:
        attach_crs(header, crs)  # GeoTIFF keys where they can say it, else WKT: a CRS without EPSG code too

    points = laspy.ScaleAwarePointRecord.zeros(len(vertex), header=header)
    points.X, points.Y, points.Z = stored[:, 0], stored[:, 1], stored[:, 2]
    if len(xyz):  # the synthetic header's bounds are the points' (tiles are planned on them)
        header.mins = np.asarray([points.x.min(), points.y.min(), points.z.min()])
        header.maxs = np.asarray([points.x.max(), points.y.max(), points.z.max()])
    for dim, values in mapping.standard.items():
        points[dim] = values
    for params, values in mapping.extra:
        points.array[params.name] = values  # the stored values: a scaled dimension's are its integers
    return header, points, notes


@dataclass(frozen=True)
class _Field:
    """One PLY property of the writer: a LAS dimension (``element`` of an array one), its type in the
    file, and the scale and offset of a scaled extra dimension (written as its true values)."""

    ply: str
    dim: str
    element: int | None
    dtype: np.dtype
    stored: np.dtype  # the LAS type; ``dtype`` is float64 where the dimension is scaled
    scale: float | None = None
    offset: float = 0.0


def _fields(header: laspy.LasHeader) -> list[_Field]:
    fields: list[_Field] = []
    for dim in header.point_format.dimensions:
        if dim.name in ("X", "Y", "Z"):
            continue
        base = np.dtype(np.dtype(dim.dtype).base if dim.dtype is not None else np.uint8)
        if base.str[1:] in ("i8", "u8"):
            raise OutputError(f"dimension {dim.name!r}: 64-bit integers cannot be stored in PLY (its integer types "
                              "hold 32 bits at most); write LAS or LAZ instead")
        if not dim.name.isascii() or not dim.name.isprintable() or any(c.isspace() for c in dim.name):
            raise OutputError(f"dimension {dim.name!r}: a PLY property name cannot hold spaces or non-ASCII "
                              "characters; write LAS or LAZ instead")
        scaled = not dim.is_standard and dim.is_scaled
        for k in range(dim.num_elements):
            ply = f"{dim.name}_{k}" if dim.num_elements > 1 else dim.name
            element = k if dim.num_elements > 1 else None
            if scaled:
                scale = float(dim.scales[k]) if dim.scales is not None else 1.0
                offset = float(dim.offsets[k]) if dim.offsets is not None else 0.0
                fields.append(_Field(ply, dim.name, element, np.dtype("<f8"), base, scale, offset))
            else:
                fields.append(_Field(ply, dim.name, element, base.newbyteorder("<"), base))
    return fields


class PlyWriter:
    """Streams LAS point records into a binary little-endian PLY file.

    The vertex count is written as a fixed-width field and patched on ``close``, so the writer
    needs a seekable destination (fgcloud always writes to a temporary file first). A scaled extra
    dimension is written as its true values, ``stored * scale + offset`` in float64 (what other
    tools should read), with a ``comment fgcloud scaled NAME TYPE SCALE OFFSET`` line from which
    ``read_ply`` restores the stored values. Errors are ``OutputError``s the caller prefixes with
    the output's name.
    """

    def __init__(self, dest: BinaryIO, header: laspy.LasHeader) -> None:
        self._dest = dest
        self._header = header
        self._count = 0
        self._fields = _fields(header)
        self._dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8")] + [(f.ply, f.dtype) for f in self._fields])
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
        lines += [f"comment {_COMMENT} scaled {f.ply} {f.stored.str[1:]} {f.scale!r} {f.offset!r}"
                  for f in self._fields if f.scale is not None]
        wkt = _crs_wkt(h)
        if wkt:
            lines.append(f"comment {_COMMENT} crs_wkt {wkt}")
        record = provenance.find(h.vlrs)  # what wrote the file (io/provenance.py), one ASCII line of JSON
        if record:
            lines.append(f"comment {_COMMENT} provenance {json.dumps(record, sort_keys=True)}")
        head = "\n".join(lines) + "\n"
        self._count_pos = len(head.encode()) + len("element vertex ")
        head += f"element vertex {0:0{_COUNT_WIDTH}d}\n"
        ply_types = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
                     "f4": "float", "f8": "double"}
        for name, dt in [("x", "f8"), ("y", "f8"), ("z", "f8")] + [(f.ply, f.dtype.str[1:]) for f in self._fields]:
            head += f"property {ply_types[dt]} {name}\n"
        head += "end_header\n"
        self._dest.write(head.encode())

    def write_points(self, points: laspy.ScaleAwarePointRecord) -> None:
        out = np.empty(len(points), dtype=self._dtype)
        out["x"], out["y"], out["z"] = points.x, points.y, points.z
        for f in self._fields:
            # a scaled dimension from its stored values, computed as laspy (and read_ply's check) does
            values = points.array[f.dim] if f.scale is not None else np.asarray(points[f.dim])
            if f.element is not None:
                values = values[:, f.element]
            out[f.ply] = values.astype(np.float64) * f.scale + f.offset if f.scale is not None else values
        self._dest.write(out.tobytes())
        self._count += len(points)

    def close(self) -> None:
        end = self._dest.tell()
        self._dest.seek(self._count_pos)
        self._dest.write(f"{self._count:0{_COUNT_WIDTH}d}".encode())
        self._dest.seek(end)
