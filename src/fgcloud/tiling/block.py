"""What a tile job sees of each point (``BLOCK_DTYPE``): metric coordinates relative to the cloud origin, the
attributes the stages use and the global index, made from laspy records (``to_block``) bit for bit as the spill's
decoder makes them (``_metres``, the one arithmetic both use)."""

from __future__ import annotations

import laspy
import numpy as np

from fgcloud.errors import OptionError
from fgcloud.io.reader import PointCloud

#: What a tile job sees of each point: metric coordinates relative to the cloud origin, the
#: attributes the stages use, and the point's global index.
BLOCK_DTYPE = np.dtype(
    [
        ("x", "<f8"),
        ("y", "<f8"),
        ("z", "<f8"),
        ("intensity", "<u2"),
        ("return_number", "u1"),
        ("number_of_returns", "u1"),
        ("classification", "u1"),
        ("red", "<u2"),
        ("green", "<u2"),
        ("blue", "<u2"),
        ("index", "<i8"),
    ]
)



def _metres(raw: np.ndarray, scale: float, offset: float, factor: float, origin: float,
            out: np.ndarray | None = None) -> np.ndarray:
    """Raw integer coordinates as metres relative to the cloud origin: laspy's ``raw * scale + offset``
    (``ScaledArrayView``), then the unit factor and the origin, in this order (the spill relies on it).
    In place in ``out`` (float64) when given: the same operations, so the same bits."""
    out = np.multiply(raw, np.float64(scale), out=out)
    out += np.float64(offset)
    out *= np.float64(factor)
    out -= np.float64(origin)
    return out



def metric_factors(cloud: PointCloud, metric: bool = True) -> tuple[float, float]:
    """(xy, z) metres per coordinate unit; refuses angular coordinates (a file without points has
    nothing to measure: its output is an empty file, whatever its CRS), unless the work measures nothing
    (``metric`` False: translate), which then takes a degree for a unit."""
    if cloud.point_count == 0:
        return 1.0, 1.0
    crs = cloud.crs
    if not metric and (crs.geographic or crs.metres_per_unit is None):
        return 1.0, crs.z_metres_per_unit or 1.0
    if crs.geographic or crs.metres_per_unit is None:
        raise OptionError(
            f"{cloud.name}: coordinates are in degrees ({crs.name}); radii and tiles need a projected CRS in "
            "metres or feet: reproject the file first (e.g. pdal translate with filters.reprojection)"
        )
    return crs.metres_per_unit, crs.z_metres_per_unit or crs.metres_per_unit



def to_block(points: laspy.ScaleAwarePointRecord, factors: tuple[float, float], origin: np.ndarray,
             first_index: int) -> np.ndarray:
    """Convert laspy records to BLOCK_DTYPE (metres relative to ``origin``). Shape (n,)."""
    out = np.empty(len(points), dtype=BLOCK_DTYPE)
    scales, offsets = points.scales, points.offsets
    for d, (axis, name) in enumerate(zip("XYZ", "xyz", strict=True)):
        # x and y in the plane's unit, z in the height's (factors[d // 2]: 0, 0, 1)
        out[name] = _metres(np.asarray(points[axis]), scales[d], offsets[d], factors[d // 2], origin[d])
    _attributes(points, out, first_index)
    return out



def _attributes(points: laspy.ScaleAwarePointRecord, out: np.ndarray, first_index: int) -> None:
    names = set(points.point_format.dimension_names)
    for name in ("intensity", "return_number", "number_of_returns", "classification", "red", "green", "blue"):
        out[name] = np.asarray(points[name]) if name in names else 0
    out["index"] = np.arange(first_index, first_index + len(points), dtype=np.int64)



def _f3(factors: tuple[float, float]) -> np.ndarray:
    return np.array([factors[0], factors[0], factors[1]])
