"""Out-of-core tiling: inputs decoded once, cut into tiles with halos, spilled to disk.

``TiledCloud.build`` makes two streaming passes with memory bounded by the chunk size:

1. decode every input once (LAZ/PLY records go to an uncompressed record cache, LAS is read in
   place), convert coordinates to metres and count points in a 2D grid histogram;
2. plan tiles of at most ``tile_points`` points on the histogram, then read the records again and
   append each point to its tile's *core* file and to the *halo* file of every other tile whose
   rectangle lies within ``halo`` metres (in xy, so every point within a 3D distance ``halo``).

Tiles are described by :class:`Tile`, a small picklable record with file paths: a tile job is a
plain function of a ``Tile``, so joblib workers (or another engine) can run it. Within a tile,
core and halo points keep their global input order, so results never depend on the chunk size.
Points carry their global index (inputs concatenated in the order given), which maps results
back to the original order.

The parts it is made of: ``block`` (what a tile job sees of a point), ``spill`` (a tile's points on disk,
``Tile``), ``records`` (an input's raw records by range, and the stamp that refuses a file rewritten
between passes), ``plan`` (the tile rectangles). Their names are importable from here too.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from fgcloud.errors import OptionError
from fgcloud.io.reader import PointCloud
from fgcloud.tiling.block import BLOCK_DTYPE, _attributes, _f3, _metres, metric_factors, to_block  # noqa: F401
from fgcloud.tiling.plan import Grid, TileRect, split_tiles
from fgcloud.tiling.records import STAMP_BYTES, RecordStore, _stamp  # noqa: F401
from fgcloud.tiling.spill import LOAD_CHUNK, SPILL_DTYPE, SpillCodec, Tile, _append_grouped  # noqa: F401

DEFAULT_TILE_POINTS = 500_000
DEFAULT_CHUNK_POINTS = 500_000

#: Work-folder bytes a run may need per point after pass 1 (spill with a generous halo, result columns,
#: an output): the record cache of a compressed input is made only if it fits beside them.
LATER_BYTES_PER_POINT = 2 * SPILL_DTYPE.itemsize + 32

#: Widening of the halo test (metres) that absorbs rounding of points onto cell borders.
HALO_SLACK = 1e-6
#: Spill bound: halo copies may number at most this many times the points (plus HALO_FREE_POINTS).
#: Tiles far smaller than their halo copy every point many times (10 m halos around tiles of
#: 2,000 points on a 650 pt/m2 scan: 5 GB of spill for 0.5 M points); such options are refused.
MAX_HALO_RATIO = 4
HALO_FREE_POINTS = 2_000_000
#: (point, candidate tile) pairs the spill tests at a time: about 100 bytes a pair in its temporaries, and a
#: halo wider than the histogram's cells gives a point several candidates (a 28 m halo around tiles of 20,000
#: points: 7 a point), so a chunk's pairs at once made the spill's peak grow with the halo and the tile count
#: (120 MB instead of 16 for a chunk of 411,000 points); slicing keeps each halo file's points in order
HALO_PAIRS = 1 << 17
#: at most this many tiles (each is two files and a job)
MAX_TILES = 1_000_000

Progress = Callable[[str, int], None]


def _gb(size: float) -> str:
    """A size in the unit that shows it (GB, MB, KB, bytes): a shortfall never reads as 0.00 GB."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("KB", 1e3)):
        if size >= scale:
            return f"{size / scale:.1f} {unit}"
    return f"{int(size)} bytes"


class TiledCloud:
    """One or more adjacent inputs, treated as one cloud, cut into tiles on disk.

    Attributes
    ----------
    clouds : the inputs, in order; global index ``i`` of input ``k`` is ``offsets[k] + i``.
    stores : their raw records (for writing outputs in the original order).
    tiles : list[Tile]
    grid : the histogram grid (metres, relative to ``origin``).
    origin : (3,) float64, metres; subtracted from all block coordinates.
    halo : the halo width in metres.
    """

    def __init__(self, clouds: Sequence[PointCloud], workdir: Path, metric: bool = True) -> None:
        self.clouds = list(clouds)
        self.workdir = Path(workdir)
        self.offsets = np.concatenate([[0], np.cumsum([c.point_count for c in self.clouds])]).astype(np.int64)
        self.factors = [metric_factors(c, metric) for c in self.clouds]  # metric False: no stage measures
        self.stores: list[RecordStore] = []
        self.tiles: list[Tile] = []
        self.halo = 0.0
        self.tile_points = DEFAULT_TILE_POINTS
        mins = np.min([np.asarray(c.header.mins) * _f3(f) for c, f in zip(self.clouds, self.factors, strict=True)], axis=0)
        maxs = np.max([np.asarray(c.header.maxs) * _f3(f) for c, f in zip(self.clouds, self.factors, strict=True)], axis=0)
        self.origin = np.floor(mins)
        #: the clouds' box in block coordinates (metres from ``origin``): (lo, hi), each (x, y, z); from the headers,
        #: then x and y from the decoded points themselves (a header can lie: what the deck rule takes for the edge)
        self.extent = (mins - self.origin, maxs - self.origin)
        self.grid = Grid.covering(mins - self.origin, maxs - self.origin)
        self.histogram = np.zeros((self.grid.nx, self.grid.ny), dtype=np.int64)
        self.intensity_histogram = np.zeros(1 << 16, dtype=np.int64)
        self.multi_return_points = 0  # points of pulses with several returns (what a model saw in training)
        #: points of neighbouring files (a catalog), in this cloud's block coordinates: halo context only,
        #: never a core point, never written; their indices are n_points, n_points + 1, ...
        self.context: list[np.ndarray] = []
        self.context_margin = 0.0

    @property
    def n_points(self) -> int:
        return int(self.offsets[-1])

    @classmethod
    def build(
        cls,
        clouds: Sequence[PointCloud],
        workdir: Path,
        *,
        tile_points: int = DEFAULT_TILE_POINTS,
        halo: float = 0.0,
        chunk_points: int = DEFAULT_CHUNK_POINTS,
        progress: Progress | None = None,
    ) -> TiledCloud:
        """Decode, plan and spill ``clouds`` into tiles of at most ``tile_points`` core points."""
        tiled = cls(clouds, workdir)
        tiled.decode(chunk_points, progress)
        tiled.spill(tile_points, halo, chunk_points, progress)
        return tiled

    def decode(self, chunk_points: int = DEFAULT_CHUNK_POINTS, progress: Progress | None = None) -> None:
        """Pass 1: read every input once, fill the histogram and the record caches."""
        self._decode(chunk_points, progress)

    def spill(self, tile_points: int = DEFAULT_TILE_POINTS, halo: float = 0.0,
              chunk_points: int = DEFAULT_CHUNK_POINTS, progress: Progress | None = None) -> None:
        """Pass 2: plan tiles on the histogram and write every point to its core and halo files."""
        if tile_points < 1:
            raise OptionError(f"--tile-points must be at least 1 (got {tile_points})")
        if halo < 0 or not np.isfinite(halo):
            raise OptionError(f"halo width must be a finite number >= 0 (got {halo})")
        self.halo = float(halo)
        self.tile_points = int(tile_points)
        rects = split_tiles(self.histogram, tile_points)
        self._check_spill(rects, tile_points)
        self._spill(rects, chunk_points, progress)

    def halo_estimate(self, rects: list[TileRect]) -> int:
        """Halo copies the tiles would get (an upper bound at cell granularity), from the histogram."""
        if self.halo <= 0 or not rects:
            return 0
        grid = self.grid
        reach = int(np.floor((self.halo + HALO_SLACK) / grid.cell)) + 1
        prefix = np.zeros((grid.nx + 1, grid.ny + 1), dtype=np.int64)
        prefix[1:, 1:] = self.histogram.cumsum(0).cumsum(1)
        r = np.array([(t.i0, t.i1, t.j0, t.j1) for t in rects], dtype=np.int64)

        def box(i0, i1, j0, j1):
            return prefix[i1, j1] - prefix[i0, j1] - prefix[i1, j0] + prefix[i0, j0]

        outer = box(np.maximum(r[:, 0] - reach, 0), np.minimum(r[:, 1] + reach, grid.nx),
                    np.maximum(r[:, 2] - reach, 0), np.minimum(r[:, 3] + reach, grid.ny))
        return int((outer - box(r[:, 0], r[:, 1], r[:, 2], r[:, 3])).sum())

    def _check_spill(self, rects: list[TileRect], tile_points: int) -> None:
        """Refuse a tiling whose spill would dwarf the input, or not fit the work folder's disk."""
        import shutil

        n = self.n_points
        if len(rects) > MAX_TILES:
            raise OptionError(f"--tile-points {tile_points:,} cuts {n:,} points into {len(rects):,} tiles; "
                              f"at most {MAX_TILES:,} are allowed: use a larger --tile-points")
        halo = self.halo_estimate(rects)
        allowed = MAX_HALO_RATIO * n + HALO_FREE_POINTS
        if halo > allowed:
            suggest = tile_points
            for _ in range(40):
                suggest *= 2
                if self.halo_estimate(split_tiles(self.histogram, suggest)) <= allowed:
                    break
            raise OptionError(
                f"--tile-points {tile_points:,} with a halo of {self.halo:g} m would copy {halo:,} halo points, "
                f"{halo / max(n, 1):.0f} times the {n:,} points (the limit is {MAX_HALO_RATIO} times): "
                f"use --tile-points {suggest:,} or more, or a smaller halo")
        need = (n + halo) * SPILL_DTYPE.itemsize
        free = shutil.disk_usage(self.workdir).free
        if need > free:
            raise OptionError(f"{self.workdir}: tiling needs {_gb(need)} of spill here and {_gb(free)} "
                              "are free: give --tmp-dir a folder on a larger disk")

    def surface_density(self) -> float:
        """Points per m² over the occupied part of the cloud, from the histogram (``histogram_density``).
        Deterministic: depends on the inputs only, never on the tiling."""
        return histogram_density(self.histogram, self.grid.cell)

    # -- pass 1 -------------------------------------------------------------------------------
    def _decode(self, chunk_points: int, progress: Progress | None) -> None:
        import shutil

        def needs_cache(c: PointCloud) -> bool:  # compressed, on disk, with points
            return not c.direct_records and not c.in_memory and c.point_count > 0

        cache_bytes = sum(c.point_count * c.header.point_format.size for c in self.clouds if needs_cache(c))
        free = shutil.disk_usage(self.workdir).free
        later = self.n_points * LATER_BYTES_PER_POINT
        cached = cache_bytes + later <= free
        if not cached:
            for c in filter(needs_cache, self.clouds):
                c.warnings.append(  # what happens first: a warning line longer than the terminal loses its end
                    f"{c.name}: decoding the file again in each pass, slower: {self.workdir} has {_gb(free)} free, "
                    f"short of the record cache ({_gb(c.point_count * c.header.point_format.size)}) plus "
                    f"~{_gb(later)} of spill and results; --tmp-dir on a larger disk avoids it")
        lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
        for k, cloud in enumerate(self.clouds):
            cache = self.workdir / f"records_{k:03d}.bin" if cached and needs_cache(cloud) else None
            store = RecordStore(cloud, cache)  # its stamp of the input: later passes check the file is the same
            out = open(cache, "wb") if cache is not None else None
            try:
                if cloud.direct_records:
                    source = (rec for _, rec in store.chunks(chunk_points))
                else:
                    source = cloud.chunks(chunk_points)
                for rec in source:
                    if out is not None:
                        try:
                            out.write(rec.array.tobytes())
                        except OSError as exc:
                            raise OSError(exc.errno, exc.strerror, str(cache)) from None
                    f = self.factors[k]
                    px, py = np.asarray(rec.x) * f[0] - self.origin[0], np.asarray(rec.y) * f[0] - self.origin[1]
                    if len(px):
                        lo = np.minimum(lo, [px.min(), py.min()])
                        hi = np.maximum(hi, [px.max(), py.max()])
                    ix, iy = self.grid.cells(px, py)
                    self.histogram += np.bincount(
                        ix * self.grid.ny + iy, minlength=self.grid.nx * self.grid.ny
                    ).reshape(self.grid.nx, self.grid.ny)
                    self.multi_return_points += int(np.count_nonzero(np.asarray(rec.number_of_returns) > 1))
                    if "intensity" in rec.point_format.dimension_names:
                        self.intensity_histogram += np.bincount(np.asarray(rec["intensity"]), minlength=1 << 16)
                    else:
                        self.intensity_histogram[0] += len(rec)
                    if progress:
                        progress("read", len(rec))
                if not cloud.in_memory and not cloud.direct_records:
                    store._check_unchanged()  # a file rewritten during this pass would be in the cache and the plan
            finally:
                if out is not None:
                    out.close()
            self.stores.append(store)
        if np.isfinite(lo).all():
            self.extent = (np.r_[lo, self.extent[0][2]], np.r_[hi, self.extent[1][2]])
        self._replan_if_bounds_lie(lo, hi)

    def _replan_if_bounds_lie(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Headers can lie about the bounds: then the histogram is made again on the points' own box.

        Tiles are cut on the histogram, whose grid comes from the header; a box far larger than the
        points puts them all in one cell (one tile holding the whole file), a box far smaller clamps
        them into the edge cells.
        """
        if not np.isfinite(lo).all():
            return
        grid = self.grid
        box_lo, box_hi = np.array([grid.x0, grid.y0]), np.array([grid.x0 + grid.nx * grid.cell,
                                                                  grid.y0 + grid.ny * grid.cell])
        span = np.maximum(hi - lo, 1.0)
        outside = (lo < box_lo - grid.cell).any() or (hi > box_hi + grid.cell).any()
        oversized = ((box_hi - box_lo) > 4 * span + 4 * grid.cell).any()
        if not (outside or oversized):
            return
        for cloud in self.clouds:
            cloud.warnings.append(f"{cloud.name}: the header's bounds do not match the points (x {lo[0]:.1f}..{hi[0]:.1f}, "
                                  f"y {lo[1]:.1f}..{hi[1]:.1f} m from the cloud origin); tiles are planned on the points")
        self.grid = Grid.covering(np.floor(lo), np.ceil(hi))
        self.histogram = np.zeros((self.grid.nx, self.grid.ny), dtype=np.int64)
        for k, store in enumerate(self.stores):
            f = self.factors[k]
            for _, rec in store.chunks(DEFAULT_CHUNK_POINTS):
                ix, iy = self.grid.cells(np.asarray(rec.x) * f[0] - self.origin[0],
                                         np.asarray(rec.y) * f[0] - self.origin[1])
                self.histogram += np.bincount(ix * self.grid.ny + iy,
                                              minlength=self.grid.nx * self.grid.ny).reshape(self.grid.nx, self.grid.ny)

    # -- pass 2 -------------------------------------------------------------------------------
    def _spill(self, rects: list[TileRect], chunk_points: int, progress: Progress | None) -> None:
        grid = self.grid
        n_tiles = len(rects)
        cell_tile = np.full((grid.nx, grid.ny), -1, dtype=np.int64)
        bounds = np.array([r.bounds(grid) for r in rects], dtype=np.float64).reshape(-1, 4)
        for t, r in enumerate(rects):
            cell_tile[r.i0 : r.i1, r.j0 : r.j1] = t
        ptr, cand, f = self._halo_candidates(rects)
        nby = -(-grid.ny // f)
        core_n = np.zeros(n_tiles, dtype=np.int64)
        halo_n = np.zeros(n_tiles, dtype=np.int64)
        paths = [(self.workdir / f"tile_{t:06d}.core", self.workdir / f"tile_{t:06d}.halo") for t in range(n_tiles)]
        for p_core, p_halo in paths:
            p_core.touch()
            p_halo.touch()
        codec = self.codec()
        for k, store in enumerate(self.stores):
            for start, rec in store.chunks(chunk_points):
                raw = codec.encode(rec, int(self.offsets[k]) + start)
                px, py = codec.xy(raw, k)
                ix, iy = grid.cells(px, py)
                tile_of = cell_tile[ix, iy]
                _append_grouped(raw, tile_of, [p for p, _ in paths], core_n)
                if self.halo > 0 and len(cand):
                    cell = (ix // f) * nby + iy // f  # the point's block of f x f cells
                    for a, b in _pair_slices(ptr[cell + 1] - ptr[cell]):
                        self._spill_halo(raw[a:b], px[a:b], py[a:b], cell[a:b], tile_of[a:b], ptr, cand, bounds,
                                         [p for _, p in paths], halo_n)
                if progress:
                    progress("tile", len(rec))
        context_n = np.zeros(n_tiles, dtype=np.int64)
        context_paths = [self.workdir / f"tile_{t:06d}.context" for t in range(n_tiles)]
        if self.halo > 0 and self.context and n_tiles:
            self._spill_context(bounds, context_paths, context_n)
        self.tiles = [
            Tile(t, tuple(bounds[t]), str(paths[t][0]), str(paths[t][1]), int(core_n[t]), int(halo_n[t]), codec,
                 str(context_paths[t]) if context_n[t] else "", int(context_n[t]))
            for t in range(n_tiles)
        ]

    def _spill_halo(self, raw: np.ndarray, px: np.ndarray, py: np.ndarray, cell: np.ndarray, tile_of: np.ndarray,
                    ptr: np.ndarray, cand: np.ndarray, bounds: np.ndarray, paths: list[Path],
                    halo_n: np.ndarray) -> None:
        """Append the points (one slice of a chunk, in order) to the halo file of every candidate tile of their
        block (``cell``: the block's index in ``_halo_candidates``) whose rectangle they lie within ``halo`` of."""
        counts = ptr[cell + 1] - ptr[cell]
        point = np.repeat(np.arange(len(raw)), counts)
        first = np.repeat(ptr[cell] - np.cumsum(counts) + counts, counts)
        t = cand[np.arange(len(point)) + first]
        h = self.halo + HALO_SLACK
        x, y = px[point], py[point]
        b = bounds[t]
        inside = (
            (t != tile_of[point])
            & (x >= b[:, 0] - h) & (x < b[:, 1] + h)
            & (y >= b[:, 2] - h) & (y < b[:, 3] + h)
        )
        _append_grouped(raw[point[inside]], t[inside], paths, halo_n)

    def codec(self) -> SpillCodec:
        """How this cloud's spill files decode (see ``SpillCodec``)."""
        return SpillCodec(
            starts=tuple(int(o) for o in self.offsets[:-1]),
            scales=tuple(tuple(float(v) for v in c.header.scales) for c in self.clouds),
            offsets=tuple(tuple(float(v) for v in c.header.offsets) for c in self.clouds),
            factors=tuple((float(f[0]), float(f[1])) for f in self.factors),
            origin=tuple(float(v) for v in self.origin),
        )

    def _spill_context(self, bounds: np.ndarray, context_paths: list[Path], context_n: np.ndarray) -> None:
        """Neighbouring files' points into the context file of every tile they are within ``halo`` of.

        Edge tiles are open-ended on the grid's outer sides (for clamped points of this file); for
        context the test uses the grid's real box there, so a neighbour's point far outside is not
        taken for a border point."""
        g = self.grid
        box = np.array([g.x0, g.x0 + g.nx * g.cell, g.y0, g.y0 + g.ny * g.cell])
        finite = np.where(np.isfinite(bounds), bounds, box[None, :])
        h = self.halo + HALO_SLACK
        for block in self.context:
            x, y = block["x"], block["y"]
            for t in range(len(finite)):
                b = finite[t]
                inside = (x >= b[0] - h) & (x < b[1] + h) & (y >= b[2] - h) & (y < b[3] + h)
                if inside.any():
                    _append_grouped(block[inside], np.full(int(inside.sum()), t), context_paths, context_n)

    def _halo_candidates(self, rects: list[TileRect]) -> tuple[np.ndarray, np.ndarray, int]:
        """CSR map: block of f x f cells -> tiles whose halo-widened rectangle touches the block; and f.

        Blocks about a quarter of the halo wide, not cells: a tile's ring of cells within a 28 m halo on a grid
        of 0.25 m cells is 10^5 cells, and 26 tiles made a map of 78 MB; per block it is a few hundred entries.
        A block gives a point a few more candidate tiles than its cell did; the spill's exact test on the
        coordinates decides, so the halos are the same points in the same order."""
        grid = self.grid
        # a point at exactly `halo` past the last core cell lies in the cell after the ring's last
        # full cell, hence floor(...) + 1 cells
        reach = int(np.floor((self.halo + HALO_SLACK) / grid.cell)) + 1 if self.halo > 0 else 0
        f = max(1, reach // 4)
        nbx, nby = -(-grid.nx // f), -(-grid.ny // f)
        pairs_cell, pairs_tile = [], []
        for t, r in enumerate(rects):
            i0, i1 = max(r.i0 - reach, 0) // f, -(-min(r.i1 + reach, grid.nx) // f)
            j0, j1 = max(r.j0 - reach, 0) // f, -(-min(r.j1 + reach, grid.ny) // f)
            ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
            # blocks wholly inside the core hold none of its halo
            inner = (ii * f >= r.i0) & ((ii + 1) * f <= r.i1) & (jj * f >= r.j0) & ((jj + 1) * f <= r.j1)
            ring = ~inner
            pairs_cell.append((ii[ring] * nby + jj[ring]).ravel())
            pairs_tile.append(np.full(int(ring.sum()), t, dtype=np.int64))
        if not pairs_cell:
            return np.zeros(nbx * nby + 1, dtype=np.int64), np.empty(0, dtype=np.int64), f
        cells = np.concatenate(pairs_cell)
        tiles = np.concatenate(pairs_tile)
        order = np.argsort(cells, kind="stable")
        ptr = np.zeros(nbx * nby + 1, dtype=np.int64)
        np.cumsum(np.bincount(cells, minlength=nbx * nby), out=ptr[1:])
        return ptr, tiles[order], f

    def close(self) -> None:
        """Remove the working folder with every spill, cache and result-column file in it."""
        import shutil

        self.cleanup()
        shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> TiledCloud:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def cleanup(self) -> None:
        """Remove the spill and cache files."""
        for tile in self.tiles:
            tile.remove()
        for store in self.stores:
            if store.cache_path is not None:
                store.cache_path.unlink(missing_ok=True)


def histogram_density(hist: np.ndarray, cell: float) -> float:
    """Points per m² over occupied cells of a 2D count histogram of ``cell`` metres: the one density
    estimate every stage uses (auto radii, DTM cells, the model's domain check).

    Cells are merged (2x2, 4x4, ...) until the median occupied block (point-weighted: the block holding
    the median point) has at least 16 points, so sparse clouds are not overestimated by cells smaller
    than their spacing.
    """
    if hist.sum() == 0:
        return 0.0
    f = 1
    while True:
        nx, ny = -(-hist.shape[0] // f), -(-hist.shape[1] // f)
        padded = np.zeros((nx * f, ny * f), dtype=np.int64)
        padded[: hist.shape[0], : hist.shape[1]] = hist
        blocks = padded.reshape(nx, f, ny, f).sum(axis=(1, 3)).ravel()
        occupied = np.sort(blocks[blocks > 0])
        median = occupied[np.searchsorted(np.cumsum(occupied), occupied.sum() / 2)]
        if median >= 16 or (nx == 1 and ny == 1):
            return float(median) / (f * cell) ** 2
        f *= 2


def _pair_slices(counts: np.ndarray) -> Iterator[tuple[int, int]]:
    """Consecutive slices [a, b) of a chunk's points holding at most HALO_PAIRS (point, candidate tile) pairs
    each (at least one point). ``counts`` : (n,) candidate tiles per point."""
    ends = np.cumsum(counts)
    a = 0
    while a < len(counts):
        done = int(ends[a - 1]) if a else 0
        b = max(int(np.searchsorted(ends, done + HALO_PAIRS, side="right")), a + 1)
        yield a, b
        a = b


def workdir_for(base: str | os.PathLike[str] | None) -> Path:
    """A fresh temporary folder for spill files (under ``base`` or the system temp folder)."""
    import tempfile

    return Path(tempfile.mkdtemp(prefix="fgcloud-", dir=base))
