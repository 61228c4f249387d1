"""``fgcloud sample`` as a library function: samplers over tiled files, with global count targets.

How each method meets its target across tiles (docs/sampling.md):

* ``random`` and ``ids`` give every point a key that depends only on its global index, the
  seed and (for IDS) its density; the global top-m threshold over all keys is found in two
  streaming passes; the result is exactly m points and does not depend on the tiling at all.
  IDS density is the neighbour count within r (tiles carry a halo of r), or an extra dimension
  written earlier by ``fgcloud filter --density-dim`` (then no neighbour search runs).
* ``voxel`` keeps one point per voxel of ``--voxel-size`` on a grid of the CRS's coordinates (multiples of the size);
  tiles carry a halo of one voxel diagonal, so the winner of a voxel straddling a tile border
  is the same as in the whole cloud: tile-independent.
* ``fps`` is inherently global; it runs per tile with the count shared out in proportion to each
  tile's core points (largest remainder). Its result depends on the tile size (documented).
"""

from __future__ import annotations

import functools
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from fgcloud.choices import Method, values
from fgcloud.errors import OptionError
from fgcloud.io import PointCloud
from fgcloud.runner.pipeline import PipelineOptions, Stage, StageContext, StageReport, run_stage
from fgcloud.spatial.sampling import (
    ALL,
    fps_indices,
    ids_keys,
    local_density,
    random_keys,
    top_m_threshold,
    voxel_winners,
)
from fgcloud.tiling.engine import convert_records, map_tiles, scatter
from fgcloud.tiling.tiled import DEFAULT_TILE_POINTS, HALO_SLACK, Progress, Tile

#: IDS auto radius: 12 expected neighbours on a flat surface (2 mean spacings), below the k cap
#: of 16 so that the count still tells dense from sparse.
IDS_RADIUS_NEIGHBOURS = 12.0


@dataclass(frozen=True)
class SampleConfig:
    """What to sample. Exactly one of count / ratio (ids, random, fps) or voxel_size (voxel)."""

    method: str = "ids"
    count: int | None = None
    ratio: float | None = None
    voxel_size: float | None = None
    radius: float | None = None  # IDS density radius in metres; None = auto
    k: int = 16
    seed: int = 0
    voxel_mode: str = "nearest"
    density_dim: str | None = None  # read IDS density from this extra dimension

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise OptionError(f"--method must be one of {', '.join(METHODS)} (got {self.method!r})")
        if self.method == "voxel":
            if self.voxel_size is None or not self.voxel_size > 0:
                raise OptionError("--method voxel needs --voxel-size > 0 (metres)")
            if self.count is not None or self.ratio is not None:
                raise OptionError("--method voxel takes --voxel-size, not --count/--ratio")
        else:
            if (self.count is None) == (self.ratio is None):
                raise OptionError(f"--method {self.method} needs exactly one of --count N or --ratio F")
            if self.count is not None and self.count < 0:
                raise OptionError(f"--count must be >= 0 (got {self.count})")
            if self.ratio is not None and not 0 <= self.ratio <= 1:
                raise OptionError(f"--ratio must be in [0, 1] (got {self.ratio})")
        if self.radius is not None and not self.radius > 0:
            raise OptionError(f"--radius must be positive (got {self.radius})")

    def target(self, n: int) -> int:
        return min(n, self.count) if self.count is not None else int(round(n * float(self.ratio or 0)))


@dataclass
class SampleReport(StageReport):
    points_in: int = 0
    kept: int = 0
    config: dict = field(default_factory=dict)
    radius: float | None = None
    density_source: str | None = None
    tiles: int = 0
    tile_independent: bool = True
    jobs: int = 1
    tile_points: int = DEFAULT_TILE_POINTS

    def stage_dict(self) -> dict:
        return {"points_in": self.points_in, "kept": self.kept, "config": self.config, "radius": self.radius,
                "density_source": self.density_source, "tiles": self.tiles, "tile_independent": self.tile_independent}

    def to_dict(self) -> dict:
        """The JSON report (``--report``): the figures, the jobs and tile size, then the run's."""
        return {**self.stage_dict(), "jobs": self.jobs, "tile_points": self.tile_points, **self.run_dict()}


def _density_tile(tile: Tile, radius: float, k: int) -> tuple[np.ndarray, np.ndarray]:
    core, halo = tile.load()
    xyz = np.stack([core["x"], core["y"], core["z"]], axis=1)
    hxyz = np.stack([halo["x"], halo["y"], halo["z"]], axis=1)
    return core["index"], local_density(xyz, hxyz, radius, k)


def _voxel_tile(tile: Tile, size: float, mode: str, origin: tuple[float, float, float]) -> np.ndarray:
    core, halo = tile.load()
    pts = np.concatenate([core, halo])
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1)
    win = voxel_winners(xyz, pts["index"], size, mode, origin)
    return pts["index"][win[win < len(core)]]


def _fps_tile(tile: Tile, counts: dict[int, int], workdir: str) -> np.ndarray:
    core, _ = tile.load()
    xyz = np.stack([core["x"], core["y"], core["z"]], axis=1)
    return core["index"][fps_indices(xyz, counts[tile.id], workdir=workdir)]


def share_out(total: int, sizes: list[int]) -> list[int]:
    """Split ``total`` in proportion to ``sizes`` (largest remainder; ties to the lower position)."""
    n = sum(sizes)
    if n == 0:
        return [0] * len(sizes)
    exact = np.array(sizes, dtype=np.float64) * total / n
    base = np.floor(exact).astype(int)
    rest = total - int(base.sum())
    order = np.lexsort((np.arange(len(sizes)), -(exact - base)))
    base[order[:rest]] += 1
    return base.tolist()


METHODS = values(Method)


class SampleStage(Stage):
    """A sampler as a pipeline stage (it removes points: a stage after it sees the sample)."""

    name = "sample"
    removes_points = True

    def __init__(self, cfg: SampleConfig, jobs: int = 1) -> None:
        self.cfg, self.jobs = cfg, jobs
        self.reads = frozenset({cfg.density_dim}) if cfg.density_dim else frozenset()
        self.rep = SampleReport(config=asdict(cfg), jobs=jobs)
        self._halo: float | None = None

    def setup(self, ctx: StageContext) -> None:
        cfg = self.cfg
        if cfg.density_dim:
            for c in ctx.tiled.clouds:
                if cfg.density_dim not in c.header.point_format.dimension_names:
                    raise OptionError(f"{c.name}: has no dimension {cfg.density_dim!r} (written by filter --density-dim)")
        if cfg.method == "ids" and not cfg.density_dim:
            self.rep.radius = cfg.radius or ids_radius(ctx.tiled.surface_density())
            self._halo = self.rep.radius
        elif cfg.method == "voxel":
            self._halo = float(cfg.voxel_size) * np.sqrt(2.0) + HALO_SLACK
        elif cfg.method == "fps":
            self._halo = 0.0

    def halo(self) -> float | None:
        return self._halo

    def max_halo(self, density: float) -> float | None:
        cfg = self.cfg
        if cfg.method == "ids" and not cfg.density_dim:
            return cfg.radius or ids_radius(density)
        if cfg.method == "voxel":
            return float(cfg.voxel_size) * np.sqrt(2.0) + HALO_SLACK
        return None

    def run(self, ctx: StageContext) -> None:
        t = time.perf_counter()
        cfg, tiled, cols = self.cfg, ctx.tiled, ctx.columns
        n = tiled.n_points
        self.rep.points_in = n
        self.keys = self.keep = None
        self.threshold = ALL
        if cfg.method in ("ids", "random"):
            self.keys = cols.add("sample_keys", np.float64)
            density = self._ids_density(ctx) if cfg.method == "ids" else None
            for s in range(0, n, 1 << 20):
                idx = np.arange(s, min(n, s + (1 << 20)))
                self.keys[idx] = ids_keys(idx, density[idx], cfg.seed) if density is not None else random_keys(idx, cfg.seed)
                cols.release()
            self.threshold = top_m_threshold(self.keys, cfg.target(n))
        else:
            self.keep = cols.add("sample_keep", np.bool_, False)
            if cfg.method == "voxel":
                job = functools.partial(_voxel_tile, size=float(cfg.voxel_size), mode=cfg.voxel_mode,
                                        origin=tuple(float(v) for v in tiled.origin))  # the CRS's grid
            else:
                counts = share_out(cfg.target(n), [t.n_core for t in tiled.tiles])
                job = functools.partial(_fps_tile, counts={t.id: c for t, c in zip(tiled.tiles, counts, strict=True)},
                                        workdir=str(tiled.workdir))  # a long FPS call: in a child, killable
                self.rep.tile_independent = len(tiled.tiles) <= 1
            for kept in map_tiles(job, tiled.tiles, self.jobs):
                scatter(kept, (self.keep, np.ones(len(kept), dtype=np.bool_)))
                cols.release()
        self.rep.tiles = len(tiled.tiles)
        self._ties = self.threshold.ties
        ctx.time("sample", t)

    def _ids_density(self, ctx: StageContext) -> np.ndarray:
        """N^r per point: from an extra dimension, or from the tiles' neighbour query."""
        cfg, tiled = self.cfg, ctx.tiled
        density = ctx.columns.add("sample_density", np.int32)
        if cfg.density_dim:
            self.rep.density_source = f"extra dimension {cfg.density_dim}"
            for k, store in enumerate(tiled.stores):
                for start, records in store.chunks(1 << 20):
                    s = int(tiled.offsets[k]) + start
                    density[s : s + len(records)] = np.asarray(records[cfg.density_dim])
            return density
        radius = self.rep.radius
        self.rep.density_source = f"neighbour count within r = {radius:.3f} m (k <= {cfg.k})"
        for idx, count in map_tiles(functools.partial(_density_tile, radius=radius, k=cfg.k), tiled.tiles, self.jobs):
            scatter(idx, (density, count))
            ctx.columns.release()
        return density

    def apply(self, start: int, records, header):
        if self.keys is not None:
            mask, self._ties = self.threshold.select(np.asarray(self.keys[start : start + len(records)]), self._ties)
        else:
            mask = np.asarray(self.keep[start : start + len(records)])
        self.rep.kept += int(mask.sum())
        return convert_records(records, header)[np.flatnonzero(mask)]

    def report(self) -> dict:
        return {"stage": self.name, **self.rep.stage_dict()}


def run_sample(clouds: list[PointCloud], output: str, cfg: SampleConfig, *, jobs: int = 1,
               tile_points: int = DEFAULT_TILE_POINTS, force: bool = False, tmp_dir: str | None = None,
               progress: Progress | None = None, report_path: str | None = None, merge: bool = False) -> SampleReport:
    """Sample ``clouds`` (one cloud) into ``output``; see the module docstring for guarantees."""
    stage = SampleStage(cfg, jobs)
    stage.rep.tile_points = tile_points
    run_stage(stage, clouds, output, PipelineOptions(tile_points=tile_points, force=force, tmp_dir=tmp_dir,
                                                     report=report_path, merge=merge), progress)
    return stage.rep


def ids_radius(density_per_m2: float) -> float:
    return float(np.sqrt(IDS_RADIUS_NEIGHBOURS / (np.pi * density_per_m2))) if density_per_m2 > 0 else 1.0
