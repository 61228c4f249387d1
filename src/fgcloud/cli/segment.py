"""``fgcloud segment``: FG-Net's labels written back, a thin command over ``fgcloud.inference.segment.run_segment``;
``--strict``'s refusal (``refused``) is shared with ``fgcloud run``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from fgcloud.choices import Backend, Device, WriteMode
from fgcloud.cli.aliases import old_spellings
from fgcloud.cli.errors import cli_errors
from fgcloud.cli.lines import LINE_WIDTH, short_line
from fgcloud.cli.options import BackendOpt, Batch, NetworkJobs, OldThreads, batch_command, enum_value
from fgcloud.cli.png import check_preview, write_preview
from fgcloud.cli.progress import say
from fgcloud.errors import ImplausibleLabels
from fgcloud.models.pretrained import DEFAULT as DEFAULT_MODEL
from fgcloud.models.pretrained import PRETRAINED
from fgcloud.runner.report import strict_json


@cli_errors
@batch_command(last=("preview", "strict"))
def segment_cmd(
    batch: Batch,
    weights: Annotated[Optional[str], typer.Option("--weights", "-w", help=f"Checkpoint, an .onnx from fgcloud export, or a shipped model's name ({', '.join(PRETRAINED)}; default: {DEFAULT_MODEL}).")] = None,
    device: Annotated[Device, typer.Option("--device", help="auto picks CUDA when available.")] = Device.auto,
    jobs: NetworkJobs = 0,
    threads: OldThreads = None,
    write: Annotated[WriteMode, typer.Option("--write", help="Overwrite classification, or add a pred_class extra dimension.")] = WriteMode.classification,
    probabilities: Annotated[bool, typer.Option("--probabilities", help="Add confidence and per-class probability extra dimensions.")] = False,
    min_confidence: Annotated[float, typer.Option("--min-confidence", help="Only overwrite where the model's confidence is at least this.")] = 0.0,
    forest_weight: Annotated[Optional[float], typer.Option("--forest-weight", help="The share of the checkpoint's "
                             "forest in each point's probabilities (default: the checkpoint's, 0.5 for the shipped "
                             "default, and 1 on a cloud under half the lowest density the network was trained on; "
                             "0: the network alone; 1: the forest alone, the network not run).")] = None,
    keep_classes: Annotated[str, typer.Option("--keep-classes", help="Leave points of these codes untouched: noise "
                                              "(the network has no noise class) and a producer's own codes 64-255; "
                                              "a list replaces the default; 'none' relabels every point.")] = "7,18,64-255",
    split_vegetation: Annotated[bool, typer.Option("--split-vegetation/--no-split-vegetation", help="Vegetation as 3/4/5 by height above predicted ground.")] = True,
    bridges: Annotated[Optional[bool], typer.Option("--bridges/--no-bridges", help="Bridge decks (17) among the "
                                                    "points the model calls building: level with the ground at both "
                                                    "ends, 2 m above the terrain between; 1+ pt/m2 (docs/model.md, "
                                                    "'Bridges'). Default: on with the default weights, off with "
                                                    "others.")] = None,
    halo: Annotated[float, typer.Option("--halo", help="Context margin around each tile, metres.")] = 10.0,
    workers: Annotated[Optional[int], typer.Option("--workers", hidden=True, help="Deprecated: CPU threads "
                                                   "preparing upcoming tiles (0: none; default 1).")] = None,
    prefetch: Annotated[int, typer.Option("--prefetch", help="Prepared tiles kept ready ahead of the network.")] = 2,
    batch_points: Annotated[int, typer.Option(
        "--batch-points", help="Run consecutive tiles as one batch up to this many points (-1: 2e6 on CUDA, "
        "off on CPU; 0: off). Same labels either way.")] = -1,
    compile_: Annotated[str, typer.Option(
        "--compile", help="torch.compile the first two FG-Conv layers: on, off, or auto (off where the model's "
        "FG-Convs run as fgcloud's compiled CPU kernel, as the shipped one's do: faster than torch.compile and no "
        "10-40 s compile; else on for CPU files of 2e6+ points).")] = "auto",
    dim_prefix: Annotated[str, typer.Option("--dim-prefix", help="Prefix for the added dimensions' names "
                                            "(pred_class, confidence, prob_*), when the input already has them.")] = "",
    backend: BackendOpt = Backend.auto,
    preview: Annotated[Optional[str], typer.Option("--preview", metavar="PNG", help="Also write a top-down PNG of "
                                                   "the labels (fgcloud preview --by class of the output).")] = None,
    strict: Annotated[bool, typer.Option("--strict", help="Implausible labels (one class nearly everywhere, or labels "
                                         "against the DTM: see docs/model.md) are an error, exit 3, nothing written; "
                                         "without it, a warning.")] = False,
    fallback: Annotated[bool, typer.Option("--fallback/--no-fallback", help="Labels the collapse guard finds "
                                           "implausible are made again, with the network reading no intensity, "
                                           "then by the forest alone, then by the forest reading no intensity; "
                                           "the first the guard passes is kept, with a warning (checkpoints with "
                                           "a forest: the default).")] = True,
) -> None:
    """Semantic segmentation with FG-Net, streamed in tiles; labels written back, every attribute kept.

    \b
    fgcloud segment city.laz -o labels.laz                  # shipped weights, CUDA if available
    fgcloud segment city.laz -o labels.laz --write extra-dim --probabilities
    fgcloud filter city.laz -o - | fgcloud segment - -o labels.laz
    fgcloud segment tiles/ -o labelled/ --executor dask --scheduler tcp://host:8786
    fgcloud segment city.laz -o labels.laz --preview labels.png --bounds 652000,6862000,652500,6862500
    """
    from fgcloud.inference.segment import run_segment
    from fgcloud.runner.stages import segment_config

    params = old_spellings("segment", batch.stage_params(locals()))
    params.pop("preview")
    run = segment_config(params)
    output, report, force = batch.output, batch.report, batch.force
    if preview is not None:
        check_preview(preview, batch.inputs, output, report, force)
    try:
        rep = batch.execute("segment", [("segment", params)],
                            lambda clouds, progress, merge: run_segment(clouds, output, run, progress=progress,
                                                                        report_path=report, merge=merge))
    except ImplausibleLabels as exc:
        raise refused(exc, report, force, "segment") from None
    if preview is not None:
        drawn = [output] if rep is not None else sorted(str(p) for p in Path(output).iterdir()
                                                        if p.suffix.lower() in (".las", ".laz", ".ply"))
        labels = f"{dim_prefix}pred_class" if enum_value(write) == "extra-dim" else "classification"
        write_preview(drawn, preview, "class", 2048, force, batch.quiet, "segment", class_dim=labels)
    if rep is None:
        return
    if not batch.quiet:
        say(f"fgcloud segment: {segment_summary(rep)}")


def segment_summary(rep) -> str:
    """The run in one line: points, tiles, where it ran, time (per 10^5 points when there were points), and
    the model's loading apart: a fixed cost, which per point would make a small file look slow."""
    t = rep.timings
    where = f"on {rep.device} ({rep.backend})"
    load = f"; model load {t['load_model']:.1f} s" if "load_model" in t else ""
    if not rep.points:
        return f"0 points: nothing to segment, the output is empty ({where}, {t['total']:.1f} s{load})"
    per = 1e5 / rep.points
    return (f"{rep.points:,} points in {rep.tiles} tile{'' if rep.tiles == 1 else 's'} {where}: {t['total']:.1f} s "
            f"({t['total'] * per:.3f} s per 1e5 points; network {t.get('network', 0.0) * per:.3f}){load}")


def refused(exc: ImplausibleLabels, report, force: bool, command: str) -> ImplausibleLabels:
    """``--strict`` stopped the run: the labelled output is not written, but ``--report`` is (what the
    cloud looked like, the guard's figures, the remedy), and the error is one short line pointing to it."""
    detail = getattr(exc, "detail", None)
    if detail is None:
        return exc
    if report is not None and getattr(exc, "report", None) is not None:
        from fgcloud.io.writer import OutputSet

        with OutputSet(force) as outputs:
            outputs.add_text(report, strict_json(exc.report))
    verdict = getattr(exc, "verdict", None) or {}
    shares = verdict.get("shares") or {}
    if shares and verdict.get("failed"):  # the gist: the class that took the file, how many checks failed
        top = max(shares, key=shares.get)
        n = len(verdict["failed"])
        detail = (f"{detail.partition(': implausible labels')[0]}: implausible labels: {shares[top]:.0%} {top} "
                  f"({n} failed check{'s' if n > 1 else ''})")
    line = short_line(f"fgcloud {command}: error: ", detail, report, tail="; nothing written (--strict)")
    more = f" (figures and remedy in {Path(report).name})" if report is not None else ""
    if more and "(whole in" not in line and len(line + more) <= LINE_WIDTH:
        line += more
    return ImplausibleLabels(line.removeprefix(f"fgcloud {command}: error: "))
