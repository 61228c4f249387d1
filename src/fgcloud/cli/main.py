"""The ``fgcloud`` command line: thin commands over library functions.

Each command parses options, builds a config, calls one library function and renders its
report. Errors raised as FgcloudError become a one-line message on stderr and exit code 2;
data goes to stdout (``-o -``, ``stats --json``), everything else to stderr.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from fgcloud import __version__
from fgcloud.cli.progress import say, stage_progress
from fgcloud.errors import FgcloudError, OptionError

app = typer.Typer(
    name="fgcloud",
    help="FG-Net noise filtering, inverse-density sampling and segmentation for huge LiDAR files.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

Inputs = Annotated[list[str], typer.Argument(help="Input LAS/LAZ/PLY files ('-' for stdin); several are one cloud.")]
Output = Annotated[str, typer.Option("-o", "--output", help="Output file ('-' for stdout), or a folder for several inputs.")]
Force = Annotated[bool, typer.Option("--force", help="Overwrite an existing output.")]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars.")]
Jobs = Annotated[int, typer.Option("--jobs", "-j", help="Worker processes over tiles (-1: one per core).")]
TilePoints = Annotated[int, typer.Option("--tile-points", help="Maximum core points per tile.")]
TmpDir = Annotated[Optional[str], typer.Option("--tmp-dir", help="Folder for spill files (default: system temp).")]
ReportOpt = Annotated[Optional[Path], typer.Option("--report", help="Write a JSON report (config, counts, timings).")]


def cli_errors(fn):
    """Turn an FgcloudError into a one-line message on stderr and its exit code (2)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except FgcloudError as exc:
            say(f"fgcloud {fn.__name__.removesuffix('_cmd')}: error: {exc}")
            raise typer.Exit(exc.exit_code) from None

    return wrapper


def _version(value: bool) -> None:
    if value:
        typer.echo(f"fgcloud {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")] = False,
) -> None:
    """fgcloud: batch processing of LAS/LAZ/PLY point clouds."""


def _write_report(path: Path | None, report: dict) -> None:
    if path is None:
        return
    if not path.parent.exists():
        raise OptionError(f"--report {path}: folder {path.parent} does not exist")
    tmp = path.with_name(f".{path.name}.part")
    tmp.write_text(json.dumps(report, indent=2, default=str) + "\n")
    os.replace(tmp, path)


# -- stats ------------------------------------------------------------------------------------
@app.command()
@cli_errors
def stats(
    files: Annotated[list[str], typer.Argument(help="LAS/LAZ/PLY files ('-' for stdin).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON document (a list, one object per file).")] = False,
    duplicates: Annotated[bool, typer.Option("--duplicates/--no-duplicates", help="Count exact XYZ duplicates.")] = True,
) -> None:
    """Point count, bounds, CRS, density, classes, returns, attribute ranges of each file (streamed)."""
    from fgcloud.io import open_cloud
    from fgcloud.stats import file_stats

    results, failed = [], 0
    for name in files:
        try:
            cloud = open_cloud(name)
            try:
                results.append(file_stats(cloud, duplicates=duplicates))
            finally:
                cloud.close()
        except FgcloudError as exc:
            failed += 1
            say(f"fgcloud stats: error: {exc}")
    if as_json:
        sys.stdout.write(json.dumps(results, indent=2) + "\n")
    else:
        from fgcloud.cli.render import render_stats

        for r in results:
            render_stats(r)
    if failed:
        say(f"fgcloud stats: {failed} of {len(files)} files failed")
        raise typer.Exit(2)


# -- filter -----------------------------------------------------------------------------------
class ActionChoice(str, Enum):
    remove = "remove"
    classify = "classify"
    withhold = "withhold"


class Statistic(str, Enum):
    point = "point"
    pair = "pair"


@app.command("filter")
@cli_errors
def filter_cmd(
    inputs: Inputs,
    output: Output,
    radius: Annotated[str, typer.Option("--radius", "-r", help="Ball radius in metres, or 'auto' (4 mean spacings).")] = "auto",
    min_neighbors: Annotated[int, typer.Option("--min-neighbors", help="Omega: at most this many neighbours = isolated.")] = 2,
    sigma: Annotated[float, typer.Option("--sigma", "-m", help="m: reject mean distances outside mu +- m sigma.")] = 4.0,
    k: Annotated[int, typer.Option("--k", help="Cap on neighbours per point (the k nearest within r).")] = 16,
    upper_only: Annotated[bool, typer.Option("--upper-only", help="One-sided test (reject only d > mu + m sigma).")] = False,
    statistic: Annotated[Statistic, typer.Option("--statistic", help="mu/sigma over per-point means or over all pairs (Eqs. 1-2).")] = Statistic.point,
    action: Annotated[ActionChoice, typer.Option("--action", help="remove, classify (noise class) or withhold (flag).")] = ActionChoice.remove,
    noise_class: Annotated[str, typer.Option("--noise-class", help="7, 18, or auto (7 below the neighbourhood, 18 above).")] = "auto",
    rejected: Annotated[Optional[str], typer.Option("--rejected", help="Write removed points to this file.")] = None,
    density_dim: Annotated[Optional[str], typer.Option("--density-dim", help="Add the neighbour count N^r as an extra dimension of this name.")] = None,
    jobs: Jobs = 1,
    tile_points: TilePoints = 500_000,
    report: ReportOpt = None,
    force: Force = False,
    tmp_dir: TmpDir = None,
    quiet: Quiet = False,
) -> None:
    """Remove (or classify/withhold) noise and outliers: the paper's radius + Gaussian filter, exact across tiles."""
    from fgcloud.filtering import Action, FilterConfig, FilterRun, run_filter
    from fgcloud.io import open_clouds

    base = dict(min_neighbors=min_neighbors, sigma=sigma, k=k, two_sided=not upper_only, statistic=statistic.value)
    auto = radius.strip().lower() == "auto"
    cfg = None
    if not auto:
        try:
            r = float(radius)
        except ValueError:
            raise OptionError(f"--radius must be a number of metres or 'auto' (got {radius!r})") from None
        cfg = FilterConfig(radius=r, **base)
    else:
        FilterConfig(**base)  # validate the other options before any reading
    run = FilterRun(action=Action(action.value), noise_class=noise_class, rejected=rejected, density_dim=density_dim,
                    jobs=jobs, tile_points=tile_points, force=force, tmp_dir=tmp_dir)
    run.noise_code()
    with open_clouds(inputs) as clouds:
        total = sum(c.point_count for c in clouds)
        with stage_progress(total, quiet) as progress:
            rep = run_filter(clouds, output, cfg, run, radius_auto=auto, base_cfg=base, progress=progress)
    summary = {
        "points_in": rep.points_in, "kept": rep.kept, "rejected": rep.rejected,
        "rejected_isolated": rep.rejected_isolated, "rejected_gaussian": rep.rejected_gaussian,
        "action": run.action.value, "config": rep.config, "radius_auto": rep.radius_auto,
        "density_per_m2": rep.density_per_m2, "model": rep.model, "tiles": rep.tiles,
        "jobs": jobs, "tile_points": tile_points, "timings_s": rep.timings, "inputs": inputs, "outputs": rep.outputs,
    }
    _write_report(report, summary)
    if not quiet:
        say(
            f"fgcloud filter: {rep.points_in} points, kept {rep.kept}, rejected {rep.rejected} "
            f"({rep.rejected_isolated} isolated, {rep.rejected_gaussian} outside mu+-{sigma:g} sigma); "
            f"r = {rep.config['radius']:.3f} m, mu = {rep.model['mu']:.4f}, sigma = {rep.model['sigma']:.4f}",
        )


# -- sample -----------------------------------------------------------------------------------
class Method(str, Enum):
    ids = "ids"
    random = "random"
    voxel = "voxel"
    fps = "fps"


class VoxelMode(str, Enum):
    nearest = "nearest"
    first = "first"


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
    report: ReportOpt = None,
    force: Force = False,
    tmp_dir: TmpDir = None,
    quiet: Quiet = False,
) -> None:
    """Down-sample: inverse-density (the paper's IDS), random, voxel or farthest-point sampling."""
    from fgcloud.io import open_clouds
    from fgcloud.sampling import SampleConfig, run_sample

    cfg = SampleConfig(method=method.value, count=count, ratio=ratio, voxel_size=voxel_size, radius=radius, k=k,
                       seed=seed, voxel_mode=voxel_mode.value, density_dim=density_dim)
    with open_clouds(inputs) as clouds:
        total = sum(c.point_count for c in clouds)
        with stage_progress(total, quiet) as progress:
            rep = run_sample(clouds, output, cfg, jobs=jobs, tile_points=tile_points, force=force, tmp_dir=tmp_dir,
                             progress=progress)
    summary = {"points_in": rep.points_in, "kept": rep.kept, "config": rep.config, "radius": rep.radius,
               "density_source": rep.density_source, "tiles": rep.tiles, "tile_independent": rep.tile_independent,
               "jobs": jobs, "tile_points": tile_points, "timings_s": rep.timings, "inputs": inputs,
               "outputs": rep.outputs}
    _write_report(report, summary)
    if not quiet:
        say(f"fgcloud sample: {method.value}: kept {rep.kept} of {rep.points_in} points"
            + (f" (IDS density: {rep.density_source})" if rep.density_source else ""))


# -- benchmark --------------------------------------------------------------------------------
class BenchStage(str, Enum):
    filter = "filter"
    sample = "sample"


@app.command()
@cli_errors
def benchmark(
    stage: Annotated[BenchStage, typer.Option("--stage", help="Stage to time.")] = BenchStage.filter,
    inputs: Annotated[Optional[list[Path]], typer.Option("--input", help="Input file(s); default: BCTS tiles or the sample.")] = None,
    points: Annotated[Optional[list[int]], typer.Option("--points", help="Sizes to time (replicating the input); repeatable.")] = None,
    repeat: Annotated[int, typer.Option("--repeat", help="Runs per figure (the median is reported).")] = 3,
    peer: Annotated[bool, typer.Option("--peer/--no-peer", help="Time Open3D on the same points when installed.")] = True,
    end_to_end: Annotated[bool, typer.Option("--end-to-end", help="Also time the whole command on a LAZ file.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")] = False,
    plot: Annotated[Optional[Path], typer.Option("--plot", help="sample: write a log-log PNG of time and memory.")] = None,
) -> None:
    """Time a stage on real data, beside a peer in the same run; seconds per 10^6 points and ratios."""
    from fgcloud.bench.common import default_inputs

    paths = list(inputs) if inputs else default_inputs()
    for p in paths:
        if not p.exists():
            raise OptionError(f"--input {p}: no such file")
    sizes = list(points) if points else [100_000, 1_000_000]
    if stage is BenchStage.filter:
        from fgcloud.bench import filter as bench

        result = bench.run(paths, sizes, repeat=repeat, peer=peer, end_to_end=end_to_end)
    else:
        from fgcloud.bench import sample as bench_sample

        result = bench_sample.run(paths, sizes, repeat=repeat, peer=peer, plot=str(plot) if plot else None)
    if as_json:
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
    else:
        from fgcloud.cli.render import render_benchmark

        render_benchmark(result)


# -- commands not built yet -------------------------------------------------------------------
def _not_built(name: str, issue: str) -> None:
    raise FgcloudError(f"'fgcloud {name}' is not implemented yet ({issue}); nothing was done")


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
@cli_errors
def segment() -> None:
    """FG-Net semantic segmentation streamed in tiles (not built yet)."""
    _not_built("segment", "see the segment issue")


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
@cli_errors
def train() -> None:
    """Train FG-Net (not built yet)."""
    _not_built("train", "see the train/evaluate issue")


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
@cli_errors
def evaluate() -> None:
    """Evaluate a model: OA, mIoU, confusion matrix (not built yet)."""
    _not_built("evaluate", "see the train/evaluate issue")


def main() -> None:
    """Console entry point."""
    os.environ["RUST_BACKTRACE"] = "0"  # a lazrs panic must not print a Rust backtrace
    try:
        code = app(standalone_mode=False)
    except (KeyboardInterrupt, typer.Abort):
        say("fgcloud: interrupted; no output was written")
        sys.exit(130)
    except Exception as exc:
        # usage errors (typer vendors click, so match on the interface, not the class)
        if hasattr(exc, "show") and isinstance(getattr(exc, "exit_code", None), int):
            exc.show(file=sys.stderr)
            sys.exit(exc.exit_code)
        raise
    sys.exit(code if isinstance(code, int) else 0)
