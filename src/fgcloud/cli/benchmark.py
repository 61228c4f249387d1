"""``fgcloud benchmark``: a stage timed on real data beside a peer (Open3D), over ``fgcloud.bench``."""

from __future__ import annotations

import sys
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from fgcloud.choices import Backend, Device
from fgcloud.cli.aliases import network_threads
from fgcloud.cli.errors import cli_errors
from fgcloud.cli.options import BackendOpt, Force, NetworkJobs, OldThreads, TilePoints
from fgcloud.cli.png import check_plot, write_png
from fgcloud.errors import OptionError
from fgcloud.runner.report import strict_json


class BenchStage(str, Enum):
    all = "all"
    read = "read"
    filter = "filter"
    sample = "sample"
    prepare = "prepare"
    network = "network"
    write = "write"
    total = "total"


@cli_errors
def benchmark_cmd(
    stage: Annotated[BenchStage, typer.Option("--stage", help="all (every pipeline stage), one of them, or filter / sample (size sweeps beside Open3D).")] = BenchStage.all,
    inputs: Annotated[Optional[list[Path]], typer.Option("--input", metavar="<file>", help="Input file (repeatable); default: the shipped sample (--stage filter / sample: the BCTS tiles of "
    "../shared/data when there).")] = None,
    points: Annotated[Optional[list[int]], typer.Option("--points", metavar="<int>", help="Sizes to time (replicating the input); repeatable.")] = None,
    repeat: Annotated[int, typer.Option("--repeat", help="Runs per figure (the median is reported).")] = 3,
    peer: Annotated[bool, typer.Option("--peer/--no-peer", help="Time Open3D on the same points when installed.")] = True,
    end_to_end: Annotated[bool, typer.Option("--end-to-end", help="Also time the whole command on a LAZ file.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")] = False,
    plot: Annotated[Optional[Path], typer.Option("--plot", help="sample: write a log-log PNG of time and memory.")] = None,
    force: Force = False,
    weights: Annotated[Optional[str], typer.Option("--weights", "-w", help="Model for the network stages (default: shipped).")] = None,
    device: Annotated[Device, typer.Option("--device")] = Device.auto,
    jobs: NetworkJobs = 0,
    threads: OldThreads = None,
    tile_points: TilePoints = 500_000,
    compile_: Annotated[str, typer.Option("--compile", help="As for segment: auto, on, off (compile time reported "
                                          "apart as warmup_s, outside the network figure).")] = "auto",
    backend: BackendOpt = Backend.auto,
) -> None:
    """Time a stage on real data, beside a peer in the same run: seconds per 10^5 points per stage of
    segmentation; --stage filter / sample: seconds per 10^6 points and ratios to Open3D.

    \b
    fgcloud benchmark                                   # every stage on the shipped sample
    fgcloud benchmark --input city.laz --points 1000000 --json
    fgcloud benchmark --stage filter --points 1000000   # beside Open3D
    """
    from fgcloud.bench.common import SAMPLE, default_inputs
    from fgcloud.limits import check as check_ranges

    threads = network_threads("benchmark", jobs, threads)
    check_ranges("benchmark", {"repeat": repeat, "points": points, "tile_points": tile_points})
    if plot is not None and stage is not BenchStage.sample:
        raise OptionError(f"--plot {plot}: the plot is of the sampling sweep: give --stage sample")
    if stage not in (BenchStage.filter, BenchStage.sample):
        from fgcloud.bench import pipeline

        paths = list(inputs) if inputs else [SAMPLE]
        for p in paths:
            if not p.exists():
                raise OptionError(f"--input {p}: no such file")
        stages = pipeline.STAGES if stage is BenchStage.all else (stage.value,)
        # total: the real command, with its own defaults but for the options given here
        command = [*(["filter"] if "filter" in stages else []), "segment", "--device", device.value, "--jobs",
                   str(threads), "--compile", compile_, "--backend", backend.value,
                   *(["--weights", weights] if weights else [])]
        result = pipeline.run(paths, points[0] if points else None, stages, weights=weights, device=device.value,
                              threads=threads, tile_points=tile_points, peer=peer, repeat=repeat, compile=compile_,
                              backend=backend.value, command=command)
        if as_json:
            sys.stdout.write(strict_json(result))
        else:
            from fgcloud.cli.render import render_pipeline

            render_pipeline(result)
        return
    paths = list(inputs) if inputs else default_inputs()
    for p in paths:
        if not p.exists():
            raise OptionError(f"--input {p}: no such file")
    check_plot(plot, paths, force)
    sizes = list(points) if points else [100_000, 1_000_000]
    if stage is BenchStage.filter:
        from fgcloud.bench import filter as bench

        result = bench.run(paths, sizes, repeat=repeat, peer=peer, end_to_end=end_to_end)
    else:
        from fgcloud.bench import sample as bench_sample

        result = bench_sample.run(paths, sizes, repeat=repeat, peer=peer)
        if plot is not None:
            write_png(plot, bench_sample.plot_png(result), force)
    if as_json:
        sys.stdout.write(strict_json(result))
    else:
        from fgcloud.cli.render import render_benchmark

        render_benchmark(result)
