"""``fgcloud convert IN... -o OUT --from DATASET``: a thin command over ``fgcloud.convert.convert``.

``convert_cmd`` is registered in ``cli/app.py``, under ``cli_errors`` like every command.
"""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from fgcloud.datasets import Dataset


def convert_cmd(
    inputs: Annotated[list[str], typer.Argument(
        metavar="IN", help="Scans, rooms or files of the dataset, or folders in its own layout (see docs/datasets.md).")],
    output: Annotated[str, typer.Option("-o", "--output",
                                        help="A .las/.laz file for one input, else a folder (created if missing).")],
    dataset: Annotated[Dataset, typer.Option("--from", help="The dataset the inputs come from.")],
    force: Annotated[bool, typer.Option("--force", help="Overwrite existing outputs.")] = False,
    chunk_points: Annotated[int, typer.Option(
        "--chunk-points", help="Points (or lines of text) read at a time; memory grows with it.")] = 1_000_000,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report (outputs, points, classes, failures) "
                                          "as JSON on stdout.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No summary line.")] = False,
) -> None:
    """Convert SemanticKITTI, S3DIS, Semantic3D, NPM3D, Toronto-3D or DALES files to LAS/LAZ 1.4: classification
    through the dataset's class table, the original ids as extra dimensions (label, instance).

    \b
    fgcloud convert dataset/sequences -o data/semantickitti --from semantickitti
    fgcloud convert Stanford3dDataset_v1.2_Aligned_Version -o data/s3dis --from s3dis
    fgcloud convert sem8/bildstein_station1_xyz_intensity_rgb.txt -o bildstein1.laz --from semantic3d
    """
    from fgcloud.cli.progress import say
    from fgcloud.convert import convert
    from fgcloud.limits import check as check_ranges
    from fgcloud.runner.report import strict_json

    check_ranges("convert", {"chunk_points": chunk_points})

    report = convert(Dataset(dataset).value, inputs, output, force=force, chunk_points=chunk_points,
                     log=lambda message: say(f"fgcloud convert: error: {message}"))
    if as_json:
        sys.stdout.write(strict_json(report.to_dict()))
    done, failed = len(report.files), len(report.failed)
    if not quiet and done:
        say(f"fgcloud convert: {done} file{'s' if done != 1 else ''}, {report.points:,} points ({report.dataset}) "
            f"into {report.output}; {report.seconds:.1f} s")
    if failed:
        if done + failed > 1:  # with one input the error line says it all
            say(f"fgcloud convert: {failed} of {done + failed} inputs failed")
        raise typer.Exit(2)

