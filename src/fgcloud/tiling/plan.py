"""Planning tiles: a 2D point-count histogram cut into rectangles of at most N points.

The histogram grid depends only on the inputs' header bounds (never on the tile size), and every
point falls in exactly one grid cell (points outside the declared bounds are clamped into the
edge cells). Tiles are unions of whole cells, found by recursive cuts along the longer side of a
rectangle into a fixed number of parts of about equal counts (``split_tiles``). A tile's rectangle is open-ended on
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


#: tiles aim at this share of ``tile_points`` (their count is fixed first: ceil(N / (share x tile_points))),
#: so that every file's tiles are about the same size: median cuts made 2^k tiles, T/2 to T points each,
#: depending on N (10^7 points: tiles of 313k; 10^8: 390k), and a model's memory with them
TARGET_SHARE = 0.8


def split_tiles(hist: np.ndarray, tile_points: int) -> list[TileRect]:
    """Cut a (nx, ny) count histogram into rectangles holding at most ``tile_points`` points.

    A cloud of at most ``tile_points`` points is one tile; a larger one is cut into
    k = ceil(N / (TARGET_SHARE x tile_points)) tiles of about equal counts: a rectangle of k parts is cut
    along its longer side where the running count passes floor(k/2)/k of its points, and each side gets its
    share of the parts (more where whole cells made a side exceed them). A single cell holding more than
    ``tile_points`` points cannot be cut and stays one tile. Empty rectangles are dropped. The order is
    deterministic (depth-first, low side first).
    """
    if tile_points < 1:
        raise ValueError("tile_points must be positive")
    prefix = np.zeros((hist.shape[0] + 1, hist.shape[1] + 1), dtype=np.int64)
    prefix[1:, 1:] = hist.cumsum(0).cumsum(1)
    target = max(1.0, TARGET_SHARE * tile_points)

    def total(r: TileRect) -> int:
        return int(prefix[r.i1, r.j1] - prefix[r.i0, r.j1] - prefix[r.i1, r.j0] + prefix[r.i0, r.j0])

    root = TileRect(0, hist.shape[0], 0, hist.shape[1])
    n_all = total(root)
    out: list[TileRect] = []
    stack = [(root, 1 if n_all <= tile_points else int(np.ceil(n_all / target)))]
    while stack:
        r, k = stack.pop()
        n = total(r)
        if n == 0:
            continue
        if n > tile_points:  # whole cells made this side larger than its share: more parts
            k = max(k, int(np.ceil(n / target)), 2)
        w, h = r.i1 - r.i0, r.j1 - r.j0
        if k <= 1 or (w == 1 and h == 1):
            out.append(r)
            continue
        k_low = k // 2
        share = n * k_low / k
        if w >= h and w > 1:
            # counts per column of the rectangle, cut where the running sum passes the low side's share
            cols = prefix[r.i0 + 1 : r.i1 + 1, r.j1] - prefix[r.i0 + 1 : r.i1 + 1, r.j0]
            cols = cols - (prefix[r.i0, r.j1] - prefix[r.i0, r.j0])
            cut = r.i0 + int(np.clip(np.searchsorted(cols, share) + 1, 1, w - 1))
            low, high = TileRect(r.i0, cut, r.j0, r.j1), TileRect(cut, r.i1, r.j0, r.j1)
        else:
            rows = prefix[r.i1, r.j0 + 1 : r.j1 + 1] - prefix[r.i0, r.j0 + 1 : r.j1 + 1]
            rows = rows - (prefix[r.i1, r.j0] - prefix[r.i0, r.j0])
            cut = r.j0 + int(np.clip(np.searchsorted(rows, share) + 1, 1, h - 1))
            low, high = TileRect(r.i0, r.i1, r.j0, cut), TileRect(r.i0, r.i1, cut, r.j1)
        stack.extend([(high, k - k_low), (low, k_low)])
    return out
