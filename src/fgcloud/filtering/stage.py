"""``fgcloud filter`` as a library function: the noise detectors over tiled files, exact and parallel.

Setup (``elm``, ``dtm``): one streaming pass over every record builds the per-cloud rasters
(``detectors.NoiseRasters``: cell minima, the robust DTM).
Pass 1 (per tile, in parallel): for ``paper``, neighbour counts and distances of each tile's core
points, searched among core + halo (halo = r, so border points see all their true neighbours); for
``ivf`` and ``dtm``, their per-point flags (the halo is the widest any method asks for). Then, for
``paper``, mu and sigma over the whole input, from the per-point results in global index order.
Pass 2 (streaming, in order): each point is kept or flagged (raster tests per chunk), and written.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgcloud.choices import Action
from fgcloud.errors import OptionError, OutputError
from fgcloud.filtering.detectors import (
    DTM_HIGH,
    DTM_LOW,
    ELM,
    IVF,
    PAPER,
    NoiseConfig,
    NoiseRasters,
    is_noise,
    noise_classes,
    tile_flags,
)
from fgcloud.filtering.outlier import (
    GAUSSIAN,
    ISOLATED,
    KEPT,
    FilterConfig,
    classify,
    fit_model,
    local_statistics,
)
from fgcloud.io import PointCloud
from fgcloud.io.laswriter import AddedDimension
from fgcloud.runner.pipeline import PipelineOptions, Stage, StageContext, StageReport, run_stage
from fgcloud.tiling.engine import convert_records, map_tiles, scatter
from fgcloud.tiling.tiled import DEFAULT_TILE_POINTS, Progress, Tile, to_block

#: ASPRS LAS 1.4 R15 noise classes
LOW_NOISE, HIGH_NOISE = 7, 18
#: Expected neighbours within an auto radius on a flat surface: pi r^2 rho = 50, i.e. r = 4 mean
#: spacings. Chosen on ../shared/data (docs/filter.md): at 20 the isolation test rejected 1.5-3%
#: of clean IGN points and 15% of the BCTS forest canopy; at 50 it is 0.2-1.2% and 2.7%, with
#: the same recall of injected gross outliers; beyond 70 recall drops.
AUTO_RADIUS_NEIGHBOURS = 50.0


@dataclass(frozen=True)
class FilterRun:
    """Everything ``run_filter`` needs beyond Algorithm 1's parameters."""

    action: Action = Action.classify
    noise_class: str = "auto"  # "7", "18" or "auto"
    rejected: str | None = None
    density_dim: str | None = None
    jobs: int = 1
    tile_points: int = DEFAULT_TILE_POINTS
    force: bool = False
    tmp_dir: str | None = None
    noise: NoiseConfig = field(default_factory=NoiseConfig)  # the methods (default: the paper's alone)

    def to_dict(self) -> dict:
        return {"action": self.action.value, "noise_class": self.noise_class, "rejected": self.rejected,
                "density_dim": self.density_dim, "jobs": self.jobs, "tile_points": self.tile_points,
                "force": self.force, "tmp_dir": self.tmp_dir, "methods": list(self.noise.methods)}

    def noise_code(self) -> int | None:
        if self.noise_class == "auto":
            return None
        try:
            code = int(self.noise_class)
        except ValueError:
            code = -1
        if code not in (LOW_NOISE, HIGH_NOISE):
            raise OptionError(f"--noise-class must be 7, 18 or auto (got {self.noise_class!r})")
        return code


@dataclass
class FilterReport(StageReport):
    points_in: int = 0
    kept: int = 0
    rejected_isolated: int = 0
    rejected_gaussian: int = 0
    rejected_points: int = 0  # flagged by any method (a point flagged by two counts once)
    rejected_by: dict = field(default_factory=dict)  # per method (a point may count under several)
    #: with --action remove: points kept that the input already classes noise (7 or 18), which no detector flagged
    input_noise_kept: int = 0
    methods: list = field(default_factory=list)
    noise: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)
    model: dict = field(default_factory=dict)
    radius_auto: bool = False
    density_per_m2: float = 0.0
    tiles: int = 0
    run: dict = field(default_factory=dict)
    added_dims: list = field(default_factory=list)

    @property
    def rejected(self) -> int:
        return self.rejected_points

    def summary(self) -> str:
        """One line for the terminal: the counts per method and the paper's model."""
        verb = "rejected" if self.run.get("action") == Action.remove.value else "noise"
        line = f"{self.points_in} points, {verb} {self.rejected}"
        by = [f"{n} {k}" for k, n in self.rejected_by.items() if k != "paper"]
        if "paper" in self.methods:
            sigma = self.config.get("sigma", 0.0)
            by = [f"{self.rejected_isolated} isolated", f"{self.rejected_gaussian} outside mu+-{sigma:g} sigma"] + by
        line += f" ({', '.join(by)})" if by else ""
        if "paper" in self.methods and self.config:
            line += (f"; r = {self.config['radius']:.3f} m, mu = {self.model.get('mu', float('nan')):.4f}, "
                     f"sigma = {self.model.get('sigma', float('nan')):.4f}")
        line += f"; methods {','.join(self.methods)}"
        if self.input_noise_kept:  # remove drops what the detectors flag, never a point for its input class alone
            line += (f"; {self.input_noise_kept} kept points were noise (class 7/18) in the input: "
                     "fgcloud translate --drop-classes 7,18 drops them")
        return line

    def stage_dict(self) -> dict:
        """The filter's own figures (a stage of ``fgcloud run``)."""
        return self._figures()

    def to_dict(self) -> dict:
        """The JSON report (``--report``): the figures with the jobs and tile size, then the run's."""
        return {**self._figures(jobs=self.run.get("jobs"), tile_points=self.run.get("tile_points")), **self.run_dict()}

    def _figures(self, **options) -> dict:
        return {"points_in": self.points_in, "kept": self.kept, "rejected": self.rejected,
                "rejected_isolated": self.rejected_isolated, "rejected_gaussian": self.rejected_gaussian,
                "rejected_by": self.rejected_by, "input_noise_kept": self.input_noise_kept, "methods": self.methods,
                "noise": self.noise,
                "action": self.run.get("action"), "config": self.config, "radius_auto": self.radius_auto,
                "density_per_m2": self.density_per_m2, "model": self.model, "tiles": self.tiles, **options,
                "run": self.run, "added_dims": self.added_dims}


def auto_radius(density: float) -> float:
    """The radius holding ``AUTO_RADIUS_NEIGHBOURS`` points on a flat surface of this density."""
    if density <= 0:
        return 1.0
    return float(np.sqrt(AUTO_RADIUS_NEIGHBOURS / (np.pi * density)))


def filter_tile(tile: Tile, cfg: FilterConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pass-1 job: (index, count, mean distance, sum of squares, dz) of the tile's core points."""
    core, halo = tile.load()
    st = local_statistics((core["x"], core["y"], core["z"]), (halo["x"], halo["y"], halo["z"]), cfg)
    return core["index"], st.count, st.mean_distance, st.sum_sq, st.dz


def detect_tile(tile: Tile, cfg: FilterConfig | None, noise: NoiseConfig, dtm, halo: float,
                origin: np.ndarray) -> tuple:
    """Pass-1 job with other methods: (index, count, mean, sum of squares, dz, flags) of the core points
    (the paper's four are None without ``paper``)."""
    core, halo_pts = tile.load()
    stats = (None,) * 4
    if cfg is not None:
        st = local_statistics((core["x"], core["y"], core["z"]), (halo_pts["x"], halo_pts["y"], halo_pts["z"]), cfg)
        stats = (st.count, st.mean_distance, st.sum_sq, st.dz)
    parts = [(block["x"], block["y"], block["z"]) for block in (core, halo_pts)]
    flags = tile_flags(parts, dtm, tile.bounds, halo, noise, origin)
    return (core["index"], *stats, flags)


class FilterStage(Stage):
    """The noise detectors as a pipeline stage: the per-cloud rasters in ``setup``, tile jobs for the
    neighbour statistics and flags (halo: the widest any method needs), the paper's global Gaussian
    model, and a per-chunk decision (remove, classify or withhold)."""

    name = "filter"

    def __init__(self, cfg: FilterConfig | None, run: FilterRun, *, radius_auto: bool = False,
                 base_cfg: dict | None = None) -> None:
        noise = run.noise
        self.paper = "paper" in noise.methods
        if self.paper and cfg is None and not radius_auto:
            raise OptionError("filter: a radius or --radius auto is needed")
        if run.density_dim and not self.paper:
            raise OptionError("--density-dim needs --method paper (N^r is the paper's neighbour count; the "
                              f"methods are {','.join(noise.methods)})")
        if run.rejected is not None and run.action is not Action.remove:
            raise OptionError("--rejected only applies to --action remove (other actions keep every point; the "
                              "default is classify)")
        self.cfg, self.run_opts, self.radius_auto, self.base_cfg = cfg, run, radius_auto, base_cfg or {}
        #: the paper's parameters for this cloud (``setup``): ``cfg``, or with ``--radius auto`` the radius of its density
        self.cfg_: FilterConfig | None = cfg
        self.noise = noise
        self.noise_code = run.noise_code()
        self.removes_points = run.action is Action.remove
        self.writes = frozenset({"classification"} if run.action is Action.classify else
                                {"withheld"} if run.action is Action.withhold else set()) | (
            frozenset({run.density_dim}) if run.density_dim else frozenset())
        self.rep = FilterReport(run=run.to_dict(), radius_auto=radius_auto, methods=list(noise.methods),
                                noise=noise.to_dict())
        self.rasters: NoiseRasters | None = None
        self.flags = None

    def added_dims(self) -> list[AddedDimension]:
        d = self.run_opts.density_dim
        return [AddedDimension(d, "u2", "N^r, fgcloud filter")] if d else []

    def side_targets(self, clouds) -> list[str]:
        rejected = self.run_opts.rejected
        if rejected is None:
            return []
        if len(clouds) > 1 and not Path(rejected).is_dir():
            raise OptionError(f"{rejected}: with several inputs, --rejected must be an existing folder")
        return [rejected] if len(clouds) == 1 else [str(Path(rejected) / Path(c.name).name) for c in clouds]

    def setup(self, ctx: StageContext) -> None:
        density = ctx.tiled.surface_density()
        self.cfg_ = FilterConfig(radius=auto_radius(density), **self.base_cfg) if self.radius_auto else self.cfg
        self.rep.density_per_m2 = density
        self.rep.config = self.cfg_.to_dict() if self.cfg_ is not None and self.paper else {}
        self.tiled = ctx.tiled
        if self.noise.rasters:
            t = time.perf_counter()
            self.rasters = cloud_rasters(ctx.tiled, self.noise, ctx.progress)
            ctx.time("noise_rasters", t)

    def halo(self) -> float | None:
        h = [self.cfg_.radius] if self.paper else []
        if self.noise.tiles:
            h.append(self.noise.halo())
        return max(h) if h else None

    def max_halo(self, density: float) -> float | None:
        h = [self.cfg.radius if self.cfg is not None else auto_radius(density)] if self.paper else []
        if self.noise.tiles:
            h.append(self.noise.halo())
        if self.noise.rasters:  # a catalog's context: what reaches a file's raster cells near its edge
            h.append(self.noise.raster_reach(density))
        return max(h) if h else None

    def run(self, ctx: StageContext) -> None:
        t = time.perf_counter()
        cols, cfg = ctx.columns, self.cfg_
        self.rep.tiles = len(ctx.tiled.tiles)
        self.rep.points_in = ctx.tiled.n_points
        self._codes: tuple[int, np.ndarray, np.ndarray] | None = None
        if self.paper:
            self.count = cols.add("filter_count", np.int32)
            self.mean = cols.add("filter_mean", np.float64, np.nan)
            sum_sq = cols.add("filter_sum_sq", np.float64)
            self.dz = cols.add("filter_dz", np.float32, np.nan)
        if self.noise.tiles:
            self.flags = cols.add("filter_flags", np.uint8)
            dtm = self.rasters.dtm if self.rasters is not None else None
            job = functools.partial(detect_tile, cfg=cfg if self.paper else None, noise=self.noise, dtm=dtm,
                                    halo=self.halo() or 0.0, origin=np.asarray(ctx.tiled.origin, np.float64))
            for idx, c, m, s2, d, f in map_tiles(job, ctx.tiled.tiles, self.run_opts.jobs):
                pairs = [(self.flags, f)]
                if self.paper:
                    pairs += [(self.count, c), (self.mean, m), (sum_sq, s2), (self.dz, d)]
                scatter(idx, *pairs)
                cols.release()
                if ctx.progress:
                    ctx.progress("filter", len(idx))
        elif self.paper:
            for idx, c, m, s2, d in map_tiles(functools.partial(filter_tile, cfg=cfg), ctx.tiled.tiles,
                                              self.run_opts.jobs):
                scatter(idx, (self.count, c), (self.mean, m), (sum_sq, s2), (self.dz, d))
                cols.release()  # the columns' pages stay on disk, not in this process
                if ctx.progress:
                    ctx.progress("filter", len(idx))
        if self.paper:
            self.model = fit_model(self.count, self.mean, sum_sq, cfg)
            self.rep.model = self.model.to_dict()
        ctx.time("filter", t)

    def _decide(self, start: int, records) -> tuple[np.ndarray, np.ndarray]:
        """(noise, flags) of the chunk. The main and the side output of a chunk share one decision (and
        one count in the report)."""
        n = len(records)
        if self._codes is None or self._codes[0] != start:
            flags = np.zeros(n, np.uint8)
            if self.paper:
                codes = classify(np.asarray(self.count[start : start + n]), np.asarray(self.mean[start : start + n]),
                                 self.model, self.cfg_)
                self.rep.rejected_isolated += int((codes == ISOLATED).sum())
                self.rep.rejected_gaussian += int((codes == GAUSSIAN).sum())
                flags[codes != KEPT] |= PAPER
            if self.flags is not None:
                flags |= np.asarray(self.flags[start : start + n])
            if self.rasters is not None:
                tiled = self.tiled
                k = int(np.searchsorted(tiled.offsets, start, side="right") - 1)
                block = to_block(records, tiled.factors[k], tiled.origin, start)
                flags |= self.rasters.flags(block["x"], block["y"], block["z"])
            noise = is_noise(flags)
            self.rep.rejected_points += int(noise.sum())
            for name, bit in _BITS.items():
                if name.split("_")[0] not in self.noise.methods:
                    continue
                hit = int(((flags & bit) != 0).sum())
                self.rep.rejected_by[name] = self.rep.rejected_by.get(name, 0) + hit
            self._codes = (start, noise, flags)
        return self._codes[1], self._codes[2]

    def _annotate(self, start: int, records, header):
        out = convert_records(records, header)
        if self.run_opts.density_dim:
            out[self.run_opts.density_dim] = np.asarray(self.count[start : start + len(records)]).astype(np.uint16)
        return out

    def apply(self, start: int, records, header):
        noise, flags = self._decide(start, records)
        out = self._annotate(start, records, header)
        action = self.run_opts.action
        if action is Action.remove:
            keep = np.flatnonzero(~noise)
            cls = np.asarray(out.classification)[keep]
            self.rep.input_noise_kept += int(np.count_nonzero((cls == LOW_NOISE) | (cls == HIGH_NOISE)))
            return out[keep]
        if action is Action.classify:
            cls = np.asarray(out.classification).copy()
            if self.noise_code is None:
                low = np.asarray(self.dz[start : start + len(records)]) < 0 if self.paper else None
                cls[noise] = noise_classes(flags, low)[noise]
            else:
                cls[noise] = self.noise_code
            out.classification = cls
        else:
            out.withheld = (np.asarray(out.withheld).astype(bool) | noise).astype(np.uint8)
        return out

    def side(self, start: int, records, header):
        noise, _ = self._decide(start, records)
        return self._annotate(start, records, header)[np.flatnonzero(noise)]

    def report(self) -> dict:
        self.rep.kept = self.rep.points_in - self.rep.rejected
        self.rep.added_dims = [d.name for d in self.added_dims()]
        if self.rasters is not None:
            self.rep.noise["pit_cells"] = self.rasters.pits
        return {"stage": self.name, **self.rep.stage_dict()}


def cloud_rasters(tiled, noise: NoiseConfig, progress: Progress | None = None) -> NoiseRasters:
    """The rasters of ``elm`` / ``dtm`` over every record of a decoded cloud (and a catalog's context
    points, on a raster widened by their margin, as ``fgcloud.ground.stage.cloud_dtm``)."""
    g = tiled.grid
    m = tiled.context_margin if tiled.context else 0.0
    rasters = NoiseRasters(g.x0 - m, g.y0 - m, g.x0 + g.nx * g.cell + m, g.y0 + g.ny * g.cell + m,
                           tiled.surface_density(), noise, np.asarray(tiled.origin, np.float64))
    for k, store in enumerate(tiled.stores):
        for start, records in store.chunks(1 << 20):
            block = to_block(records, tiled.factors[k], tiled.origin, int(tiled.offsets[k]) + start)
            rasters.add(block["x"], block["y"], block["z"])
            if progress:
                progress("filter", 0)
    for block in tiled.context:
        rasters.add(block["x"], block["y"], block["z"])
    rasters.finish()
    return rasters


_BITS = {"paper": PAPER, "elm": ELM, "ivf": IVF, "dtm_low": DTM_LOW, "dtm_high": DTM_HIGH}


def run_filter(
    clouds: list[PointCloud],
    output: str,
    cfg: FilterConfig | None,
    run: FilterRun,
    *,
    radius_auto: bool = False,
    base_cfg: dict | None = None,
    progress: Progress | None = None,
    report_path: str | None = None,
    merge: bool = False,
) -> FilterReport:
    """Filter ``clouds`` (one cloud) into ``output``; see the module docstring.

    With ``radius_auto`` the radius is derived from the cloud's surface density and ``base_cfg``
    gives the other FilterConfig fields. The report is written to ``report_path`` together with
    the outputs. ``run.noise`` chooses the methods (default: the paper's Algorithm 1 alone).
    """
    stage = FilterStage(cfg, run, radius_auto=radius_auto, base_cfg=base_cfg)
    options = PipelineOptions(tile_points=run.tile_points, force=run.force, tmp_dir=run.tmp_dir, report=report_path,
                              merge=merge)

    pipe = run_stage(stage, clouds, output, options, progress)
    if run.action is Action.remove and pipe.points_out != stage.rep.kept:
        raise OutputError(f"internal error: wrote {pipe.points_out} points, kept {stage.rep.kept}")
    return stage.rep
