"""``fgcloud raster``: a GeoTIFF (DTM, DSM, CHM, density, class) of one file or a mosaic of many, a thin
command over ``fgcloud.raster.run_raster``."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from fgcloud.cli.errors import cli_errors
from fgcloud.cli.options import Force, Inputs, Quiet, ReportOpt, TmpDir
from fgcloud.cli.progress import say, stage_progress, warn
from fgcloud.raster import Kind
from fgcloud.runner.execute import expand_inputs


@cli_errors
def raster_cmd(
    inputs: Inputs,
    output: Annotated[str, typer.Option("-o", "--output", help="The GeoTIFF (.tif) to write; several inputs make "
                                        "one mosaic.")],
    kind: Annotated[Kind, typer.Option("--kind", help="dtm (SMRF ground), dsm (highest point), chm (dsm - dtm), "
                                       "density (points/m²) or class (of the highest point).")] = Kind.dsm,
    resolution: Annotated[float, typer.Option("--resolution", "-r", help="Cell size in metres.")] = 1.0,
    cell: Annotated[Optional[float], typer.Option("--cell", help="dtm/chm: SMRF's own cell in metres (default: "
                                                  "1 m, coarser for sparse clouds).")] = None,
    slope: Annotated[float, typer.Option("--slope", help="dtm/chm: SMRF slope (rise over run).")] = 0.15,
    window: Annotated[float, typer.Option("--window", help="dtm/chm: SMRF largest object radius, metres.")] = 18.0,
    report: ReportOpt = None,
    force: Force = False,
    tmp_dir: TmpDir = None,
    quiet: Quiet = False,
) -> None:
    """Rasterise: a cloud-optimised GeoTIFF with the CRS and nodata, one mosaic for many files, streamed.

    \b
    fgcloud raster city.laz -o dsm.tif --kind dsm --resolution 0.5
    fgcloud raster tiles/ -o dtm.tif --kind dtm                # one seamless mosaic
    fgcloud raster city.laz -o chm.tif --kind chm
    fgcloud raster city.laz -o density.tif --kind density --resolution 5
    """
    from fgcloud.ground import GroundConfig
    from fgcloud.io import open_clouds
    from fgcloud.limits import check as check_ranges
    from fgcloud.raster.rasterize import RasterConfig, describe, run_raster

    check_ranges("raster", {"resolution": resolution, "cell": cell, "slope": slope, "window": window})
    cfg = RasterConfig(kind=kind.value, resolution=resolution,
                       ground=GroundConfig(cell=cell, slope=slope, window=window))
    with open_clouds(expand_inputs(inputs), tmp_dir) as clouds:
        passes = 2 if kind.value in ("dtm", "chm") else 1
        with stage_progress(passes * sum(c.point_count for c in clouds), quiet) as progress:
            rep = run_raster(clouds, output, cfg, force=force, report_path=str(report) if report else None,
                             progress=progress)
        warn(clouds, "raster")
    if not quiet:
        say(f"fgcloud raster: {describe(rep)}")
