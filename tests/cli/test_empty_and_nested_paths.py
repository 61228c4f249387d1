"""Reviewer findings of session 13: `-o "$OUT"` with OUT unset, a folder whose files are in subfolders, stats ranges."""

from __future__ import annotations

import os
import shutil

import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from tests.conftest import FIXTURES

runner = CliRunner()
SMALL = FIXTURES / "warsaw_small.las"


@pytest.mark.parametrize("command", [["filter"], ["sample", "--ratio", "0.5"], ["translate"], ["run", "-", "filter"]])
@pytest.mark.parametrize("empty", ["", "  "])
def test_an_empty_output_is_refused_and_nothing_is_written(tmp_path, monkeypatch, command, empty):
    """``-o ''`` was the current folder: a catalog run wrote the file and a manifest into it."""
    monkeypatch.chdir(tmp_path)
    shutil.copy(SMALL, tmp_path / "in.las")
    args = [command[0], "in.las", "-o", empty, *command[1:]]
    if command[0] == "run":
        args = ["run", "in.las", "-o", empty, *command[2:]]
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert "an empty output path" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert sorted(os.listdir(tmp_path)) == ["in.las"]


def test_a_folder_of_subfolders_says_how_to_take_them(tmp_path):
    (tmp_path / "a").mkdir()
    shutil.copy(SMALL, tmp_path / "a" / "one.las")
    res = runner.invoke(app, ["stats", str(tmp_path)])
    assert res.exit_code == 2 and "subfolders are not searched" in res.stderr and "**" in res.stderr, res.output
    res = runner.invoke(app, ["stats", "--json", "--no-duplicates", f"{tmp_path}/**/*.la[sz]"])
    assert res.exit_code == 0 and "one.las" in res.stdout, res.output
    (tmp_path / "b").mkdir()
    res = runner.invoke(app, ["stats", str(tmp_path / "b")])
    assert res.exit_code == 2 and "not searched" not in res.stderr and "no .las" in res.stderr


def test_stats_prints_integer_ranges_as_integers_and_says_when_colour_is_absent():
    from tests.conftest import SAMPLE

    res = runner.invoke(app, ["stats", "--no-duplicates", str(SAMPLE)])
    assert res.exit_code == 0, res.output
    rows = {line.split("│")[1].strip(): line.split("│")[2].strip() for line in res.stdout.splitlines()
            if line.count("│") >= 3}
    assert rows["intensity range"] == "64, 2,562"  # the shipped IGN sample
    assert rows["red range"] == "0 (all zero: no colour recorded)"
    assert "." in rows["gps_time range"]


def test_two_outputs_on_stdout_are_refused(tmp_path):
    """``-o - --rejected -`` wrote two LAZ files one after the other on stdout, exit 0 (a reader downstream saw
    the first only: the rejected points vanished)."""
    from tests.conftest import SAMPLE

    res = runner.invoke(app, ["filter", str(SAMPLE), "-o", "-", "--rejected", "-", "--action", "remove"])
    assert res.exit_code == 2 and "two outputs" in res.stderr and not res.stdout_bytes, res.output


@pytest.mark.parametrize("side", [["segment", "--preview", "/proc/p.png"], ["ground", "--dtm", "/sys/d.tif"]])
def test_a_side_output_that_cannot_be_written_stops_the_run_before_any_output(tmp_path, side, tiny_weights):
    """As root, ``os.access`` says yes to /proc and /sys: the points were committed, then the preview or the
    DTM failed (exit 2 with the output on disk). A file is now made and removed in each output's folder first."""
    from tests.conftest import SAMPLE

    command, *extra = side
    weights = ["-w", str(tiny_weights)] if command == "segment" else []
    res = runner.invoke(app, [command, str(SAMPLE), "-o", str(tmp_path / "o.laz"), *extra, *weights, "-q"])
    assert res.exit_code == 2 and "cannot write in folder" in res.stderr, res.output
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("command,option,says", [
    (["ground"], "--keep-classes", "--keep-classes '': empty"),
    (["segment"], "--keep-classes", "--keep-classes '': empty"),
    (["filter"], "--method", "--method ''"),
    (["filter"], "--tmp-dir", "--tmp-dir '': empty"),
])
def test_an_empty_option_value_is_refused_not_read_as_none(tmp_path, monkeypatch, command, option, says):
    """``--keep-classes ""`` made noise ground, ``--method ""`` ran auto, ``--tmp-dir ''`` spilled into the
    current folder: a script's unset variable must not drop a safeguard or change the method unseen."""
    from tests.conftest import SAMPLE

    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, [*command, str(SAMPLE), "-o", "out.laz", option, ""])
    assert res.exit_code == 2 and says in res.stderr, res.output
    assert not any(tmp_path.iterdir())
