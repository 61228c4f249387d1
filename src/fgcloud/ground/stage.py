"""``fgcloud ground`` as a library function: SMRF ground points and height above ground, streamed.

One decode pass (histogram, record cache), one pass over the records for the minimum surface, the
DTM on one raster, and one writing pass that classifies each chunk and adds its height above
ground. No tiles are needed: the raster is the only state shared between points, so the result
cannot depend on tiling or chunking (tested).

Classification: ground points become 2; points that were 2 and are not ground become 1
(unclassified); every other point keeps its class. Points of ``keep_classes`` (noise 7 and 18,
water 9, bridge deck 17 and the producer's own codes 64-255 by default) are never made ground, and neither is a
return that is not the last of its pulse (a pulse that went on after it did not stop on the ground; PDAL's SMRF
default too).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from fgcloud.classes import USER_CODES
from fgcloud.errors import OptionError
from fgcloud.ground.dtm import LOWEST, Dtm, GroundConfig, RasterGrid, build_dtm
from fgcloud.io import PointCloud
from fgcloud.io.laswriter import AddedDimension
from fgcloud.runner.pipeline import PipelineOptions, Stage, StageReport, run_stage
from fgcloud.tiling.engine import convert_records
from fgcloud.tiling.tiled import Progress, TiledCloud, to_block

GROUND, UNCLASSIFIED = 2, 1
#: noise (7, 18), water (9), bridge deck (17) and the producer's codes: never made ground unless the user says so
KEEP_CLASSES = (7, 9, 17, 18, *USER_CODES)
HAG_DIM = "height_above_ground"


@dataclass(frozen=True)
class GroundRun:
    """What ``run_ground`` writes, beyond the SMRF parameters."""

    hag: bool = False  # add a height_above_ground (float32, metres) dimension
    #: write the height above the DTM as the points' z (lidR ``normalize_height``, PDAL ``filters.hag_*`` +
    #: ``ferry``): in the file's z unit, on its z scale and offset; x, y and every other attribute unchanged
    hag_as_z: bool = False
    classify: bool = True  # set classification (else only --hag)
    #: never made ground (default KEEP_CLASSES); a list given replaces the default whole: (7, 18) keeps only noise
    keep_classes: tuple[int, ...] = KEEP_CLASSES
    force: bool = False
    tmp_dir: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class GroundReport(StageReport):
    points: int = 0
    ground: int = 0
    reclassified_ground_to_unclassified: int = 0
    cell: float = 0.0
    raster: list = field(default_factory=list)
    object_cells: int = 0
    plateau_cells: int = 0  # of the object cells, those of roofs wider than the window (ground/plateaus.py)
    density_per_m2: float = 0.0
    config: dict = field(default_factory=dict)
    run: dict = field(default_factory=dict)
    added_dims: list = field(default_factory=list)

    def stage_dict(self) -> dict:
        run = {f.name for f in fields(StageReport)}
        return {k: v for k, v in asdict(self).items() if k not in run}

    def to_dict(self) -> dict:
        """The JSON report (``--report``): its keys, in their order, as before the base report (``timings``, not
        ``timings_s``)."""
        own = self.stage_dict()
        added = own.pop("added_dims")
        return {**own, "timings": self.timings, "inputs": self.inputs, "outputs": self.outputs, "added_dims": added,
                "warnings": self.warnings}


def cloud_dtm(tiled: TiledCloud, cfg: GroundConfig, progress: Progress | None = None) -> Dtm:
    """The DTM of a decoded cloud: its minimum surface over every record (and over the neighbouring
    files' points a catalog gives as context, on a raster widened by their margin), then SMRF."""
    g = tiled.grid
    m = tiled.context_margin if tiled.context else 0.0
    grid = RasterGrid(np.array([g.x0 - m, g.y0 - m]), np.array([g.x0 + g.nx * g.cell + m, g.y0 + g.ny * g.cell + m]),
                      cfg.cell_for(tiled.surface_density()))
    zmin = grid.empty(LOWEST)
    for k, store in enumerate(tiled.stores):
        for start, records in store.chunks(1 << 20):
            block = to_block(records, tiled.factors[k], tiled.origin, int(tiled.offsets[k]) + start)
            grid.add(zmin, block["x"], block["y"], block["z"])
            if progress:
                progress("ground", len(records))
    for block in tiled.context:
        grid.add(zmin, block["x"], block["y"], block["z"])
    return build_dtm(zmin, grid, cfg, tiled.workdir)


def last_return(block: np.ndarray) -> np.ndarray:
    """Whether each point is the last (or only) return of its pulse; unknown returns count as last."""
    rn, nr = block["return_number"], block["number_of_returns"]
    return (rn >= nr) | (rn == 0) | (nr == 0)


class GroundStage(Stage):
    """SMRF as a pipeline stage: the DTM in ``setup`` (no tiles needed), classes and heights in ``apply``."""

    name = "ground"

    def __init__(self, cfg: GroundConfig, run: GroundRun) -> None:
        if not run.hag and not run.classify and not run.hag_as_z:
            raise OptionError("nothing to do: --no-classify without --hag or --hag-as-z")
        self.cfg, self.run_opts = cfg, run
        self.writes = frozenset({"classification"}) if run.classify else frozenset()
        if run.hag_as_z:  # the points move: a later stage of a pipeline sees the new z, as through a pipe
            self.writes |= {"z"}
            self.removes_points = True
        self.keep = np.zeros(256, dtype=bool)
        self.keep[list(run.keep_classes)] = True
        self.rep = GroundReport(config=cfg.to_dict(), run=run.to_dict())

    def added_dims(self) -> list[AddedDimension]:
        return [AddedDimension(HAG_DIM, "f4", "metres above the SMRF DTM")] if self.run_opts.hag else []

    def max_halo(self, density: float) -> float | None:
        # the opening near a file's edge sees the neighbours' surface within one window
        return self.cfg.window

    def setup(self, ctx) -> None:
        t = time.perf_counter()
        self.tiled = ctx.tiled
        self.rep.density_per_m2 = ctx.tiled.surface_density()
        self.dtm = cloud_dtm(ctx.tiled, self.cfg, ctx.progress)
        self.rep.cell, self.rep.raster, self.rep.object_cells = self.dtm.cell, list(self.dtm.shape), self.dtm.objects
        self.rep.plateau_cells = self.dtm.plateaus
        self.rep.points = ctx.tiled.n_points
        ctx.time("dtm", t)

    def apply(self, start: int, records, header):
        tiled = self.tiled
        k = int(np.searchsorted(tiled.offsets, start, side="right") - 1)
        block = to_block(records, tiled.factors[k], tiled.origin, start)
        out = convert_records(records, header)
        if self.run_opts.classify:
            cls = np.asarray(out.classification).copy()
            ground = self.dtm.is_ground(block["x"], block["y"], block["z"], self.cfg) & last_return(block) \
                & ~self.keep[cls]
            self.rep.reclassified_ground_to_unclassified += int(((cls == GROUND) & ~ground).sum())
            cls[ground] = GROUND
            cls[(cls == GROUND) & ~ground] = UNCLASSIFIED
            out.classification = cls
            self.rep.ground += int(ground.sum())
        if self.run_opts.hag or self.run_opts.hag_as_z:
            hag = self.dtm.height(block["x"], block["y"], block["z"])
            if self.run_opts.hag:
                out[HAG_DIM] = hag
            if self.run_opts.hag_as_z:
                out.Z = self._z_integers(hag, tiled.factors[k][1], header, tiled.clouds[k].name)
        return out

    @staticmethod
    def _z_integers(hag: np.ndarray, z_metres_per_unit: float, header, name: str) -> np.ndarray:
        """The heights as the record's Z integers (the file's unit, scale and offset); refused where they do
        not fit (a z offset far from 0 with a fine scale)."""
        scale, offset = float(header.header.scales[2]), float(header.header.offsets[2])
        ints = np.round((hag.astype(np.float64) / z_metres_per_unit - offset) / scale)
        info = np.iinfo(np.int32)
        if len(ints) and (ints.min() < info.min or ints.max() > info.max):
            raise OptionError(f"{name}: --hag-as-z: heights above ground do not fit its z scale {scale:g} and offset "
                              f"{offset:g}; translate it to another z offset first")
        return ints.astype(np.int32)

    def report(self) -> dict:
        self.rep.added_dims = [d.name for d in self.added_dims()]
        return {"stage": self.name, **self.rep.stage_dict()}


def run_ground(clouds: list[PointCloud], output: str, cfg: GroundConfig, run: GroundRun, *,
               progress: Progress | None = None, report_path: str | None = None, merge: bool = False) -> GroundReport:
    """Classify ground and add heights above ground for ``clouds`` (one cloud) into ``output``."""
    stage = GroundStage(cfg, run)
    run_stage(stage, clouds, output, PipelineOptions(force=run.force, tmp_dir=run.tmp_dir, report=report_path,
                                                     merge=merge), progress)
    return stage.rep
