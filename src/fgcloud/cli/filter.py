"""``fgcloud filter``: noise classified (or removed, withheld), a thin command over ``fgcloud.filtering.run_filter``."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from fgcloud.choices import Action, Statistic
from fgcloud.cli.aliases import old_spellings
from fgcloud.cli.errors import cli_errors
from fgcloud.cli.options import Batch, Jobs, batch_command
from fgcloud.cli.progress import say


@cli_errors
@batch_command()
def filter_cmd(
    batch: Batch,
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

    params = old_spellings("filter", batch.stage_params(locals()))
    cfg, run, auto, base = filter_config(params)
    rep = batch.execute("filter", [("filter", params)],
                        lambda clouds, progress, merge: run_filter(clouds, batch.output, cfg, run, radius_auto=auto,
                                                                   base_cfg=base, progress=progress,
                                                                   report_path=batch.report, merge=merge))
    if rep is None:
        return
    if not batch.quiet and rep.points_in == 0:
        say("fgcloud filter: the input has no points; the outputs are empty")
    elif not batch.quiet:
        say(f"fgcloud filter: {rep.summary()}")
