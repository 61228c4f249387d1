"""LAS -> PLY -> LAS keeps every CRS pyproj reads (issue 32, item 14): a CRS without an EPSG code (Autzen's
Lambert conformal conic) made every read of the PLY crash (laspy: 'Projected CRS without epsg is not
supported'); a UTM WKT with "°" in its area of use made fgcloud refuse its own PLY (an ASCII header)."""

from __future__ import annotations

import json

import laspy
import pyproj
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.io.crs import crs_from_line, crs_line
from tests.conftest import shared

runner = CliRunner()


def invoke(*args):
    res = runner.invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, (res.output, res.exception)
    return res


@pytest.mark.parametrize("rel", ["io/autzen_trim.laz", "als/de/isprs/samp21-utm.laz", "io/crop_duplicate.laz"])
def test_las_ply_las_keeps_the_crs(tmp_path, rel):
    src = shared(rel)
    crs = laspy.open(src).header.parse_crs()
    ply, back = tmp_path / "a.ply", tmp_path / "b.las"
    invoke("sample", "-q", src, "-o", ply, "--method", "random", "--ratio", "1")
    head = ply.read_bytes().split(b"end_header")[0]
    assert head.isascii()  # PLY headers are ASCII: plyfile refuses anything else
    stats = json.loads(invoke("stats", "--json", "--no-duplicates", ply).stdout)[0]
    assert stats["crs"]["name"] == crs.name, stats["crs"]
    invoke("sample", "-q", ply, "-o", back, "--method", "random", "--ratio", "1")
    again = laspy.open(back).header.parse_crs()
    assert again is not None and again.equals(crs, ignore_axis_order=True), (again, crs)
    assert json.loads(invoke("stats", "--json", "--no-duplicates", back).stdout)[0]["crs"]["name"] == crs.name


def test_a_crs_line_is_ascii_and_exact():
    crs = pyproj.CRS.from_epsg(32632)  # its area of use: "Between 6°E and 12°E, ..."
    assert not crs.to_wkt().isascii()
    line = crs_line(crs)
    assert line.isascii() and "\n" not in line
    assert crs_from_line(line).to_wkt() == crs.to_wkt()
    weird = pyproj.CRS.from_wkt(crs.to_wkt().replace("UTM zone 32N", "UTM zone 32N \\u00b0 back\\slash"))
    assert crs_from_line(crs_line(weird)).to_wkt() == weird.to_wkt()
