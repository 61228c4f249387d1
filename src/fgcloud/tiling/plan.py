"""Planning tiles: a 2D point-count histogram cut into rectangles of at most N points.

The histogram grid depends only on the inputs' header bounds (never on the tile size), and every
point falls in exactly one grid cell (points outside the declared bounds are clamped into the
edge cells). Tiles are unions of whole cells, found by recursive median cuts along the longer side
of a rectangle until it holds at most ``tile_points`` points. A tile's rectangle is open-ended on
the outer sides of the grid, so a clamped point still lies inside its own tile's rectangle: this
is what makes "the halo holds every point within ``halo`` of the core" true even for files whose
header bounds are wrong.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_CELLS_PER_SIDE = 2048
MIN_CELL_SIZE = 0.25  # metres; finer cells only cost memory


@dataclass(frozen=True)
class Grid:
    """A regular xy grid over the cloud, in metres relative to the cloud origin."""

    x0: float
    y0: float
    cell: float
    nx: int
    ny: int

    @classmethod
    def covering(cls, mins: np.ndarray, maxs: np.ndarray) -> Grid:
        """A grid covering the xy box ``[mins, maxs]`` with at most 2048 cells a side."""
        extent = np.maximum(np.asarray(maxs[:2], float) - np.asarray(mins[:2], float), 0.0)
        cell = max(float(extent.max()) / MAX_CELLS_PER_SIDE, MIN_CELL_SIZE)
        nx, ny = (np.floor(extent / cell).astype(int) + 1).tolist()
        return cls(float(mins[0]), float(mins[1]), cell, int(nx), int(ny))

    def cells(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell column/row of each point, clamped into the grid. Shapes (n,) int64."""
        ix = np.clip(np.floor((x - self.x0) / self.cell), 0, self.nx - 1).astype(np.int64)
        iy = np.clip(np.floor((y - self.y0) / self.cell), 0, self.ny - 1).astype(np.int64)
        return ix, iy


@dataclass(frozen=True)
class TileRect:
    """A tile as a half-open cell range ``[i0, i1) x [j0, j1)`` of the grid."""

    i0: int
    i1: int
    j0: int
    j1: int

    def bounds(self, grid: Grid) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) in metres; infinite on the grid's outer sides."""
        xmin = -np.inf if self.i0 == 0 else grid.x0 + self.i0 * grid.cell
        xmax = np.inf if self.i1 == grid.nx else grid.x0 + self.i1 * grid.cell
        ymin = -np.inf if self.j0 == 0 else grid.y0 + self.j0 * grid.cell
        ymax = np.inf if self.j1 == grid.ny else grid.y0 + self.j1 * grid.cell
        return float(xmin), float(xmax), float(ymin), float(ymax)


def split_tiles(hist: np.ndarray, tile_points: int) -> list[TileRect]:
    """Cut a (nx, ny) count histogram into rectangles holding at most ``tile_points`` points.

    A single cell holding more than ``tile_points`` points cannot be cut and stays one tile.
    Empty rectangles are dropped. The order is deterministic (depth-first, low side first).
    """
    if tile_points < 1:
        raise ValueError("tile_points must be positive")
    prefix = np.zeros((hist.shape[0] + 1, hist.shape[1] + 1), dtype=np.int64)
    prefix[1:, 1:] = hist.cumsum(0).cumsum(1)

    def total(r: TileRect) -> int:
        return int(prefix[r.i1, r.j1] - prefix[r.i0, r.j1] - prefix[r.i1, r.j0] + prefix[r.i0, r.j0])

    out: list[TileRect] = []
    stack = [TileRect(0, hist.shape[0], 0, hist.shape[1])]
    while stack:
        r = stack.pop()
        n = total(r)
        if n == 0:
            continue
        w, h = r.i1 - r.i0, r.j1 - r.j0
        if n <= tile_points or (w == 1 and h == 1):
            out.append(r)
            continue
        if w >= h and w > 1:
            # counts per column of the rectangle, cut where the running sum passes half
            cols = prefix[r.i0 + 1 : r.i1 + 1, r.j1] - prefix[r.i0 + 1 : r.i1 + 1, r.j0]
            cols = cols - (prefix[r.i0, r.j1] - prefix[r.i0, r.j0])
            cut = r.i0 + int(np.clip(np.searchsorted(cols, n / 2) + 1, 1, w - 1))
            low, high = TileRect(r.i0, cut, r.j0, r.j1), TileRect(cut, r.i1, r.j0, r.j1)
        else:
            rows = prefix[r.i1, r.j0 + 1 : r.j1 + 1] - prefix[r.i0, r.j0 + 1 : r.j1 + 1]
            rows = rows - (prefix[r.i1, r.j0] - prefix[r.i0, r.j0])
            cut = r.j0 + int(np.clip(np.searchsorted(rows, n / 2) + 1, 1, h - 1))
            low, high = TileRect(r.i0, r.i1, r.j0, cut), TileRect(r.i0, r.i1, cut, r.j1)
        stack.extend([high, low])
    return out
