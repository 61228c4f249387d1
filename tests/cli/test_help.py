"""Help at 80 columns (issue #31): no option name, default or choice list cut mid-word, no line too wide.

Every command's ``--help`` is read as a user of an 80-column terminal sees it (``COLUMNS=80``).
"""

from __future__ import annotations

import re
from enum import Enum

import pytest
import typer
from typer.testing import CliRunner

from fgcloud.cli.main import app

runner = CliRunner()
COMMANDS = sorted(typer.main.get_command(app).commands)


def help_text(*args: str) -> str:
    res = runner.invoke(app, [*args, "--help"], env={"COLUMNS": "80"})
    assert res.exit_code == 0, res.output
    return res.output


def test_every_command_is_tested():
    assert {"stats", "filter", "sample", "ground", "segment", "run", "benchmark", "preview", "evaluate", "raster",
            "translate", "convert", "export", "train"} <= set(COMMANDS)


@pytest.mark.parametrize("command", ["", *COMMANDS])
def test_help_fits_80_columns_and_cuts_nothing(command):
    text = help_text(*([command] if command else []))
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= 80, [line for line in lines if len(line) > 80]
    assert "…" not in text, text
    if not command:  # the listing: click cuts a command's first sentence to fit, and says so with "..."
        assert "..." not in "\n".join(lines[1:]), text
    flat = " ".join(text.split())
    if not command:
        for name in COMMANDS:
            assert re.search(rf"^  {name}\b", text, re.M), name
        return
    cmd = typer.main.get_command(app).commands[command]
    for param in cmd.params:
        if getattr(param, "hidden", False) or not param.opts[0].startswith("-"):
            continue
        for opt in param.opts + param.secondary_opts:
            # a whole option name, never a piece of one: followed by a space, a comma, a bracket or the line end
            assert re.search(rf"(^|[\s,/]){re.escape(opt)}([\s,=]|$)", text, re.M), (command, opt)
        choices = getattr(getattr(param, "type_descriptor", None), "annotation", None)
        if isinstance(choices, type) and issubclass(choices, Enum):
            listed = "|".join(str(c.value) for c in choices)
            assert listed in flat, (command, param.name, listed)
        if param.show_default and param.default not in (None, False, (), "") and not param.is_flag:
            default = getattr(param.default, "value", param.default)
            assert f"[default: {default}]" in flat, (command, param.name, default)


@pytest.mark.parametrize("command", COMMANDS)
def test_examples_are_whole_lines(command):
    """Each example of a command's docstring (its ``\\b`` blocks) survives 80 columns whole: its comment on one
    line (beside the command, or alone above it), its command unbroken but at spaces, with shell continuations."""
    cmd = typer.main.get_command(app).commands[command]
    blocks = (cmd.help or "").split("\b\n")[1:]
    examples = [line.strip() for block in blocks for line in block.split("\n\n")[0].splitlines() if line.strip()]
    shown = help_text(command)
    lines = [line.strip() for line in shown.splitlines()]
    joined = " ".join(shown.replace(" \\\n", " ").split())  # continuation lines joined back
    for example in examples:
        command_part, sep, comment = example.partition(" # ")
        assert " ".join(command_part.split()) in joined, (command, command_part)
        if sep:
            assert any(line == f"# {comment.strip()}" or line.endswith(f" # {comment.strip()}") for line in lines), \
                (command, comment)
    for line in shown.splitlines():
        if line.rstrip().endswith("\\"):
            assert len(line) <= 80, line


def test_evaluate_tables_at_80_columns(tiny_weights):
    """evaluate's per-file results: a column per class cut every cell to "0.8…" at 80 columns."""
    from tests.conftest import FIXTURES, SAMPLE

    files = [FIXTURES / "warsaw_small.las", SAMPLE]
    res = runner.invoke(app, ["evaluate", *map(str, files), "-w", str(tiny_weights), "--device", "cpu"],
                        env={"COLUMNS": "80"})
    assert res.exit_code == 0, res.output
    assert "…" not in res.stdout, res.stdout
    assert all(len(line) <= 80 for line in res.stdout.splitlines()), res.stdout
    for path in files:
        assert f"{path.name}: " in res.stdout, res.stdout
