"""The per-cell reductions of a raster, one chunk of points at a time (memory: the rasters).

``Surface`` holds, for every cell, the highest point's Z and class (points of the noise classes left
out) and the number of points. Z is compared strictly, so among points of equal Z the first in input
order (files in the order given, records in file order) gives the class: the result does not depend
on the chunk size.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fgcloud.raster.grid import Grid

#: classes never on a surface: ASPRS low noise (7) and high noise (18)
NOISE_CLASSES = (7, 18)


class Surface:
    """Highest Z, its class, and the point count of every cell of ``grid``."""

    def __init__(self, grid: Grid, noise: tuple[int, ...] = NOISE_CLASSES) -> None:
        self.grid = grid
        self.top = np.full(grid.shape, -np.inf)  # (nrows, ncols) float64, CRS z units
        self.cls = np.zeros(grid.shape, dtype=np.int16)  # class of the highest point
        self.count = np.zeros(grid.shape, dtype=np.int64)  # every point, noise included
        self.noise = np.zeros(256, dtype=np.bool_)
        self.noise[list(noise)] = True
        self.outside = 0  # points beyond the grid (a header box that lies)

    def add(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, cls: np.ndarray) -> None:
        """Points (n,) float64 x, y, z in CRS units and their (n,) classes."""
        g = self.grid
        self.outside += _accumulate(self.top, self.cls, self.count, np.asarray(x, np.float64),
                                    np.asarray(y, np.float64), np.asarray(z, np.float64),
                                    np.asarray(cls, np.int64), self.noise, g.x0, g.y0, g.pixel)

    def dsm(self) -> np.ndarray:
        """The highest Z per cell, NaN where no (non-noise) point fell. (nrows, ncols) float64."""
        return np.where(np.isfinite(self.top), self.top, np.nan)


@njit(cache=True)
def _accumulate(top, cls_out, count, x, y, z, cls, noise, x0, y0, pixel):  # pragma: no cover - compiled
    nrows, ncols = top.shape
    outside = 0
    for p in range(len(x)):
        j = int(math.floor((x[p] - x0) / pixel))
        i = int(math.floor((y[p] - y0) / pixel))
        if j < 0 or j >= ncols or i < 0 or i >= nrows:
            outside += 1
            continue
        r = nrows - 1 - i
        count[r, j] += 1
        c = cls[p]
        if 0 <= c < 256 and noise[c]:
            continue
        if z[p] > top[r, j]:
            top[r, j] = z[p]
            cls_out[r, j] = c
    return outside
