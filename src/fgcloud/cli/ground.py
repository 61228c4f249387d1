"""``fgcloud ground``: ground points and height above ground, a thin command over ``fgcloud.ground.stage.run_ground``;
``--dtm`` also writes the DTM as ``fgcloud raster --kind dtm`` would."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from fgcloud.choices import GroundMethod
from fgcloud.cli.errors import cli_errors
from fgcloud.cli.options import Batch, batch_command
from fgcloud.cli.progress import say, stage_progress
from fgcloud.errors import OptionError
from fgcloud.runner.execute import expand_inputs


def ground_dtm_raster(inputs, path: str, resolution: float, cfg, force: bool, tmp_dir):
    """``ground --dtm``: check the GeoTIFF's target now; return the step that writes it after the points (the
    DTM ``fgcloud raster --kind dtm`` gives with the same SMRF or CSF parameters)."""
    from fgcloud.io import open_clouds
    from fgcloud.io.reader import STDIO
    from fgcloud.limits import check as check_ranges
    from fgcloud.raster.geotiff import require_rasterio
    from fgcloud.raster.rasterize import RasterConfig, check_raster_target, describe, run_raster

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


@cli_errors
@batch_command(tile_points=False)
def ground_cmd(
    batch: Batch,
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
                                              "water (9), bridge deck (17) and the producer's own codes 64-255 "
                                              "(ASPRS: user definable); a list given replaces them all (7,18: only "
                                              "noise); 'none' for none.")] = "7,9,17,18,64-255",
) -> None:
    """Ground points (SMRF on one DTM raster per cloud) and height above ground, streamed.

    \b
    fgcloud ground city.laz -o ground.laz                    # class 2 on ground points
    fgcloud ground city.laz -o hag.laz --hag --no-classify   # only add height_above_ground
    fgcloud ground city.laz -o norm.laz --hag-as-z           # z = height above ground
    fgcloud ground forest.laz -o ground.laz --method csf     # the cloth simulation filter
    fgcloud ground city.laz -o ground.laz --dtm dtm.tif      # and the DTM as a GeoTIFF
    """
    from fgcloud.ground.stage import run_ground
    from fgcloud.runner.stages import ground_config

    params = batch.stage_params({k: v for k, v in locals().items() if k not in ("dtm", "dtm_resolution")})
    cfg, run = ground_config(params)
    if dtm is not None:  # the GeoTIFF's target is checked before any work, like the point output's
        dtm_raster = ground_dtm_raster(batch.inputs, dtm, dtm_resolution, cfg, batch.force, batch.tmp_dir)
    rep = batch.execute("ground", [("ground", params)],
                        lambda clouds, progress, merge: run_ground(clouds, batch.output, cfg, run, progress=progress,
                                                                   report_path=batch.report, merge=merge))
    if dtm is not None:
        dtm_raster(batch.quiet)
    if rep is None:
        return
    if not batch.quiet:
        say(f"fgcloud ground: {rep.points} points, {rep.ground} ground; DTM {rep.raster[0]} x {rep.raster[1]} cells "
            f"of {rep.cell:g} m" + (f", {rep.plateau_cells} under roofs wider than the window" if rep.plateau_cells
                                    else ""))
