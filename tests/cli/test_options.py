"""The shared option bundle (cli/options.py): declared once, so every batch command and ``fgcloud run`` list the same
options with the same help, and ``run``'s hand parser takes exactly the options its help lists."""

from __future__ import annotations

import dataclasses

import pytest
import typer
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.cli.options import BUNDLE_NAMES, Batch
from fgcloud.cli.run import stage_params
from fgcloud.errors import OptionError
from fgcloud.runner.stages import STAGES
from tests.conftest import FIXTURES

runner = CliRunner()
COMMANDS = typer.main.get_command(app).commands
BUNDLE = [f.name for f in dataclasses.fields(Batch) if f.name != "taken"]


def records(command: str) -> dict:
    """Each parameter's help line (names, type, help) by name."""
    cmd = COMMANDS[command]
    ctx = cmd.context_class(cmd, info_name=command)
    return {p.name: p.get_help_record(ctx) for p in cmd.params}


def test_the_run_options_are_the_bundle_and_pipeline_wherever_they_are_listed(tmp_path):
    """One list, three readers: run's parser (its --help), the stages' refusal of a run option, the error that
    names the run options. Each is read here on its own terms and compared with the bundle's fields."""
    assert list(BUNDLE_NAMES) == BUNDLE
    run = COMMANDS["run"]
    assert sorted(p.name for p in run.params) == sorted([*BUNDLE, "pipeline"])
    for name in STAGES:  # a stage refuses exactly the run options it has, after its name
        for param in COMMANDS[name].params:
            if not param.opts[0].startswith("-"):
                continue
            option = param.opts[0]
            args = [option] if param.is_flag else [option, "1"]
            if param.name in BUNDLE:
                with pytest.raises(OptionError, match="a run option"):
                    stage_params(name, args, COMMANDS)
            else:
                try:
                    stage_params(name, args, COMMANDS)
                except OptionError as exc:
                    assert "a run option" not in str(exc), (name, option)
    res = runner.invoke(app, ["run", str(FIXTURES / "warsaw_small.las"), "-o", str(tmp_path / "o.las"), "--nope"])
    listed = res.stderr.split("not a run option (", 1)[1].split(")", 1)[0].split(", ")
    assert listed == [min(p.opts, key=len) for p in run.params if p.opts[0].startswith("-")]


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


def test_run_takes_help_where_click_did(tmp_path):
    src, out = str(FIXTURES / "warsaw_small.las"), str(tmp_path / "o.las")
    for args in (["filter", "-h"], ["-qh", "filter"], ["filter", "--help"]):
        res = runner.invoke(app, ["run", src, "-o", out, *args])
        assert res.exit_code == 0 and "Stages:" in res.output, (args, res.output)
    res = runner.invoke(app, ["run", "-q", "--", src, "-o", out, "filter"])  # "--" is dropped, as click did
    assert res.exit_code == 0, res.output
    assert (tmp_path / "o.las").exists()
