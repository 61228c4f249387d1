"""convert refuses coordinates no LAS file fgcloud reads can hold (issue 32, item 20): ``convert --from
semantic3d`` took x = 1e30 and wrote a LAZ whose offset every other command refused."""

from __future__ import annotations

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.convert import convert
from fgcloud.io import open_cloud
from tests.convert.util import leftovers, xyz

runner = CliRunner()


def scan(folder, rows):
    folder.mkdir(parents=True, exist_ok=True)
    txt = folder / "s.txt"
    txt.write_text("".join(f"{x!r} {y!r} {z!r} 0 1 2 3\n" for x, y, z in rows))
    return txt


@pytest.mark.parametrize("rows, line, axis", [
    ([(1e30, 2.0, 3.0)], 1, "x"),  # one point: the offset is its own x, every integer 0
    ([(1.0, -2e12, 3.0), (1.5, -2e12 - 7, 3.5)], 2, "y"),
    ([(1.0, 2.0, 1e15), (1.0, 2.0, 1e15 + 1)], 2, "z"),
])
def test_far_coordinates_are_refused(tmp_path, rows, line, axis):
    txt = scan(tmp_path / "in", rows)
    report = convert("semantic3d", [txt], tmp_path / "o.laz")
    assert not report.files and len(report.failed) == 1, report
    error = report.failed[0]["error"]
    assert error.startswith(f"{txt}: line {line}: {axis} = ") and "cannot be stored" in error, error
    assert "at scale 0.0001" in error
    assert not (tmp_path / "o.laz").exists() and not leftovers(tmp_path)
    res = runner.invoke(app, ["convert", "--from", "semantic3d", str(txt), "-o", str(tmp_path / "o.laz")])
    assert res.exit_code == 2 and "cannot be stored" in res.stderr, res.output


def test_the_farthest_storable_coordinates_are_read_back(tmp_path):
    """UTM-sized and larger coordinates that fit are written, and every command reads the file."""
    rows = [(4.0e11, 7.0e6, 100.0), (4.0e11 + 10.5, 7.0e6 + 3.25, 101.0)]
    txt = scan(tmp_path / "in", rows)
    convert("semantic3d", [txt], tmp_path / "o.laz")
    cloud = open_cloud(tmp_path / "o.laz")  # the check every command runs on its inputs
    cloud.close()
    assert np.allclose(xyz(laspy.read(tmp_path / "o.laz")), rows, atol=1e-4, rtol=0)
