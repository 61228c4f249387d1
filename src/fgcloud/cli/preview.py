"""``fgcloud preview``: a top-down PNG of a file or a catalog, a thin command over ``fgcloud.preview.render``."""

from __future__ import annotations

from enum import Enum
from typing import Annotated

import typer

from fgcloud.cli.errors import cli_errors
from fgcloud.cli.options import BoundsOpt, Force, Inputs, PolygonOpt, Quiet, TmpDir, enum_value, parse_crop
from fgcloud.cli.png import write_preview
from fgcloud.runner.execute import expand_inputs


class PreviewBy(str, Enum):
    class_ = "class"
    height = "height"
    intensity = "intensity"


@cli_errors
def preview_cmd(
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
    write_preview(expand_inputs(inputs), output, enum_value(by), size, force, quiet, "preview", crop=crop, tmp_dir=tmp_dir)
