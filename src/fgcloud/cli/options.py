"""The options commands share, declared once: ``Batch`` is the bundle of every batch command.

A batch command (``filter``, ``sample``, ``ground``, ``segment``, ``translate`` and ``run``) is written as
``@batch_command()`` over a function of its own options and ``batch: Batch``: the decorator gives the
command IN and -o first, then its own options, then the bundle's (``--tile-points``, ``--catalog``, ...,
``--polygon``) and -q last, and hands the body the bundle's values as one ``Batch``. The single options
(``Force``, ``Quiet``, ``ReportOpt``, ...) serve the other commands as ``Annotated`` types.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import typing
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from fgcloud.choices import Backend, CatalogMode
from fgcloud.cli.progress import say, stage_progress, warn
from fgcloud.runner.execute import BatchOptions, Feedback, execute

Inputs = Annotated[list[str], typer.Argument(metavar="IN", help="Input LAS/LAZ/PLY files, folders or quoted globs ('-' for stdin); several are a catalog (--catalog).")]
Output = Annotated[str, typer.Option("-o", "--output", help="Output file ('-' for stdout), or a folder for several inputs.")]
Force = Annotated[bool, typer.Option("--force", help="Overwrite an existing output.")]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars.")]
Jobs = Annotated[int, typer.Option("--jobs", "-j", help="Worker processes over tiles (-1: one per core).")]
NetworkJobs = Annotated[int, typer.Option("--jobs", "-j", help="CPU threads for the network (0 or -1: one per "
                                         "core, torch's default).")]
#: the old name of --jobs for the network (until 0.x): hidden, with a deprecation note, for one release
OldThreads = Annotated[Optional[int], typer.Option("--threads", hidden=True, help="Deprecated: --jobs.")]
TilePoints = Annotated[int, typer.Option("--tile-points", help="Maximum core points per tile.")]
BackendOpt = Annotated[Backend, typer.Option("--backend", help="Where the network runs: torch, onnx (onnxruntime; "
                                             "pip install 'fgcloud[onnx]'), auto (onnx for an .onnx --weights, else torch).")]
TmpDir = Annotated[Optional[str], typer.Option("--tmp-dir", help="Folder for spill files (default: system temp).")]
ReportOpt = Annotated[Optional[Path], typer.Option("--report", help="Write a JSON report (config, counts, timings).")]
BoundsOpt = Annotated[Optional[str], typer.Option(
    "--bounds", metavar="XMIN,YMIN,XMAX,YMAX", help="Crop first: keep only the points in this box (the input's CRS "
    "units, edges included).")]
PolygonOpt = Annotated[Optional[str], typer.Option(
    "--polygon", metavar="FILE.geojson", help="Crop first: keep only the points inside the (Multi)Polygons of this "
    "GeoJSON file (the input's CRS, boundary included).")]
CatalogOpt = Annotated[Optional[CatalogMode], typer.Option(
    "--catalog", help="Several inputs: per-file (the default; one output each in the -o folder, context from the "
    "neighbouring files) or merge (one cloud, one output file).")]


class ExecutorChoice(str, Enum):
    local = "local"
    dask = "dask"


ExecutorOpt = Annotated[ExecutorChoice, typer.Option("--executor", help="Catalog: run the files here (local) or "
                                                     "as tasks on a Dask cluster (dask; pip install 'fgcloud[dask]').")]
SchedulerOpt = Annotated[str, typer.Option("--scheduler", help="With --executor dask: a scheduler address "
                                           "(tcp://host:8786) or local:N for N local worker processes.")]
RetriesOpt = Annotated[int, typer.Option("--retries", help="With --executor dask: runs of a file whose worker died.")]
ResumeOpt = Annotated[bool, typer.Option("--resume", help="Catalog: skip files the output folder's manifest says are "
                                         "done (same options, unchanged input and output).")]


def parse_crop(bounds: str | None, polygon: str | None):
    """The ``--bounds``/``--polygon`` crop (``fgcloud.io.crop.Crop``), or None."""
    if bounds is None and polygon is None:
        return None
    from fgcloud.io.crop import parse_crop as parse

    return parse(bounds, polygon)


def enum_value(value):
    """An Enum option's value, or the value itself (``fgcloud run`` parses its options to strings)."""
    return getattr(value, "value", value)


#: how a batch talks on a terminal: one-line messages and progress on stderr
TERMINAL = Feedback(say=say, progress=stage_progress, warn=warn)


@dataclass(frozen=True)
class Batch:
    """The options of every batch command but its own, in the order its help lists them (IN and -o come
    first, -q last; the command's own options between -o and ``--tile-points``).

    The fields are the options: each one's type is its declaration. ``taken`` names the fields the command
    has as options (``ground`` and ``translate`` have no ``--tile-points`` and tile by 500,000 points).
    """

    inputs: Inputs
    output: Output
    tile_points: TilePoints = 500_000
    catalog: CatalogOpt = None
    resume: ResumeOpt = False
    executor: ExecutorOpt = ExecutorChoice.local
    scheduler: SchedulerOpt = "local:2"
    retries: RetriesOpt = 2
    report: ReportOpt = None
    force: Force = False
    tmp_dir: TmpDir = None
    bounds: BoundsOpt = None
    polygon: PolygonOpt = None
    quiet: Quiet = False
    taken: tuple[str, ...] = dataclasses.field(default=(), repr=False)

    def stage_params(self, own: dict) -> dict:
        """The command's options as one dict by parameter name, as the stage configs (runner/stages.py) and a
        catalog's file jobs take them: IN and -o, the command's own (``own``, its body's ``locals()``), the
        bundle's."""
        own = {k: v for k, v in own.items() if k != "batch"}
        return {"inputs": self.inputs, "output": self.output, **own,
                **{name: getattr(self, name) for name in self.taken if name not in ("inputs", "output")}}

    def options(self) -> BatchOptions:
        """The batch's options for ``fgcloud.runner.execute``, with the crop parsed (its errors come here)."""
        return BatchOptions(inputs=list(self.inputs), output=self.output, catalog=enum_value(self.catalog),
                            resume=self.resume, force=self.force, tmp_dir=self.tmp_dir, report=self.report,
                            tile_points=self.tile_points, quiet=self.quiet, executor=enum_value(self.executor),
                            scheduler=self.scheduler, retries=self.retries,
                            crop=parse_crop(self.bounds, self.polygon))

    def execute(self, command: str, stage_args: list[tuple[str, dict]], single):
        """``fgcloud.runner.execute.execute`` over these options, talking on the terminal."""
        return execute(command, stage_args, self.options(), single, TERMINAL)


#: the bundle's options (``taken`` is not one)
BUNDLE = tuple(f for f in dataclasses.fields(Batch) if f.name != "taken")
#: their parameter names: the one list of ``fgcloud run``'s own options (with its ``--pipeline``), which a stage of
#: the run may not take (cli/run.py)
BUNDLE_NAMES = tuple(f.name for f in BUNDLE)


def batch_command(*, tile_points: bool = True, last: tuple[str, ...] = ()):
    """Give a command the bundle: its signature (which Typer reads) becomes IN, -o, its own options, the
    bundle's (``--tile-points`` only with ``tile_points``), its own options named in ``last``, then -q; its body
    gets the bundle's values as ``batch: Batch`` and its own options as they were."""
    hints = typing.get_type_hints(Batch, include_extras=True)
    names = tuple(f.name for f in BUNDLE if tile_points or f.name != "tile_points")

    def bundled(name: str) -> inspect.Parameter:
        default = next(f.default for f in BUNDLE if f.name == name)
        return inspect.Parameter(name, inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=hints[name],
                                 default=inspect.Parameter.empty if default is dataclasses.MISSING else default)

    def decorate(fn):
        own_hints = typing.get_type_hints(fn, include_extras=True)
        own = [p.replace(annotation=own_hints.get(p.name, p.annotation))
               for p in inspect.signature(fn).parameters.values() if p.name != "batch"]
        params = [*map(bundled, ("inputs", "output")), *(p for p in own if p.name not in last),
                  *(bundled(n) for n in names if n not in ("inputs", "output", "quiet")),
                  *(p for p in own if p.name in last), bundled("quiet")]

        @functools.wraps(fn)
        def command(**kwargs):
            batch = Batch(**{n: kwargs.pop(n) for n in names}, taken=names)
            return fn(batch=batch, **kwargs)

        command.__signature__ = inspect.Signature(params)
        command.__annotations__ = {p.name: p.annotation for p in params}
        return command

    return decorate
