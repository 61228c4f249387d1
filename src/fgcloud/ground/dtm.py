"""A ground model (DTM) from points: SMRF (Pingel et al. 2013) on one raster per cloud.

1. **Minimum surface**: the lowest *supported* point of each cell of a grid aligned to the cloud origin
   (cell ``cell`` metres): of the cell's ``LOWEST`` lowest points, the lowest that has the next one within
   ``SUPPORT`` metres above it, else the lowest. A layer of low noise (1% of the points 20 m under the
   ground, as multipath returns) puts noise in a third of a dense survey's cells; with a plain minimum some
   3 x 3 medians below were noise too, one surviving noise cell was enough for the opening to take the
   terrain round it for objects, and the DTM sank 23 m: every point looked elevated (issue #28's robustness
   matrix). Ground comes in groups of points; a noise point rarely has a second within 1 m. Only on a dense
   raster (``DENSE_CELLS`` of the occupied cells hold ``LOWEST`` points; session 13): on a sparse one a lone
   ground point under a pair of canopy returns was skipped (the sparse IGN forest tile's ground IoU 0.20 ->
   0.13), and the plain minimum with the outlier drop below keeps low noise out there (tested under
   ``low1`` on four sparse and two dense files).
   Isolated low points (a cell more than ``low_noise`` metres below the median of
   its 3 x 3 neighbourhood, e.g. multipath returns) are dropped first: one of them would pull the
   whole opening down.
2. **Empty cells** are filled from their neighbours (iterated 3 x 3 means, then the nearest
   filled cell): sparse surveys (1 pt/m2 at 1 m cells) leave most cells empty.
3. **Progressive opening** with square windows of radius 1 .. ``window / cell`` cells: a cell whose
   surface drops by more than ``slope * radius * cell`` metres when the window grows is an object
   (building, tree), not ground.
4. **Roofs wider than the window** (``ground/plateaus.py``): regions of the minimum surface that are smooth
   inside and step down nearly all round their outline are objects too; the opening cannot see them.
5. **The DTM** is the minimum surface without the object cells, filled again as in 2.
6. **Points**: a point is ground when it lies within ``threshold + scalar * local slope`` metres of
   the DTM (bilinear at the point); its height above ground is ``z - DTM``.

The raster covers the whole cloud, so a point's height and class do not depend on the tiling at
all: tile jobs only sample the one raster. Its size is bounded (``MAX_CELLS``): a larger extent
gets coarser cells (reported in ``Dtm.cell``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numba import njit, prange

from fgcloud.errors import OptionError
from fgcloud.ground.plateaus import elevated_plateaus
from fgcloud.signals import native

#: the raster's cells at most (40 MB per float32 raster; SMRF holds about six float64 ones): a cloud of
#: more than 10 km2 at 1 m gets coarser cells (reported)
MAX_CELLS = 10_000_000
#: metres: a cell's lowest point is terrain when the next lowest lies within this above it (module docstring)
SUPPORT = 1.0
#: the lowest points kept per cell for the supported minimum
LOWEST = 3
#: share of the occupied cells that must hold ``LOWEST`` points for the support rule to apply (a dense raster)
DENSE_CELLS = 0.8
#: ``--cell`` at least this many mean point spacings (a quarter: 16 cells per point)
MIN_CELL_SPACINGS = 0.25
#: how the DTM is made from the minimum surface
GROUND_METHODS = ("smrf", "csf")


@dataclass(frozen=True)
class GroundConfig:
    """SMRF parameters (PDAL's ``filters.smrf`` names and defaults where they exist).

    cell : raster cell in metres; None = from the cloud's density (1 m, coarser for sparse clouds).
    slope : terrain slope (rise over run) below which a surface change is not an object.
    window : the largest object radius in metres (buildings up to about twice this across).
    threshold : elevation threshold in metres for a point to be ground.
    scalar : extra threshold in metres per unit of local DTM slope.
    low_noise : a cell this many metres below its 3 x 3 median is a low outlier, not terrain.
    plateaus : drop elevated plateaus bounded by step edges (roofs wider than the window) from the ground.
    method : "smrf" (the default) or "csf" (the cloth simulation filter of Zhang et al. 2016, through the
        ``cloth-simulation-filter`` package, on the same minimum surface: ``csf_surface``).
    """

    cell: float | None = None
    slope: float = 0.15
    window: float = 18.0
    threshold: float = 0.5
    scalar: float = 1.25
    low_noise: float = 2.0
    plateaus: bool = True
    method: str = "smrf"

    def __post_init__(self) -> None:
        if self.method not in GROUND_METHODS:
            raise OptionError(f"--method must be one of {', '.join(GROUND_METHODS)} (got {self.method!r})")
        if self.cell is not None and not (self.cell > 0 and math.isfinite(self.cell)):
            raise OptionError(f"--cell must be a positive number of metres (got {self.cell})")
        for name in ("slope", "window", "threshold", "scalar", "low_noise"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise OptionError(f"--{name.replace('_', '-')} must be a number >= 0 (got {value})")

    def cell_for(self, density: float) -> float:
        """The raster cell for a cloud of ``density`` points per m2: 1 m, or about 1.5 point spacings.

        A ``cell`` finer than ``MIN_CELL_SPACINGS`` point spacings is refused: such a raster is
        nearly all empty cells (at most one in 16 holds a point), which the fill invents, and its
        size and the opening's steps (``window / cell``) grow with the inverse square and inverse
        of the cell (``--cell 1e-5`` on 14k points ran for minutes at 0.75 GB).
        """
        if self.cell is not None:
            if density > 0 and self.cell < MIN_CELL_SPACINGS / math.sqrt(density):
                spacing = 1 / math.sqrt(density)
                raise OptionError(
                    f"--cell {self.cell:g}: finer than {MIN_CELL_SPACINGS:g} of the cloud's mean point spacing "
                    f"({spacing:.3g} m at {density:.3g} points/m2), a DTM of empty cells: give --cell "
                    f"{_ceil_sig(MIN_CELL_SPACINGS * spacing)} or more, or leave it out (1 m, coarser for sparse "
                    "clouds)")
            return float(self.cell)
        if density <= 0:
            return 1.0
        return float(max(1.0, math.ceil(2 * 1.5 / math.sqrt(density)) / 2))  # in steps of 0.5 m

    def to_dict(self) -> dict:
        return asdict(self)


def _ceil_sig(value: float) -> str:
    """``value`` rounded up to two significant digits, as text (a bound a user can type)."""
    step = 10 ** (math.floor(math.log10(value)) - 1)
    return f"{math.ceil(value / step - 1e-9) * step:.3g}"


@dataclass
class Dtm:
    """A ground raster: ``z[i, j]`` at the centre of cell (i, j) of the grid at ``x0, y0``.

    Coordinates are the same metres as the tile blocks (relative to the cloud origin).
    """

    x0: float
    y0: float
    cell: float
    z: np.ndarray  # (nx, ny) float32, every cell filled
    slope: np.ndarray  # (nx, ny) float32, |gradient| (rise over run)
    objects: int = 0  # cells found to be objects
    plateaus: int = 0  # of which in roofs wider than the window (``ground/plateaus.py``)

    @property
    def shape(self) -> tuple[int, int]:
        return self.z.shape

    @native
    def at(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ground z, local slope) bilinear at the points. Shapes (n,) float64."""
        return _bilinear(self.z, self.slope, np.asarray(x, np.float64), np.asarray(y, np.float64),
                         self.x0, self.y0, self.cell)

    def height(self, x, y, z) -> np.ndarray:
        """Height above ground of each point, metres. (n,) float32."""
        ground, _ = self.at(x, y)
        return (np.asarray(z, np.float64) - ground).astype(np.float32)

    def is_ground(self, x, y, z, cfg: GroundConfig) -> np.ndarray:
        """The SMRF classification of each point. (n,) bool."""
        ground, slope = self.at(x, y)
        return np.abs(np.asarray(z, np.float64) - ground) <= cfg.threshold + cfg.scalar * slope


class RasterGrid:
    """The cell layout of a cloud's DTM: aligned to (x0, y0), ``cell`` metres, nx x ny cells."""

    def __init__(self, mins: np.ndarray, maxs: np.ndarray, cell: float) -> None:
        extent = np.maximum(np.asarray(maxs[:2], float) - np.asarray(mins[:2], float), 0.0)
        while float(np.prod(np.floor(extent / cell) + 1)) > MAX_CELLS:
            cell *= 1.25
        self.x0, self.y0 = float(mins[0]), float(mins[1])
        self.cell = float(cell)
        self.nx = int(np.floor(extent[0] / self.cell)) + 1
        self.ny = int(np.floor(extent[1] / self.cell)) + 1

    def empty(self, lowest: int = 1) -> np.ndarray:
        """inf everywhere: (nx, ny) for the plain minimum, (nx, ny, lowest) for the ``lowest`` lowest points."""
        shape = (self.nx, self.ny) if lowest == 1 else (self.nx, self.ny, lowest)
        return np.full(shape, np.inf, dtype=np.float32)

    @native
    def add(self, zmin: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> None:
        """Lower ``zmin`` (from ``empty``) with the points (x, y, z); points outside the grid go to its edge cells."""
        args = (np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(z, np.float64), self.x0, self.y0,
                self.cell)
        if zmin.ndim == 3:
            _lowest_kernel(zmin, *args)
        else:
            _zmin_kernel(zmin, *args)


@njit(cache=True)
def _lowest_kernel(low, x, y, z, x0, y0, cell):  # pragma: no cover - compiled
    """Insert each point's z into its cell's ascending list of the k lowest."""
    nx, ny, k = low.shape
    for p in range(len(x)):
        i = min(max(int(math.floor((x[p] - x0) / cell)), 0), nx - 1)
        j = min(max(int(math.floor((y[p] - y0) / cell)), 0), ny - 1)
        v = z[p]
        if v >= low[i, j, k - 1]:
            continue
        m = k - 1
        while m > 0 and low[i, j, m - 1] > v:
            low[i, j, m] = low[i, j, m - 1]
            m -= 1
        low[i, j, m] = v


@njit(cache=True)
def _zmin_kernel(zmin, x, y, z, x0, y0, cell):  # pragma: no cover - compiled
    nx, ny = zmin.shape
    for p in range(len(x)):
        i = min(max(int(math.floor((x[p] - x0) / cell)), 0), nx - 1)
        j = min(max(int(math.floor((y[p] - y0) / cell)), 0), ny - 1)
        if z[p] < zmin[i, j]:
            zmin[i, j] = z[p]


@njit(parallel=True, cache=True)
def _bilinear(zg, sg, x, y, x0, y0, cell):  # pragma: no cover - compiled
    """Bilinear interpolation between cell centres (clamped at the raster's edges)."""
    nx, ny = zg.shape
    n = len(x)
    out_z = np.empty(n)
    out_s = np.empty(n)
    for p in prange(n):
        fx = min(max((x[p] - x0) / cell - 0.5, 0.0), nx - 1.0)
        fy = min(max((y[p] - y0) / cell - 0.5, 0.0), ny - 1.0)
        i = min(int(fx), nx - 2) if nx > 1 else 0
        j = min(int(fy), ny - 2) if ny > 1 else 0
        tx = fx - i if nx > 1 else 0.0
        ty = fy - j if ny > 1 else 0.0
        i1 = i + 1 if nx > 1 else i
        j1 = j + 1 if ny > 1 else j
        out_z[p] = ((1 - tx) * (1 - ty) * zg[i, j] + tx * (1 - ty) * zg[i1, j] + (1 - tx) * ty * zg[i, j1]
                    + tx * ty * zg[i1, j1])
        out_s[p] = ((1 - tx) * (1 - ty) * sg[i, j] + tx * (1 - ty) * sg[i1, j] + (1 - tx) * ty * sg[i, j1]
                    + tx * ty * sg[i1, j1])
    return out_z, out_s


def fill_empty(surface: np.ndarray, smooth: int = 12) -> np.ndarray:
    """Fill NaN cells smoothly: a coarse-to-fine harmonic fill.

    The raster is halved (2 x 2 means of filled cells) until it has no holes; each finer level takes
    the coarser one's values in its holes, then ``smooth`` Gauss-Seidel passes of 4-neighbour means
    over its holes (filled cells stay fixed). A plane under a building comes back as that plane (a
    nearest-cell fill gave steps of 1.5 m under 30 m on a 10% slope), in O(cells) time.
    """
    out = surface.astype(np.float64, copy=True)
    holes = ~np.isfinite(out)
    if not holes.any():
        return out.astype(np.float32)
    if holes.all():
        return np.zeros_like(out, dtype=np.float32)
    nx, ny = out.shape
    if nx > 1 or ny > 1:
        px, py = nx + nx % 2, ny + ny % 2
        padded = np.full((px, py), np.nan)
        padded[:nx, :ny] = out
        blocks = padded.reshape(px // 2, 2, py // 2, 2)
        valid = np.isfinite(blocks)
        count = valid.sum(axis=(1, 3))
        total = np.where(valid, blocks, 0.0).sum(axis=(1, 3))
        coarse = np.where(count > 0, total / np.maximum(count, 1), np.nan)
        up = np.repeat(np.repeat(fill_empty(coarse, smooth).astype(np.float64), 2, axis=0), 2, axis=1)[:nx, :ny]
        out[holes] = up[holes]
    ii, jj = np.nonzero(holes)
    _relax(out, ii.astype(np.int64), jj.astype(np.int64), smooth)
    return out.astype(np.float32)


@njit(cache=True)
def _relax(z, ii, jj, passes):  # pragma: no cover - compiled
    """Gauss-Seidel passes of 4-neighbour means over the hole cells (ii, jj), edges clamped."""
    nx, ny = z.shape
    for _ in range(passes):
        for h in range(len(ii)):
            i, j = ii[h], jj[h]
            z[i, j] = (z[max(i - 1, 0), j] + z[min(i + 1, nx - 1), j] + z[i, max(j - 1, 0)]
                       + z[i, min(j + 1, ny - 1)]) / 4.0


def drop_low_outliers(zmin: np.ndarray, depth: float) -> np.ndarray:
    """Cells more than ``depth`` below the median of their filled 3 x 3 neighbours become empty."""

    if depth <= 0:
        return zmin
    filled = np.isfinite(zmin)
    med = _median3(zmin)
    low = filled & np.isfinite(med) & (zmin < med - depth)
    out = zmin.copy()
    out[low] = np.nan
    return out


def supported_minimum(lowest: np.ndarray, support: float = SUPPORT) -> np.ndarray:
    """(nx, ny) surface of an (nx, ny, k) stack of each cell's k lowest points (ascending, inf = none): the lowest
    point with the next within ``support`` metres above it, else the lowest (module docstring).

    Only where the raster is dense (``DENSE_CELLS`` of its occupied cells hold k points): on a sparse one (a few
    points a cell, as ``cell_for`` makes it) a lone ground point under two canopy returns is the cell's terrain,
    and the plain minimum with ``drop_low_outliers`` is kept (the sparse IGN forest tile's ground at a median
    4.8 m under the DTM, 76% of its ground points demoted, otherwise)."""
    out = lowest[..., 0].copy()
    occupied = np.isfinite(out)
    if not occupied.any() or np.isfinite(lowest[..., -1]).sum() < DENSE_CELLS * occupied.sum():
        return out
    found = np.zeros(out.shape, dtype=bool)
    for i in range(lowest.shape[-1] - 1):
        with np.errstate(invalid="ignore"):  # inf - inf in cells with fewer points
            gap = lowest[..., i + 1] - lowest[..., i]
        ok = ~found & np.isfinite(lowest[..., i + 1]) & (gap <= support)
        out[ok] = lowest[..., i][ok]
        found |= ok
    return out


def _median3(zmin: np.ndarray, rows: int = 256) -> np.ndarray:
    """NaN-aware 3 x 3 median, vectorised over blocks of ``rows`` rows (generic_filter is slow on large
    rasters; a whole-raster stack of the 9 shifted copies is 9 rasters of memory)."""
    import warnings

    padded = np.pad(zmin.astype(np.float32), 1, mode="edge")
    nx, ny = zmin.shape
    out = np.empty((nx, ny), dtype=np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN neighbourhoods
        for i0 in range(0, nx, rows):
            i1 = min(i0 + rows, nx)
            stack = np.stack([padded[i0 + di : i1 + di, dj : dj + ny] for di in range(3) for dj in range(3)])
            out[i0:i1] = np.nanmedian(stack, axis=0)
    return out


def smrf(zmin: np.ndarray, cell: float, cfg: GroundConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The DTM of a minimum surface (NaN = empty cell), its object mask and, of those, the cells of roofs
    wider than the window (see the module docstring). Shapes (nx, ny): float32, bool, bool."""
    from scipy import ndimage

    surface = zmin.astype(np.float64)
    surface[~np.isfinite(surface)] = np.nan
    surface = drop_low_outliers(surface, cfg.low_noise)
    filled = fill_empty(surface).astype(np.float64)
    objects = np.zeros(filled.shape, dtype=bool)
    last = filled
    erosion = filled
    # beyond the raster's size the eroded surface is its minimum everywhere and the opening changes no
    # more: the same objects, without a step per cell of a window wider than the cloud
    radius_max = max(1, min(int(round(cfg.window / cell)), max(filled.shape)))
    for radius in range(1, radius_max + 1):
        erosion = ndimage.minimum_filter(erosion, size=3, mode="nearest")  # the eroded surface grows by 1 cell
        opening = ndimage.maximum_filter(erosion, size=2 * radius + 1, mode="nearest")
        objects |= (last - opening) > cfg.slope * radius * cell
        last = opening
    plateaus = (elevated_plateaus(np.where(objects, np.nan, surface), cell, radius_max) if cfg.plateaus
                else np.zeros_like(objects))
    if not (np.isfinite(surface) & ~objects & ~plateaus).any():
        plateaus[:] = False  # no terrain would be left to fill from: the file is one roof or one plateau
    objects |= plateaus
    ground = np.where(objects | ~np.isfinite(surface), np.nan, surface)
    return fill_empty(ground), objects, plateaus


def csf_surface(zmin: np.ndarray, cell: float, cfg: GroundConfig, workdir=None) -> tuple[np.ndarray, np.ndarray]:
    """The DTM of a minimum surface (NaN = empty cell) by the cloth simulation filter, and its object mask.

    The cloth falls on the cells' lowest points (one point per occupied cell, at the cell's centre, after the
    same low-outlier removal as SMRF), with a resolution of one cell: the filter's cost and memory follow the
    raster, not the cloud. Cells whose lowest point lies within ``threshold`` of the cloth are ground; the
    others are objects, and the DTM is filled under them from the ground cells as SMRF's is.
    """
    from fgcloud.ground.csf import csf_ground

    surface = drop_low_outliers(zmin.astype(np.float64), cfg.low_noise)
    occupied = np.isfinite(surface)
    objects = np.zeros(surface.shape, dtype=bool)
    if occupied.sum() < 3:  # nothing to drape: every occupied cell is ground
        return fill_empty(surface), objects
    i, j = np.nonzero(occupied)
    ground = csf_ground(np.c_[(i + 0.5) * cell, (j + 0.5) * cell, surface[i, j]], cell, cfg.threshold, workdir)
    objects[i[~ground], j[~ground]] = True
    return fill_empty(np.where(objects | ~occupied, np.nan, surface)), objects


def build_dtm(zmin: np.ndarray, grid: RasterGrid, cfg: GroundConfig, workdir=None) -> Dtm:
    """The DTM of a cloud from its minimum surface (``RasterGrid.add`` over every point; inf = empty), or from
    each cell's lowest points (``RasterGrid.empty(LOWEST)``: the supported minimum)."""
    if zmin.ndim == 3:
        zmin = supported_minimum(zmin)
    surface = np.where(np.isfinite(zmin), zmin, np.nan)
    if cfg.method == "csf":
        z, objects = csf_surface(surface, grid.cell, cfg, workdir)
        plateaus = np.zeros_like(objects)
    else:
        z, objects, plateaus = smrf(surface, grid.cell, cfg)
    gx, gy = np.gradient(z.astype(np.float64), grid.cell) if min(z.shape) > 1 else (np.zeros_like(z),) * 2
    slope = np.hypot(gx, gy).astype(np.float32)
    return Dtm(grid.x0, grid.y0, grid.cell, z.astype(np.float32), slope, int(objects.sum()), int(plateaus.sum()))


def dtm_of_points(x: np.ndarray, y: np.ndarray, z: np.ndarray, cfg: GroundConfig,
                  density: float | None = None) -> Dtm:
    """The DTM of points held in memory (a training file, a test): one raster over their extent."""
    mins = np.array([x.min(), y.min()]) if len(x) else np.zeros(2)
    maxs = np.array([x.max(), y.max()]) if len(x) else np.zeros(2)
    if density is None:
        area = max(float(np.prod(maxs - mins)), 1.0)
        density = len(x) / area
    grid = RasterGrid(mins, maxs, cfg.cell_for(density))
    zmin = grid.empty(LOWEST)
    grid.add(zmin, x, y, z)
    return build_dtm(zmin, grid, cfg)


def occupied_density(x: np.ndarray, y: np.ndarray) -> float:
    """Points per m2 of points held in memory, exactly as the tiler estimates it: the same grid
    (``Grid.covering``) and rule (``histogram_density``)."""
    from fgcloud.tiling.plan import Grid
    from fgcloud.tiling.tiled import histogram_density

    if len(x) == 0:
        return 0.0
    lo = np.array([x.min(), y.min()])
    grid = Grid.covering(lo, np.array([x.max(), y.max()]))
    ix, iy = grid.cells(x, y)
    hist = np.bincount(ix * grid.ny + iy, minlength=grid.nx * grid.ny).reshape(grid.nx, grid.ny)
    return histogram_density(hist, grid.cell)
