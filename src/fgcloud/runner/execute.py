"""A command over its inputs: one cloud, a catalog (one output per file, here or on Dask) or a merge.

Every batch command (``filter``, ``sample``, ``ground``, ``segment``, ``translate``, ``run``) gives
``execute`` its stages' options, a ``BatchOptions`` and how to run one cloud; ``execute`` expands the
inputs, picks the mode, crops, and runs the single cloud or the catalog. What it says goes through a
``Feedback`` (the CLI's writes one-line messages and progress bars on stderr; the default says nothing).
"""

from __future__ import annotations

import contextlib
import glob
import itertools
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from fgcloud.errors import InputError, OptionError

#: the suffixes a folder is searched for
_CLOUD_SUFFIXES = (".las", ".laz", ".ply")


def expand_inputs(inputs: Sequence[str]) -> list[str]:
    """Files as given, folders as their LAS/LAZ/PLY files, quoted globs as their matches (sorted)."""
    out: list[str] = []
    for item in inputs:
        if item == "-":
            out.append(item)
        elif Path(item).is_dir():
            found = sorted(str(p) for p in Path(item).iterdir() if p.is_file() and p.suffix.lower() in _CLOUD_SUFFIXES)
            if not found:
                deeper = sorted({p.suffix for p in itertools.islice(Path(item).rglob("*"), 100_000)
                                 if p.suffix.lower() in _CLOUD_SUFFIXES and p.is_file()})
                # the globs that take them all, whatever their case (".LAZ" too), each quoted
                globs = (["*.la[sz]"] if set(deeper) <= {".las", ".laz"} else [f"*{x}" for x in deeper])
                hint = (" (its subfolders have some: subfolders are not searched; give "
                        + " ".join(f"'{Path(item) / '**' / g}'" for g in globs) + " for all of them)") if deeper else ""
                raise InputError(f"{item}: a folder with no .las, .laz or .ply file{hint}")
            out += found
        elif any(ch in item for ch in "*?[") and not Path(item).exists():
            found = sorted(glob.glob(item, recursive=True))
            if not found:
                raise InputError(f"{item}: no file matches")
            out += found
        else:
            out.append(item)
    return out


def names_folder(output: str) -> bool:
    """``-o newdir/`` (a folder, whether or not it exists yet) or ``-o folder`` that exists."""
    return output != "-" and (output.endswith(("/", os.sep)) or Path(output).is_dir())


@dataclass(frozen=True)
class BatchOptions:
    """Where a batch reads and writes and how a catalog runs (the options every batch command shares).

    ``catalog`` is None (one input: one cloud; several: per-file), ``"per-file"`` or ``"merge"``;
    ``executor`` ``"local"`` or ``"dask"`` (``scheduler``, ``retries``: the Dask cluster's); ``crop`` a
    ``fgcloud.io.crop.Crop`` applied to every input first, or None.
    """

    inputs: Sequence[str]
    output: str
    catalog: str | None = None
    resume: bool = False
    force: bool = False
    tmp_dir: str | None = None
    report: str | os.PathLike | None = None
    tile_points: int = 500_000
    quiet: bool = False
    executor: str = "local"
    scheduler: str = "local:2"
    retries: int = 2
    crop: object | None = None


def _no_progress(total_points: int, quiet: bool):
    return contextlib.nullcontext(None)


@dataclass(frozen=True)
class Feedback:
    """How a batch talks to whoever started it.

    ``say(line)``: a one-line message; ``progress(total_points, quiet)``: a context manager yielding a
    ``progress(stage, n_points)`` callback or None; ``warn(clouds, command, report)``: the inputs' warnings.
    """

    say: Callable[[str], None] = lambda line: None
    progress: Callable = _no_progress
    warn: Callable = lambda clouds, command, report: None


def execute(command: str, stage_args: list[tuple[str, dict]], options: BatchOptions,
            single: Callable, feedback: Feedback = Feedback()):
    """Run a command over its inputs: one cloud (``single(clouds, progress, merge)``), several files as a
    catalog (one output each, neighbours as context, resumable; in this process or on Dask), or merged.
    ``options.crop`` (``--bounds``/``--polygon``) crops every input first; a catalog leaves out the files whose
    header box is outside it and crops the others in its file jobs.
    Returns the single run's report, or None after a catalog run (whose summary is said here)."""
    from fgcloud.io import open_clouds
    from fgcloud.io.writer import FORMATS

    output, crop, quiet, report, say = options.output, options.crop, options.quiet, options.report, feedback.say
    if not output.strip():  # -o "$OUT" with OUT unset named the current folder: a catalog run into it
        raise OptionError(f"-o {output!r}: an empty output path; give a file, a folder, or - for stdout")
    paths = expand_inputs(options.inputs)
    # a trailing slash says "a folder", as -o does for several inputs: one input then goes into it by its name
    mode = options.catalog or ("per-file" if len(paths) > 1 or names_folder(output) else None)
    if options.resume and mode != "per-file":
        raise OptionError("--resume applies to a catalog run (several inputs, --catalog per-file)")
    if options.executor == "dask" and mode != "per-file":
        raise OptionError("--executor dask runs a catalog (several inputs, --catalog per-file) file by file")
    if mode == "merge" and names_folder(output):
        raise OptionError(f"-o {output}: a folder, and --catalog merge writes one file: give -o FILE (.las, .laz, "
                          ".copc.laz or .ply)")
    if mode == "per-file" and output == "-":
        raise OptionError("-o -: a catalog writes one file per input into a folder; give -o FOLDER")
    if mode == "per-file" and not names_folder(output) and Path(output).suffix.lower().lstrip(".") in FORMATS:
        # a new folder named like a point file is the user's merge gone wrong (-o both.las: a folder 'both.las')
        raise OptionError(f"-o {output}: a point file's name, and {len(paths)} inputs are a catalog (one output "
                          "each, into a folder): add --catalog merge for one file, or give -o FOLDER/")
    with open_clouds(paths, options.tmp_dir, crop=crop if mode != "per-file" else None,
                     skip_outside=mode == "merge") as clouds:
        outside = []
        if crop is not None and mode == "per-file":
            from fgcloud.io.crop import meets

            outside = [c for c in clouds if not meets(c, crop)]
            clouds = [c for c in clouds if meets(c, crop)]
            if not clouds:
                raise InputError(f"no input's header box meets {crop.describe()} ({len(outside)} files)")
            if outside and not quiet:
                say(f"fgcloud {command}: {len(outside)} of {len(outside) + len(clouds)} files lie outside "
                    f"{crop.describe()} (header boxes): left out")
        if crop is not None and mode == "merge" and any(c.point_count for c in clouds):
            clouds = [c for c in clouds if c.point_count]  # a file with no point inside adds nothing to a merge
        total = sum(c.point_count for c in clouds)
        if crop is not None and mode != "per-file" and total == 0:
            raise InputError(clouds[0].warnings.pop() if len(clouds) == 1 else
                             f"no point of the {len(clouds)} inputs lies inside {crop.describe()}")
        with feedback.progress(total, quiet) as progress:
            if mode != "per-file":
                rep = single(clouds, progress, mode == "merge")
            else:
                rep = _catalog(clouds, stage_args, options, progress, say)
        feedback.warn(clouds, command, report)
    if mode == "per-file":
        if not quiet:
            if rep.empty:
                n = len(rep.empty)
                say(f"fgcloud {command}: {n} file{'s have' if n > 1 else ' has'} no point inside {crop.describe()}: "
                    "no output")
            done = len(rep.files)
            say(f"fgcloud {command}: {done} file{'' if done == 1 else 's'} done, {len(rep.skipped)} already done "
                f"(--resume), into {output}; {rep.timings['total']:.1f} s")
        return None
    return rep


def _catalog(clouds, stage_args, options: BatchOptions, progress, say):
    """The per-file catalog run of ``execute``, in this process or on Dask, and its ``--report``."""
    from fgcloud.runner.catalog import options_key, run_catalog
    from fgcloud.runner.pipeline import PipelineOptions

    report, force = options.report, options.force
    if report is not None:
        from fgcloud.io.writer import Target, check_outputs

        check_outputs([Target(str(report), "--report", "report")], clouds, force, beside=[options.output])
    runner = None
    if options.executor == "dask":
        from fgcloud.runner.executor import DaskExecutor

        runner = DaskExecutor(options.scheduler, options.retries, log=None if options.quiet else say)
    try:
        pipeline = PipelineOptions(tile_points=options.tile_points, force=force, tmp_dir=options.tmp_dir)
        rep = run_catalog(clouds, options.output, stage_args, pipeline, key=options_key(stage_args, options.crop),
                          resume=options.resume, progress=progress, executor=runner, crop=options.crop)
    finally:
        if runner is not None:
            runner.close()
    if report is not None:
        from fgcloud.io.writer import OutputSet
        from fgcloud.runner.report import strict_json

        with OutputSet(force) as outputs:
            outputs.add_text(report, strict_json(rep.to_dict()))
    return rep
