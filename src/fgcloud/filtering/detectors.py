"""Noise detectors for the noise real ALS has, beside the paper's Algorithm 1 (``outlier.py``).

Every detector is a ``filter --method`` and they compose (``--method elm,dtm``: a point is noise when
any of them says so). Two kinds, by what they need to be exact whatever the tiling:

* **raster detectors** (``elm``, the low half of ``dtm``) read one raster per cloud, built in one
  streaming pass over every record (as ``fgcloud ground`` builds its DTM): a point's verdict depends
  on the raster and the point only, never on a tile;
* **tile detectors** (``ivf``, the high half of ``dtm``) look at a point's neighbours: they run in the
  tile jobs on core + halo, with a halo wide enough that every core point sees what it would see in
  the whole cloud (the reason for each halo is given where it is computed).

What each finds (docs/filter.md has the measurements):

``elm``  extended local minimum, read after PDAL ``filters.elm``: on a grid of ``elm_cell`` metres, a
         point more than ``elm_threshold`` below the lowest *good* point of every one of its cell's 8
         neighbours is low noise (7). A cell's lowest good point is found by the same test, repeated
         until nothing changes (PDAL walks a cell's points upwards and stops at the first that passes),
         over the ``ELM_KEEP`` lowest points of each cell (a fixed buffer per cell: flat memory); a cell
         whose buffer is all noise gives no reference. Finds isolated low points and low clusters
         smaller than a cell; flags real ground in the bottom cell of a valley steeper than
         threshold / cell.
``ivf``  isolated voxel filter, after lidR ``ivf(res, n)``: voxels of ``ivf_res`` metres; a point with at
         most ``ivf_n`` other points in its 3 x 3 x 3 voxel block is noise (7 below the block's other
         points, else 18; with ``dtm`` among the methods, 7 under the DTM, else 18, as for ``paper``). Finds isolated points anywhere; blind to clusters of more than n points.
``dtm``  against fgcloud's own DTM (SMRF, ``fgcloud.ground.dtm``) made robust to low clusters first:
         cells of the minimum surface lower than the whole ring of cells around them (rings of 1, 2, 4
         and 8 cells) by ``dtm_low`` are pits; pits are grouped into connected components and a
         component up to ``pit_area`` m2 is dropped from the surface before SMRF (a low cluster of tens
         of points pulls a plain DTM down with it, and then hides under it). Then a point more than
         ``max(dtm_low, cell / 2) + 1.25 * slope`` below the DTM is low noise (7); and a point of a small connected
         component (voxels of ``cluster_voxel`` metres, 26-connected; at most ``cluster_points``
         points and ``cluster_size`` metres across) whose lowest point is more than ``dtm_high``
         above the DTM is high noise (18): birds, clouds, multipath returns, with the gap under them
         that a tree crown, a pylon or a roof does not have.
``paper`` Algorithm 1 (``outlier.py``), unchanged.

Nothing here finds noise that lies on the surface among dense neighbours (most of the IGN class 65 and
St_Barth class 7 in ../shared/data): no geometric test can, without flagging the surface itself.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numba import njit

from fgcloud.errors import OptionError
from fgcloud.ground.dtm import Dtm, GroundConfig, RasterGrid, build_dtm

#: per-point flags, one bit per detector (a uint8 column)
PAPER, ELM, IVF, DTM_LOW, DTM_HIGH, BELOW = 1, 2, 4, 8, 16, 32
#: BELOW is the DTM's side (under the ground surface), not ivf's block mean: set when the DTM is built
DTM_SIDE = 64
METHODS = ("paper", "elm", "ivf", "dtm")
#: ``--method auto``: the combination with the best score under the rule in docs/filter.md ("How auto was
#: chosen", fixed before it was scored): ``dtm`` (score 0.515; elm,dtm 0.516 ties within 0.005 and loses on
#: fewer methods). ``python benchmarks/filter_methods.py`` re-scores every combination.
AUTO = ("dtm",)
LOW_NOISE, HIGH_NOISE = 7, 18
#: ring radii (cells) of the pit test: a low cluster up to 16 cells across lies inside the largest ring
PIT_RINGS = (1, 2, 4, 8, 16)
#: the most cells of ``dtm``'s raster (0.25 km2 at 1 m; a 1 km2 tile gets 2 m cells): bounded memory
DTM_MAX_CELLS = 250_000
#: the rings are run again while they find more pits: a deep cluster found by the wide ring of one pass
#: hides a shallower one next to it from that pass's narrower rings
PIT_PASSES = 3
#: lowest points kept per ELM cell (noise deeper than this many points in one 10 m cell hides the ground)
ELM_KEEP = 8
#: cells of a catalog's context for ``elm``. A cell's reference is its neighbours' lowest good points, and
#: "good" is judged against their own neighbours, round after round: the exact reach is the rounds of
#: ``elm_reference`` + 1 cells (+ one partly covered), 18 cells, 180 m, a ring of context larger than a
#: 1 km tile's points held in memory. 2 cells (the neighbour and its neighbours) left 6 of 411,318 points
#: different on the six IGN grid tiles with injected noise (per file against merged); 4 cells: none
#: (docs/filter.md, "Exactness across a catalog's files")
ELM_REACH = 4
#: cell and voxel indices are floor(v / size + EPS): a point exactly on a border (common: coordinates on a
#: 1 cm grid, borders on whole metres) falls on the same side whichever origin its block coordinates have
#: (a catalog's file alone and the merged files differ by one rounding)
EPS = 1e-7
#: voxel keys: 21 bits per axis, biased so that coordinates a little below the origin stay positive
_BIAS = 1 << 20


def parse_methods(text: str) -> tuple[str, ...]:
    """``"elm,dtm"`` -> ("elm", "dtm"); ``auto`` expands to ``AUTO``. Order and duplicates do not matter."""
    names = [t.strip().lower() for t in str(text).split(",") if t.strip()]
    out: list[str] = []
    for name in names:
        if name == "auto":
            out += AUTO
        elif name in METHODS:
            out.append(name)
        else:
            raise OptionError(f"--method {text!r}: unknown method {name!r}; use auto or a comma list of "
                              f"{', '.join(METHODS)}")
    if not out:
        raise OptionError(f"--method {text!r}: give at least one of auto, {', '.join(METHODS)}")
    return tuple(m for m in METHODS if m in out)


@dataclass(frozen=True)
class NoiseConfig:
    """Which detectors run, and their parameters (metres unless said; see the module docstring)."""

    methods: tuple[str, ...] = ("paper",)
    elm_cell: float = 10.0
    elm_threshold: float = 1.0
    ivf_res: float = 5.0
    ivf_n: int = 6
    dtm_low: float = 1.0
    dtm_high: float = 10.0
    pit_area: float = 400.0
    cluster_voxel: float = 2.0
    cluster_points: int = 500
    cluster_size: float = 20.0

    def __post_init__(self) -> None:
        for m in self.methods:
            if m not in METHODS:
                raise OptionError(f"--method: unknown method {m!r}; use {', '.join(METHODS)}")
        if not self.methods:
            raise OptionError("--method: give at least one method")
        for name in ("elm_cell", "elm_threshold", "ivf_res", "dtm_low", "dtm_high", "pit_area", "cluster_voxel",
                     "cluster_size"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise OptionError(f"--{name.replace('_', '-')} must be a positive number (got {v})")
        if self.ivf_n < 0 or self.cluster_points < 1:
            raise OptionError(f"--ivf-n must be >= 0 and the cluster size >= 1 (got {self.ivf_n}, "
                              f"{self.cluster_points})")

    @property
    def rasters(self) -> bool:
        return "elm" in self.methods or "dtm" in self.methods

    @property
    def tiles(self) -> bool:
        return "ivf" in self.methods or "dtm" in self.methods

    def halo(self) -> float:
        """The halo the tile detectors need (0 for none).

        ivf: a point's 3 x 3 x 3 block reaches up to two voxels from it (it may sit at its voxel's edge).
        dtm (high): a component that is noise is at most ``cluster_size`` across, so its voxels lie within
        ``cluster_size`` + one voxel of the core, wholly in core + halo and more than the edge band (two
        voxels) from the halo's outer edge; one that reaches the band is too wide to be noise in any tile."""
        h = 0.0
        if "ivf" in self.methods:
            h = max(h, 2 * self.ivf_res)
        if "dtm" in self.methods:
            h = max(h, self.cluster_size + 4 * self.cluster_voxel)
        return h

    def raster_reach(self, density: float) -> float:
        """How far a neighbouring file's points reach into this file's raster verdicts (a catalog's context):
        ``ELM_REACH`` cells for ``elm``; for ``dtm`` the widest pit ring plus SMRF's window (``fgcloud ground``'s
        context is the window alone). Neither is a proof: ELM's exact reach is 18 cells, and SMRF's empty-cell
        fill is global (docs/filter.md, "Exactness across a catalog's files")."""
        reach = ELM_REACH * self.elm_cell if "elm" in self.methods else 0.0
        if "dtm" in self.methods:
            g = GroundConfig()
            reach = max(reach, g.window + PIT_RINGS[-1] * g.cell_for(density))
        return reach

    def to_dict(self) -> dict:
        d = asdict(self)
        d["methods"] = list(self.methods)
        return d


# -- rasters (one per cloud) -------------------------------------------------------------------
class NoiseRasters:
    """The per-cloud rasters of ``elm`` and ``dtm``, filled by ``add`` over every point, then ``finish``.

    x0, y0 : the raster origin (metres, the cloud's block coordinates); ``extent`` its far corner.
    """

    def __init__(self, x0: float, y0: float, x1: float, y1: float, density: float, cfg: NoiseConfig,
                 origin: np.ndarray | None = None) -> None:
        self.cfg = cfg
        self.ground_cfg = GroundConfig()
        lo, hi = np.array([x0, y0]), np.array([x1, y1])
        origin = np.zeros(2) if origin is None else np.asarray(origin[:2], np.float64)
        self.dtm_grid = aligned_grid(lo, hi, dtm_cell(lo, hi, density), origin)
        self.elm_grid = aligned_grid(lo, hi, cfg.elm_cell, origin)
        self.dtm_zmin = self.dtm_grid.empty()
        self.elm_low = np.full((self.elm_grid.nx, self.elm_grid.ny, ELM_KEEP), np.inf)  # ascending per cell
        self.dtm: Dtm | None = None
        self.elm_ref: np.ndarray | None = None
        self.pits = 0

    def add(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> None:
        x, y, z = (np.asarray(a, np.float64) for a in (x, y, z))
        if "dtm" in self.cfg.methods:
            i, j = cells(self.dtm_grid, x, y)
            np.minimum.at(self.dtm_zmin, (i, j), z.astype(np.float32))
        if "elm" in self.cfg.methods:
            i, j = cells(self.elm_grid, x, y)
            _keep_lowest(self.elm_low, i, j, z)

    def finish(self) -> None:
        if "dtm" in self.cfg.methods:
            self.dtm_zmin = crop_to_points(self.dtm_zmin, self.dtm_grid)
            zmin = np.where(np.isfinite(self.dtm_zmin), self.dtm_zmin, np.nan)
            pits = pit_cells(zmin, self.cfg.dtm_low, self.cfg.pit_area / self.dtm_grid.cell ** 2)
            self.pits = int(pits.sum())
            clean = np.where(pits, np.float32(np.inf), self.dtm_zmin)
            del zmin, pits
            self.dtm_zmin = None  # the rasters of one cloud: freed as soon as the DTM is made
            self.dtm = build_dtm(clean, self.dtm_grid, self.ground_cfg)
        if "elm" in self.cfg.methods:
            self.elm_ref = elm_reference(self.elm_low, self.cfg.elm_threshold)
            self.elm_low = None

    def flags(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """ELM | DTM_LOW per point. (n,) uint8."""
        out = np.zeros(len(x), np.uint8)
        z = np.asarray(z, np.float64)
        if self.elm_ref is not None:
            i, j = cells(self.elm_grid, x, y)
            out[z < self.elm_ref[i, j] - self.cfg.elm_threshold] |= ELM
        if self.dtm is not None:
            ground, slope = self.dtm.at(x, y)
            out[z < ground - (low_depth(self.cfg.dtm_low, self.dtm_grid.cell) + self.ground_cfg.scalar * slope)] |= DTM_LOW
        return out


def low_depth(dtm_low: float, cell: float) -> float:
    """How far under the DTM a point is low noise, before the slope term: ``dtm_low``, and at least half a cell.
    A bilinear DTM on coarse cells (a sparse survey's 3 m) misses the terrain between its nodes by up to about
    half a cell in rough ground: on the 0.33 pt/m2 IGN tile real ground points lay 1-1.5 m under it and were
    flagged (injected-noise precision 0.925 -> 0.951, recall 1.000 -> 0.998; 1 m cells unchanged)."""
    return max(dtm_low, cell / 2)


def dtm_cell(lo: np.ndarray, hi: np.ndarray, density: float) -> float:
    """The cell of ``dtm``'s raster: ``fgcloud ground``'s (1 m, coarser when sparse), doubled until the raster
    has at most ``DTM_MAX_CELLS`` cells. SMRF holds about 120 bytes a cell at its peak: at 1 m the raster of a
    10^7-point cloud cost more memory than the rest of the streaming filter, and grew with the area."""
    cell = GroundConfig().cell_for(density)
    extent = np.maximum(np.asarray(hi, float) - np.asarray(lo, float), 0.0)
    while float(np.prod(np.floor(extent / cell) + 2)) > DTM_MAX_CELLS:
        cell *= 2
    return cell


def aligned_grid(lo: np.ndarray, hi: np.ndarray, cell: float, origin: np.ndarray) -> RasterGrid:
    """A ``RasterGrid`` over [lo, hi] (block coordinates) whose cell borders sit on multiples of the cell in
    map coordinates (block + ``origin``), so that a catalog's file alone and the merged files share cells.
    ``shift`` (origin mod cell) and ``i0, j0`` (the first cell's index) are kept for ``cells``."""
    grid = RasterGrid(lo, hi, cell)  # the cell may grow on a huge extent (MAX_CELLS)
    c = grid.cell
    grid.shift = np.mod(origin, c)
    grid.i0 = int(np.floor((lo[0] + grid.shift[0]) / c + EPS))
    grid.j0 = int(np.floor((lo[1] + grid.shift[1]) / c + EPS))
    grid.x0 = grid.i0 * c - float(grid.shift[0])
    grid.y0 = grid.j0 * c - float(grid.shift[1])
    grid.nx = int(np.floor((hi[0] + grid.shift[0]) / c + EPS)) - grid.i0 + 1
    grid.ny = int(np.floor((hi[1] + grid.shift[1]) / c + EPS)) - grid.j0 + 1
    return grid


def crop_to_points(zmin: np.ndarray, grid: RasterGrid) -> np.ndarray:
    """``zmin`` (nx, ny; inf = empty) cut to the rows and columns from the first to the last holding a point, and
    ``grid`` (an ``aligned_grid``) moved to match, in place.

    Why: SMRF fills empty cells and opens the surface with edge-replicating filters, so empty rows beyond the
    points change the DTM near that edge. The raster's box comes from the header (plus, in a catalog, the
    context margin), so at a catalog's outer edge a file run with its neighbours and the merged files had
    rasters ending at different cells (a real 1 km tile cut into four: 20 points of 289,055 differed, 2 after)."""
    filled = np.isfinite(zmin)
    if not filled.any():
        return zmin
    rows, cols = np.flatnonzero(filled.any(axis=1)), np.flatnonzero(filled.any(axis=0))
    i0, i1, j0, j1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    grid.i0, grid.j0 = grid.i0 + i0, grid.j0 + j0
    grid.x0 = grid.i0 * grid.cell - float(grid.shift[0])  # as ``aligned_grid`` computes it: the same bits
    grid.y0 = grid.j0 * grid.cell - float(grid.shift[1])
    grid.nx, grid.ny = i1 - i0, j1 - j0
    return np.ascontiguousarray(zmin[i0:i1, j0:j1])


def cells(grid: RasterGrid, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cell (i, j) of each point of an ``aligned_grid``; points off the grid go to its edge cells."""
    i = np.floor((np.asarray(x, np.float64) + grid.shift[0]) / grid.cell + EPS).astype(np.int64) - grid.i0
    j = np.floor((np.asarray(y, np.float64) + grid.shift[1]) / grid.cell + EPS).astype(np.int64) - grid.j0
    return np.clip(i, 0, grid.nx - 1), np.clip(j, 0, grid.ny - 1)


@njit(cache=True)
def _keep_lowest(low, ci, cj, z):  # pragma: no cover - compiled
    """Insert each point's z into its cell's (ci, cj) ascending buffer of the K lowest."""
    k = low.shape[2]
    for p in range(len(z)):
        i, j = ci[p], cj[p]
        v = z[p]
        if v >= low[i, j, k - 1]:
            continue
        q = k - 1
        while q > 0 and low[i, j, q - 1] > v:
            low[i, j, q] = low[i, j, q - 1]
            q -= 1
        low[i, j, q] = v


def elm_reference(low: np.ndarray, threshold: float, rounds: int = 16) -> np.ndarray:
    """Per cell, the lowest good point of its 8 neighbours (inf where none), the ELM reference.

    low : (nx, ny, K) ascending lowest z per cell (inf = none). A cell's lowest good point is its lowest
    value not more than ``threshold`` below the neighbours' reference; repeated until no cell changes (at
    most ``rounds`` times)."""
    # start from a high guess (the middle of the buffer, or the highest value a sparse cell has): started
    # from the lowest points, two neighbouring cells with noise would vouch for each other forever
    finite = np.isfinite(low)
    top = np.where(finite, low, -np.inf).max(axis=2)
    good = np.where(finite[:, :, low.shape[2] // 2], low[:, :, low.shape[2] // 2], top)
    good[~finite[:, :, 0]] = np.inf
    full = finite[:, :, -1]
    for _ in range(rounds):
        ref = neighbour_minimum(good)
        # the first value of each cell's buffer that passes the test; inf when the whole buffer fails
        passes = low >= (ref - threshold)[:, :, None]
        first = np.argmax(passes, axis=2)
        new = np.take_along_axis(low, first[:, :, None], axis=2)[:, :, 0]
        new[~passes.any(axis=2)] = np.inf
        # a full buffer that is all noise may hide good points above it: no reference from that cell
        new[full & ~passes.any(axis=2)] = np.inf
        if np.array_equal(new, good):
            break
        good = new
    return neighbour_minimum(good)


def neighbour_minimum(zmin: np.ndarray) -> np.ndarray:
    """The lowest value of each cell's 8 neighbours (inf where none is filled). (nx, ny) float64."""
    a = np.pad(zmin.astype(np.float64), 1, constant_values=np.inf)
    nx, ny = zmin.shape
    out = np.full((nx, ny), np.inf)
    for di in (0, 1, 2):
        for dj in (0, 1, 2):
            if di == 1 and dj == 1:
                continue
            np.minimum(out, a[di : di + nx, dj : dj + ny], out=out)
    return out


def ring_minimum(a: np.ndarray, r: int) -> np.ndarray:
    """Minimum over the square ring of cells at Chebyshev distance exactly ``r``. a : (nx, ny), inf = empty."""
    from scipy.ndimage import minimum_filter1d

    size = 2 * r + 1
    rows = minimum_filter1d(a, size, axis=1, mode="constant", cval=np.inf)  # [i, j]: min of a[i, j-r..j+r]
    cols = minimum_filter1d(a, size, axis=0, mode="constant", cval=np.inf)
    out = np.full(a.shape, np.inf, dtype=a.dtype)
    out[r:] = np.minimum(out[r:], rows[:-r])  # row i - r
    out[:-r] = np.minimum(out[:-r], rows[r:])  # row i + r
    out[:, r:] = np.minimum(out[:, r:], cols[:, :-r])
    out[:, :-r] = np.minimum(out[:, :-r], cols[:, r:])
    return out


def pit_cells(zmin: np.ndarray, depth: float, max_cells: float) -> np.ndarray:
    """Cells of the minimum surface (NaN = empty) lying more than ``depth`` below the whole ring around
    them at some radius of ``PIT_RINGS``, grouped into 8-connected components; components of at most
    ``max_cells`` cells are pits (a larger one is a real depression: a quarry, a pond basin). (nx, ny) bool.

    A ring, not a window minimum: on a plane the ring's lowest cell is below its centre, and a valley or a
    ditch crosses the ring, so neither is a pit; a cluster narrower than the ring is one. The rings go from
    small to wide, each on the surface without the pits already found: one low point in a wide ring would
    otherwise hide a cluster inside it."""
    from scipy import ndimage

    a = np.where(np.isfinite(zmin), zmin, np.inf).astype(np.float32)  # float32: the raster's own precision
    low = np.zeros(a.shape, bool)
    for _ in range(PIT_PASSES):
        before = int(low.sum())
        for r in PIT_RINGS:  # small rings first; their pits leave the surface before the wider rings look
            if r >= max(a.shape):
                break
            ring = ring_minimum(np.where(low, np.inf, a), r)
            low |= np.isfinite(a) & np.isfinite(ring) & (a < ring - depth)
        if int(low.sum()) == before:
            break
    if not low.any():
        return low
    labels, n = ndimage.label(low, structure=np.ones((3, 3), bool))
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    keep = sizes <= max_cells
    keep[0] = False
    return keep[labels]


# -- tile detectors ----------------------------------------------------------------------------
def voxel_keys(x: np.ndarray, y: np.ndarray, z: np.ndarray, size: float, origin=None) -> np.ndarray:
    """int64 keys of the voxels of ``size`` metres holding the points (block coordinates; ``origin``: the
    cloud origin, so that voxel borders sit on multiples of ``size`` in map coordinates: a catalog's file
    alone and the merged files then share voxels, the keys differing by a constant)."""
    shift = np.zeros(3) if origin is None else np.mod(np.asarray(origin, np.float64), size)
    out = np.zeros(len(x), np.int64)
    tmp = np.empty(len(x), np.float64)
    for axis, (v, bits) in enumerate(((x, 42), (y, 21), (z, 0))):
        np.add(v, shift[axis], out=tmp)  # in place: a tile's keys cost 16 bytes a point, not 40
        tmp /= size
        tmp += EPS
        np.floor(tmp, out=tmp)
        out |= (tmp.astype(np.int64) + _BIAS) << bits
    return out


def part_keys(parts, size: float, origin=None) -> np.ndarray:
    """``voxel_keys`` of the points of every part ((x, y, z) per part: a tile's core, then its halo), in order."""
    return np.concatenate([voxel_keys(x, y, z, size, origin) for x, y, z in parts])


def _per_part(inv: np.ndarray, parts):
    """(slice of ``inv``, z) of each part."""
    a = 0
    for _, _, z in parts:
        yield inv[a : a + len(z)], np.asarray(z, np.float64)
        a += len(z)


def _offsets(forward: bool) -> np.ndarray:
    out = []
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for dk in (-1, 0, 1):
                out.append((di << 42) + (dj << 21) + dk)
    out = np.array(sorted(out), dtype=np.int64)
    return out[out > 0] if forward else out


def ivf_flags(parts, n_core: int, cfg: NoiseConfig, origin=None) -> np.ndarray:
    """IVF (| BELOW) for the ``n_core`` points of the first part (parts: (x, y, z) of the core, then the halo).
    (n_core,) uint8. A point is noise when its 3 x 3 x 3 voxel block holds at most ``ivf_n`` points besides
    itself."""
    u, inv, cnt = np.unique(part_keys(parts, cfg.ivf_res, origin), return_inverse=True, return_counts=True)
    zsum = np.zeros(len(u))
    for sub, z in _per_part(inv, parts):
        zsum += np.bincount(sub, weights=z, minlength=len(u))
    block = np.zeros(len(u), np.int64)
    bz = np.zeros(len(u))
    for off in _offsets(False):
        pos = np.minimum(np.searchsorted(u, u + off), len(u) - 1)
        hit = u[pos] == u + off
        block[hit] += cnt[pos[hit]]
        bz[hit] += zsum[pos[hit]]
    c = inv[:n_core]
    others = block[c] - 1
    out = np.zeros(n_core, np.uint8)
    noise = others <= cfg.ivf_n
    out[noise] = IVF
    zc = np.asarray(parts[0][2], np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_others = (bz[c] - zc) / others
    out[noise & (others > 0) & (zc < mean_others)] |= BELOW
    return out


@njit(cache=True)
def _find(parent, i):  # pragma: no cover - compiled
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True)
def _union_pairs(parent, a, b):  # pragma: no cover - compiled
    for t in range(len(a)):
        ra, rb = _find(parent, a[t]), _find(parent, b[t])
        if ra != rb:
            if ra < rb:
                parent[rb] = ra
            else:
                parent[ra] = rb


@njit(cache=True)
def _roots(parent):  # pragma: no cover - compiled
    out = np.empty(len(parent), np.int64)
    for i in range(len(parent)):
        out[i] = _find(parent, i)
    return out


def voxel_components(keys: np.ndarray) -> np.ndarray:
    """Component (the index of its root voxel) of each voxel of sorted unique ``keys``: 26-adjacent voxels
    are connected. (m,) int64."""
    parent = np.arange(len(keys), dtype=np.int64)
    for off in _offsets(True):
        pos = np.minimum(np.searchsorted(keys, keys + off), len(keys) - 1)
        hit = np.flatnonzero(keys[pos] == keys + off)
        _union_pairs(parent, hit.astype(np.int64), pos[hit].astype(np.int64))
    return _roots(parent)


def high_flags(parts, n_core: int, dtm: Dtm, bounds: tuple[float, float, float, float] | None,
               halo: float, cfg: NoiseConfig, origin=None) -> np.ndarray:
    """DTM_HIGH for the first ``n_core`` points (core then halo): small floating components (module docstring).

    Worked per voxel (``cluster_voxel`` metres), not per point: a component's size is its voxels' extent, its
    height the lowest point of its voxels, taken at the centre of the voxel that holds it (the lowest key on a
    tie), so a tile needs a few arrays of its points' size and the rest is per voxel.
    bounds : the tile's core rectangle (xmin, xmax, ymin, ymax; ``Tile.bounds``), or None for the whole cloud.
    A component with a voxel in the outer band of core + halo (two voxels wide) may go on outside and is
    never noise: one that is noise in the whole cloud is at most ``cluster_size`` across, so its voxels lie
    within ``cluster_size`` + one voxel of the core, and the band starts a voxel further out."""
    out = np.zeros(n_core, np.uint8)
    if n_core == 0:
        return out
    size = cfg.cluster_voxel
    u, inv, cnt = np.unique(part_keys(parts, size, origin), return_inverse=True, return_counts=True)
    zlow_v = np.full(len(u), np.inf)
    for sub, z in _per_part(inv, parts):
        np.minimum.at(zlow_v, sub, z)
    root = voxel_components(u)
    mask = (1 << 21) - 1
    vi = ((u >> 42) & mask) - _BIAS  # voxel indices (block coordinates shifted to map multiples)
    vj = ((u >> 21) & mask) - _BIAS
    m = len(u)
    count = np.bincount(root, weights=cnt, minlength=m)
    lo_i, hi_i = np.full(m, np.iinfo(np.int64).max), np.full(m, np.iinfo(np.int64).min)
    lo_j, hi_j = lo_i.copy(), hi_i.copy()
    np.minimum.at(lo_i, root, vi)
    np.maximum.at(hi_i, root, vi)
    np.minimum.at(lo_j, root, vj)
    np.maximum.at(hi_j, root, vj)
    small = (count <= cfg.cluster_points) & ((hi_i - lo_i + 1) * size <= cfg.cluster_size) \
        & ((hi_j - lo_j + 1) * size <= cfg.cluster_size) & (count > 0)
    shift = np.zeros(3) if origin is None else np.mod(np.asarray(origin, np.float64), size)
    if bounds is not None:
        band = 2 * size
        x0, x1, y0, y1 = bounds  # infinite on the cloud's outer sides: no band there
        left, right = vi * size - shift[0], (vi + 1) * size - shift[0]  # the voxel's x range
        bottom, top = vj * size - shift[1], (vj + 1) * size - shift[1]
        edge = (left < x0 - halo + band) | (right > x1 + halo - band) | (bottom < y0 - halo + band) \
            | (top > y1 + halo - band)
        touches = np.zeros(m, bool)
        touches[root[edge]] = True
        small &= ~touches
    cand = np.flatnonzero(small)
    if len(cand) == 0:
        return out
    order = np.lexsort((u, zlow_v, root))  # by component, then lowest z, then key
    first = order[np.r_[0, np.flatnonzero(np.diff(root[order])) + 1]]
    lowest = np.full(m, -1, np.int64)
    lowest[root[first]] = first
    v = lowest[cand]
    cx, cy = (vi[v] + 0.5) * size - shift[0], (vj[v] + 0.5) * size - shift[1]
    ground, _ = dtm.at(cx, cy)
    high = np.zeros(m, bool)
    high[cand[zlow_v[v] - ground > cfg.dtm_high]] = True
    out[high[root[inv[:n_core]]]] = DTM_HIGH
    return out


def tile_flags(parts, dtm: Dtm | None, bounds, halo: float, cfg: NoiseConfig, origin=None) -> np.ndarray:
    """IVF | DTM_HIGH | BELOW for the core points of one tile (or of a whole cloud). (n_core,) uint8.

    parts : [(x, y, z) of the core, (x, y, z) of the halo, ...] (block coordinates; never concatenated: a
    tile's coordinates are 24 bytes a point). origin : the cloud origin (map coordinates of block (0, 0, 0)),
    for voxels aligned across files."""
    n_core = len(parts[0][0])
    out = np.zeros(n_core, np.uint8)
    if "ivf" in cfg.methods:
        out |= ivf_flags(parts, n_core, cfg, origin)
    if "dtm" in cfg.methods and dtm is not None:
        out |= high_flags(parts, n_core, dtm, bounds, halo, cfg, origin)
        if "ivf" in cfg.methods or "paper" in cfg.methods:
            # which side of the ground an isolated point is on: the DTM knows, a neighbourhood's mean does not (a
            # point 4 m up under a 20 m canopy is below its neighbours, and high noise all the same)
            x, y, z = parts[0]
            under = np.asarray(z, np.float64) < dtm.at(x, y)[0]
            out = (out & ~np.uint8(BELOW)) | np.where(under, np.uint8(BELOW), np.uint8(0)) | np.uint8(DTM_SIDE)
    return out


def noise_classes(flags: np.ndarray, paper_low: np.ndarray | None = None) -> np.ndarray:
    """ASPRS class (7 or 18) per flagged point, 0 where none: low detectors first, then high, then the side of
    the ground an ivf or paper point is on: the DTM's (``DTM_SIDE``: with ``dtm`` among the methods), else ivf's
    block mean and the paper's neighbours' mean (``paper_low``). (n,) uint8."""
    out = np.zeros(len(flags), np.uint8)
    paper = (flags & PAPER) != 0
    if paper_low is not None:
        side = (flags & DTM_SIDE) != 0
        low = np.where(side, (flags & BELOW) != 0, paper_low)
        out[paper] = np.where(low[paper], LOW_NOISE, HIGH_NOISE)
    ivf = (flags & IVF) != 0
    out[ivf] = np.where((flags[ivf] & BELOW) != 0, LOW_NOISE, HIGH_NOISE)
    out[(flags & DTM_HIGH) != 0] = HIGH_NOISE
    out[(flags & (ELM | DTM_LOW)) != 0] = LOW_NOISE
    return out


def is_noise(flags: np.ndarray) -> np.ndarray:
    return (flags & (PAPER | ELM | IVF | DTM_LOW | DTM_HIGH)) != 0


def detect_array(xyz: np.ndarray, cfg: NoiseConfig, density: float | None = None,
                 origin: np.ndarray | None = None) -> np.ndarray:
    """Whole-cloud reference of the raster and tile detectors (not ``paper``) on one array.

    xyz : (n, 3) float64 metres, shifted by the cloud origin as the tiler does (``floor`` of the minimum).
    origin : (3,) that origin in map coordinates (cells and voxels sit on its multiples); default zeros.
    Returns the flags, (n,) uint8. The raster origin is the tiler's histogram grid (``Grid.covering``)."""
    from fgcloud.ground.dtm import occupied_density
    from fgcloud.tiling.plan import Grid

    xyz = np.asarray(xyz, np.float64)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    n = len(x)
    out = np.zeros(n, np.uint8)
    if n == 0:
        return out
    if density is None:
        density = occupied_density(x, y)
    dtm = None
    if cfg.rasters:
        grid = Grid.covering(np.array([x.min(), y.min()]), np.array([x.max(), y.max()]))
        rasters = NoiseRasters(grid.x0, grid.y0, grid.x0 + grid.nx * grid.cell, grid.y0 + grid.ny * grid.cell,
                               density, cfg, origin)
        rasters.add(x, y, z)
        rasters.finish()
        out |= rasters.flags(x, y, z)
        dtm = rasters.dtm
    if cfg.tiles:
        out |= tile_flags([(x, y, z)], dtm, None, 0.0, cfg, origin)
    return out
