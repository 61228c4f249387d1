"""``fgcloud raster`` as a library function: one GeoTIFF from the records of one or many files, streamed.

Kinds (Z in the file's units, cells of ``resolution`` metres; docs/raster.md):

- ``dsm``: the highest point of each cell, noise classes (7, 18) left out; nodata where no point fell.
- ``dtm``: fgcloud's SMRF ground surface (ground/dtm.py, the DTM ``fgcloud ground`` classifies
  against: the same minimum surface of every point and the same parameters), sampled bilinearly at
  each cell's centre; nodata outside every input's header box.
- ``chm``: DSM − DTM (metres above ground of the highest point), where the DSM has a value.
- ``density``: points per m² of each cell, every point counted (0 where none fell).
- ``class``: the class of the highest non-noise point of each cell (the first in input order among
  equal Z); nodata -1.

One pass over the records (two for dtm/chm: the SMRF cell follows the density the first pass
measures), each chunk reduced into the rasters and dropped, so memory is the rasters whatever the
number of points. Several inputs give one mosaic: one grid over all of them, so a cell on a border
between two tiles holds the points of both, and the DTM is one SMRF over the union — no seam.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from fgcloud.errors import OptionError, OutputError
from fgcloud.ground.dtm import GroundConfig, RasterGrid, build_dtm
from fgcloud.io.reader import DEFAULT_CHUNK, STDIO, PointCloud
from fgcloud.raster.geotiff import geotiff_bytes, require_rasterio
from fgcloud.raster.grid import Grid, covering
from fgcloud.raster.kinds import DESCRIPTIONS, Kind
from fgcloud.raster.surface import NOISE_CLASSES, Surface
from fgcloud.tiling.tiled import Progress, histogram_density

NODATA = -9999.0
CLASS_NODATA = -1
RASTER_SUFFIXES = (".tif", ".tiff")
_ROWS = 256  # output rows sampled from the DTM at a time


@dataclass(frozen=True)
class RasterConfig:
    """What ``run_raster`` computes: the kind, the cell in metres, SMRF's parameters (dtm, chm)."""

    kind: str = "dsm"
    resolution: float = 1.0
    ground: GroundConfig = field(default_factory=GroundConfig)

    def __post_init__(self) -> None:
        kinds = [k.value for k in Kind]
        if self.kind not in kinds:
            raise OptionError(f"--kind {self.kind!r}: use one of {', '.join(kinds)}")

    def to_dict(self) -> dict:
        return {"kind": self.kind, "resolution_m": self.resolution, "ground": self.ground.to_dict()}


@dataclass
class RasterReport:
    kind: str = ""
    config: dict = field(default_factory=dict)
    shape: list = field(default_factory=list)  # rows, columns
    pixel: float = 0.0  # CRS units
    origin: list = field(default_factory=list)  # x, y of the north-west corner
    crs: str | None = None
    points: int = 0
    cells_with_points: int = 0
    points_outside_grid: int = 0
    dtm_cell_m: float | None = None
    timings: dict = field(default_factory=dict)
    inputs: list = field(default_factory=list)
    output: str = ""
    warnings: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def check_raster_target(output: str, clouds, report: str | None, force: bool) -> None:
    """A GeoTIFF is a file with a .tif name, never an input, a link or an existing file without ``force``."""
    from fgcloud.io.writer import Target, check_outputs

    if output == STDIO:
        raise OptionError("-o -: a GeoTIFF is written to a file (it is laid out by seeking); give -o NAME.tif")
    if not output.lower().endswith(RASTER_SUFFIXES):
        raise OutputError(f"{output}: a GeoTIFF: give it a .tif name")
    targets = [Target(output, "", "raster")]
    if report is not None:
        targets.append(Target(str(report), "--report", "report"))
    check_outputs(targets, clouds, force)


def _crs_of(clouds: list[PointCloud]):
    """The inputs' common CRS (catalog rule: one for all) as (pyproj CRS or None, metres per x/y unit, per z unit)."""
    from fgcloud.tiling.index import index

    index(clouds)  # refuses files of different CRS or units
    info = clouds[0].crs
    if info.geographic:
        raise OptionError(f"{clouds[0].name}: coordinates in degrees ({info.name}); cells are metres: reproject "
                          "first (fgcloud translate --crs EPSG:...)")
    try:
        crs = clouds[0].header.parse_crs()
    except Exception:  # an unreadable CRS record: the raster gets none, as the cloud has none pyproj reads
        crs = None
    return crs, info.metres_per_unit or 1.0, info.z_metres_per_unit or 1.0


def _xyzc(records) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return (np.asarray(records.x, np.float64), np.asarray(records.y, np.float64), np.asarray(records.z, np.float64),
            np.asarray(records.classification, np.int64))


def terrain(clouds: list[PointCloud], grid: Grid, density: float, cfg: GroundConfig, z_factor: float,
            progress: Progress | None = None, chunk_points: int = DEFAULT_CHUNK) -> tuple[np.ndarray, float]:
    """SMRF's DTM of every point of ``clouds`` at the centres of ``grid``'s cells, in the file's Z units,
    NaN outside every input's header box; and the SMRF cell in metres. (nrows, ncols) float64."""
    f = grid.metres_per_unit
    origin = np.array([grid.x0 * f, grid.y0 * f])  # SMRF works in metres from the grid's corner
    smrf_grid = RasterGrid(np.zeros(2), np.array([grid.ncols * grid.pixel * f, grid.nrows * grid.pixel * f]),
                           cfg.cell_for(density))
    zmin = smrf_grid.empty()
    for cloud in clouds:
        for records in cloud.chunks(chunk_points):
            x, y, z, _ = _xyzc(records)
            smrf_grid.add(zmin, x * f - origin[0], y * f - origin[1], z * z_factor)
            if progress:
                progress("dtm", len(records))
    dtm = build_dtm(zmin, smrf_grid, cfg)
    out = np.full(grid.shape, np.nan)
    boxes = [(c.header.mins, c.header.maxs) for c in clouds if c.point_count]
    for start in range(0, grid.nrows, _ROWS):
        rows = slice(start, min(start + _ROWS, grid.nrows))
        xc, yc = grid.centres(rows)
        ground, _ = dtm.at((xc * f - origin[0]).ravel(), (yc * f - origin[1]).ravel())
        inside = np.zeros(xc.shape, dtype=bool)
        for lo, hi in boxes:
            inside |= (xc >= lo[0]) & (xc <= hi[0]) & (yc >= lo[1]) & (yc <= hi[1])
        out[rows] = np.where(inside, ground.reshape(xc.shape) / z_factor, np.nan)
    return out, smrf_grid.cell


def raster_band(clouds: list[PointCloud], cfg: RasterConfig, progress: Progress | None = None,
                report: RasterReport | None = None, chunk_points: int = DEFAULT_CHUNK
                ) -> tuple[np.ndarray, Grid, object]:
    """The raster of ``clouds`` (see the module docstring): (band (nrows, ncols) float32 or int16, grid, CRS),
    reading ``chunk_points`` records at a time."""
    report = report if report is not None else RasterReport()
    crs, f, fz = _crs_of(clouds)
    boxes = [(*c.header.mins[:2], *c.header.maxs[:2]) for c in clouds if c.point_count]
    if not boxes:
        raise OptionError(f"{', '.join(c.name for c in clouds)}: no points to rasterise")
    grid = covering(boxes, cfg.resolution, f)
    surface = Surface(grid, NOISE_CLASSES)
    t = time.perf_counter()
    for cloud in clouds:
        for records in cloud.chunks(chunk_points):
            surface.add(*_xyzc(records))
            if progress:
                progress("raster", len(records))
    report.timings["surface"] = time.perf_counter() - t
    report.points = int(surface.count.sum())
    report.cells_with_points = int((surface.count > 0).sum())
    report.points_outside_grid = surface.outside
    kind = cfg.kind
    if kind == "density":
        band = (surface.count / grid.cell_area_m2).astype(np.float32)
    elif kind == "class":
        band = np.where(np.isfinite(surface.top), surface.cls, CLASS_NODATA).astype(np.int16)
    else:
        dsm = surface.dsm()
        if kind in ("dtm", "chm"):
            t = time.perf_counter()
            density = histogram_density(surface.count, grid.pixel * f)
            dtm, report.dtm_cell_m = terrain(clouds, grid, density, cfg.ground, fz, progress, chunk_points)
            report.timings["dtm"] = time.perf_counter() - t
            values = dtm if kind == "dtm" else dsm - dtm
        else:
            values = dsm
        band = np.where(np.isfinite(values), values, NODATA).astype(np.float32)
    return band, grid, crs


def run_raster(clouds: list[PointCloud], output: str, cfg: RasterConfig, *, force: bool = False,
               report_path: str | None = None, progress: Progress | None = None) -> RasterReport:
    """Write the ``cfg.kind`` raster of ``clouds`` (one mosaic for several) to ``output`` (a GeoTIFF),
    atomically, with the JSON report at ``report_path``."""
    from fgcloud.io.writer import OutputSet
    from fgcloud.runner.report import strict_json

    check_raster_target(output, clouds, report_path, force)
    require_rasterio()  # a missing [raster] extra is said before the work, not after it
    t0 = time.perf_counter()
    report = RasterReport(kind=cfg.kind, config=cfg.to_dict(), inputs=[c.name for c in clouds], output=output)
    band, grid, crs = raster_band(clouds, cfg, progress, report)
    wkt = crs.to_wkt() if crs is not None else None
    nodata = CLASS_NODATA if cfg.kind == "class" else NODATA
    data = geotiff_bytes(band, grid, wkt, nodata, DESCRIPTIONS[cfg.kind])
    report.shape, report.pixel = [grid.nrows, grid.ncols], grid.pixel
    report.origin, report.crs = [grid.x0, grid.top], crs.name if crs is not None else None
    if crs is None:  # said with the inputs' own warnings (the CLI prints them)
        clouds[0].warnings.append(f"{clouds[0].name}: no CRS pyproj reads: the GeoTIFF has none either")
    report.warnings = [w for c in clouds for w in c.warnings]
    report.timings["total"] = time.perf_counter() - t0
    with OutputSet(force) as outputs:
        outputs.add_bytes(output, data)
        if report_path is not None:
            outputs.add_text(report_path, strict_json(report.to_dict()))
    return report


def describe(report: RasterReport) -> str:
    """The one summary line the CLI prints."""
    rows, cols = report.shape
    return (f"{report.kind} of {report.points:,} points: {cols} x {rows} cells of {report.config['resolution_m']:g} m"
            + (f" (SMRF cell {report.dtm_cell_m:g} m)" if report.dtm_cell_m else "")
            + f", {report.cells_with_points:,} with points -> {Path(report.output).name}")

