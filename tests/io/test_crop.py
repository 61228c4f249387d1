"""``--bounds`` / ``--polygon``: crop first, on real files, in original order, every byte kept."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np
import pytest

from fgcloud.errors import OptionError
from fgcloud.io import open_cloud
from fgcloud.io.crop import _candidates, crop_cloud, parse_crop
from tests.conftest import REPO, SAMPLE, shared

IGN = "als/ign/Semis_2022_0906_6665_LA93_IGN69_ok.laz"  # 1 km IGN tile, 64,572 points
BOX = "906200,6664200,906600,6664500"
TILES = "als/ign/tiles_770500_6277500"


def fgcloud(*args, tmp: Path, **kw) -> subprocess.CompletedProcess:
    env = dict(os.environ, TMPDIR=str(tmp))
    return subprocess.run([sys.executable, "-m", "fgcloud", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, env=env, timeout=600, **kw)


def work_folders(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if p.name.startswith(("fgcloud-", ".fgcloud-"))]


def inside(path: Path, box) -> np.ndarray:
    """The raw records of ``path`` whose x, y lie in ``box`` (edges included), in file order."""
    las = laspy.read(path)
    x, y = np.asarray(las.x), np.asarray(las.y)
    keep = (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])
    return las.points.array[keep]


def records(path: Path) -> np.ndarray:
    return laspy.read(path).points.array


def box_of(text: str) -> tuple:
    return tuple(float(v) for v in text.split(","))


# -- parsing ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("text, message", [
    ("1,2,3", "four numbers"),
    ("a,b,c,d", "four numbers"),
    ("1,2,nan,4", "finite"),
    ("5,2,3,4", "xmin must be <= xmax"),
])
def test_bad_bounds_are_refused(text, message):
    with pytest.raises(OptionError, match=message):
        parse_crop(text, None)


def test_bounds_take_ours_and_the_pdal_form():
    assert parse_crop("1,2,3,4", None).bounds == (1.0, 2.0, 3.0, 4.0)
    assert parse_crop("([1, 3], [2, 4])", None).bounds == (1.0, 2.0, 3.0, 4.0)  # ([xmin, xmax], [ymin, ymax])
    with pytest.raises(OptionError, match="z limits"):
        parse_crop("([1, 3], [2, 4], [0, 9])", None)


def _geojson(tmp_path: Path, doc) -> str:
    path = tmp_path / "area.geojson"
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return str(path)


@pytest.mark.parametrize("doc, message", [
    ("{not json", "not GeoJSON"),
    ({"type": "Point", "coordinates": [1, 2]}, "a Point geometry"),
    ({"type": "Polygon", "coordinates": [[[0, 0], [2, 2], [2, 0], [0, 2], [0, 0]]]}, "invalid polygon"),
    ({"type": "FeatureCollection", "features": []}, "no polygon"),
    ({"type": "Polygon", "coordinates": [[[0, 0], [1, 0]]]}, "malformed"),
    ([1, 2, 3], "not a GeoJSON object"),
])
def test_bad_polygons_are_refused(tmp_path, doc, message):
    with pytest.raises(OptionError, match=message):
        parse_crop(None, _geojson(tmp_path, doc))


def test_missing_polygon_file_is_refused(tmp_path):
    with pytest.raises(OptionError, match="no such file"):
        parse_crop(None, str(tmp_path / "nope.geojson"))


def test_disjoint_box_and_polygon_are_refused(tmp_path):
    square = {"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]]}
    with pytest.raises(OptionError, match="do not overlap"):
        parse_crop("5,5,6,6", _geojson(tmp_path, square))


# -- cropping real files ---------------------------------------------------------------------------------
def test_crop_keeps_the_points_inside_in_order_with_every_byte():
    path = shared(IGN)
    cloud = open_cloud(path)
    cropped = crop_cloud(cloud, parse_crop(BOX, None))
    try:
        got = np.concatenate([r.array for r in cropped.chunks()])
        want = inside(path, box_of(BOX))
        assert 1000 < len(want) < cloud.point_count
        assert got.tobytes() == want.tobytes()
        assert cropped.name == cloud.name and cropped.identity == cloud.identity
        assert cropped.output_format == "laz"
        folder = cropped.path.parent
    finally:
        cropped.close()
        cloud.close()
    assert not folder.exists()  # the copy goes with the cloud


def test_polygon_crop_matches_an_independent_point_in_polygon_test(tmp_path):
    from matplotlib.path import Path as MplPath

    path = shared(IGN)
    triangle = [[906100.3, 6664100.7], [906900.1, 6664300.2], [906400.9, 6664950.4], [906100.3, 6664100.7]]
    polygon = _geojson(tmp_path, {"type": "Feature", "properties": {}, "geometry": {"type": "Polygon",
                                                                                    "coordinates": [triangle]}})
    cloud = open_cloud(path)
    cropped = crop_cloud(cloud, parse_crop(None, polygon))
    try:
        got = np.concatenate([r.array for r in cropped.chunks()])
    finally:
        cropped.close()
        cloud.close()
    las = laspy.read(path)
    keep = MplPath(np.array(triangle)).contains_points(np.stack([las.x, las.y], axis=1))
    assert 1000 < keep.sum() < len(keep)
    assert got.tobytes() == las.points.array[keep].tobytes()


def test_copc_crop_decodes_only_the_nodes_it_needs():
    path = shared("io/lone-star.copc.laz")
    crop = parse_crop("515380,4918350,515381,4918351", None)
    cloud = open_cloud(path)
    try:
        decoded = sum(len(r) for r in _candidates(cloud, crop))
        cropped = crop_cloud(cloud, crop)
        got = np.concatenate([r.array for r in cropped.chunks()])
        cropped.close()
        streamed = np.concatenate([r.array[crop.mask(np.asarray(r.x), np.asarray(r.y))] for r in cloud.chunks()])
    finally:
        cloud.close()
    assert decoded < cloud.point_count / 3  # the octree, not the whole file
    assert len(got) > 50
    assert got.tobytes() == streamed.tobytes()  # same points, same (file) order


def test_filter_with_bounds_equals_filtering_the_crop(tmp_path):
    """Crop first (PDAL's filters.crop): the same records as filtering a file cropped beforehand."""
    path = shared(IGN)
    pre = tmp_path / "pre.laz"
    las = laspy.read(path)
    x, y = np.asarray(las.x), np.asarray(las.y)
    b = box_of(BOX)
    las.points = las.points[(x >= b[0]) & (x <= b[2]) & (y >= b[1]) & (y <= b[3])]
    las.write(pre)
    r = fgcloud("filter", path, "-o", tmp_path / "a.laz", "--bounds", BOX, "-q", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    r = fgcloud("filter", pre, "-o", tmp_path / "b.laz", "-q", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    a, bb = records(tmp_path / "a.laz"), records(tmp_path / "b.laz")
    assert 1000 < len(a) and a.tobytes() == bb.tobytes()
    assert work_folders(tmp_path) == []


def test_run_chain_crops_like_the_command(tmp_path):
    path = shared(IGN)
    r = fgcloud("run", path, "-o", tmp_path / "chain.laz", "--bounds", BOX, "-q", "filter", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    r = fgcloud("filter", path, "-o", tmp_path / "one.laz", "--bounds", BOX, "-q", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    assert records(tmp_path / "chain.laz").tobytes() == records(tmp_path / "one.laz").tobytes()
    r = fgcloud("run", path, "-o", tmp_path / "x.laz", "filter", "--bounds", BOX, tmp=tmp_path)
    assert r.returncode == 2 and "run option" in r.stderr


def test_stats_of_a_crop(tmp_path):
    path = shared(IGN)
    r = fgcloud("stats", "--json", "--no-duplicates", path, "--bounds", BOX, tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)[0]
    assert doc["points"] == len(inside(path, box_of(BOX)))


def test_empty_crop_is_an_error_with_no_output(tmp_path):
    path = shared(IGN)
    out = tmp_path / "out.laz"
    r = fgcloud("filter", path, "-o", out, "--bounds", "1,2,3,4", tmp=tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "no point lies inside --bounds 1,2,3,4" in r.stderr
    assert "longitude/latitude" in r.stderr
    assert not out.exists() and work_folders(tmp_path) == []


def test_a_crop_cannot_overwrite_its_input(tmp_path):
    src = tmp_path / "tile.laz"
    src.write_bytes(SAMPLE.read_bytes())
    before = src.read_bytes()
    r = fgcloud("filter", src, "-o", src, "--force", "--bounds", "0,0,1e9,1e9", tmp=tmp_path)
    assert r.returncode == 2 and "input" in r.stderr
    assert src.read_bytes() == before


def test_ply_input_keeps_ply_output(tmp_path):
    path = shared("io/ply/simple_binary.ply")
    cloud = open_cloud(path)
    mins, maxs = cloud.header.mins, cloud.header.maxs
    cloud.close()
    mid = (mins + maxs) / 2
    box = f"{mins[0]},{mins[1]},{mid[0]},{maxs[1]}"
    r = fgcloud("filter", path, "-o", tmp_path / "out.ply", "--bounds", box, "--action", "classify", "-q",
                tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out.ply").read_bytes()[:3] == b"ply"


def test_catalog_leaves_out_files_outside_the_box(tmp_path):
    folder = shared(TILES)
    out = tmp_path / "out"
    box = "770500,6277500,770549,6277549"  # inside the first tile only (plus the edges of its neighbours)
    r = fgcloud("filter", folder, "-o", out, "--bounds", box, tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "lie outside" in r.stderr
    written = sorted(p.name for p in out.glob("*.laz"))
    assert written == ["test_data_77050_627755_LA93_IGN69.laz"]
    got = records(out / written[0])
    want_box = box_of(box)
    las = laspy.read(out / written[0])
    assert len(got) > 1000
    assert (np.asarray(las.x) <= want_box[2]).all() and (np.asarray(las.y) <= want_box[3]).all()
    # a different crop is a different run for --resume
    r = fgcloud("filter", folder, "-o", out, "--bounds", "770500,6277500,770540,6277540", "--resume", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    assert len(records(out / written[0])) < len(got)
    assert work_folders(tmp_path) == []


# -- found by an attacker-style review ------------------------------------------------------------------
@pytest.mark.parametrize("text", ['{"type":"Polygon","coordinates":' + "[" * 100_000 + "]" * 100_000 + "}",
                                  "[" * 100_000 + "]" * 100_000])
def test_deeply_nested_geojson_is_one_line_error(tmp_path, text):
    with pytest.raises(OptionError, match="nested too deeply"):
        parse_crop(None, _geojson(tmp_path, text))


def test_one_bracket_pair_is_ambiguous_and_a_bom_is_fine(tmp_path):
    with pytest.raises(OptionError, match="ambiguous"):
        parse_crop("[1,2,3,4]", None)
    square = '{"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]]}'
    path = tmp_path / "bom.geojson"
    path.write_bytes(b"\xef\xbb\xbf" + square.encode())
    assert parse_crop(None, str(path)).box() == (0.0, 0.0, 1.0, 1.0)


def test_a_polygon_declared_in_wgs84_is_refused(tmp_path):
    doc = {"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::4326"}},
           "features": [{"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [
               [[770510, 6277510], [770530, 6277510], [770530, 6277530], [770510, 6277510]]]}}]}
    with pytest.raises(OptionError, match="longitude/latitude"):
        parse_crop(None, _geojson(tmp_path, doc))


def test_messages_print_the_crop_in_full():
    assert parse_crop("770510,6277510,770530.25,6277530", None).describe() == "--bounds 770510,6277510,770530.25,6277530"


def test_stats_of_an_empty_crop_is_an_error_and_a_crop_describes_its_file(tmp_path):
    path = shared("io/lone-star.copc.laz")
    r = fgcloud("stats", "--json", "--no-duplicates", path, "--bounds", "1,2,3,4", tmp=tmp_path)
    assert r.returncode == 2 and r.stdout.strip() in ("", "[]") and "no point lies inside" in r.stderr
    r = fgcloud("stats", "--json", "--no-duplicates", path, "--bounds", "515380,4918350,515385,4918355", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)[0]
    assert doc["format"] == "laz (COPC)" and doc["evlrs"] == 1  # the input's, not the crop copy's
    assert 0 < doc["points"] < doc["crop"]["of_points"] == 518_862


def test_merge_and_preview_read_only_the_files_that_meet_the_box(tmp_path, monkeypatch):
    from fgcloud.io import open_clouds

    folder = shared(TILES)
    files = sorted(str(p) for p in folder.glob("*.laz"))
    crop = parse_crop("770510,6277510,770530,6277530", None)
    with open_clouds(files, crop=crop, skip_outside=True) as clouds:
        assert len(clouds) == 1 and clouds[0].name.endswith("77050_627755_LA93_IGN69.laz")
    r = fgcloud("sample", folder, "-o", tmp_path / "m.laz", "--catalog", "merge", "--method", "random", "--ratio",
                "1", "--bounds", "770540,6277540,770560,6277560", "-q", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "no point lies inside" not in r.stderr
    las = laspy.read(tmp_path / "m.laz")
    assert len(las.points) == sum(len(inside(Path(f), box_of("770540,6277540,770560,6277560"))) for f in files)


def test_a_catalog_file_whose_box_meets_the_polygon_but_no_point_gets_no_output(tmp_path):
    folder = shared(TILES)
    triangle = {"type": "Polygon", "coordinates": [[[770500, 6277500], [770599, 6277500], [770500, 6277599],
                                                    [770500, 6277500]]]}
    out = tmp_path / "out"
    r = fgcloud("sample", folder, "-o", out, "--method", "random", "--ratio", "1", "--polygon",
                _geojson(tmp_path, triangle), tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "1 file has no point inside" in r.stderr
    written = sorted(p.name for p in out.glob("*.laz"))
    assert "test_data_77055_627760_LA93_IGN69.laz" not in written  # its box meets the triangle's, no point does
    assert all(len(records(out / n)) > 0 for n in written) and len(written) >= 2
    manifest = json.loads((out / ".fgcloud-manifest.json").read_text())
    assert sorted(Path(k).name for k in manifest["files"]) == written


def test_points_on_a_slanted_edge_are_kept(tmp_path):
    """The boundary is included also where rounding puts an edge point 1e-10 m outside (shapely alone drops it)."""
    path = shared(TILES + "/test_data_77050_627760_LA93_IGN69.laz")
    triangle = [[770500, 6277500], [770599, 6277500], [770500, 6277599], [770500, 6277500]]
    crop = parse_crop(None, _geojson(tmp_path, {"type": "Polygon", "coordinates": [triangle]}))
    las = laspy.read(path)
    X, Y = np.asarray(las.X, dtype=np.int64), np.asarray(las.Y, dtype=np.int64)  # exact, in 0.01 m units
    sx, sy = las.header.scales[:2]
    ox, oy = las.header.offsets[:2]
    # x + y <= 770500 + 6277599 in exact integer arithmetic (the hypotenuse), and the two legs
    ix = np.round((770500 - ox) / sx).astype(np.int64)
    iy = np.round((6277500 - oy) / sy).astype(np.int64)
    s = np.round((770500 + 6277599 - ox - oy) / sx).astype(np.int64)
    want = (X >= ix) & (Y >= iy) & (X + Y <= s)
    on_edge = int(((X + Y) == s).sum())
    assert on_edge > 5
    got = crop.mask(np.asarray(las.x), np.asarray(las.y))
    assert np.array_equal(got, want)


def test_a_polygon_in_another_declared_crs_is_refused(tmp_path):
    path = shared(TILES + "/test_data_77050_627755_LA93_IGN69.laz")
    doc = {"type": "Polygon", "crs": {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::32612"}},
           "coordinates": [[[770510, 6277510], [770530, 6277510], [770530, 6277530], [770510, 6277510]]]}
    r = fgcloud("stats", path, "--polygon", _geojson(tmp_path, doc), tmp=tmp_path)
    assert r.returncode == 2 and "EPSG:32612" in r.stderr and "EPSG:2154" in r.stderr
    doc["crs"]["properties"]["name"] = "urn:ogc:def:crs:EPSG::2154"  # the file's own: fine
    r = fgcloud("stats", path, "--polygon", _geojson(tmp_path, doc), tmp=tmp_path)
    assert r.returncode == 0, r.stderr


def test_a_mosaic_far_from_every_file_blames_none(tmp_path):
    folder = shared(TILES)
    r = fgcloud("preview", folder, "-o", tmp_path / "p.png", "--bounds", "0,0,10,10", tmp=tmp_path)
    assert r.returncode == 2 and "no input's header box meets --bounds 0,0,10,10 (6 files)" in r.stderr


def test_evaluate_scores_the_crop_and_takes_a_folder(tmp_path, tiny_weights):
    from typer.testing import CliRunner

    from fgcloud.cli.main import app

    folder = shared(TILES)
    res = CliRunner().invoke(app, ["evaluate", str(folder), "--weights", str(tiny_weights), "--json", "--source",
                                   "ign", "--bounds", "770510,6277510,770530,6277530"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    want = len(inside(folder / "test_data_77050_627755_LA93_IGN69.laz", box_of("770510,6277510,770530,6277530")))
    assert len(doc["files"]) == 1 and doc["files"][0]["points"] <= want and doc["points"] > want // 2
