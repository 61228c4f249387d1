"""The CRS of a file and the one fact most stages need from it: how long a coordinate unit is.

Radii, voxel sizes and densities are given in metres. A file in feet (Autzen) is converted with
its CRS's unit factor; a file in degrees cannot be, and stages that need metres refuse it; a file
without a CRS (or with one pyproj rejects) is assumed to be in metres, and says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import laspy


@dataclass(frozen=True)
class CrsInfo:
    """What fgcloud knows of a file's coordinate reference system."""

    name: str | None
    epsg: int | None
    unit: str | None
    #: metres per horizontal coordinate unit; None for angular units (degrees)
    metres_per_unit: float | None
    #: metres per vertical unit (the vertical sub-CRS of a compound CRS, else the horizontal one)
    z_metres_per_unit: float | None
    geographic: bool
    #: why the CRS is unknown: 'none' (no CRS record) or the parser's message
    problem: str | None = None
    geocentric: bool = False

    @property
    def assumed_metres(self) -> bool:
        return self.name is None

    @property
    def key(self) -> tuple:
        """What two files share when they share a CRS: its EPSG code where it has one (the name is the writer's
        EPSG database's: 'RGF93 / Lambert-93', later 'RGF93 v1 / Lambert-93', both EPSG:2154), else its name;
        and its units."""
        return (self.epsg if self.epsg is not None else self.name, self.metres_per_unit, self.z_metres_per_unit)


UNKNOWN = CrsInfo(None, None, None, 1.0, 1.0, False, "none")


def crs_line(crs) -> str:
    """``crs`` (a pyproj CRS) as one line of ASCII WKT 2, for a text header (PLY's is ASCII).

    UTM's WKT names its area of use in degrees ("Between 6°E and 12°E"): characters past ASCII are
    written as Python escapes (``\\xb0``), and a backslash of the WKT as two, so ``crs_from_line``
    gives back the same text exactly. A WKT without either is written as it is.
    """
    wkt = " ".join(crs.to_wkt().split())
    return wkt.replace("\\", "\\\\").encode("ascii", "backslashreplace").decode("ascii")


def crs_from_line(line: str):
    """The pyproj CRS of a ``crs_line`` (or of plain one-line WKT), or None where pyproj cannot read it."""
    try:
        import pyproj

        return pyproj.CRS.from_wkt(line.encode("ascii").decode("unicode_escape"))
    except Exception:  # a comment is a claim: an unreadable one carries no CRS
        return None


def wkt_of(crs) -> str:
    """``crs`` as WKT 1 as GDAL writes it where that can say it (what LAS 1.0-1.3 readers of WKT records expect),
    else WKT 2: pyproj raises for a CRS WKT 1 cannot hold (WGS 84 3D, EPSG:4979) or returns nothing."""
    import pyproj

    try:
        return crs.to_wkt("WKT1_GDAL") or crs.to_wkt()
    except pyproj.exceptions.CRSError:
        return crs.to_wkt()


def attach_crs(header: laspy.LasHeader, crs) -> None:
    """Give ``header`` the CRS ``crs`` so that every later read finds it: GeoTIFF keys where laspy writes
    them (LAS before 1.4, point formats 0-5) and can, else a WKT VLR. laspy's GeoTIFF keys need an EPSG
    code: a CRS without one (Autzen's Lambert conformal conic) gets the WKT record its own LAS file had."""
    try:
        header.add_crs(crs)
        return
    except Exception:  # laspy: "Projected CRS without epsg is not supported"
        pass
    from laspy.vlrs.known import WktCoordinateSystemVlr

    # (translate.reproject.crs_vlrs makes the same choice)
    header.vlrs.append(WktCoordinateSystemVlr(wkt_of(crs)))
    if header.version.minor >= 4:
        header.global_encoding.wkt = True


def crs_info(header: laspy.LasHeader) -> CrsInfo:
    """Read the CRS from the header's VLRs (WKT or GeoTIFF keys) with pyproj."""
    try:
        crs = header.parse_crs()
    except Exception as exc:  # pyproj.CRSError and laspy's own parsing errors
        return CrsInfo(None, None, None, 1.0, 1.0, False, f"unreadable CRS: {type(exc).__name__}")
    if crs is None:
        return UNKNOWN
    horizontal = crs.sub_crs_list[0] if crs.is_compound else crs
    vertical = crs.sub_crs_list[1] if crs.is_compound and len(crs.sub_crs_list) > 1 else horizontal
    axis = horizontal.axis_info[0] if horizontal.axis_info else None
    geographic = bool(horizontal.is_geographic)
    factor = None if geographic or axis is None else float(axis.unit_conversion_factor)
    z_axis = vertical.axis_info[-1] if vertical.axis_info else axis
    z_factor = float(z_axis.unit_conversion_factor) if z_axis is not None and not vertical.is_geographic else factor
    if geographic and z_axis is not None and z_axis.unit_name == "metre":
        z_factor = 1.0
    try:
        epsg = crs.to_epsg()
    except Exception:
        epsg = None
    return CrsInfo(
        name=crs.name,
        epsg=epsg,
        unit=axis.unit_name if axis is not None else None,
        metres_per_unit=factor,
        z_metres_per_unit=z_factor,
        geographic=geographic,
        geocentric=bool(crs.is_geocentric),
    )


#: geocentric coordinates of any point on land lie this far from the Earth's centre (metres): the
#: ellipsoid's 6,356.8-6,378.1 km, from the Dead Sea shore to above Everest
GEOCENTRIC_RANGE = (6.34e6, 6.40e6)


def crs_warnings(cloud) -> list[str]:
    """Warnings for coordinates that cannot be in the declared CRS (from the header's bounds).

    CRS metadata can be wrong: ``io/lone-star.copc.laz`` declares geocentric EPSG:4978 and holds
    UTM metres. fgcloud then goes on with the declared unit (metres there) and says so.
    """
    import numpy as np

    crs = cloud.crs
    h = cloud.header
    if cloud.point_count == 0 or crs.name is None:
        return []
    lo, hi = np.asarray(h.mins, dtype=np.float64), np.asarray(h.maxs, dtype=np.float64)
    centre = (lo + hi) / 2
    if crs.geocentric:
        radius = float(np.linalg.norm(centre))
        if not GEOCENTRIC_RANGE[0] <= radius <= GEOCENTRIC_RANGE[1]:
            return [f"{cloud.name}: coordinates cannot be geocentric ({crs.name}): they lie "
                    f"{radius / 1000:,.0f} km from the Earth's centre (6,357-6,378 km expected); "
                    "treating them as metres in a projected CRS"]
    if crs.geographic and (np.abs(lo[:2]) > [360, 90]).any() | (np.abs(hi[:2]) > [360, 90]).any():
        return [f"{cloud.name}: coordinates cannot be degrees ({crs.name}): x {lo[0]:.6g}..{hi[0]:.6g}, "
                f"y {lo[1]:.6g}..{hi[1]:.6g}"]
    return []
