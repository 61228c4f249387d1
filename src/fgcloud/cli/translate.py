"""``fgcloud translate``: convert, select and reproject, a thin command over ``fgcloud.translate``.

Registered on the app by ``cli/main.py`` importing this module; catalogs, resume, Dask and crops go
through ``execute`` as for every other command.
"""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from fgcloud.cli.main import (
    BoundsOpt,
    CatalogOpt,
    ExecutorChoice,
    ExecutorOpt,
    Force,
    Inputs,
    Output,
    PolygonOpt,
    Quiet,
    ReportOpt,
    ResumeOpt,
    RetriesOpt,
    SchedulerOpt,
    TmpDir,
    app,
    cli_errors,
    execute,
    parse_crop,
)
from fgcloud.cli.progress import say

Crs = Annotated[Optional[str], typer.Option(
    "--crs", metavar="CRS", help="Reproject into this CRS (EPSG:32631, a WKT or PROJ string); scales and "
    "offsets follow it.")]
InCrs = Annotated[Optional[str], typer.Option(
    "--in-crs", metavar="CRS", help="The inputs' CRS, for files without one; alone, it is written as the "
    "output's CRS (coordinates unchanged).")]


@app.command("translate")
@cli_errors
def translate_cmd(
    inputs: Inputs,
    output: Output,
    crs: Crs = None,
    in_crs: InCrs = None,
    allow_geographic: Annotated[bool, typer.Option("--allow-geographic", help="Allow a geographic (degrees) or "
                                                   "geocentric --crs.")] = False,
    keep_classes: Annotated[Optional[str], typer.Option("--keep-classes", metavar="CODES", help="Keep only these "
                                                        "classes (comma-separated codes).")] = None,
    drop_classes: Annotated[Optional[str], typer.Option("--drop-classes", metavar="CODES", help="Drop these "
                                                        "classes (e.g. 7,18).")] = None,
    returns: Annotated[Optional[str], typer.Option("--returns", metavar="WHICH", help="Keep first, last or "
                                                   "only (single) returns, or return number N.")] = None,
    range_: Annotated[Optional[str], typer.Option("--range", metavar="EXPR", help="PDAL filters.range "
                                                  "expression: 'Z[0:100]', 'Intensity(0:]', 'Classification!"
                                                  "[7:7]'; commas AND dimensions.")] = None,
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
    """Convert LAS / LAZ / COPC / PLY (by the output's suffix), select points, reproject; every attribute kept.

    \b
    fgcloud translate in.las -o out.copc.laz                       # format only
    fgcloud translate in.laz -o utm.laz --crs EPSG:32631           # reproject
    fgcloud translate in.laz -o ground.laz --keep-classes 2 --returns last
    fgcloud translate in.laz -o low.laz --range 'Z[0:100],Intensity(0:]'
    fgcloud translate tiles/ -o clean/ --drop-classes 7,18         # a catalog, one output each
    fgcloud translate a.laz b.laz -o ab.laz --catalog merge        # merge
    """
    from fgcloud.limits import check as check_ranges
    from fgcloud.translate import run_translate, translate_config

    params = dict(locals())
    check_ranges("translate", params)
    cfg = translate_config(params)
    rep = execute("translate", [("translate", params)], inputs, output, catalog=catalog, resume=resume, force=force,
                  tmp_dir=tmp_dir, report=report, tile_points=500_000, quiet=quiet, executor=executor,
                  scheduler=scheduler, retries=retries, crop=parse_crop(bounds, polygon),
                  single=lambda clouds, progress, merge: run_translate(
                      clouds, output, cfg, progress=progress, report_path=report, force=force, tmp_dir=tmp_dir,
                      merge=merge))
    if rep is None or quiet:
        return
    moved = ""
    if rep.crs:
        moved = f"; CRS set to {rep.crs['target']}" if rep.crs["assigned"] else \
            f"; {rep.crs['source']} -> {rep.crs['target']}"
    say(f"fgcloud translate: kept {rep.points_out:,} of {rep.points_in:,} points{moved}")
