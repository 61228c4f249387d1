"""The PNGs a command writes beside its results (``--preview``, ``--plot``) and ``fgcloud preview``'s: each checked
with the command's other outputs before any work, and committed whole."""

from __future__ import annotations

from pathlib import Path

from fgcloud.cli.progress import say, stage_progress
from fgcloud.errors import InputError, OptionError
from fgcloud.runner.execute import expand_inputs


def check_preview(preview: str, inputs: list[str], output: str, report: Path | None, force: bool) -> None:
    """--preview with the run's other outputs, before any work (-o is checked where it is written: a
    file, or a catalog's folder, so here it is only kept apart from the others)."""
    from fgcloud.io.writer import Target, check_outputs
    from fgcloud.preview import check_png_target

    check_png_target(preview, stdout=False)
    if output == "-":
        raise OptionError("--preview needs -o FILE (it draws the written output, which -o - does not keep)")
    targets = [Target(preview, "--preview", "png")]
    if report is not None:
        targets.append(Target(str(report), "--report", "report"))
    check_outputs(targets, expand_inputs(inputs), force, beside=[output])


def write_preview(files: list[str], target: str, by: str, size: int, force: bool, quiet: bool, command: str,
                  crop=None, tmp_dir: str | None = None, class_dim: str = "classification") -> None:
    """A top-down PNG of ``files`` (one mosaic) into ``target``, by class, height or intensity."""
    from fgcloud.io import open_clouds
    from fgcloud.io.writer import OutputSet, Target, check_outputs
    from fgcloud.preview import render

    with open_clouds(files, tmp_dir, crop=crop, skip_outside=len(files) > 1) as clouds:
        check_outputs([Target(target, "" if command == "preview" else "--preview", "png")], clouds, force)
        if crop is not None and not sum(c.point_count for c in clouds):
            raise InputError(clouds[0].warnings[-1] if len(clouds) == 1 else
                             f"no point of the {len(clouds)} inputs lies inside {crop.describe()}")
        with stage_progress(sum(c.point_count for c in clouds), quiet) as progress:
            png = render(clouds, by=by, size=size, progress=progress, class_dim=class_dim)
        with OutputSet(force) as outputs:
            outputs.add_bytes(target, png)
    if not quiet and target != "-":
        say(f"fgcloud {command}: preview by {by} into {target}")


def check_plot(plot: Path | None, inputs: list, force: bool) -> None:
    """--plot is checked as every output is, before any work."""
    from fgcloud.io.writer import Target, check_outputs

    if plot is None:
        return
    if str(plot) == "-":
        raise OptionError("--plot -: the plot is a file; stdout carries the results")
    check_outputs([Target(str(plot), "--plot", "png")], inputs, force)


def write_png(target: Path, png: bytes, force: bool) -> None:
    """A plot committed as every output is: a temporary file beside it, moved onto it when complete."""
    from fgcloud.io.writer import OutputSet

    with OutputSet(force) as outputs:
        outputs.add_bytes(target, png)
