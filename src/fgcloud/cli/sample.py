"""``fgcloud sample``: down-sampling (IDS, random, voxel, FPS), a thin command over ``fgcloud.sampling.run_sample``."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from fgcloud.choices import Method, VoxelMode
from fgcloud.cli.errors import cli_errors
from fgcloud.cli.options import Batch, Jobs, batch_command
from fgcloud.cli.progress import say


@cli_errors
@batch_command()
def sample_cmd(
    batch: Batch,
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
) -> None:
    """Down-sample: inverse-density (the paper's IDS), random, voxel or farthest-point sampling.

    \b
    fgcloud sample city.laz -o quarter.laz --ratio 0.25                 # IDS, exact count
    fgcloud sample city.laz -o thin.laz --method voxel --voxel-size 0.5
    fgcloud sample city.laz -o 1m.laz --method fps --count 1000000
    """
    from fgcloud.runner.stages import sample_config
    from fgcloud.sampling import run_sample

    params = batch.stage_params(locals())
    cfg = sample_config(params)
    rep = batch.execute("sample", [("sample", params)], lambda clouds, progress, merge: run_sample(
        clouds, batch.output, cfg, jobs=jobs, tile_points=batch.tile_points, force=batch.force, tmp_dir=batch.tmp_dir,
        progress=progress, report_path=batch.report, merge=merge))
    if rep is None:
        return
    if not batch.quiet:
        say(f"fgcloud sample: {method.value}: kept {rep.kept} of {rep.points_in} points"
            + (f" (IDS density: {rep.density_source})" if rep.density_source else ""))
