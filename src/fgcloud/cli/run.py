"""``fgcloud run``: several stages in one pass, each taking the options of the command of its name.

``fgcloud run IN... -o OUT [run options] STAGE [options] STAGE [options]...`` cannot be a click group with
``chain=True``: the group's variadic IN... would swallow the stage names, and a stage command would need
IN and -o of its own. So ``RunCommand`` splits the arguments at the first stage name by hand, but from the
same definitions as everywhere else: the run options are the batch bundle (cli/options.py) and
``--pipeline``, declared as every command's options are and listed in ``fgcloud run --help``; each stage's
options are parsed by the stage command's own parser (``stage_params``), and the help lists the stages
with their commands' own lines.
"""

from __future__ import annotations

import typing
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer
import typer.core

from fgcloud.classes import parse_codes
from fgcloud.cli.aliases import old_spellings
from fgcloud.cli.errors import cli_errors, one_line_errors
from fgcloud.cli.options import BUNDLE_NAMES, Batch, batch_command
from fgcloud.cli.progress import say
from fgcloud.cli.segment import refused
from fgcloud.errors import ImplausibleLabels, OptionError
from fgcloud.runner.stages import STAGES

RUN_HELP = """Chain stages in one pass: one decode, one tiling, one write (the same bytes as piping the commands).

\b
fgcloud run IN... -o OUT [run options] STAGE [options] [STAGE [options]]...
fgcloud run city.laz -o labels.laz filter segment
fgcloud run city.laz -o clean.laz ground --hag filter --density-dim nr
fgcloud run --pipeline pipeline.toml city.laz -o labels.laz

Each STAGE (below) takes the options of the command of that name (fgcloud STAGE --help) but the run options
(the options below), which come before the first stage. --pipeline FILE gives the stages instead: a TOML list
of [[stage]] tables, each its name (name = "filter") and its options by their long names, one value of the
option's type each (radius = 1.5, split_vegetation = false, keep_classes = "7,18"; a list or a quoted number
where a number goes is refused).
"""

PipelineOpt = Annotated[Optional[str], typer.Option("--pipeline", metavar="FILE", help="The stages from a TOML "
                                                    "file of [[stage]] tables instead of the command line.")]


class RunCommand(typer.core.TyperCommand):
    """``fgcloud run``'s click command: its parameters (the run options) are parsed by ``run_options`` from the
    arguments before the first stage name; the rest stay in ``ctx.args`` for the stages."""

    def parse_args(self, ctx, args: list[str]) -> list[str]:
        # as click's parser read them before: a first "--" dropped, and --help or -h (also in a group of short
        # options, -qh) anywhere before it is this help
        end = args.index("--") if "--" in args else len(args)
        if any(a in ctx.help_option_names or (a[:1] == "-" and a[1:2] not in ("", "-") and "h" in a)
               for a in args[:end]):
            typer.echo(ctx.get_help(), color=ctx.color)
            ctx.exit()
        args = args[:end] + args[end + 1:]
        cut = next((i for i, a in enumerate(args) if a in STAGES), len(args))
        with one_line_errors("run"):
            ctx.params = run_options(self.params, args[:cut])
        ctx.args = list(args[cut:])
        return []

    def collect_usage_pieces(self, ctx) -> list[str]:
        return ["IN... -o OUT [OPTIONS] STAGE [STAGE OPTIONS]..."]

    def format_options(self, ctx, formatter) -> None:
        """The stages, each with its command's line in ``fgcloud --help``, then the run options."""
        commands = getattr(ctx.find_root().command, "commands", {})
        rows = [(name, commands[name].get_short_help_str()) for name in STAGES if name in commands]
        if rows:
            with formatter.section("Stages"):
                formatter.write_dl(rows)
        super().format_options(ctx, formatter)


#: how ``fgcloud run`` is registered (cli/app.py)
SETTINGS = {"cls": RunCommand, "help": RUN_HELP, "context_settings": {"help_option_names": ["--help", "-h"]}}


def run_options(params, head: list[str]) -> dict:
    """``fgcloud run``'s own options by parameter name, from ``head`` (the arguments before the first stage)
    and its click ``params``: values as given (strings), integers and choices checked, with one-line errors
    that point a stage's option to its stage."""
    from fgcloud.limits import check as check_ranges

    by_opt = {o: p for p in params for o in [*p.opts, *p.secondary_opts] if o.startswith("-")}
    options = [p for p in params if p.opts[0].startswith("-")]
    inputs, given = [], {}
    i = 0
    while i < len(head):
        a = head[i]
        key, _, inline = a.partition("=")
        param = by_opt.get(key)
        if param is not None and not param.is_flag:
            if inline:
                value = inline
            elif i + 1 < len(head):
                value = head[i + 1]
                i += 1
            else:
                raise OptionError(f"{key} needs a value")
            given[param.name] = value
        elif a in by_opt:
            given[by_opt[a].name] = a not in by_opt[a].secondary_opts
        elif a.startswith("-") and a != "-":
            names = ", ".join(min(p.opts, key=len) for p in options)
            raise OptionError(f"{a}: not a run option ({names}); a stage's options come after its name "
                              f"({', '.join(STAGES)})")
        else:
            inputs.append(a)
        i += 1
    usage = "fgcloud run IN... -o OUT STAGE [options]..."
    if not inputs:
        raise OptionError(f"no input given: {usage}")
    if "output" not in given:
        raise OptionError(f"-o/--output is needed: {usage}")
    kinds = typing.get_type_hints(Batch)
    for param in options:
        if param.name not in given or param.is_flag:
            continue
        kind = next((t for t in typing.get_args(kinds.get(param.name)) if t is not type(None)),
                    kinds.get(param.name))
        name, value = max(param.opts, key=len), given[param.name]
        if kind is int:
            try:
                given[param.name] = int(value)
            except ValueError:
                raise OptionError(f"{name} must be an integer (got {value!r})") from None
        elif isinstance(kind, type) and issubclass(kind, Enum) and value not in [c.value for c in kind]:
            raise OptionError(f"{name} must be {' or '.join(c.value for c in kind)} (got {value!r})")
    check_ranges("run", {**{p.name: p.default for p in params}, **given})
    return {"inputs": inputs, **given}


def stage_params(name: str, args: list[str], commands: dict) -> dict:
    """``args`` parsed by command ``name``'s own parser (``commands``: the app's, by name; inputs and -o are
    the run's)."""
    from fgcloud.runner.stages import COMMAND_ONLY

    command = commands[name]
    for a in args:
        key = a.partition("=")[0]
        for param in command.params:
            if param.name in BUNDLE_NAMES and key in param.opts + param.secondary_opts:
                raise OptionError(f"{name} {key}: a run option: give it before the first stage")
    try:
        ctx = command.make_context(name, ["-", "-o", "-", *args])
    except Exception as exc:  # click's usage errors: one line
        message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
        raise OptionError(f"{name}: {message}") from None
    for (stage, option), reason in COMMAND_ONLY.items():
        if stage == name and ctx.params.get(option) not in (None, False):
            raise OptionError(f"{name} --{option} {ctx.params[option]}: {reason}")
    return old_spellings(name, dict(ctx.params), said_by="run")


def pipeline_file(path: str, commands: dict) -> list[tuple[str, dict]]:
    """``--pipeline FILE.toml``: [[stage]] tables, each a command name and its options by long name."""
    import tomllib

    from fgcloud.limits import check as check_ranges

    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise OptionError(f"--pipeline {path}: cannot read it ({exc})") from None
    tables = doc.get("stage", [])
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise OptionError(f"--pipeline {path}: stage = {tables!r}: the stages are [[stage]] tables, one per stage, "
                          f'each with its name and options (a line [[stage]], then name = "filter", then e.g. '
                          f"radius = 1.5)")
    out = []
    for k, table in enumerate(tables):
        name = table.get("name")
        if name not in STAGES:
            raise OptionError(f"--pipeline {path}: stage {k + 1} needs name = one of {', '.join(STAGES)}")
        command = commands[name]
        args = []
        for key, value in table.items():
            if key == "name":
                continue
            param = next((p for p in command.params if p.name == key or p.name == key.replace("-", "_")), None)
            if param is None or not param.opts or not param.opts[0].startswith("-"):
                raise OptionError(f"--pipeline {path}: {name} has no option {key!r}")
            long = next((o for o in param.opts if o.startswith("--")), param.opts[0])
            why = toml_value_problem(param, value, long)
            if why:
                raise OptionError(f"--pipeline {path}: stage {k + 1} ({name}): {key} = {toml_text(value)}: {why}")
            if isinstance(value, bool):
                if value:
                    args.append(long)
                elif param.secondary_opts:
                    args.append(param.secondary_opts[0])
            else:
                for v in value if isinstance(value, list) else [value]:
                    args += [long, str(v)]
        try:  # the stage's own parser and ranges, with the file's name on the line
            params = stage_params(name, args, commands)
            check_ranges(name, params)
            for key in ("keep_classes", "drop_classes"):  # read when the stage is built: checked here, named
                if isinstance(params.get(key), str):
                    parse_codes(params[key], "--" + key.replace("_", "-"))
        except OptionError as exc:
            raise OptionError(f"--pipeline {path}: stage {k + 1} ({name}): {exc}") from None
        out.append((name, params))
    if not out:
        raise OptionError(f"--pipeline {path}: no [[stage]] table")
    return out


def toml_value_problem(param, value, long: str) -> str | None:
    """Why a pipeline TOML value cannot be the value of option ``param`` (``long``), or None. The values become
    command-line text, so without this ``forest_weight = [0.5]`` ran as ``--forest-weight 0.5``, ``[0.2, 0.9]`` as
    its last item and ``"0.5"`` as a number: a TOML file says what type it means, and a wrong one is refused."""
    if not isinstance(value, list):
        return _toml_item_problem(param, value, long)
    if not param.multiple:
        return f"{long} takes one value, not a list"
    return next((why for v in value if (why := _toml_item_problem(param, v, long))), None)


def _toml_item_problem(param, value, long: str) -> str | None:
    import math

    if param.is_flag:
        return None if isinstance(value, bool) else f"{long} is a switch: true or false"
    if isinstance(value, (list, dict)):
        return f"{long} takes one value, not a list or table"
    kind = param.type_descriptor.annotation  # Optional[float] -> float
    if kind in (int, float):
        number = (int,) if kind is int else (int, float)
        if (isinstance(value, bool) or not isinstance(value, number)
                or (isinstance(value, float) and not math.isfinite(value))):
            return f"{long} takes {'a whole number' if kind is int else 'a number'}, unquoted"
    elif isinstance(value, bool):
        return f"{long} takes a value, not true or false"
    return None  # a text option: text, or a number as it is written (radius = 1.5, noise_class = 18)


def toml_text(value) -> str:
    """A TOML value as it is written in the file (``[0.5]``, ``"0.5"``, ``true``, ``nan``)."""
    import json
    import math

    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if value != value else ("inf" if value > 0 else "-inf")
    if isinstance(value, list):
        return "[" + ", ".join(toml_text(v) for v in value) + "]"
    return json.dumps(value) if isinstance(value, str) else str(value)


def split_stages(args: list[str]) -> list[tuple[str, list[str]]]:
    """The arguments after the run options as (stage name, its arguments), in order."""
    stages: list[tuple[str, list[str]]] = []
    for a in args:
        if a in STAGES:
            stages.append((a, []))
        else:
            stages[-1][1].append(a)
    return stages


@cli_errors
@batch_command()
def run_cmd(ctx: typer.Context, batch: Batch, pipeline: PipelineOpt = None) -> None:
    from fgcloud.runner.pipeline import PipelineOptions, run_pipeline
    from fgcloud.runner.stages import make_stage

    commands = ctx.find_root().command.commands
    stage_args = [(name, stage_params(name, args, commands)) for name, args in split_stages(ctx.args)]
    if pipeline:
        if stage_args:
            raise OptionError("give the stages either on the command line or in --pipeline, not both")
        stage_args = pipeline_file(pipeline, commands)
    if not stage_args:
        raise OptionError(f"no stage given: add one of {', '.join(STAGES)} and its options after the run options")

    def single(clouds, progress, merge):
        stages = [make_stage(name, params) for name, params in stage_args]
        options = PipelineOptions(tile_points=batch.tile_points, force=batch.force, tmp_dir=batch.tmp_dir,
                                  report=batch.report, merge=merge)
        return run_pipeline(clouds, batch.output, stages, options, progress)

    try:
        rep = batch.execute("run", stage_args, single)
    except ImplausibleLabels as exc:
        raise refused(exc, batch.report, batch.force, "run") from None
    if rep is not None and not batch.quiet:
        say(f"fgcloud run: {' -> '.join(n for n, _ in stage_args)}: {rep.points_in} points in, {rep.points_out} out "
            f"in {rep.timings['total']:.1f} s")
