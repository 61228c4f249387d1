"""``fgcloud evaluate``: OA, mIoU and the confusion matrix against the files' own labels, over
``fgcloud.evaluation.metrics.evaluate_clouds``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from fgcloud.choices import Backend, Device
from fgcloud.cli.errors import cli_errors
from fgcloud.cli.options import BackendOpt, BoundsOpt, PolygonOpt, TilePoints, parse_crop
from fgcloud.cli.png import check_plot, write_png
from fgcloud.cli.progress import warn
from fgcloud.errors import InputError, OptionError
from fgcloud.evaluation.protocols import ProtocolName
from fgcloud.models.pretrained import DEFAULT as DEFAULT_MODEL
from fgcloud.runner.execute import expand_inputs
from fgcloud.runner.report import strict_json


@cli_errors
def evaluate_cmd(
    files: Annotated[list[str], typer.Argument(metavar="FILE", help="Labelled LAS/LAZ/PLY files, folders or quoted globs.")],
    weights: Annotated[Optional[str], typer.Option("--weights", "-w", help=f"Checkpoint, an .onnx export or a shipped model's name (default: {DEFAULT_MODEL}).")] = None,
    forest_weight: Annotated[Optional[float], typer.Option("--forest-weight", help="The share of the checkpoint's "
                             "forest in each point's probabilities, as segment's (default: as segment runs it; 0: "
                             "the network alone; 1: the forest alone).")] = None,
    device: Annotated[Device, typer.Option("--device")] = Device.auto,
    as_json: Annotated[bool, typer.Option("--json", help="Print oa, miou, per_class, confusion as JSON.")] = False,
    plot: Annotated[Optional[Path], typer.Option("--plot", help="Write the confusion matrix as a PNG.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing --plot.")] = False,
    source: Annotated[Optional[str], typer.Option("--source", help="The files' class codes: asprs (default: the "
                                                  "model's own class map; the shipped ones also read IGN's 67 as "
                                                  "building), ign (67 = building, 64-66 ignored), ahn (1 ignored, "
                                                  "26 = bridge), ground (only 2 scored).")] = None,
    protocol: Annotated[Optional[ProtocolName], typer.Option(
        "--protocol", help="Score as a benchmark does (files from fgcloud convert; docs/datasets.md): its classes "
        "and metrics, e.g. semantickitti: mIoU over the 19 classes, 0 ignored.")] = None,
    bridges: Annotated[Optional[bool], typer.Option("--bridges/--no-bridges", help="Score with segment's deck rule "
                                                    "applied, or without it (default: as segment runs it, on with "
                                                    "the default weights).")] = None,
    fallback: Annotated[bool, typer.Option("--fallback/--no-fallback", help="Score the labels segment writes: "
                                           "made again when the collapse guard finds them implausible (default), "
                                           "or the first labels.")] = True,
    tile_points: TilePoints = 500_000,
    bounds: BoundsOpt = None,
    polygon: PolygonOpt = None,
    backend: BackendOpt = Backend.auto,
) -> None:
    """OA, mIoU, per-class IoU and the confusion matrix against the files' own classes, pooled and per file.

    \b
    fgcloud evaluate val/*.laz --weights runs/x/final.pt --json --plot confusion.png
    fgcloud evaluate ahn.laz --source ahn       # AHN codes: 1 is not a class, 26 is bridge
    fgcloud evaluate 'val/*.laz' --bounds 652000,6862000,652500,6862500   # a quoted glob, a crop
    fgcloud evaluate data/semantickitti/sequences/08/*.laz --weights runs/semantickitti/final.pt --protocol semantickitti
    """
    from fgcloud.evaluation import protocols
    from fgcloud.evaluation.metrics import evaluate_clouds
    from fgcloud.inference.backends import load_network
    from fgcloud.inference.predict import resolve_device
    from fgcloud.io import open_clouds
    from fgcloud.limits import check as check_ranges
    from fgcloud.models.pretrained import is_default, resolve_weights

    check_ranges("evaluate", {"tile_points": tile_points, "forest_weight": forest_weight})
    crop = parse_crop(bounds, polygon)
    files = expand_inputs(files)  # folders and quoted globs, as every command takes them
    check_plot(plot, files, force)
    proto = protocols.protocol(protocol.value) if protocol else None
    if proto and source not in (None, proto.dataset):
        raise OptionError(f"--source {source}: --protocol {proto.name} reads the files' {proto.dataset} codes")
    source = proto.dataset if proto else source or "asprs"
    dev = resolve_device(device.value)
    with open_clouds(files, crop=crop, skip_outside=len(files) > 1) as clouds:
        # the inputs are checked first: a checkpoint on --backend onnx takes ~20 s to export
        from fgcloud.models.forest import forest_of, with_weight

        path = resolve_weights(weights)
        model, class_map, state = load_network(path, dev, backend.value)
        forest = with_weight(forest_of(state, path, tuple(class_map.names), model.cfg.feature_set), forest_weight, path)
        class_map.for_source(source)  # refuse an unknown source before any work
        if proto:
            protocols.check_classes(proto, class_map.names)
        if crop is not None:
            clouds = [c for c in clouds if c.point_count] or clouds[:1]  # files with no point inside score nothing
        res = evaluate_clouds(model, class_map, clouds, sources=[source] * len(clouds), tile_points=tile_points,
                              device=dev, ground=(state.get("inputs") or {}).get("ground"), forest=forest,
                              bridges=is_default(path) if bridges is None else bridges, fallback=fallback,
                              domain=(state.get("inputs") or {}).get("domain"), sparse_forest=forest_weight is None)
        if res["points"]:
            warn(clouds, "evaluate")
    res["forest"] = None if forest is None else {"trees": forest.n_trees, "weight": forest.weight,
                                                 "gate": forest.gate and 0 < forest.weight < 1}
    if res["points"] == 0:
        raise InputError(f"{', '.join(files)}: no labelled points: none of the files' classes is in the model's "
                         f"class map ({', '.join(str(c) for c in sorted(class_map.codes))})")
    if proto:
        res["protocol"] = protocols.apply(proto, res)
    if plot:
        from fgcloud.cli.render import plot_confusion

        write_png(plot, plot_confusion(res), force)
    if as_json:
        sys.stdout.write(strict_json(res))
    else:
        from fgcloud.cli.render import render_protocol, render_scores

        render_scores(res)
        if proto:
            render_protocol(res["protocol"])
