"""The cells of a raster: aligned to whole multiples of the pixel size, so that tiles rasterised apart
line up, and one grid over every input of a catalog, so that a mosaic has no seams.

A cell is half-open: point (x, y) is in column ``floor((x - x0) / pixel)`` and, counted from the
south, row ``floor((y - y0) / pixel)``; ``x0, y0`` are the inputs' minimum corner rounded down to a
multiple of the pixel, and the grid reaches the last point. Rows are stored north first, as a
GeoTIFF holds them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fgcloud.errors import OptionError

#: cells of one raster at most (about 1.7 GB for the DSM, class and count rasters together)
MAX_CELLS = 100_000_000


@dataclass(frozen=True)
class Grid:
    """``ncols`` x ``nrows`` cells of ``pixel`` CRS units from the south-west corner (``x0``, ``y0``)."""

    x0: float
    y0: float
    pixel: float  # CRS units
    ncols: int
    nrows: int
    metres_per_unit: float = 1.0

    @property
    def top(self) -> float:
        return self.y0 + self.nrows * self.pixel

    @property
    def shape(self) -> tuple[int, int]:
        return self.nrows, self.ncols

    @property
    def cell_area_m2(self) -> float:
        return (self.pixel * self.metres_per_unit) ** 2

    def centres(self, rows: slice) -> tuple[np.ndarray, np.ndarray]:
        """CRS coordinates of the centres of the cells of ``rows`` (north first). Shapes (r, ncols)."""
        r = np.arange(self.nrows)[rows]
        x = self.x0 + (np.arange(self.ncols) + 0.5) * self.pixel
        y = self.top - (r + 0.5) * self.pixel
        return np.broadcast_to(x, (len(r), self.ncols)), np.broadcast_to(y[:, None], (len(r), self.ncols))

    def affine(self) -> tuple[float, float, float, float, float, float]:
        """GDAL's geotransform order for rasterio's ``Affine``: (a, b, c, d, e, f)."""
        return (self.pixel, 0.0, self.x0, 0.0, -self.pixel, self.top)


def covering(boxes: Sequence[tuple[float, float, float, float]], resolution_m: float, metres_per_unit: float) -> Grid:
    """The grid of ``resolution_m`` metre cells over the union of ``boxes`` (xmin, ymin, xmax, ymax in CRS units)."""
    if not (resolution_m > 0 and math.isfinite(resolution_m)):
        raise OptionError(f"--resolution must be a positive number of metres (got {resolution_m})")
    pixel = resolution_m / metres_per_unit
    xmin = min(b[0] for b in boxes)
    ymin = min(b[1] for b in boxes)
    xmax = max(b[2] for b in boxes)
    ymax = max(b[3] for b in boxes)
    x0 = math.floor(xmin / pixel) * pixel
    y0 = math.floor(ymin / pixel) * pixel
    ncols = int(math.floor((xmax - x0) / pixel)) + 1
    nrows = int(math.floor((ymax - y0) / pixel)) + 1
    if ncols * nrows > MAX_CELLS:
        need = math.sqrt(ncols * nrows / MAX_CELLS) * resolution_m
        raise OptionError(f"--resolution {resolution_m:g}: {ncols:,} x {nrows:,} cells is more than {MAX_CELLS:,}; "
                          f"use --resolution {math.ceil(need * 10) / 10:g} or coarser, or fewer files")
    return Grid(x0, y0, pixel, ncols, nrows, metres_per_unit)
