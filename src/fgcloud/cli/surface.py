"""The density ``stats`` reports: the tiler's own estimate, fed in ``file_stats``'s one pass (``io`` sits below
``tiling``, so the estimator comes from here)."""

from __future__ import annotations

import numpy as np

from fgcloud.tiling.plan import Grid
from fgcloud.tiling.tiled import histogram_density


class TilerDensity:
    """Point counts per xy cell on the grid ``TiledCloud`` plans on (``Grid.covering`` of the header's box, metres
    from a floored origin), then ``histogram_density``: the figure segment's domain check and the cards quote."""

    def __init__(self, mins: np.ndarray, maxs: np.ndarray) -> None:
        """``mins``, ``maxs``: (2,) float64, the header's xy box in metres."""
        self.origin = np.floor(mins)
        self.grid = Grid.covering(mins - self.origin, maxs - self.origin)
        self.counts = np.zeros((self.grid.nx, self.grid.ny), dtype=np.int64)

    def add(self, x: np.ndarray, y: np.ndarray) -> None:
        """``x``, ``y``: (n,) float64 metres."""
        g = self.grid
        ix, iy = g.cells(x - self.origin[0], y - self.origin[1])
        self.counts += np.bincount(ix * g.ny + iy, minlength=g.nx * g.ny).reshape(g.nx, g.ny)

    def value(self) -> float:
        return histogram_density(self.counts, self.grid.cell)
