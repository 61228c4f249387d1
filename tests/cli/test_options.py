"""The shared option bundle (cli/options.py): declared once, so every batch command and ``fgcloud run`` list the same
options with the same help, and ``run``'s hand parser takes exactly the options its help lists."""

from __future__ import annotations

import dataclasses

import pytest
import typer
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.cli.options import Batch
from fgcloud.runner.stages import RUN_OPTIONS, STAGES
from tests.conftest import FIXTURES

runner = CliRunner()
COMMANDS = typer.main.get_command(app).commands
BUNDLE = [f.name for f in dataclasses.fields(Batch) if f.name != "taken"]


def records(command: str) -> dict:
    """Each parameter's help line (names, type, help) by name."""
    cmd = COMMANDS[command]
    ctx = cmd.context_class(cmd, info_name=command)
    return {p.name: p.get_help_record(ctx) for p in cmd.params}


def test_the_bundle_is_the_run_options():
    assert set(BUNDLE) == set(RUN_OPTIONS)


@pytest.mark.parametrize("command", ["filter", "sample", "ground", "segment", "translate"])
def test_a_stage_lists_the_bundle_as_run_does(command):
    mine, run = records(command), records("run")
    for name in BUNDLE:
        if name == "tile_points" and command in ("ground", "translate"):
            assert name not in mine  # they tile by 500,000 points, as before
            continue
        assert mine[name] == run[name], name


def test_run_help_lists_the_stages_and_the_run_options():
    res = runner.invoke(app, ["run", "--help"], env={"COLUMNS": "80"})
    assert res.exit_code == 0, res.output
    stages = res.output.split("Stages:\n", 1)[1].split("\n\n", 1)[0]
    assert [line.split()[0] for line in stages.splitlines()] == list(STAGES)
    for name in STAGES:
        assert COMMANDS[name].get_short_help_str() in stages
    for param in COMMANDS["run"].params:
        assert param.opts[0] in res.output, param.name
    assert "``" not in res.output and "[[stage]]" in res.output


def test_a_wrong_run_option_lists_what_run_help_does(tmp_path):
    res = runner.invoke(app, ["run", str(FIXTURES / "warsaw_small.las"), "-o", str(tmp_path / "o.las"), "--sigma",
                              "3", "filter"])
    assert res.exit_code == 2
    listed = res.stderr.split("not a run option (", 1)[1].split(")", 1)[0].split(", ")
    run = COMMANDS["run"]
    assert listed == [min(p.opts, key=len) for p in run.params if p.opts[0].startswith("-")]


def test_run_takes_help_where_click_did(tmp_path):
    src, out = str(FIXTURES / "warsaw_small.las"), str(tmp_path / "o.las")
    for args in (["filter", "-h"], ["-qh", "filter"], ["filter", "--help"]):
        res = runner.invoke(app, ["run", src, "-o", out, *args])
        assert res.exit_code == 0 and "Stages:" in res.output, (args, res.output)
    res = runner.invoke(app, ["run", "-q", "--", src, "-o", out, "filter"])  # "--" is dropped, as click did
    assert res.exit_code == 0, res.output
    assert (tmp_path / "o.las").exists()
