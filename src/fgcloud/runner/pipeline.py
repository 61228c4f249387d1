"""The one workflow every command runs: decode once, tile once, run the stages, write once.

A command (``fgcloud filter``, ``sample``, ``ground``, ``segment``, ``translate``, and ``evaluate`` with no point
output: ``run_stage``) or a chain of them (``fgcloud run IN -o OUT filter ... segment ...``) is a list of
:class:`Stage`. ``run_pipeline``:

1. checks every output (``Run``), opens a locked work folder;
2. decodes the inputs once (``TiledCloud.decode``: record cache, histograms);
3. for each stage: ``setup`` (parameters that depend on the cloud: an auto radius, the DTM, the
   model's per-cloud inputs); then one spill with the largest halo the stages ask for; then each
   stage's ``run`` (tile jobs and global reductions into per-point columns);
4. streams the records once, in order, through every stage's ``apply`` into the outputs, which are
   committed with the report.

Stages that remove points (``filter --action remove``, ``sample``), or a stage whose tile jobs read
a dimension an earlier stage writes, end a *segment*: the points that come out of it are written to
an uncompressed intermediate file in the work folder, and the next segment starts from it, exactly
as the next command of a shell pipe would start from its stdin. So a chain gives the same bytes as
the piped standalone commands (tested), with one LAZ decode and one LAZ encode instead of two each.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import laspy
import numpy as np

from fgcloud.errors import OptionError, OutputError
from fgcloud.io import provenance
from fgcloud.io.laswriter import AddedDimension, LasSink
from fgcloud.io.reader import PointCloud, open_cloud
from fgcloud.io.writer import OutputHeader, check_suffix, format_for, naming_write_errors, output_header
from fgcloud.runner.outputs import Run
from fgcloud.tiling.engine import PointColumns, convert_records
from fgcloud.tiling.tiled import DEFAULT_TILE_POINTS, Progress, TiledCloud

Records = laspy.ScaleAwarePointRecord


@dataclass
class StageContext:
    """What a stage sees of the run: the tiled cloud, result columns, options, timings."""

    tiled: TiledCloud
    columns: PointColumns
    workdir: Path
    progress: Progress | None = None
    timings: dict = field(default_factory=dict)

    def time(self, key: str, since: float) -> None:
        self.timings[key] = self.timings.get(key, 0.0) + time.perf_counter() - since


class Stage:
    """One step of a pipeline. Subclasses override what they need.

    A stage declares the dimensions it adds, whether it removes points, which record dimensions
    its tile jobs read and which it writes (``reads``/``writes``: a later stage reading what an
    earlier one writes starts a new segment), and the halo its tile jobs need (``halo``, None for
    none: then no tiles are cut for it).
    """

    name = "stage"
    removes_points = False
    #: its work measures in metres (radii, cells, densities, tiles): inputs in degrees are refused
    metric = True
    reads: frozenset[str] = frozenset()
    writes: frozenset[str] = frozenset()
    #: the stage's figures as its own command reports them (``run_stage``)
    rep: StageReport

    def added_dims(self) -> list[AddedDimension]:
        return []

    def name_hint(self) -> str:
        """Said when an added dimension's name is taken (e.g. how to choose another)."""
        return ""

    def side_targets(self, clouds: Sequence[PointCloud]) -> list[str]:
        """Targets of a second output (one per input): ``filter --rejected``."""
        return []

    def setup(self, ctx: StageContext) -> None:
        """After decoding: parameters that depend on the cloud."""

    def halo(self) -> float | None:
        return None

    def header(self, cloud: PointCloud, dims: list[AddedDimension]) -> OutputHeader:
        """The header of this stage's output for ``cloud``'s points plus ``dims``: the input's; a stage that
        moves the points (``translate --crs``) gives its own scales, offsets and CRS records."""
        return output_header(cloud, dims, self.name_hint())

    def run(self, ctx: StageContext) -> None:
        """After tiling: tile jobs and global reductions, into ``ctx.columns``."""

    def apply(self, start: int, records: Records, header: OutputHeader) -> Records:
        """The chunk of points [start, start + n) after this stage, in ``header``'s point format."""
        return convert_records(records, header)

    def side(self, start: int, records: Records, header: OutputHeader) -> Records | None:
        """The chunk's points for the side output (``side_targets``), or None."""
        return None

    def report(self) -> dict:
        return {"stage": self.name}

    def max_halo(self, density: float) -> float | None:
        """An upper bound of ``halo`` before the cloud is decoded, for a cloud of at least ``density``
        points per m2 (a catalog's strips of neighbouring points must be this wide)."""
        return None


@dataclass
class StageReport:
    """What a stage's command reports beside the stage's own figures: the run's timings, inputs, outputs and
    warnings, taken from the pipeline's report by ``run_stage``. A subclass holds the figures (``stage_dict``,
    the stage's entry in ``fgcloud run``'s report too) and may order its JSON otherwise (``to_dict``)."""

    timings: dict = field(default_factory=dict)
    inputs: list = field(default_factory=list)
    outputs: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    def stage_dict(self) -> dict:
        """The stage's own figures."""
        return {}

    def run_dict(self) -> dict:
        """The run's part of the JSON report."""
        return {"warnings": self.warnings, "timings_s": self.timings, "inputs": self.inputs, "outputs": self.outputs}

    def to_dict(self) -> dict:
        """The JSON report (``--report``): the stage's figures, then the run's."""
        return {**self.stage_dict(), **self.run_dict()}

    def take(self, pipe: PipelineReport) -> None:
        """The run's part from the pipeline's report; timings the stage keeps itself (segment: the model's load,
        the network) are added to the pipeline's."""
        self.timings = {**pipe.timings, **self.timings}
        self.inputs, self.outputs, self.warnings = pipe.inputs, pipe.outputs, pipe.warnings


@dataclass
class PipelineOptions:
    """Options of a run that are not any one stage's."""

    tile_points: int = DEFAULT_TILE_POINTS
    force: bool = False
    tmp_dir: str | None = None
    report: str | None = None
    chunk_points: int = 500_000
    merge: bool = False  # several inputs into one output (the first input's header)


@dataclass
class PipelineReport:
    points_in: int = 0
    points_out: int = 0
    stages: list = field(default_factory=list)
    segments: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    inputs: list = field(default_factory=list)
    outputs: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"points_in": self.points_in, "points_out": self.points_out, "stages": self.stages,
                "segments": self.segments, "warnings": self.warnings, "timings_s": self.timings,
                "inputs": self.inputs, "outputs": self.outputs}


def output_targets(clouds: Sequence[PointCloud], output: str, merge: bool = False) -> list[str]:
    """One output path per input: ``output`` itself for one input (or when merging), ``output/<name>``
    for several."""
    if len(clouds) == 1 or merge:
        return [output]
    if not Path(output).is_dir():
        raise OptionError(f"{output}: with several inputs, -o must be an existing folder (one output per input)")
    return [str(Path(output) / Path(c.name).name) for c in clouds]


def segments(stages: Sequence[Stage]) -> list[list[Stage]]:
    """Split ``stages`` where the points change: after a stage that removes points, and before a
    stage whose tile jobs read a dimension an earlier stage of the segment writes."""
    out: list[list[Stage]] = [[]]
    for stage in stages:
        written = set().union(*(s.writes for s in out[-1])) if out[-1] else set()
        if out[-1] and stage.reads & written:
            out.append([])
        out[-1].append(stage)
        if stage.removes_points:
            out.append([])
    return [s for s in out if s]


def run_pipeline(clouds: list[PointCloud], output: str | None, stages: Sequence[Stage], options: PipelineOptions,
                 progress: Progress | None = None,
                 finish: Callable[[PipelineReport], dict] | None = None,
                 context: Callable[[np.ndarray], list[np.ndarray]] | None = None,
                 context_margin: float = 0.0) -> PipelineReport:
    """Run ``stages`` over ``clouds`` (one cloud; one output per input, or one for all with
    ``options.merge``) into ``output``; with ``output`` None, into no point file: the points still stream through
    every stage's ``apply`` (a scoring stage, ``fgcloud evaluate``, counts them there) and nothing is written but
    the report.

    ``finish`` turns the pipeline's report into the JSON report written with the outputs (a
    standalone command keeps its own report's keys); by default ``PipelineReport.to_dict``.
    ``context(origin)`` gives a catalog's neighbouring points (block coordinates for ``origin``),
    used as halo context by the first segment's tiles (``context_margin``: how far they reach).
    """
    t0 = time.perf_counter()  # "total" covers the checks too: a stage's model loads in them (output_header)
    if not stages:
        raise OptionError("no stage to run")
    if options.merge:
        check_mergeable(clouds)
        if any(s.side_targets(clouds[:1]) for s in stages):
            raise OptionError("--rejected with --catalog merge: give one output per input (--catalog per-file)")
    targets = [] if output is None else output_targets(clouds, output, options.merge)
    side = [(i, s.side_targets(clouds)) for i, s in enumerate(stages) if s.side_targets(clouds)]
    if output is None and side:
        raise OptionError("a second output (--rejected) needs a point output (-o)")
    all_targets = targets + [t for _, ts in side for t in ts]
    for t in all_targets:
        check_suffix(t)
    run = Run(clouds, all_targets, report=options.report, force=options.force, tmp_dir=options.tmp_dir)  # checks
    # the names every stage adds must be free in the input and among themselves, before any work
    added = [d for s in stages for d in s.added_dims()]
    for c in clouds:
        output_header(c, added, next((s.name_hint() for s in stages if s.name_hint()), ""))
    report = PipelineReport(inputs=[c.name for c in clouds], outputs=targets + [t for _, ts in side for t in ts])
    with run as job, provenance.stages(stages):  # outputs name the model a stage ran
        current = list(clouds)
        parts = segments(stages)
        for n, part in enumerate(parts):
            last = n == len(parts) - 1
            current, info = _run_segment(current, part, targets if last else None, side, stages, job, options,
                                         progress, report, n, context if n == 0 else None, context_margin)
            report.segments.append(info)
        report.points_in = sum(c.point_count for c in clouds)
        report.stages = [s.report() for s in stages]
        report.timings["total"] = time.perf_counter() - t0
        report.warnings = [w for c in clouds for w in c.warnings]
        job.finish(finish(report) if finish else report.to_dict())
    return report


def run_stage(stage: Stage, clouds: list[PointCloud], output: str | None, options: PipelineOptions,
              progress: Progress | None = None) -> PipelineReport:
    """``stage`` as its own command: the pipeline over it alone, with the stage's report (``stage.rep``,
    final once the pipeline has asked for ``stage.report()``) as the JSON written with the outputs."""

    def finish(pipe: PipelineReport) -> dict:
        stage.rep.take(pipe)
        return stage.rep.to_dict()

    return run_pipeline(clouds, output, [stage], options, progress, finish)


def _run_segment(clouds: list[PointCloud], part: list[Stage], targets: list[str] | None, side: list, stages, job: Run,
                 options: PipelineOptions, progress: Progress | None, report: PipelineReport,
                 number: int, context=None, context_margin: float = 0.0) -> tuple[list[PointCloud], dict]:
    """Decode, tile, run and write one segment; returns the clouds the next segment starts from."""
    workdir = job.workdir / f"segment_{number}"
    workdir.mkdir()
    timings = report.timings
    t = time.perf_counter()
    tiled = TiledCloud(clouds, workdir, metric=any(s.metric for s in part))
    tiled.decode(progress=progress)
    if context is not None:
        tiled.context = context(tiled.origin)
        tiled.context_margin = context_margin
        first = tiled.n_points
        for block in tiled.context:  # indices past the cloud's own: never a column row
            block["index"] = np.arange(first, first + len(block))
            first += len(block)
    timings["read"] = timings.get("read", 0.0) + time.perf_counter() - t
    ctx = StageContext(tiled, PointColumns(workdir, tiled.n_points), workdir, progress, timings)
    for stage in part:
        stage.setup(ctx)
    halos = [h for h in (s.halo() for s in part) if h is not None]
    info = {"stages": [s.name for s in part], "points": tiled.n_points, "tiles": 0, "halo": max(halos) if halos else None,
            "context_points": int(sum(len(b) for b in tiled.context))}
    if halos:
        t = time.perf_counter()
        tiled.spill(options.tile_points, max(halos), progress=progress)
        ctx.time("tile", t)
        info["tiles"] = len(tiled.tiles)
    for stage in part:
        stage.run(ctx)
    for tile in tiled.tiles:  # every tile job is done: the spill's disk goes back before the outputs take theirs
        tile.remove()
    # headers: each stage's output adds its dimensions to the previous one's
    headers: list[list[OutputHeader]] = []
    for c in clouds:
        dims, per_stage = [], []
        for stage in part:
            dims = dims + stage.added_dims()
            per_stage.append(stage.header(c, dims))
        headers.append(per_stage)
    t = time.perf_counter()
    if targets:
        _write(tiled, part, headers, targets, side, stages, job, options, progress, report, ctx.columns)
        nxt = clouds
    elif targets is not None:  # the last segment of a run with no point output
        _stream(tiled, part, headers, options, report, ctx.columns)
        nxt = clouds
    else:
        nxt = _materialize(tiled, part, headers, side, stages, job, options, workdir, number, ctx.columns)
    ctx.time("write", t)
    return nxt, info


def _side_streams(part, side, stages, tiled) -> dict[int, list[str]]:
    index = {id(s): i for i, s in enumerate(stages)}
    return {j: ts for j, stage in enumerate(part) for i, ts in side if i == index[id(stage)]}


def _chunk(part: list[Stage], start: int, records: Records, headers: list[OutputHeader], side_sinks: dict,
           k: int) -> Records:
    """One chunk through every stage of a segment (side outputs written on the way)."""
    for j, stage in enumerate(part):
        if j in side_sinks:
            rejected = stage.side(start, records, headers[j])
            if rejected is not None and len(rejected):
                target, sink = side_sinks[j][k]
                with naming_write_errors(target):
                    sink.write_points(convert_records(rejected, headers[j]))
        records = stage.apply(start, records, headers[j])
    return records


def _write(tiled: TiledCloud, part, headers, targets, side, stages, job: Run, options, progress, report,
           columns: PointColumns) -> None:
    sides = _side_streams(part, side, stages, tiled)
    merged = None
    for k, store in enumerate(tiled.stores):
        if options.merge:  # every input into the first one's output, in its coordinates
            if merged is None:
                merged = job.outputs.open(targets[0], headers[0][-1], format_for(targets[0], store.cloud.output_format))
            sink = _Reoffset(merged, headers[k][-1], headers[0][-1])
            targets = [targets[0]] * len(tiled.stores)
        else:
            sink = job.outputs.open(targets[k], headers[k][-1], format_for(targets[k], store.cloud.output_format))
        side_sinks = {j: {k: (ts[k], job.outputs.open(ts[k], headers[k][j], format_for(ts[k], store.cloud.output_format)))}
                      for j, ts in sides.items()}
        for start, records in store.chunks(options.chunk_points):
            out = _chunk(part, int(tiled.offsets[k]) + start, records, headers[k], side_sinks, k)
            if len(out):
                with naming_write_errors(targets[k]):
                    sink.write_points(convert_records(out, headers[k][-1]))
                report.points_out += len(out)
            columns.release()
            if progress:
                progress("write", len(records))


def _stream(tiled: TiledCloud, part, headers, options, report, columns: PointColumns) -> None:
    """The points through every stage of the segment, in order, as ``_write`` sends them, into no file."""
    for k, store in enumerate(tiled.stores):
        for start, records in store.chunks(options.chunk_points):
            report.points_out += len(_chunk(part, int(tiled.offsets[k]) + start, records, headers[k], {}, k))
            columns.release()


def _materialize(tiled: TiledCloud, part, headers, side, stages, job: Run, options, workdir: Path,
                 number: int, columns: PointColumns) -> list[PointCloud]:
    """Write the segment's points to uncompressed intermediate files (the piped stdin of the next
    command) and open them as the next segment's inputs."""
    sides = _side_streams(part, side, stages, tiled)
    out_clouds = []
    for k, store in enumerate(tiled.stores):
        path = workdir / f"intermediate_{k:03d}.las"
        head = headers[k][-1]
        side_sinks = {j: {k: (ts[k], job.outputs.open(ts[k], headers[k][j], format_for(ts[k], store.cloud.output_format)))}
                      for j, ts in sides.items()}
        with open(path, "w+b") as dest:
            # keep_laszip: a LAZ input's LASzip VLR stays at its place, as in a piped LAZ stream
            sink = LasSink(dest, head.layout, head.point_format, head.added, compress=False, keep_laszip=True)
            for start, records in store.chunks(options.chunk_points):
                out = _chunk(part, int(tiled.offsets[k]) + start, records, headers[k], side_sinks, k)
                if len(out):
                    with naming_write_errors(str(path)):
                        sink.write_points(convert_records(out, head))
                columns.release()
            with naming_write_errors(str(path)):
                sink.close()
        cloud = open_cloud(path)
        original = store.cloud
        cloud.name, cloud.output_format, cloud.warnings = original.name, original.output_format, original.warnings
        out_clouds.append(cloud)
    if len(out_clouds) != len(tiled.clouds):
        raise OutputError("internal error: an intermediate file per input was not written")
    return out_clouds


def check_mergeable(clouds: Sequence[PointCloud]) -> None:
    """``--catalog merge`` writes every input into the first one's point format and scales."""
    first = clouds[0]
    for c in clouds[1:]:
        problem = None
        if c.header.point_format.id != first.header.point_format.id or \
                c.layout.record_length != first.layout.record_length:
            problem = "point format or record layout"
        elif c.layout.extra_names() != first.layout.extra_names():
            problem = "extra dimensions"
        elif not np.array_equal(c.header.scales, first.header.scales):
            problem = "coordinate scales"
        elif c.crs.key != first.crs.key:
            problem = "CRS or unit"
        if problem:
            raise OptionError(f"{c.name} cannot be merged with {first.name}: its {problem} differs; use --catalog "
                              "per-file, or convert the files first")


class _Reoffset:
    """A sink writing another input's records into the merged output: X/Y/Z re-expressed for the
    output's offsets (same scales: checked), every other byte kept."""

    def __init__(self, sink, header: OutputHeader, into: OutputHeader) -> None:
        self.sink = sink
        self.shift = np.round((np.asarray(header.header.offsets) - np.asarray(into.header.offsets))
                              / np.asarray(into.header.scales)).astype(np.int64)
        self.into = into

    def write_points(self, points) -> None:
        if self.shift.any():
            array = points.array.copy()
            for axis, dim in enumerate(("X", "Y", "Z")):
                moved = array[dim].astype(np.int64) + self.shift[axis]
                if moved.min() < -(2**31) or moved.max() >= 2**31:
                    raise OutputError(f"merged coordinates overflow the first input's {dim} integers")
                array[dim] = moved.astype(np.int32)
            points = laspy.ScaleAwarePointRecord(array, self.into.point_format, self.into.header.scales,
                                                 self.into.header.offsets)
        self.sink.write_points(points)
