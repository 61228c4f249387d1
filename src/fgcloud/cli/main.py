"""The ``fgcloud`` command line: thin commands over library functions.

Each command parses options, builds a config, calls one library function and renders its
report. Errors raised as FgcloudError become a one-line message on stderr and exit code 2;
data goes to stdout (``-o -``, ``stats --json``), everything else to stderr.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import sys
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer
import typer.core

from fgcloud import __version__
from fgcloud.choices import (
    Action,
    Backend,
    CatalogMode,
    Device,
    ExportFormat,
    GroundMethod,
    Method,
    Statistic,
    VoxelMode,
    WriteMode,
)
from fgcloud.cli import helpformat
from fgcloud.cli.aliases import network_threads, old_spellings
from fgcloud.cli.convert import convert_cmd
from fgcloud.cli.lines import LINE_WIDTH, os_error_line, short_line
from fgcloud.cli.progress import say, stage_progress
from fgcloud.errors import FgcloudError, ImplausibleLabels, InputError, OptionError
from fgcloud.evaluation.protocols import ProtocolName
from fgcloud.models.pretrained import DEFAULT as DEFAULT_MODEL
from fgcloud.models.pretrained import PRETRAINED
from fgcloud.runner.execute import BatchOptions, Feedback, expand_inputs, names_folder  # noqa: F401 (names_folder: re-exported)
from fgcloud.runner.execute import execute as run_execute
from fgcloud.runner.report import strict_json
from fgcloud.signals import Interrupted, install_signal_handlers, stop_signal


def _flag_type(self, ctx):
    """No type column for flags: typer 0.29 shows ``<bool>``, which reads as if ``--force`` took a value."""
    return None if self.is_flag else _option_type(self, ctx)


_option_type = typer.core.TyperOption.display_type_rich
typer.core.TyperOption.display_type_rich = _flag_type
# arguments are named for what they take (IN, FILE): no ``<list[str]>`` beside the name
typer.core.TyperArgument.display_type_rich = lambda self, ctx: None if self.metavar else self.display_type(ctx)


helpformat.install()

# Plain (click) help, not rich panels: rich's table gives the names, types and help three columns of
# whatever width is left and cuts them with an ellipsis (``--min-confiden…``) on an 80-column terminal;
# click's layout puts a long name on its own line and wraps the help under it, whole words only.
app = typer.Typer(
    name="fgcloud",
    help="FG-Net noise filtering, inverse-density sampling and segmentation for huge LiDAR files.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)

Inputs = Annotated[list[str], typer.Argument(metavar="IN", help="Input LAS/LAZ/PLY files, folders or quoted globs ('-' for stdin); several are a catalog (--catalog).")]
Output = Annotated[str, typer.Option("-o", "--output", help="Output file ('-' for stdout), or a folder for several inputs.")]
Force = Annotated[bool, typer.Option("--force", help="Overwrite an existing output.")]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars.")]
Jobs = Annotated[int, typer.Option("--jobs", "-j", help="Worker processes over tiles (-1: one per core).")]
NetworkJobs = Annotated[int, typer.Option("--jobs", "-j", help="CPU threads for the network (0 or -1: one per "
                                         "core, torch's default).")]
#: the old name of --jobs for the network (until 0.x): hidden, with a deprecation note, for one release
OldThreads = Annotated[Optional[int], typer.Option("--threads", hidden=True, help="Deprecated: --jobs.")]
TilePoints = Annotated[int, typer.Option("--tile-points", help="Maximum core points per tile.")]
BackendOpt = Annotated[Backend, typer.Option("--backend", help="Where the network runs: torch, onnx (onnxruntime; "
                                             "pip install 'fgcloud[onnx]'), auto (onnx for an .onnx --weights, else torch).")]
TmpDir = Annotated[Optional[str], typer.Option("--tmp-dir", help="Folder for spill files (default: system temp).")]
ReportOpt = Annotated[Optional[Path], typer.Option("--report", help="Write a JSON report (config, counts, timings).")]
BoundsOpt = Annotated[Optional[str], typer.Option(
    "--bounds", metavar="XMIN,YMIN,XMAX,YMAX", help="Crop first: keep only the points in this box (the input's CRS "
    "units, edges included).")]
PolygonOpt = Annotated[Optional[str], typer.Option(
    "--polygon", metavar="FILE.geojson", help="Crop first: keep only the points inside the (Multi)Polygons of this "
    "GeoJSON file (the input's CRS, boundary included).")]


CatalogOpt = Annotated[Optional[CatalogMode], typer.Option(
    "--catalog", help="Several inputs: per-file (the default; one output each in the -o folder, context from the "
    "neighbouring files) or merge (one cloud, one output file).")]
class ExecutorChoice(str, Enum):
    local = "local"
    dask = "dask"


ExecutorOpt = Annotated[ExecutorChoice, typer.Option("--executor", help="Catalog: run the files here (local) or "
                                                     "as tasks on a Dask cluster (dask; pip install 'fgcloud[dask]').")]
SchedulerOpt = Annotated[str, typer.Option("--scheduler", help="With --executor dask: a scheduler address "
                                           "(tcp://host:8786) or local:N for N local worker processes.")]
RetriesOpt = Annotated[int, typer.Option("--retries", help="With --executor dask: runs of a file whose worker died.")]
ResumeOpt = Annotated[bool, typer.Option("--resume", help="Catalog: skip files the output folder's manifest says are "
                                         "done (same options, unchanged input and output).")]


class StdoutClosed(BaseException):
    """The reader of stdout went away (``| head``). Typer would exit 1; main() exits 141 quietly."""


#: the options that name a file a command writes
_OUTPUT_OPTIONS = ("output", "report", "preview", "plot", "rejected")


def _targets(kwargs: dict) -> tuple[str, ...]:
    """The files a command was asked to write (its -o, --report, ...), for error messages."""
    found = [str(kwargs[k]) for k in _OUTPUT_OPTIONS if kwargs.get(k) is not None]
    ctx = kwargs.get("ctx")
    args = list(getattr(ctx, "args", []) or [])  # fgcloud run parses its own arguments
    for i, a in enumerate(args):
        key, _, inline = a.partition("=")
        if key in ("-o", "--output", "--report", "--rejected"):
            value = inline or (args[i + 1] if i + 1 < len(args) else None)
            if value:
                found.append(value)
    return tuple(found)


def cli_errors(fn):
    """Turn an FgcloudError or an OSError into a one-line message on stderr and exit code 2.

    Anything raised while a stop signal is being handled is the interruption, whatever native
    code made of it (numba: SystemError, lazrs: LazrsError): exit 128 + signal, one line.
    """
    command = fn.__name__.removesuffix("_cmd")

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt:
            # Typer would turn it into a silent exit 130; main() prints the one line
            raise Interrupted(signal.SIGINT) from None
        except Interrupted:
            raise
        except FgcloudError as exc:
            if stop_signal() is not None:
                raise Interrupted(stop_signal()) from None
            say(f"fgcloud {command}: error: {exc}")
            raise typer.Exit(exc.exit_code) from None
        except OSError as exc:
            if stop_signal() is not None:
                raise Interrupted(stop_signal()) from None
            if isinstance(exc, BrokenPipeError):
                raise StdoutClosed from None
            say(f"fgcloud {command}: error: {os_error_line(exc, _targets(kwargs))}")
            raise typer.Exit(2) from None
        except Exception:
            if stop_signal() is not None:
                raise Interrupted(stop_signal()) from None
            raise

    return wrapper


def execute(command: str, stage_args: list[tuple[str, dict]], inputs: list[str], output: str, *, catalog, resume: bool,
            force: bool, tmp_dir: str | None, report: Path | None, tile_points: int, quiet: bool, single,
            executor: str = "local", scheduler: str = "local:2", retries: int = 2, crop=None):
    """``fgcloud.runner.execute.execute`` over a command's options, talking on the terminal."""
    options = BatchOptions(inputs=list(inputs), output=output, catalog=_v(catalog), resume=resume, force=force,
                           tmp_dir=tmp_dir, report=report, tile_points=tile_points, quiet=quiet,
                           executor=_v(executor), scheduler=scheduler, retries=retries, crop=crop)
    return run_execute(command, stage_args, options, single, Feedback(say=say, progress=stage_progress, warn=warn))


def _v(value):
    return getattr(value, "value", value)


def parse_crop(bounds: str | None, polygon: str | None):
    """The ``--bounds``/``--polygon`` crop (``fgcloud.io.crop.Crop``), or None."""
    if bounds is None and polygon is None:
        return None
    from fgcloud.io.crop import parse_crop as parse

    return parse(bounds, polygon)


def warn(clouds, command: str, report=None, whole: str | None = None) -> None:
    """Print each input's warnings on stderr, one line each: ``fgcloud CMD: warning: FILE: ...``, at most
    LINE_WIDTH characters; the whole text is in ``report`` (the run's --report) or where ``whole`` says."""
    for cloud in clouds:
        for line in cloud.warnings:
            say(short_line(f"fgcloud {command}: warning: ", line, report, whole=whole))


def _version(value: bool) -> None:
    if value:
        import importlib.metadata as md

        def version(dist: str) -> str:
            try:
                return md.version(dist)
            except md.PackageNotFoundError:
                return "not installed"

        import torch

        cuda = f"CUDA visible ({torch.cuda.get_device_name(0)})" if torch.cuda.is_available() else "no CUDA device"
        typer.echo(f"fgcloud {__version__} (torch {torch.__version__}, numba {version('numba')}, laspy "
                   f"{version('laspy')}, lazrs {version('lazrs')}; {cuda})")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")] = False,
) -> None:
    """fgcloud: batch processing of LAS/LAZ/PLY point clouds."""


# -- stats ------------------------------------------------------------------------------------
@app.command()
@cli_errors
def stats(
    files: Annotated[list[str], typer.Argument(metavar="FILE", help="LAS/LAZ/PLY files, folders or quoted globs "
                                               "('-' for stdin).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON document (a list, one object per file).")] = False,
    duplicates: Annotated[bool, typer.Option("--duplicates/--no-duplicates", help="Count exact XYZ duplicates.")] = True,
    bounds: BoundsOpt = None,
    polygon: PolygonOpt = None,
) -> None:
    """Point count, bounds, CRS, density, classes, returns, attribute ranges of each file (streamed).

    \b
    fgcloud stats city.laz                    # tables on stdout
    fgcloud stats --json tiles/*.laz | jq '.[].density'
    cat city.laz | fgcloud stats --json -     # stdin
    fgcloud stats city.laz --bounds 652000,6862000,652500,6862500   # of a crop
    """
    from fgcloud.cli.surface import TilerDensity
    from fgcloud.io import open_cloud
    from fgcloud.io.stats import file_stats

    crop = parse_crop(bounds, polygon)
    files = expand_inputs(files)  # folders and quoted globs, as every command takes them
    results, failed = [], 0
    for name in files:
        try:
            cloud = open_cloud(name)
            try:
                if crop is not None:
                    from fgcloud.io.crop import crop_cloud

                    whole, cloud = cloud, crop_cloud(cloud, crop)
                    try:
                        if cloud.point_count == 0:
                            raise InputError(cloud.warnings.pop())
                        results.append(file_stats(cloud, duplicates=duplicates, density=TilerDensity))
                        # what the file is, not the crop's uncompressed copy: its format, header and records
                        h = whole.header
                        results[-1].update({"format": whole.format + (" (COPC)" if whole.is_copc else ""),
                                            "version": str(h.version), "vlrs": len(h.vlrs),
                                            "evlrs": len(h.evlrs or [])})
                        results[-1]["crop"] = {"of_points": whole.point_count, "region": crop.describe()}
                    finally:
                        whole.close()
                else:
                    results.append(file_stats(cloud, duplicates=duplicates, density=TilerDensity))
            finally:
                cloud.close()
            results[-1]["warnings"] = list(cloud.warnings)  # whole, where the line on stderr may be cut
            warn([cloud], "stats", whole="stats --json")
        except FgcloudError as exc:
            failed += 1
            say(f"fgcloud stats: error: {exc}")
    if as_json:
        sys.stdout.write(strict_json(results))
    else:
        from fgcloud.cli.render import render_stats

        for r in results:
            render_stats(r)
    if failed:
        if len(files) > 1:  # with one file the error line says it all
            say(f"fgcloud stats: {failed} of {len(files)} files failed")
        raise typer.Exit(2)


# -- convert ----------------------------------------------------------------------------------
app.command("convert")(cli_errors(convert_cmd))
# translate and raster register themselves on the app (cli/translate.py, cli/raster.py)
from fgcloud.cli import raster as _raster  # noqa: E402, F401
from fgcloud.cli import translate as _translate  # noqa: E402, F401


# -- filter -----------------------------------------------------------------------------------
@app.command("filter")
@cli_errors
def filter_cmd(
    inputs: Inputs,
    output: Output,
    radius: Annotated[str, typer.Option("--radius", "-r", help="Ball radius in metres, or 'auto' (4 mean spacings).")] = "auto",
    min_neighbors: Annotated[int, typer.Option("--min-neighbors", help="Omega: at most this many neighbours = isolated.")] = 2,
    sigma: Annotated[float, typer.Option("--sigma", help="m: reject mean distances outside mu +- m sigma.")] = 4.0,
    sigma_m: Annotated[Optional[float], typer.Option("-m", hidden=True, help="Deprecated: --sigma.")] = None,
    k: Annotated[int, typer.Option("--k", help="Cap on neighbours per point (the k nearest within r).")] = 16,
    upper_only: Annotated[bool, typer.Option("--upper-only", help="One-sided test (reject only d > mu + m sigma).")] = False,
    statistic: Annotated[Statistic, typer.Option("--statistic", help="mu/sigma over per-point means or over all pairs (Eqs. 1-2).")] = Statistic.point,
    method: Annotated[Optional[str], typer.Option("--method", help="auto (the default; paper with --density-dim), or a comma list of paper (Algorithm 1), elm, ivf, dtm (docs/filter.md).")] = None,
    action: Annotated[Optional[Action], typer.Option("--action", help="classify (noise class 7/18: the default; remove with --rejected), remove, or withhold (flag).")] = None,
    noise_class: Annotated[str, typer.Option("--noise-class", help="7, 18, or auto (7 below the neighbourhood, 18 above).")] = "auto",
    rejected: Annotated[Optional[str], typer.Option("--rejected", help="Write removed points to this file.")] = None,
    density_dim: Annotated[Optional[str], typer.Option("--density-dim", help="Add the neighbour count N^r as an extra dimension of this name.")] = None,
    jobs: Jobs = 1,
    tile_points: TilePoints = 500_000,
    catalog: CatalogOpt = None,
    resume: ResumeOpt = False,
    executor: ExecutorOpt = ExecutorChoice.local,
    scheduler: SchedulerOpt = "local:2",
    retries: RetriesOpt = 2,
    report: ReportOpt = None,
    force: Force = False,
    tmp_dir: TmpDir = None,
    bounds: BoundsOpt = None,
    polygon: PolygonOpt = None,
    quiet: Quiet = False,
) -> None:
    """Classify (or remove/withhold) noise: low points, birds, artefact clusters, the paper's filter; exact across tiles.

    \b
    fgcloud filter city.laz -o classified.laz                  # auto methods, noise -> class 7 / 18
    fgcloud filter city.laz -o clean.laz --action remove --rejected noise.laz --report filter.json
    fgcloud filter city.laz -o paper.laz --method paper         # the paper's Algorithm 1 alone
    fgcloud filter tiles/ -o cleaned/ --resume       # a catalog, one output each
    pdal translate in.las - | fgcloud filter - -o - | fgcloud stats --json -
    """
    from fgcloud.filtering import run_filter
    from fgcloud.runner.stages import filter_config

    params = old_spellings("filter", dict(locals()))
    cfg, run, auto, base = filter_config(params)
    rep = execute("filter", [("filter", params)], inputs, output, catalog=catalog, resume=resume, force=force,
                  tmp_dir=tmp_dir, report=report, tile_points=tile_points, quiet=quiet, executor=executor, scheduler=scheduler,
                  retries=retries, crop=parse_crop(bounds, polygon),
                  single=lambda clouds, progress, merge: run_filter(clouds, output, cfg, run, radius_auto=auto,
                                                                    base_cfg=base, progress=progress,
                                                                    report_path=report, merge=merge))
    if rep is None:
        return
    if not quiet and rep.points_in == 0:
        say("fgcloud filter: the input has no points; the outputs are empty")
    elif not quiet:
        say(f"fgcloud filter: {rep.summary()}")


# -- sample -----------------------------------------------------------------------------------
@app.command()
@cli_errors
def sample(
    inputs: Inputs,
    output: Output,
    method: Annotated[Method, typer.Option("--method", help="ids (inverse density), random, voxel or fps.")] = Method.ids,
    ratio: Annotated[Optional[float], typer.Option("--ratio", help="Keep this fraction of the points.")] = None,
    count: Annotated[Optional[int], typer.Option("--count", help="Keep exactly this many points.")] = None,
    voxel_size: Annotated[Optional[float], typer.Option("--voxel-size", help="Voxel side in metres (voxel).")] = None,
    voxel_mode: Annotated[VoxelMode, typer.Option("--voxel-mode", help="Point kept per voxel: nearest the centre, or first in file order.")] = VoxelMode.nearest,
    radius: Annotated[Optional[float], typer.Option("--radius", "-r", help="IDS density radius in metres (default: 2 mean spacings).")] = None,
    k: Annotated[int, typer.Option("--k", help="IDS: cap on the neighbour count.")] = 16,
    density_dim: Annotated[Optional[str], typer.Option("--density-dim", help="IDS: take N^r from this extra dimension (from filter --density-dim).")] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed for ids/random (same seed, same output).")] = 0,
    jobs: Jobs = 1,
    tile_points: TilePoints = 500_000,
    catalog: CatalogOpt = None,
    resume: ResumeOpt = False,
    executor: ExecutorOpt = ExecutorChoice.local,
    scheduler: SchedulerOpt = "local:2",
    retries: RetriesOpt = 2,
    report: ReportOpt = None,
    force: Force = False,
    tmp_dir: TmpDir = None,
    bounds: BoundsOpt = None,
    polygon: PolygonOpt = None,
    quiet: Quiet = False,
) -> None:
    """Down-sample: inverse-density (the paper's IDS), random, voxel or farthest-point sampling.

    \b
    fgcloud sample city.laz -o quarter.laz --ratio 0.25                 # IDS, exact count
    fgcloud sample city.laz -o thin.laz --method voxel --voxel-size 0.5
    fgcloud sample city.laz -o 1m.laz --method fps --count 1000000
    """
    from fgcloud.runner.stages import sample_config
    from fgcloud.sampling import run_sample

    params = dict(locals())
    cfg = sample_config(params)
    rep = execute("sample", [("sample", params)], inputs, output, catalog=catalog, resume=resume, force=force,
                  tmp_dir=tmp_dir, report=report, tile_points=tile_points, quiet=quiet, executor=executor, scheduler=scheduler,
                  retries=retries, crop=parse_crop(bounds, polygon),
                  single=lambda clouds, progress, merge: run_sample(
                      clouds, output, cfg, jobs=jobs, tile_points=tile_points, force=force, tmp_dir=tmp_dir,
                      progress=progress, report_path=report, merge=merge))
    if rep is None:
        return
    if not quiet:
        say(f"fgcloud sample: {method.value}: kept {rep.kept} of {rep.points_in} points"
            + (f" (IDS density: {rep.density_source})" if rep.density_source else ""))


# -- ground -----------------------------------------------------------------------------------
def ground_dtm_raster(inputs, path: str, resolution: float, cfg, force: bool, tmp_dir):
    """``ground --dtm``: check the GeoTIFF's target now; return the step that writes it after the points (the
    DTM ``fgcloud raster --kind dtm`` gives with the same SMRF or CSF parameters)."""
    from fgcloud.io import open_clouds
    from fgcloud.io.reader import STDIO
    from fgcloud.limits import check as check_ranges
    from fgcloud.raster.geotiff import require_rasterio
    from fgcloud.raster.run import RasterConfig, check_raster_target, describe, run_raster

    check_ranges("ground", {"dtm_resolution": resolution})
    names = expand_inputs(inputs)
    if STDIO in names:
        raise OptionError("--dtm reads the input a second time: give a file, not stdin")
    require_rasterio()
    with open_clouds(names, tmp_dir) as clouds:
        check_raster_target(path, clouds, None, force)

    def write(quiet: bool) -> None:
        with open_clouds(names, tmp_dir) as clouds, stage_progress(2 * sum(c.point_count for c in clouds),
                                                                   quiet) as progress:
            rep = run_raster(clouds, path, RasterConfig(kind="dtm", resolution=resolution, ground=cfg), force=force,
                             progress=progress)
        if not quiet:
            say(f"fgcloud ground --dtm: {describe(rep)}")

    return write


@app.command()
@cli_errors
def ground(
    inputs: Inputs,
    output: Output,
    hag: Annotated[bool, typer.Option("--hag", help="Add a height_above_ground dimension (metres, float32).")] = False,
    hag_as_z: Annotated[bool, typer.Option("--hag-as-z", help="Write the height above the DTM as z (normalised "
                                           "heights, in the file's z unit; ground is classified as without it: "
                                           "add --no-classify to keep every other byte).")] = False,
    classify: Annotated[bool, typer.Option("--classify/--no-classify", help="Set ground points to class 2 (and "
                                           "former ground points to 1).")] = True,
    plateaus: Annotated[bool, typer.Option("--plateaus/--no-plateaus", help="Take flat areas wider than the window "
                                           "that step down on all sides for roofs, not ground.")] = True,
    method: Annotated[GroundMethod, typer.Option("--method", help="smrf, or csf: the cloth simulation filter (the "
                                                 "[csf] extra), often better under forest.")] = GroundMethod.smrf,
    dtm: Annotated[Optional[str], typer.Option("--dtm", help="Also write the DTM as a GeoTIFF (.tif; the [raster] "
                                               "extra); several inputs make one mosaic.")] = None,
    dtm_resolution: Annotated[float, typer.Option("--dtm-resolution", help="The GeoTIFF's cell, metres.")] = 1.0,
    cell: Annotated[Optional[float], typer.Option("--cell", help="DTM cell in metres (default: 1 m, coarser for "
                                                  "sparse clouds).")] = None,
    slope: Annotated[float, typer.Option("--slope", help="SMRF slope (rise over run) of the terrain.")] = 0.15,
    window: Annotated[float, typer.Option("--window", help="SMRF largest object radius, metres.")] = 18.0,
    threshold: Annotated[float, typer.Option("--threshold", help="Metres from the DTM for a point to be ground.")] = 0.5,
    scalar: Annotated[float, typer.Option("--scalar", help="Extra threshold, metres per unit of DTM slope.")] = 1.25,
    keep_classes: Annotated[str, typer.Option("--keep-classes", help="Codes never made ground: noise (7, 18), "
                                              "water (9), bridge deck (17); 'none' for none.")] = "7,9,17,18",
    catalog: CatalogOpt = None,
    resume: ResumeOpt = False,
    executor: ExecutorOpt = ExecutorChoice.local,
    scheduler: SchedulerOpt = "local:2",
    retries: RetriesOpt = 2,
    report: ReportOpt = None,
    force: Force = False,
    tmp_dir: TmpDir = None,
    bounds: BoundsOpt = None,
    polygon: PolygonOpt = None,
    quiet: Quiet = False,
) -> None:
    """Ground points (SMRF on one DTM raster per cloud) and height above ground, streamed.

    \b
    fgcloud ground city.laz -o ground.laz                    # class 2 on ground points
    fgcloud ground city.laz -o hag.laz --hag --no-classify   # only add height_above_ground
    fgcloud ground city.laz -o norm.laz --hag-as-z           # z = height above ground
    fgcloud ground forest.laz -o ground.laz --method csf     # the cloth simulation filter
    fgcloud ground city.laz -o ground.laz --dtm dtm.tif      # and the DTM as a GeoTIFF
    """
    from fgcloud.ground.run import run_ground
    from fgcloud.runner.stages import ground_config

    params = {k: v for k, v in locals().items() if k not in ("dtm", "dtm_resolution")}
    cfg, run = ground_config(params)
    if dtm is not None:  # the GeoTIFF's target is checked before any work, like the point output's
        dtm_raster = ground_dtm_raster(inputs, dtm, dtm_resolution, cfg, force, tmp_dir)
    rep = execute("ground", [("ground", params)], inputs, output, catalog=catalog, resume=resume, force=force,
                  tmp_dir=tmp_dir, report=report, tile_points=500_000, quiet=quiet, executor=executor, scheduler=scheduler,
                  retries=retries, crop=parse_crop(bounds, polygon),
                  single=lambda clouds, progress, merge: run_ground(clouds, output, cfg, run, progress=progress,
                                                                    report_path=report, merge=merge))
    if dtm is not None:
        dtm_raster(quiet)
    if rep is None:
        return
    if not quiet:
        say(f"fgcloud ground: {rep.points} points, {rep.ground} ground; DTM {rep.raster[0]} x {rep.raster[1]} cells "
            f"of {rep.cell:g} m" + (f", {rep.plateau_cells} under roofs wider than the window" if rep.plateau_cells
                                    else ""))


# -- run: several stages in one pass --------------------------------------------------------------
RUN_HELP = """Chain stages in one pass: one decode, one tiling, one write (the same bytes as piping the commands).

\b
fgcloud run IN... -o OUT [run options] STAGE [options] [STAGE [options]]...
fgcloud run city.laz -o labels.laz filter segment
fgcloud run city.laz -o clean.laz ground --hag filter --density-dim nr
fgcloud run --pipeline pipeline.toml city.laz -o labels.laz

STAGE is filter, sample, ground, segment or translate, with the options of the command of that name (see
``fgcloud STAGE --help``), minus the run options, which come before the first stage: -o/--output,
--force, --tmp-dir, --report, --tile-points, -q/--quiet, --bounds, --polygon, --pipeline FILE (a TOML list of
[[stage]] tables: name = "filter", then the options by their long names, e.g. keep_classes = "7,18").
"""


@app.command("run", help=RUN_HELP, context_settings={"allow_extra_args": True, "ignore_unknown_options": True,
                                                     "help_option_names": ["--help", "-h"]})
@cli_errors
def run_cmd(ctx: typer.Context) -> None:
    from fgcloud.runner.pipeline import PipelineOptions, run_pipeline
    from fgcloud.runner.stages import STAGES, make_stage

    opts, stage_args = _run_options(list(ctx.args))
    if opts.pipeline:
        if stage_args:
            raise OptionError("give the stages either on the command line or in --pipeline, not both")
        stage_args = _pipeline_file(opts.pipeline)
    if not stage_args:
        raise OptionError(f"no stage given: add one of {', '.join(STAGES)} and its options after the run options")
    def single(clouds, progress, merge):
        stages = [make_stage(name, params) for name, params in stage_args]
        options = PipelineOptions(tile_points=opts.tile_points, force=opts.force, tmp_dir=opts.tmp_dir,
                                  report=opts.report, merge=merge)
        return run_pipeline(clouds, opts.output, stages, options, progress)

    try:
        rep = execute("run", stage_args, opts.inputs, opts.output, catalog=opts.catalog, resume=opts.resume,
                      force=opts.force, tmp_dir=opts.tmp_dir, report=opts.report, tile_points=opts.tile_points,
                      quiet=opts.quiet, single=single, executor=opts.executor, scheduler=opts.scheduler,
                      retries=opts.retries, crop=parse_crop(opts.bounds, opts.polygon))
    except ImplausibleLabels as exc:
        raise refused(exc, opts.report, opts.force, "run") from None
    if rep is not None and not opts.quiet:
        say(f"fgcloud run: {' -> '.join(n for n, _ in stage_args)}: {rep.points_in} points in, {rep.points_out} out "
            f"in {rep.timings['total']:.1f} s")


@dataclass
class _RunOpts:
    inputs: list
    output: str
    force: bool = False
    tmp_dir: str | None = None
    report: str | None = None
    tile_points: int = 500_000
    quiet: bool = False
    pipeline: str | None = None
    catalog: str | None = None
    resume: bool = False
    executor: str = "local"
    scheduler: str = "local:2"
    retries: int = 2
    bounds: str | None = None
    polygon: str | None = None


def _run_options(args: list[str]) -> tuple[_RunOpts, list[tuple[str, dict]]]:
    """Split ``fgcloud run``'s arguments into the run's own and each stage's, parsed by the stage's
    command so that a stage takes exactly that command's options."""
    from fgcloud.limits import check as check_ranges
    from fgcloud.runner.stages import STAGES

    cut = next((i for i, a in enumerate(args) if a in STAGES), len(args))
    head, rest = args[:cut], args[cut:]
    inputs, output, flags = [], None, {}
    takes = {"-o": "output", "--output": "output", "--tmp-dir": "tmp_dir", "--report": "report",
             "--tile-points": "tile_points", "--pipeline": "pipeline", "--catalog": "catalog",
             "--executor": "executor", "--scheduler": "scheduler", "--retries": "retries", "--bounds": "bounds",
             "--polygon": "polygon"}
    i = 0
    while i < len(head):
        a = head[i]
        key, _, inline = a.partition("=")
        if key in takes:
            if inline:
                value = inline
            elif i + 1 < len(head):
                value = head[i + 1]
                i += 1
            else:
                raise OptionError(f"{key} needs a value")
            if takes[key] == "output":
                output = value
            else:
                flags[takes[key]] = value
        elif a in ("--force",):
            flags["force"] = True
        elif a == "--resume":
            flags["resume"] = True
        elif a in ("-q", "--quiet"):
            flags["quiet"] = True
        elif a.startswith("-") and a != "-":
            raise OptionError(f"{a}: not a run option (-o, --force, --tmp-dir, --report, --tile-points, -q, "
                              f"--pipeline, --catalog, --resume, --executor, --scheduler, --retries, --bounds, "
                              f"--polygon); a stage's "
                              f"options come after its name "
                              f"({', '.join(STAGES)})")
        else:
            inputs.append(a)
        i += 1
    if not inputs:
        raise OptionError("no input given: fgcloud run IN... -o OUT STAGE [options]...")
    if output is None:
        raise OptionError("-o/--output is needed: fgcloud run IN... -o OUT STAGE [options]...")
    try:
        tile_points = int(flags.get("tile_points", 500_000))
    except ValueError:
        raise OptionError(f"--tile-points must be an integer (got {flags['tile_points']!r})") from None
    if flags.get("catalog") not in (None, "per-file", "merge"):
        raise OptionError(f"--catalog must be per-file or merge (got {flags['catalog']!r})")
    if flags.get("executor", "local") not in ("local", "dask"):
        raise OptionError(f"--executor must be local or dask (got {flags['executor']!r})")
    try:
        retries = int(flags.get("retries", 2))
    except ValueError:
        raise OptionError(f"--retries must be an integer (got {flags['retries']!r})") from None
    check_ranges("run", {"tile_points": tile_points, "retries": retries})
    opts = _RunOpts(inputs, output, force=flags.get("force", False), tmp_dir=flags.get("tmp_dir"),
                    report=flags.get("report"), tile_points=tile_points, quiet=flags.get("quiet", False),
                    pipeline=flags.get("pipeline"), catalog=flags.get("catalog"), resume=flags.get("resume", False),
                    executor=flags.get("executor", "local"), scheduler=flags.get("scheduler", "local:2"),
                    retries=retries, bounds=flags.get("bounds"), polygon=flags.get("polygon"))
    stages, current = [], None
    for a in rest:
        if a in STAGES:
            current = [a, []]
            stages.append(current)
        else:
            current[1].append(a)
    return opts, [(name, _stage_params(name, stage_args)) for name, stage_args in stages]


def _stage_params(name: str, args: list[str]) -> dict:
    """``args`` parsed by command ``name``'s own parser (inputs and -o are the run's)."""
    from fgcloud.runner.stages import COMMAND_ONLY, RUN_OPTIONS

    command = typer.main.get_command(app).commands[name]
    for a in args:
        key = a.partition("=")[0]
        for param in command.params:
            if param.name in RUN_OPTIONS and key in param.opts + param.secondary_opts:
                raise OptionError(f"{name} {key}: a run option: give it before the first stage")
    try:
        ctx = command.make_context(name, ["-", "-o", "-", *args])
    except Exception as exc:  # click's usage errors: one line
        message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
        raise OptionError(f"{name}: {message}") from None
    for (stage, option), reason in COMMAND_ONLY.items():
        if stage == name and ctx.params.get(option) not in (None, False):
            raise OptionError(f"{name} --{option} {ctx.params[option]}: {reason}")
    return old_spellings(name, dict(ctx.params), said_by="run")


def _pipeline_file(path: str) -> list[tuple[str, dict]]:
    """``--pipeline FILE.toml``: [[stage]] tables, each a command name and its options by long name."""
    import tomllib

    from fgcloud.runner.stages import STAGES

    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise OptionError(f"--pipeline {path}: cannot read it ({exc})") from None
    tables = doc.get("stage", [])
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise OptionError(f"--pipeline {path}: stage = {tables!r}: the stages are [[stage]] tables, one per stage, "
                          f'each with its name and options (a line [[stage]], then name = "filter", then e.g. '
                          f"radius = 1.5)")
    out = []
    for k, table in enumerate(tables):
        name = table.get("name")
        if name not in STAGES:
            raise OptionError(f"--pipeline {path}: stage {k + 1} needs name = one of {', '.join(STAGES)}")
        command = typer.main.get_command(app).commands[name]
        args = []
        for key, value in table.items():
            if key == "name":
                continue
            param = next((p for p in command.params if p.name == key or p.name == key.replace("-", "_")), None)
            if param is None or not param.opts or not param.opts[0].startswith("-"):
                raise OptionError(f"--pipeline {path}: {name} has no option {key!r}")
            long = next((o for o in param.opts if o.startswith("--")), param.opts[0])
            if isinstance(value, bool):
                if value:
                    args.append(long)
                elif param.secondary_opts:
                    args.append(param.secondary_opts[0])
            else:
                for v in value if isinstance(value, list) else [value]:
                    args += [long, str(v)]
        out.append((name, _stage_params(name, args)))
    if not out:
        raise OptionError(f"--pipeline {path}: no [[stage]] table")
    return out


# -- benchmark --------------------------------------------------------------------------------
class BenchStage(str, Enum):
    all = "all"
    read = "read"
    filter = "filter"
    sample = "sample"
    prepare = "prepare"
    network = "network"
    write = "write"
    total = "total"


@app.command()
@cli_errors
def benchmark(
    stage: Annotated[BenchStage, typer.Option("--stage", help="all (every pipeline stage), one of them, or filter / sample (size sweeps beside Open3D).")] = BenchStage.all,
    inputs: Annotated[Optional[list[Path]], typer.Option("--input", metavar="<file>", help="Input file (repeatable); default: the shipped sample (--stage filter / sample: the BCTS tiles of "
    "../shared/data when there).")] = None,
    points: Annotated[Optional[list[int]], typer.Option("--points", metavar="<int>", help="Sizes to time (replicating the input); repeatable.")] = None,
    repeat: Annotated[int, typer.Option("--repeat", help="Runs per figure (the median is reported).")] = 3,
    peer: Annotated[bool, typer.Option("--peer/--no-peer", help="Time Open3D on the same points when installed.")] = True,
    end_to_end: Annotated[bool, typer.Option("--end-to-end", help="Also time the whole command on a LAZ file.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")] = False,
    plot: Annotated[Optional[Path], typer.Option("--plot", help="sample: write a log-log PNG of time and memory.")] = None,
    force: Force = False,
    weights: Annotated[Optional[str], typer.Option("--weights", "-w", help="Model for the network stages (default: shipped).")] = None,
    device: Annotated[Device, typer.Option("--device")] = Device.auto,
    jobs: NetworkJobs = 0,
    threads: OldThreads = None,
    tile_points: TilePoints = 500_000,
    compile_: Annotated[str, typer.Option("--compile", help="As for segment: auto, on, off (compile time reported "
                                          "apart as warmup_s, outside the network figure).")] = "auto",
    backend: BackendOpt = Backend.auto,
) -> None:
    """Time a stage on real data, beside a peer in the same run: seconds per 10^5 points per stage of
    segmentation; --stage filter / sample: seconds per 10^6 points and ratios to Open3D.

    \b
    fgcloud benchmark                                   # every stage on the shipped sample
    fgcloud benchmark --input city.laz --points 1000000 --json
    fgcloud benchmark --stage filter --points 1000000   # beside Open3D
    """
    from fgcloud.bench.common import SAMPLE, default_inputs
    from fgcloud.limits import check as check_ranges

    threads = network_threads("benchmark", jobs, threads)
    check_ranges("benchmark", {"repeat": repeat, "points": points, "tile_points": tile_points})
    if plot is not None and stage is not BenchStage.sample:
        raise OptionError(f"--plot {plot}: the plot is of the sampling sweep: give --stage sample")
    if stage not in (BenchStage.filter, BenchStage.sample):
        from fgcloud.bench import pipeline

        paths = list(inputs) if inputs else [SAMPLE]
        for p in paths:
            if not p.exists():
                raise OptionError(f"--input {p}: no such file")
        stages = pipeline.STAGES if stage is BenchStage.all else (stage.value,)
        # total: the real command, with its own defaults but for the options given here
        command = [*(["filter"] if "filter" in stages else []), "segment", "--device", device.value, "--jobs",
                   str(threads), "--compile", compile_, "--backend", backend.value,
                   *(["--weights", weights] if weights else [])]
        result = pipeline.run(paths, points[0] if points else None, stages, weights=weights, device=device.value,
                              threads=threads, tile_points=tile_points, peer=peer, repeat=repeat, compile=compile_,
                              backend=backend.value, command=command)
        if as_json:
            sys.stdout.write(strict_json(result))
        else:
            from fgcloud.cli.render import render_pipeline

            render_pipeline(result)
        return
    paths = list(inputs) if inputs else default_inputs()
    for p in paths:
        if not p.exists():
            raise OptionError(f"--input {p}: no such file")
    _check_plot(plot, paths, force)
    sizes = list(points) if points else [100_000, 1_000_000]
    if stage is BenchStage.filter:
        from fgcloud.bench import filter as bench

        result = bench.run(paths, sizes, repeat=repeat, peer=peer, end_to_end=end_to_end)
    else:
        from fgcloud.bench import sample as bench_sample

        result = bench_sample.run(paths, sizes, repeat=repeat, peer=peer)
        if plot is not None:
            _write_png(plot, bench_sample.plot_png(result), force)
    if as_json:
        sys.stdout.write(strict_json(result))
    else:
        from fgcloud.cli.render import render_benchmark

        render_benchmark(result)


# -- segment / train / evaluate ---------------------------------------------------------------
@app.command()
@cli_errors
def segment(
    inputs: Inputs,
    output: Output,
    weights: Annotated[Optional[str], typer.Option("--weights", "-w", help=f"Checkpoint, an .onnx from fgcloud export, or a shipped model's name ({', '.join(PRETRAINED)}; default: {DEFAULT_MODEL}).")] = None,
    device: Annotated[Device, typer.Option("--device", help="auto picks CUDA when available.")] = Device.auto,
    jobs: NetworkJobs = 0,
    threads: OldThreads = None,
    write: Annotated[WriteMode, typer.Option("--write", help="Overwrite classification, or add a pred_class extra dimension.")] = WriteMode.classification,
    probabilities: Annotated[bool, typer.Option("--probabilities", help="Add confidence and per-class probability extra dimensions.")] = False,
    min_confidence: Annotated[float, typer.Option("--min-confidence", help="Only overwrite where the model's confidence is at least this.")] = 0.0,
    keep_classes: Annotated[str, typer.Option("--keep-classes", help="Leave points of these codes untouched (the "
                                              "network has no noise class); 'none' relabels every point.")] = "7,18",
    split_vegetation: Annotated[bool, typer.Option("--split-vegetation/--no-split-vegetation", help="Vegetation as 3/4/5 by height above predicted ground.")] = True,
    halo: Annotated[float, typer.Option("--halo", help="Context margin around each tile, metres.")] = 10.0,
    workers: Annotated[Optional[int], typer.Option("--workers", hidden=True, help="Deprecated: CPU threads "
                                                   "preparing upcoming tiles (0: none; default 1).")] = None,
    prefetch: Annotated[int, typer.Option("--prefetch", help="Prepared tiles kept ready ahead of the network.")] = 2,
    batch_points: Annotated[int, typer.Option(
        "--batch-points", help="Run consecutive tiles as one batch up to this many points (-1: 2e6 on CUDA, "
        "off on CPU; 0: off). Same labels either way.")] = -1,
    compile_: Annotated[str, typer.Option(
        "--compile", help="torch.compile the first two FG-Conv layers: on, off, or auto (off where the model's "
        "FG-Convs run as fgcloud's compiled CPU kernel, as the shipped one's do: faster than torch.compile and no "
        "10-40 s compile; else on for CPU files of 2e6+ points).")] = "auto",
    dim_prefix: Annotated[str, typer.Option("--dim-prefix", help="Prefix for the added dimensions' names "
                                            "(pred_class, confidence, prob_*), when the input already has them.")] = "",
    backend: BackendOpt = Backend.auto,
    tile_points: TilePoints = 500_000,
    catalog: CatalogOpt = None,
    resume: ResumeOpt = False,
    executor: ExecutorOpt = ExecutorChoice.local,
    scheduler: SchedulerOpt = "local:2",
    retries: RetriesOpt = 2,
    report: ReportOpt = None,
    force: Force = False,
    tmp_dir: TmpDir = None,
    bounds: BoundsOpt = None,
    polygon: PolygonOpt = None,
    preview: Annotated[Optional[str], typer.Option("--preview", metavar="PNG", help="Also write a top-down PNG of "
                                                   "the labels (fgcloud preview --by class of the output).")] = None,
    strict: Annotated[bool, typer.Option("--strict", help="Implausible labels (one class nearly everywhere, or labels "
                                         "against the DTM: see docs/model.md) are an error, exit 3, nothing written; "
                                         "without it, a warning.")] = False,
    quiet: Quiet = False,
) -> None:
    """Semantic segmentation with FG-Net, streamed in tiles; labels written back, every attribute kept.

    \b
    fgcloud segment city.laz -o labels.laz                  # shipped weights, CUDA if available
    fgcloud segment city.laz -o labels.laz --write extra-dim --probabilities
    fgcloud filter city.laz -o - | fgcloud segment - -o labels.laz
    fgcloud segment tiles/ -o labelled/ --executor dask --scheduler tcp://host:8786
    fgcloud segment city.laz -o labels.laz --preview labels.png --bounds 652000,6862000,652500,6862500
    """
    from fgcloud.inference.segment import run_segment
    from fgcloud.runner.stages import segment_config

    params = old_spellings("segment", dict(locals()))
    params.pop("preview")
    run = segment_config(params)
    if preview is not None:
        _check_preview(preview, inputs, output, report, force)
    try:
        rep = execute("segment", [("segment", params)], inputs, output, catalog=catalog, resume=resume, force=force,
                      tmp_dir=tmp_dir, report=report, tile_points=tile_points, quiet=quiet, executor=executor,
                      scheduler=scheduler, retries=retries, crop=parse_crop(bounds, polygon),
                      single=lambda clouds, progress, merge: run_segment(clouds, output, run, progress=progress,
                                                                         report_path=report, merge=merge))
    except ImplausibleLabels as exc:
        raise refused(exc, report, force, "segment") from None
    if preview is not None:
        drawn = [output] if rep is not None else sorted(str(p) for p in Path(output).iterdir()
                                                        if p.suffix.lower() in (".las", ".laz", ".ply"))
        labels = f"{dim_prefix}pred_class" if _v(write) == "extra-dim" else "classification"
        _write_preview(drawn, preview, "class", 2048, force, quiet, "segment", class_dim=labels)
    if rep is None:
        return
    if not quiet:
        say(f"fgcloud segment: {segment_summary(rep)}")


def segment_summary(rep) -> str:
    """The run in one line: points, tiles, where it ran, time (per 10^5 points when there were points), and
    the model's loading apart: a fixed cost, which per point would make a small file look slow."""
    t = rep.timings
    where = f"on {rep.device} ({rep.backend})"
    load = f"; model load {t['load_model']:.1f} s" if "load_model" in t else ""
    if not rep.points:
        return f"0 points: nothing to segment, the output is empty ({where}, {t['total']:.1f} s{load})"
    per = 1e5 / rep.points
    return (f"{rep.points:,} points in {rep.tiles} tile{'' if rep.tiles == 1 else 's'} {where}: {t['total']:.1f} s "
            f"({t['total'] * per:.3f} s per 1e5 points; network {t.get('network', 0.0) * per:.3f}){load}")


def refused(exc: ImplausibleLabels, report, force: bool, command: str) -> ImplausibleLabels:
    """``--strict`` stopped the run: the labelled output is not written, but ``--report`` is (what the
    cloud looked like, the guard's figures, the remedy), and the error is one short line pointing to it."""
    detail = getattr(exc, "detail", None)
    if detail is None:
        return exc
    if report is not None and getattr(exc, "report", None) is not None:
        from fgcloud.io.writer import OutputSet

        with OutputSet(force) as outputs:
            outputs.add_text(report, strict_json(exc.report))
    verdict = getattr(exc, "verdict", None) or {}
    shares = verdict.get("shares") or {}
    if shares and verdict.get("failed"):  # the gist: the class that took the file, how many checks failed
        top = max(shares, key=shares.get)
        n = len(verdict["failed"])
        detail = (f"{detail.partition(': implausible labels')[0]}: implausible labels: {shares[top]:.0%} {top} "
                  f"({n} failed check{'s' if n > 1 else ''})")
    line = short_line(f"fgcloud {command}: error: ", detail, report, tail="; nothing written (--strict)")
    more = f" (figures and remedy in {Path(report).name})" if report is not None else ""
    if more and "(whole in" not in line and len(line + more) <= LINE_WIDTH:
        line += more
    return ImplausibleLabels(line.removeprefix(f"fgcloud {command}: error: "))


def _check_preview(preview: str, inputs: list[str], output: str, report: Path | None, force: bool) -> None:
    """--preview with the run's other outputs, before any work (-o is checked where it is written: a
    file, or a catalog's folder, so here it is only kept apart from the others)."""
    from fgcloud.io.writer import Target, check_outputs
    from fgcloud.preview import check_png_target

    check_png_target(preview, stdout=False)
    if output == "-":
        raise OptionError("--preview needs -o FILE (it draws the written output, which -o - does not keep)")
    targets = [Target(preview, "--preview", "png")]
    if report is not None:
        targets.append(Target(str(report), "--report", "report"))
    check_outputs(targets, expand_inputs(inputs), force, beside=[output])


def _write_preview(files: list[str], target: str, by: str, size: int, force: bool, quiet: bool, command: str,
                   crop=None, tmp_dir: str | None = None, class_dim: str = "classification") -> None:
    from fgcloud.io import open_clouds
    from fgcloud.io.writer import OutputSet, Target, check_outputs
    from fgcloud.preview import render

    with open_clouds(files, tmp_dir, crop=crop, skip_outside=len(files) > 1) as clouds:
        check_outputs([Target(target, "" if command == "preview" else "--preview", "png")], clouds, force)
        if crop is not None and not sum(c.point_count for c in clouds):
            raise InputError(clouds[0].warnings[-1] if len(clouds) == 1 else
                             f"no point of the {len(clouds)} inputs lies inside {crop.describe()}")
        with stage_progress(sum(c.point_count for c in clouds), quiet) as progress:
            png = render(clouds, by=by, size=size, progress=progress, class_dim=class_dim)
        with OutputSet(force) as outputs:
            outputs.add_bytes(target, png)
    if not quiet and target != "-":
        say(f"fgcloud {command}: preview by {by} into {target}")


# -- preview ----------------------------------------------------------------------------------
class PreviewBy(str, Enum):
    class_ = "class"
    height = "height"
    intensity = "intensity"


@app.command()
@cli_errors
def preview(
    inputs: Inputs,
    output: Annotated[str, typer.Option("-o", "--output", help="The PNG to write ('-' for stdout).")],
    by: Annotated[PreviewBy, typer.Option("--by", help="Colour by the top point's class (ASPRS colours, legend), "
                                          "its height, or the pixel's mean intensity.")] = PreviewBy.class_,
    size: Annotated[int, typer.Option("--size", help="Pixels along the longer side of the raster.")] = 2048,
    bounds: BoundsOpt = None,
    polygon: PolygonOpt = None,
    force: Force = False,
    tmp_dir: TmpDir = None,
    quiet: Quiet = False,
) -> None:
    """A top-down PNG of a file or a catalog (one mosaic), streamed: memory is the raster, not the points.

    \b
    fgcloud preview labels.laz -o labels.png                 # classes, with a legend
    fgcloud preview tiles/ -o mosaic.png --by height --size 4096
    fgcloud preview city.laz -o - --by intensity --bounds 652000,6862000,652500,6862500 > part.png
    """
    from fgcloud.limits import check as check_ranges
    from fgcloud.preview import check_png_target

    check_ranges("preview", {"size": size})
    check_png_target(output)
    crop = parse_crop(bounds, polygon)
    _write_preview(expand_inputs(inputs), output, _v(by), size, force, quiet, "preview", crop=crop, tmp_dir=tmp_dir)


@app.command()
@cli_errors
def train(
    config: Annotated[Path, typer.Option("--config", "-c", help="TOML training config (data, split, classes, model, epochs).")],
    init: Annotated[Optional[str], typer.Option("--init", help="Start from these weights (fine-tuning).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from out_dir/last.pt.")] = False,
    label_fraction: Annotated[Optional[float], typer.Option("--label-fraction", help="Train on this random fraction of the labels.")] = None,
    epochs: Annotated[Optional[int], typer.Option("--epochs", help="Override the config's epochs.")] = None,
    out_dir: Annotated[Optional[str], typer.Option("--out", help="Override the config's out_dir.")] = None,
    device: Annotated[Device, typer.Option("--device", help="auto picks CUDA when available.")] = Device.auto,
    force: Force = False,
) -> None:
    """Train FG-Net on labelled files; checkpoints (weights + config + class map) in out_dir.

    \b
    fgcloud train --config configs/multi-country.toml            # the default weights' recipe (then -ft.toml)
    fgcloud train --config configs/multi-country.toml --resume   # continue from out_dir/last.pt, exactly
    fgcloud train --config my.toml --init fgnet-v0-ign --epochs 10 --out runs/finetune
    """
    from fgcloud.inference.predict import resolve_device
    from fgcloud.training.trainer import load_config
    from fgcloud.training.trainer import train as run_train

    if not config.exists():
        raise OptionError(f"--config {config}: no such file")
    cfg = load_config(config, {"label_fraction": label_fraction, "epochs": epochs, "out_dir": out_dir})
    run_train(cfg, init=init, resume=resume, force=force, device=resolve_device(device.value), log=say)


@app.command(name="export")
@cli_errors
def export_cmd(
    output: Annotated[str, typer.Option("--output", "-o", metavar="MODEL", help="The exported file: *.onnx (onnx), "
                                        "*.pt, *.ts or *.torchscript (torchscript).")],
    format_: Annotated[ExportFormat, typer.Option("--format", help="onnx (onnxruntime, C++, GPU servers) or "
                                                  "torchscript (torch.jit.load, libtorch).")] = ExportFormat.onnx,
    weights: Annotated[Optional[str], typer.Option("--weights", "-w", help="Checkpoint or a shipped model's name "
                                                   f"(default: {DEFAULT_MODEL}).")] = None,
    force: Force = False,
    quiet: Quiet = False,
) -> None:
    """Export the network for other runtimes: one prepared tile of any size in, per-point logits out.

    The file's metadata holds the class map, feature set, model config and fgcloud version
    (docs/export.md has the inputs, and how to prepare them without fgcloud's model code).

    \b
    fgcloud export -o fgnet.onnx                         # the shipped weights, for onnxruntime
    fgcloud segment city.laz -o labels.laz --weights fgnet.onnx
    fgcloud export --format torchscript -w runs/x/final.pt -o fgnet.ts
    """
    from fgcloud.inference.backends import export_model
    from fgcloud.models.pretrained import resolve_weights

    done = export_model(resolve_weights(weights), format_.value, output, force)
    if not quiet:
        meta = done["metadata"]
        say(f"fgcloud export: {meta['weights']} -> {done['file']} ({done['format']}, {done['bytes'] / 1e6:.1f} MB, "
            f"{done['seconds']:.1f} s; classes {', '.join(meta['class_map']['names'])})")


@app.command()
@cli_errors
def evaluate(
    files: Annotated[list[str], typer.Argument(metavar="FILE", help="Labelled LAS/LAZ/PLY files, folders or quoted globs.")],
    weights: Annotated[Optional[str], typer.Option("--weights", "-w", help=f"Checkpoint, an .onnx export or a shipped model's name (default: {DEFAULT_MODEL}).")] = None,
    device: Annotated[Device, typer.Option("--device")] = Device.auto,
    as_json: Annotated[bool, typer.Option("--json", help="Print oa, miou, per_class, confusion as JSON.")] = False,
    plot: Annotated[Optional[Path], typer.Option("--plot", help="Write the confusion matrix as a PNG.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing --plot.")] = False,
    source: Annotated[Optional[str], typer.Option("--source", help="The files' class codes: asprs (default: the "
                                                  "model's own class map; the shipped ones also read IGN's 67 as "
                                                  "building), ign (67 = building, 64-66 ignored), ahn (1 ignored, "
                                                  "26 = bridge), ground (only 2 scored).")] = None,
    protocol: Annotated[Optional[ProtocolName], typer.Option(
        "--protocol", help="Score as a benchmark does (files from fgcloud convert; docs/datasets.md): its classes "
        "and metrics, e.g. semantickitti: mIoU over the 19 classes, 0 ignored.")] = None,
    tile_points: TilePoints = 500_000,
    bounds: BoundsOpt = None,
    polygon: PolygonOpt = None,
    backend: BackendOpt = Backend.auto,
) -> None:
    """OA, mIoU, per-class IoU and the confusion matrix against the files' own classes, pooled and per file.

    \b
    fgcloud evaluate val/*.laz --weights runs/x/final.pt --json --plot confusion.png
    fgcloud evaluate ahn.laz --source ahn       # AHN codes: 1 is not a class, 26 is bridge
    fgcloud evaluate 'val/*.laz' --bounds 652000,6862000,652500,6862500   # a quoted glob, a crop
    fgcloud evaluate data/semantickitti/sequences/08/*.laz --weights runs/semantickitti/final.pt --protocol semantickitti
    """
    from fgcloud.evaluation import protocols
    from fgcloud.evaluation.metrics import evaluate_clouds
    from fgcloud.inference.backends import load_network
    from fgcloud.inference.predict import resolve_device
    from fgcloud.io import open_clouds
    from fgcloud.limits import check as check_ranges
    from fgcloud.models.pretrained import resolve_weights

    check_ranges("evaluate", {"tile_points": tile_points})
    crop = parse_crop(bounds, polygon)
    files = expand_inputs(files)  # folders and quoted globs, as every command takes them
    _check_plot(plot, files, force)
    proto = protocols.protocol(protocol.value) if protocol else None
    if proto and source not in (None, proto.dataset):
        raise OptionError(f"--source {source}: --protocol {proto.name} reads the files' {proto.dataset} codes")
    source = proto.dataset if proto else source or "asprs"
    dev = resolve_device(device.value)
    with open_clouds(files, crop=crop, skip_outside=len(files) > 1) as clouds:
        # the inputs are checked first: a checkpoint on --backend onnx takes ~20 s to export
        model, class_map, state = load_network(resolve_weights(weights), dev, backend.value)
        class_map.for_source(source)  # refuse an unknown source before any work
        if proto:
            protocols.check_classes(proto, class_map.names)
        if crop is not None:
            clouds = [c for c in clouds if c.point_count] or clouds[:1]  # files with no point inside score nothing
        res = evaluate_clouds(model, class_map, clouds, sources=[source] * len(clouds), tile_points=tile_points,
                              device=dev, ground=(state.get("inputs") or {}).get("ground"))
        if res["points"]:
            warn(clouds, "evaluate")
    if res["points"] == 0:
        raise InputError(f"{', '.join(files)}: no labelled points: none of the files' classes is in the model's "
                         f"class map ({', '.join(str(c) for c in sorted(class_map.codes))})")
    if proto:
        res["protocol"] = protocols.apply(proto, res)
    if plot:
        from fgcloud.cli.render import plot_confusion

        _write_png(plot, plot_confusion(res), force)
    if as_json:
        sys.stdout.write(strict_json(res))
    else:
        from fgcloud.cli.render import render_protocol, render_scores

        render_scores(res)
        if proto:
            render_protocol(res["protocol"])


def _check_plot(plot: Path | None, inputs: list, force: bool) -> None:
    """--plot is checked as every output is, before any work."""
    from fgcloud.io.writer import Target, check_outputs

    if plot is None:
        return
    if str(plot) == "-":
        raise OptionError("--plot -: the plot is a file; stdout carries the results")
    check_outputs([Target(str(plot), "--plot", "png")], inputs, force)


def _write_png(target: Path, png: bytes, force: bool) -> None:
    """A plot committed as every output is: a temporary file beside it, moved onto it when complete."""
    from fgcloud.io.writer import OutputSet

    with OutputSet(force) as outputs:
        outputs.add_bytes(target, png)


#: each command in ``fgcloud --help``'s listing, whole (click would cut its first sentence to the width left)
SHORT_HELP = {
    "stats": "Count, bounds, CRS, density, classes of each file.",
    "convert": "Benchmark datasets (SemanticKITTI, S3DIS and others) to LAS/LAZ.",
    "raster": "A DTM, DSM, CHM, density or class GeoTIFF.",
    "translate": "Convert formats, select points, reproject.",
    "filter": "Classify or remove noise (low points, birds, clusters).",
    "sample": "Down-sample: inverse density, random, voxel, FPS.",
    "ground": "Ground points (SMRF) and height above ground.",
    "run": "Chain stages in one pass (one decode, one write).",
    "benchmark": "Time each stage, and the whole command.",
    "segment": "Semantic segmentation with FG-Net.",
    "preview": "A top-down PNG of a file or a catalog.",
    "train": "Train FG-Net on labelled files.",
    "export": "Export the network to ONNX or TorchScript.",
    "evaluate": "OA, mIoU and the confusion matrix against labels.",
}
for _info in app.registered_commands:
    _name = _info.name or _info.callback.__name__.removesuffix("_cmd").replace("_", "-")
    if _info.short_help is None and _name in SHORT_HELP:
        _info.short_help = SHORT_HELP[_name]


def _quiet_libraries() -> None:
    """Library log lines (laspy warns about its own repairs) would break the one-line rule."""
    import logging
    import warnings

    logging.getLogger("laspy").setLevel(logging.CRITICAL)
    # numpy's multi-line RuntimeWarnings (overflow in a cast of a corrupt file's values) are not
    # messages for a user; every problem fgcloud finds is reported as its own one-line error
    warnings.simplefilter("ignore", RuntimeWarning)
    # torch.compile's caches go under fgcloud's own cache folder, not into $TMPDIR
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "fgcloud"
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(cache / "inductor"))
    os.environ.setdefault("TRITON_CACHE_DIR", str(cache / "triton"))


def main() -> None:
    """Console entry point."""
    os.environ["RUST_BACKTRACE"] = "0"  # a lazrs panic must not print a Rust backtrace
    _quiet_libraries()
    install_signal_handlers()
    try:
        code = app(standalone_mode=False)
        if code == 130 and stop_signal() == signal.SIGINT:
            # Typer turns a KeyboardInterrupt raised outside the command's body (a Ctrl-C that lands
            # while it parses options, or just after a catalog's last file) into a silent 130
            _interrupted(signal.SIGINT, "Ctrl-C")
    except (KeyboardInterrupt, typer.Abort, Interrupted) as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else 2
        _interrupted(signum, "Ctrl-C" if signum == 2 else f"signal {exc}")
    except (BrokenPipeError, StdoutClosed):
        # the reader of stdout went away (``| head``): stop quietly, as other tools do
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(141)
    except Exception as exc:
        # usage errors (typer vendors click, so match on the interface, not the class)
        if hasattr(exc, "show") and isinstance(getattr(exc, "exit_code", None), int):
            exc.show(file=sys.stderr)
            _done()
            sys.exit(exc.exit_code)
        raise
    _done()
    sys.exit(code if isinstance(code, int) else 0)


def _interrupted(signum: int, name: str) -> None:
    """One line for a run stopped by a signal, saying what it left, and exit 128 + signal."""
    from fgcloud import signals

    done = signals.files_committed
    say(f"fgcloud: interrupted ({name}); " + (f"{done} file{'s were' if done > 1 else ' was'} written before it, "
                                              "each whole and in the output "
                                              "folder's manifest (--resume goes on from there)" if done else
                                              "no output was written"))
    _done()
    sys.exit(128 + signum)


def _done() -> None:
    """The run is over (its outputs committed or removed): a stop signal arriving while the
    interpreter shuts down must not turn the exit code into 130."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
