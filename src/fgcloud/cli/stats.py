"""``fgcloud stats``: count, bounds, CRS, density, classes, returns and ranges of each file, over
``fgcloud.io.stats.file_stats``; a file that fails is one line, the others go on."""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from fgcloud.cli.errors import cli_errors
from fgcloud.cli.options import BoundsOpt, PolygonOpt, parse_crop
from fgcloud.cli.progress import say, warn
from fgcloud.errors import FgcloudError, InputError
from fgcloud.runner.execute import expand_inputs
from fgcloud.runner.report import strict_json


@cli_errors
def stats_cmd(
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
