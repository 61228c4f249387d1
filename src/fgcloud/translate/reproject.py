"""Reprojection: coordinates through pyproj, into a header whose scales, offsets and CRS fit them.

**Scales.** A scale is the coordinate grid of the file. The output keeps the input's grid when the
units do not change (0.01 m stays 0.01 m), else it takes the largest power of ten that is no coarser
than the input's scale expressed in the target's unit (0.01 m → 0.01 US ft; 0.01 m → 1e-8 °, at
most 1.1 mm on the ground: a degree of latitude is at most ~111.7 km). Rounding to that grid moves a
point by at most half a scale unit, so a round trip through another projected CRS stays within one
scale unit of the original integers (tested on IGN Lambert-93 ↔ UTM 31N).

**Offsets.** The centre of the reprojected header box (the box's edges densified, so that a curved
image of a straight edge is covered), rounded to whole units; Z keeps the input's offset when its
scale is kept, so an unchanged Z keeps its integers. A point whose reprojected integer does not fit
32 bits is an error naming the file, never a wrapped coordinate.

**CRS records.** The input's CRS VLRs and EVLRs (``LASF_Projection``: WKT, GeoTIFF keys, and the
``liblas`` WKT copy some writers add) are removed and the target's written, where the first of them was
(else after the other VLRs), as laspy's ``add_crs`` chooses them: WKT (OGC WKT 1, which every reader
of LAS 1.4 takes) and the WKT bit of the global encoding for LAS 1.4 or point formats 6-10, else GeoTIFF
keys. A 2D target keeps the input's vertical CRS
(Lambert-93 + NGF-IGN69 → UTM 31N + NGF-IGN69), since Z is not changed.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import struct
from dataclasses import dataclass

import laspy
import numpy as np
from laspy.vlrs.vlrlist import VLRList

from fgcloud.errors import InputError, OptionError, OutputError
from fgcloud.io.crs import wkt_of
from fgcloud.io.layout import RawVlr

#: ground length of one degree, at most (a degree of latitude near the poles): degrees' scales are chosen
#: with it, so that an angular grid is never coarser than the input's metric grid
METRES_PER_DEGREE = 111_700.0
_CRS_USERS = ("LASF_Projection", "liblas")
_CRS_RECORDS = (2111, 2112, 34735, 34736, 34737)
_INT32 = 2**31 - 1


def parse_crs(text: str, option: str = "--crs"):
    """A pyproj CRS from ``EPSG:2154``, ``2154``, a WKT or PROJ string; OptionError otherwise."""
    import pyproj

    value = text.strip()
    if value.isdigit():
        value = f"EPSG:{value}"
    try:
        return pyproj.CRS.from_user_input(value)
    except pyproj.exceptions.CRSError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "not a CRS"
        raise OptionError(f"{option} {text!r}: not a coordinate reference system pyproj knows ({first}); give "
                          "e.g. EPSG:2154") from None


def _horizontal(crs):
    return crs.sub_crs_list[0] if crs.is_compound and crs.sub_crs_list else crs


def _vertical(crs):
    if crs.is_compound and len(crs.sub_crs_list) > 1:
        return crs.sub_crs_list[1]
    return None


def is_angular(crs) -> bool:
    h = _horizontal(crs)
    return bool(h.is_geographic or h.is_geocentric)


def _metres_per_unit(crs, axis: int) -> float:
    """Metres per unit of ``axis`` (0, 1: horizontal; 2: Z). Z is in the vertical axis' unit where the CRS has
    one, else in the horizontal unit of a projected CRS (Autzen's feet, as io/crs.py reads it), else metres."""
    h = _horizontal(crs)
    if axis < 2:
        if h.is_geographic:
            return METRES_PER_DEGREE
        return float(h.axis_info[0].unit_conversion_factor) if h.axis_info else 1.0
    for part in (_vertical(crs), crs):
        up = [a for a in (part.axis_info if part is not None else []) if a.direction in ("up", "down")]
        if up:
            return float(up[0].unit_conversion_factor)
    if h.is_geographic or h.is_geocentric or not h.axis_info:
        return 1.0
    return float(h.axis_info[0].unit_conversion_factor)


def with_vertical(target, source):
    """``target``; a 2D ``target`` with ``source``'s vertical CRS when the source has one (Z is kept)."""
    import pyproj

    vertical = _vertical(source)
    if vertical is None or target.is_compound or len(target.axis_info) > 2:
        return target
    h = _horizontal(target)
    return pyproj.crs.CompoundCRS(name=f"{h.name} + {vertical.name}", components=[h, vertical])


def output_scale(scale: float, src_mpu: float, dst_mpu: float) -> float:
    """The output's scale for an input ``scale`` in units of ``src_mpu`` metres (see the module docstring)."""
    if math.isclose(src_mpu, dst_mpu, rel_tol=1e-12):
        return float(scale)
    wanted = abs(scale) * src_mpu / dst_mpu
    return float(10.0 ** math.floor(math.log10(wanted) + 1e-9))


def crs_vlrs(crs, version: tuple[int, int], point_format: int) -> tuple[list, bool]:
    """The CRS records of an output of LAS ``version`` and ``point_format`` as laspy VLRs (GeoTIFF keys for
    LAS < 1.4 with formats 0-5, as laspy's ``add_crs`` chooses, else WKT), and whether the global
    encoding's WKT bit must be set."""
    from laspy.vlrs.known import WktCoordinateSystemVlr

    if point_format < 6 and version < (1, 4):
        # GeoTIFF keys are the same records in LAS 1.0-1.3; laspy makes no header older than 1.2
        header = laspy.LasHeader(version=f"1.{max(version[1], 2)}", point_format=point_format)
        try:
            header.add_crs(crs, keep_compatibility=True)
            return list(header.vlrs), False
        except Exception:  # GeoTIFF keys cannot express every CRS (no EPSG code): WKT then
            pass
    return [WktCoordinateSystemVlr(wkt_of(crs))], version >= (1, 4)


def _raw(vlr) -> RawVlr:
    return RawVlr.new(vlr.user_id, vlr.record_id, vlr.description, vlr.record_data_bytes())


def _is_crs_vlr(v: RawVlr) -> bool:
    return v.user_id in _CRS_USERS and v.record_id in _CRS_RECORDS


@dataclass
class Reprojection:
    """One input's reprojection: the transformer and the output's grid."""

    source: object  # pyproj.CRS
    target: object
    transformer: object
    scales: np.ndarray
    offsets: np.ndarray
    name: str
    #: Z's unit change when neither CRS has a vertical part (pyproj then leaves Z as it is, but fgcloud reads
    #: Z in the horizontal unit: Autzen's feet, io/crs.py)
    z_factor: float = 1.0

    def header(self, out):
        """``out`` (an OutputHeader over the input's layout) rewritten for the reprojected points."""
        layout = out.layout
        kept = [v for v in layout.vlrs if not _is_crs_vlr(v)]
        made, wkt_bit = crs_vlrs(self.target, layout.version, out.point_format.id)
        new = [_raw(v) for v in made]
        removed = [i for i, v in enumerate(layout.vlrs) if _is_crs_vlr(v)]
        at = removed[0] if removed else len(kept)  # the new CRS records where the old ones began
        vlrs = tuple(kept[:at] + new + kept[at:])
        extra_vlr = layout.extra_vlr
        if extra_vlr is not None:  # its index in the new list
            extra_vlr -= sum(1 for i in removed if i < extra_vlr)
            extra_vlr += len(new) if extra_vlr >= at else 0
        evlrs = tuple(v for v in layout.evlrs if not _is_crs_vlr(v))
        head = bytearray(layout.header)
        struct.pack_into("<3d", head, 131, *self.scales)
        struct.pack_into("<3d", head, 155, *self.offsets)
        struct.pack_into("<I", head, 100, len(vlrs))
        encoding = struct.unpack_from("<H", head, 6)[0]
        encoding = encoding | 0x10 if wkt_bit else encoding & ~0x10
        struct.pack_into("<H", head, 6, encoding)
        if layout.version >= (1, 4):
            struct.pack_into("<I", head, 243, len(evlrs))
        layout = dataclasses.replace(layout, header=bytes(head), vlrs=vlrs, evlrs=evlrs, extra_vlr=extra_vlr)
        header = copy.deepcopy(out.header)
        header.scales, header.offsets = self.scales.copy(), self.offsets.copy()

        def crs_record(v) -> bool:
            return v.user_id in _CRS_USERS and v.record_id in _CRS_RECORDS

        # laspy's own lists: what PLY and COPC outputs read the CRS from
        header._vlrs = VLRList([v for v in header.vlrs if not crs_record(v)] + made)
        if header.evlrs is not None:
            header.evlrs = VLRList([v for v in header.evlrs if not crs_record(v)])
        header.global_encoding.wkt = wkt_bit
        return type(out)(layout, header, out.added)

    def apply(self, records: laspy.ScaleAwarePointRecord, header) -> laspy.ScaleAwarePointRecord:
        """``records`` (the input's scales and offsets) with reprojected X/Y/Z in ``header``'s."""
        from fgcloud.tiling.engine import convert_records

        if self.transformer is None:  # a CRS assigned: the coordinates stay as they are
            return convert_records(records, header)
        x, y, z = (np.asarray(records[d], dtype=np.float64) for d in ("x", "y", "z"))
        tx, ty, tz = self.transformer.transform(x, y, z)
        if self.z_factor != 1.0:
            tz = np.asarray(tz, dtype=np.float64) * self.z_factor
        moved = convert_records(records, header)
        array = moved.array.copy() if moved is records else moved.array
        for axis, (dim, values) in enumerate((("X", tx), ("Y", ty), ("Z", tz))):
            values = np.asarray(values, dtype=np.float64)
            if len(values) and not np.isfinite(values).all():
                bad = int((~np.isfinite(values)).sum())
                raise OutputError(f"{self.name}: {bad} points have no coordinates in {self.target.name} (outside "
                                  "the area where the transformation is defined)")
            ints = np.round((values - self.offsets[axis]) / self.scales[axis])
            if len(ints) and (ints.min() < -_INT32 - 1 or ints.max() > _INT32):
                raise OutputError(f"{self.name}: reprojected {dim} does not fit 32-bit integers at scale "
                                  f"{self.scales[axis]:g} and offset {self.offsets[axis]:g}")
            array[dim] = ints.astype(np.int32)
        return laspy.ScaleAwarePointRecord(array, header.point_format, header.header.scales, header.header.offsets)


def plan(cloud, target, source_override=None, allow_angular: bool = False) -> Reprojection:
    """The reprojection of ``cloud`` into ``target`` (its own CRS, or ``source_override``)."""
    import pyproj

    source = source_override
    if source is None:
        try:
            source = cloud.header.parse_crs()
        except Exception as exc:  # laspy's and pyproj's parse errors: the CRS records are unreadable
            raise InputError(f"{cloud.name}: its CRS records cannot be read ({type(exc).__name__}): give the "
                             "input's CRS with --in-crs") from None
        if source is None:
            raise InputError(f"{cloud.name}: has no CRS, so it cannot be reprojected: give its CRS with --in-crs")
    target = with_vertical(target, source)
    if is_angular(target) and not allow_angular:
        kind = "geographic (degrees)" if _horizontal(target).is_geographic else "geocentric"
        raise OptionError(f"--crs {target.name}: a {kind} CRS: LiDAR tools measure radii, cells and densities in "
                          "metres, so fgcloud's other commands would refuse the output; add --allow-geographic if "
                          "that is what you want")
    transformer = pyproj.Transformer.from_crs(source, target, always_xy=True)
    h = cloud.header
    scales = np.array([output_scale(h.scales[a], _metres_per_unit(source, a), _metres_per_unit(target, a))
                       for a in range(3)])
    offsets = np.array(h.offsets, dtype=np.float64)
    flat = _vertical(source) is None and _vertical(target) is None and len(source.axis_info) < 3 \
        and len(target.axis_info) < 3
    z_factor = _metres_per_unit(source, 2) / _metres_per_unit(target, 2) if flat else 1.0
    lo, hi = np.asarray(h.mins, float), np.asarray(h.maxs, float)
    if cloud.point_count:
        # the box through the horizontal parts: PROJ's transform_bounds takes no compound geographic CRS
        # (RD New + NAP into WGS 84 + NAP), and heights do not move a box
        flat_box = pyproj.Transformer.from_crs(_horizontal(source), _horizontal(target), always_xy=True)
        box = flat_box.transform_bounds(lo[0], lo[1], hi[0], hi[1], densify_pts=21)
        if not all(math.isfinite(b) for b in box):
            raise OptionError(f"{cloud.name}: its box has no image in {target.name}")
        offsets[0], offsets[1] = round((box[0] + box[2]) / 2), round((box[1] + box[3]) / 2)
        if not math.isclose(scales[2], h.scales[2]) or _vertical(source) != _vertical(target):
            zs = np.asarray(transformer.transform(np.array([(lo[0] + hi[0]) / 2] * 2),
                                                  np.array([(lo[1] + hi[1]) / 2] * 2), np.array([lo[2], hi[2]]))[2])
            zs = zs * z_factor
            offsets[2] = round(float(np.mean(zs))) if np.isfinite(zs).all() else offsets[2]
    return Reprojection(source, target, transformer, scales, offsets, cloud.name, z_factor)


def assign(cloud, crs) -> Reprojection:
    """``cloud``'s points as they are, declared in ``crs`` (``--in-crs`` without ``--crs``: PDAL's
    ``a_srs``, ``las2las -epsg``): only the CRS records change."""
    h = cloud.header
    return Reprojection(crs, crs, None, np.array(h.scales, dtype=np.float64), np.array(h.offsets, dtype=np.float64),
                        cloud.name)
