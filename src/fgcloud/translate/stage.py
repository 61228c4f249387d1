"""``fgcloud translate`` as a pipeline stage: select points, reproject them, change the format.

A translate needs no neighbours (no halo, no tiles): the runner streams the records once through
``apply`` into the output, whose format follows its suffix (LAS, LAZ, COPC, PLY: io/writer.py), with
every attribute, VLR and EVLR of the input kept (the CRS records excepted when reprojecting). A
translate that selects or reprojects ends its segment of a pipeline (``removes_points``): the points
a later stage sees are the translated ones, as with a pipe. With no selection and no ``--crs`` the
stage passes the records through: a format conversion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fgcloud.io.reader import PointCloud
from fgcloud.io.writer import OutputHeader, output_header
from fgcloud.runner.pipeline import PipelineOptions, Stage, StageReport, run_stage
from fgcloud.tiling.engine import convert_records
from fgcloud.tiling.tiled import Progress
from fgcloud.translate import reproject
from fgcloud.translate.selection import Selection, parse_ranges, parse_returns


@dataclass(frozen=True)
class TranslateConfig:
    """What a translate does: a selection, and optionally a target CRS (text as given, e.g. ``EPSG:32631``)."""

    selection: Selection = field(default_factory=Selection)
    crs: str | None = None
    in_crs: str | None = None  # the inputs' CRS, for files without one (or with a wrong one)
    allow_geographic: bool = False

    def __post_init__(self) -> None:
        # parse now: a bad CRS is an option error before any file is read
        if self.crs is not None:
            reproject.parse_crs(self.crs)
        if self.in_crs is not None:
            reproject.parse_crs(self.in_crs, "--in-crs")

    def to_dict(self) -> dict:
        return {**self.selection.describe(), "crs": self.crs, "in_crs": self.in_crs,
                "allow_geographic": self.allow_geographic}


@dataclass
class TranslateReport(StageReport):
    points_in: int = 0
    points_out: int = 0
    config: dict = field(default_factory=dict)
    crs: dict = field(default_factory=dict)

    def stage_dict(self) -> dict:
        return {"points_in": self.points_in, "points_out": self.points_out, "config": self.config, "crs": self.crs}

    def to_dict(self) -> dict:
        """The JSON report (``--report``): the figures, then the run's (warnings last, as before the base report)."""
        run = self.run_dict()
        warnings = run.pop("warnings")
        return {**self.stage_dict(), **run, "warnings": warnings}


class TranslateStage(Stage):
    """Selection and reprojection, chunk by chunk (no tiles)."""

    name = "translate"
    metric = False  # selection and reprojection measure nothing: a file in degrees is translated too

    def __init__(self, cfg: TranslateConfig) -> None:
        self.cfg = cfg
        self.target = reproject.parse_crs(cfg.crs) if cfg.crs else None
        self.source = reproject.parse_crs(cfg.in_crs, "--in-crs") if cfg.in_crs else None
        self.removes_points = not cfg.selection.empty or self.target is not None or self.source is not None
        self.rep = TranslateReport(config=cfg.to_dict())
        #: per output header (by identity): the reprojection of the cloud it was made for
        self._plans: dict[int, tuple[OutputHeader, reproject.Reprojection]] = {}
        self._names: list[str] = []

    def setup(self, ctx) -> None:
        self._names = [c.name for c in ctx.tiled.clouds]
        self._layouts = [c.layout for c in ctx.tiled.clouds]
        self._offsets = np.asarray(ctx.tiled.offsets)
        for c in ctx.tiled.clouds:
            self.cfg.selection.check(c.header.point_format, c.name, c.layout)

    def header(self, cloud: PointCloud, dims) -> OutputHeader:
        out = output_header(cloud, dims, self.name_hint())
        target = self.target if self.target is not None else self.source
        if target is None:
            return out
        if self.target is None:  # --in-crs alone: the CRS records say what the coordinates are, nothing moves
            plan = reproject.assign(cloud, self.source)
        else:
            plan = reproject.plan(cloud, self.target, self.source, self.cfg.allow_geographic)
        made = plan.header(out)
        self._plans[id(made)] = (made, plan)
        self.rep.crs = {"source": plan.source.name, "target": plan.target.name, "assigned": plan.transformer is None,
                        "scales": plan.scales.tolist(), "offsets": plan.offsets.tolist()}
        return made

    def _source(self, start: int) -> tuple[str, object]:
        """The name and layout of the input whose records start at ``start``."""
        if not self._names:
            return "", None
        k = int(np.searchsorted(self._offsets, start, side="right") - 1)
        return self._names[k], self._layouts[k]

    def apply(self, start: int, records, header: OutputHeader):
        self.rep.points_in += len(records)
        if not self.cfg.selection.empty:
            records = records[self.cfg.selection.mask(records, *self._source(start))]
        found = self._plans.get(id(header))
        out = found[1].apply(records, header) if found else convert_records(records, header)
        self.rep.points_out += len(out)
        return out

    def report(self) -> dict:
        return {"stage": self.name, "config": self.rep.config, "crs": self.rep.crs,
                "points_in": self.rep.points_in, "points_out": self.rep.points_out}


def translate_config(p: dict) -> TranslateConfig:
    """``translate``'s options (the command's, or a catalog job's) as its config."""
    from fgcloud.classes import parse_codes as codes

    selection = Selection(keep_classes=codes(p.get("keep_classes")),
                          drop_classes=codes(p.get("drop_classes"), "--drop-classes"),
                          returns=parse_returns(p.get("returns")), ranges=parse_ranges(p.get("range_")))
    return TranslateConfig(selection, crs=p.get("crs"), in_crs=p.get("in_crs"),
                           allow_geographic=bool(p.get("allow_geographic")))


def run_translate(clouds: list[PointCloud], output: str, cfg: TranslateConfig, *, progress: Progress | None = None,
                  report_path: str | None = None, force: bool = False, tmp_dir: str | None = None,
                  merge: bool = False) -> TranslateReport:
    """Translate ``clouds`` (one cloud, or several merged) into ``output``."""
    stage = TranslateStage(cfg)
    for cloud in clouds:  # a missing CRS, a geographic target, a range over no dimension: before any work
        cfg.selection.check(cloud.header.point_format, cloud.name, cloud.layout)
        stage.header(cloud, [])
    run_stage(stage, clouds, output, PipelineOptions(force=force, tmp_dir=tmp_dir, report=report_path, merge=merge),
              progress)
    return stage.rep
