"""``fgcloud export``: the network for other runtimes (ONNX, TorchScript), over
``fgcloud.inference.backends.export_model``."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from fgcloud.choices import ExportFormat
from fgcloud.cli.errors import cli_errors
from fgcloud.cli.options import Force, Quiet
from fgcloud.cli.progress import say
from fgcloud.models.pretrained import DEFAULT as DEFAULT_MODEL


@cli_errors
def export_cmd(
    output: Annotated[str, typer.Option("--output", "-o", metavar="MODEL", help="The exported file: *.onnx (onnx), "
                                        "*.pt, *.ts or *.torchscript (torchscript).")],
    format_: Annotated[ExportFormat, typer.Option("--format", help="onnx (onnxruntime, C++, GPU servers) or "
                                                  "torchscript (torch.jit.load, libtorch).")] = ExportFormat.onnx,
    weights: Annotated[Optional[str], typer.Option("--weights", "-w", help="Checkpoint or a shipped model's name "
                                                   f"(default: {DEFAULT_MODEL}).")] = None,
    force: Force = False,
    quiet: Quiet = False,
) -> None:
    """Export the network for other runtimes: one prepared tile of any size in, per-point logits out.

    The file's metadata holds the class map, feature set, model config and fgcloud version
    (docs/export.md has the inputs, and how to prepare them without fgcloud's model code).

    \b
    fgcloud export -o fgnet.onnx                         # the shipped weights, for onnxruntime
    fgcloud segment city.laz -o labels.laz --weights fgnet.onnx
    fgcloud export --format torchscript -w runs/x/final.pt -o fgnet.ts
    """
    from fgcloud.inference.backends import export_model
    from fgcloud.models.pretrained import resolve_weights

    done = export_model(resolve_weights(weights), format_.value, output, force)
    if not quiet:
        meta = done["metadata"]
        say(f"fgcloud export: {meta['weights']} -> {done['file']} ({done['format']}, {done['bytes'] / 1e6:.1f} MB, "
            f"{done['seconds']:.1f} s; classes {', '.join(meta['class_map']['names'])}"
            + (f"; its forest of {len(meta['forest']['roots']['shape']) and meta['forest']['roots']['shape'][0]} trees "
               "in the metadata" if meta.get("forest") else "") + ")")
