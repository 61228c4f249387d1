"""``fgcloud translate``: convert, select and reproject, a thin command over ``fgcloud.translate``.

Catalogs, resume, Dask and crops go through ``fgcloud.runner.execute`` as for every other batch command.
"""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from fgcloud.cli.errors import cli_errors
from fgcloud.cli.options import Batch, batch_command
from fgcloud.cli.progress import say

Crs = Annotated[Optional[str], typer.Option(
    "--crs", metavar="CRS", help="Reproject into this CRS (EPSG:32631, a WKT or PROJ string); scales and "
    "offsets follow it.")]
InCrs = Annotated[Optional[str], typer.Option(
    "--in-crs", metavar="CRS", help="The inputs' CRS, for files without one; alone, it is written as the "
    "output's CRS (coordinates unchanged).")]


@cli_errors
@batch_command(tile_points=False)
def translate_cmd(
    batch: Batch,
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

    params = batch.stage_params(locals())
    check_ranges("translate", params)
    cfg = translate_config(params)
    rep = batch.execute("translate", [("translate", params)], lambda clouds, progress, merge: run_translate(
        clouds, batch.output, cfg, progress=progress, report_path=batch.report, force=batch.force,
        tmp_dir=batch.tmp_dir, merge=merge))
    if rep is None or batch.quiet:
        return
    moved = ""
    if rep.crs:
        moved = f"; CRS set to {rep.crs['target']}" if rep.crs["assigned"] else \
            f"; {rep.crs['source']} -> {rep.crs['target']}"
    say(f"fgcloud translate: kept {rep.points_out:,} of {rep.points_in:,} points{moved}")
