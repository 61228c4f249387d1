"""fgcloud translate: format conversion, selection (against masks computed here with laspy) and
reprojection (against pyproj, and a round trip) on real files; streamed results equal whole-file ones."""

from __future__ import annotations

import laspy
import numpy as np
import pyproj
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.io import open_cloud
from fgcloud.runner.pipeline import PipelineOptions, run_pipeline
from fgcloud.translate import TranslateStage, translate_config
from tests.conftest import FIXTURES, shared
from tests.lasraw import read_raw

runner = CliRunner()
TILES = "als/ign/tiles_770500_6277500"
IGN = f"{TILES}/test_data_77050_627755_LA93_IGN69.laz"  # EPSG:2154, LAS 1.4 pf8, 5 returns


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def one_line(res) -> str:
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, res.stderr
    return lines[0]


def attributes(las) -> dict:
    return {n: np.asarray(las[n]) for n in las.point_format.dimension_names if n not in ("X", "Y", "Z")}


def test_lambert93_to_utm31_and_back_stays_within_one_scale_unit(tmp_path):
    src = shared(IGN)
    res = invoke("translate", "-q", src, "-o", tmp_path / "utm.laz", "--crs", "EPSG:32631")
    assert res.exit_code == 0, res.output
    res = invoke("translate", "-q", tmp_path / "utm.laz", "-o", tmp_path / "back.laz", "--crs", "EPSG:2154")
    assert res.exit_code == 0, res.output
    a, utm, back = laspy.read(src), laspy.read(tmp_path / "utm.laz"), laspy.read(tmp_path / "back.laz")
    assert utm.header.parse_crs().to_epsg() == 32631 and back.header.parse_crs().to_epsg() == 2154
    # the UTM file holds pyproj's coordinates to half a scale unit (the grid of the output)
    x, y = pyproj.Transformer.from_crs(2154, 32631, always_xy=True).transform(a.x, a.y)
    np.testing.assert_array_equal(utm.header.scales, a.header.scales)  # metres to metres: the same grid
    assert np.abs(np.asarray(utm.x) - x).max() <= 0.5 * utm.header.scales[0] + 1e-6
    assert np.abs(np.asarray(utm.y) - y).max() <= 0.5 * utm.header.scales[1] + 1e-6
    # and the round trip is within one scale unit of the original, Z unchanged to the integer
    for axis in ("x", "y"):
        assert np.abs(np.asarray(back[axis]) - np.asarray(a[axis])).max() <= a.header.scales[0] + 1e-6
    np.testing.assert_array_equal(np.asarray(back.z), np.asarray(a.z))
    for name, values in attributes(a).items():
        np.testing.assert_array_equal(attributes(back)[name], values, err_msg=name)
    # the input's other VLRs stay (liblas' stale WKT copy and the old WKT go; the target's WKT comes)
    kinds = [(v.user_id, v.record_id) for v in utm.header.vlrs]
    assert kinds.count(("LASF_Projection", 2112)) == 1 and ("liblas", 2112) not in kinds
    assert utm.header.global_encoding.wkt


def test_a_geographic_target_needs_to_be_asked_for(tmp_path):
    src = shared(IGN)
    res = invoke("translate", src, "-o", tmp_path / "geo.laz", "--crs", "EPSG:4326")
    assert res.exit_code == 2
    assert "--allow-geographic" in one_line(res) and not (tmp_path / "geo.laz").exists()
    res = invoke("translate", "-q", src, "-o", tmp_path / "geo.laz", "--crs", "EPSG:4326", "--allow-geographic")
    assert res.exit_code == 0, res.output
    a, geo = laspy.read(src), laspy.read(tmp_path / "geo.laz")
    assert geo.header.scales[0] <= 1e-7  # 1e-8 degrees: at most 1.1 mm, finer than the input's 1 cm
    lon, lat = pyproj.Transformer.from_crs(2154, 4326, always_xy=True).transform(a.x, a.y)
    assert np.abs(np.asarray(geo.x) - lon).max() <= geo.header.scales[0]
    assert np.abs(np.asarray(geo.y) - lat).max() <= geo.header.scales[1]
    np.testing.assert_array_equal(np.asarray(geo.z), np.asarray(a.z))  # heights stay metres



def test_a_file_in_degrees_is_translated(tmp_path):
    """translate measures nothing in metres: a file in degrees converts and reprojects. It was refused ('radii
    and tiles need a projected CRS ... reproject the file first'), so the --allow-geographic output of the test
    above could not be translated back, nor io/epsg_4326.las reprojected or even written as LAZ."""
    src = shared("io/epsg_4326.las")
    res = invoke("translate", "-q", src, "-o", tmp_path / "same.laz")
    assert res.exit_code == 0, res.output
    assert read_raw(tmp_path / "same.laz").records.tobytes() == read_raw(src).records.tobytes()
    res = invoke("translate", "-q", src, "-o", tmp_path / "utm.laz", "--crs", "EPSG:32615", "--range", "Z[:60]")
    assert res.exit_code == 0, res.output
    a, utm = laspy.read(src), laspy.read(tmp_path / "utm.laz")
    keep = np.asarray(a.z) <= 60
    assert 0 < keep.sum() < len(keep) and len(utm.points) == keep.sum()
    x, y = pyproj.Transformer.from_crs(4326, 32615, always_xy=True).transform(np.asarray(a.x)[keep],
                                                                             np.asarray(a.y)[keep])
    assert np.abs(np.asarray(utm.x) - x).max() <= utm.header.scales[0]
    assert np.abs(np.asarray(utm.y) - y).max() <= utm.header.scales[1]
    res = invoke("segment", "-q", src, "-o", tmp_path / "seg.laz")  # a stage that measures still refuses
    assert res.exit_code == 2 and "degrees" in one_line(res)



@pytest.mark.parametrize("options", [["--crs", "EPSG:4326", "--allow-geographic"], ["--in-crs", "EPSG:26915"]],
                         ids=["crs", "in-crs"])
def test_a_las_1_0_file_gets_its_new_crs_records(tmp_path, options):
    """laspy makes no LAS 1.0 header: the CRS records of a 1.0 file's output were a traceback (exit 1)."""
    src = FIXTURES / "1.0_0.las"  # LAS 1.0, point format 0, one point, EPSG:26915
    res = invoke("translate", "-q", src, "-o", tmp_path / "o.las", *options)
    assert res.exit_code == 0, res.output
    a, b = laspy.read(src), laspy.read(tmp_path / "o.las")
    assert b.header.version == a.header.version and len(b.points) == 1
    target = int(options[1].split(":")[1])
    assert b.header.parse_crs().to_epsg() == target
    x, y = pyproj.Transformer.from_crs(26915, target, always_xy=True).transform(a.x, a.y)
    np.testing.assert_allclose([b.x[0], b.y[0]], [x[0], y[0]], atol=b.header.scales[0])



def test_a_compound_crs_into_degrees(tmp_path):
    """AHN's RD New + NAP height (EPSG:7415) into WGS 84 (+ NAP, Z kept): PROJ's transform_bounds takes no
    compound geographic CRS, and the output's offsets were a ProjError traceback (exit 1)."""
    src = shared("als/nl/ahn_2463_9714.laz")
    res = invoke("translate", "-q", src, "-o", tmp_path / "geo.laz", "--crs", "EPSG:4326", "--allow-geographic")
    assert res.exit_code == 0, res.output
    a, geo = laspy.read(src), laspy.read(tmp_path / "geo.laz")
    lon, lat = pyproj.Transformer.from_crs(7415, 4326, always_xy=True).transform(a.x, a.y)
    # within 1e-8 degrees (1.1 mm): PROJ's compound pipeline and its 2D one differ by up to 4e-9
    assert np.abs(np.asarray(geo.x) - lon).max() <= 1e-8 and np.abs(np.asarray(geo.y) - lat).max() <= 1e-8
    np.testing.assert_array_equal(np.asarray(geo.z), np.asarray(a.z))



def test_a_3d_geographic_target_is_written_as_wkt2(tmp_path):
    """WGS 84 3D (EPSG:4979) has no WKT 1: pyproj raises rather than returning nothing, and the CRS record of a
    LAS 1.4 output was a CRSError traceback (exit 1)."""
    src = shared(IGN)
    res = invoke("translate", "-q", src, "-o", tmp_path / "geo3d.laz", "--crs", "EPSG:4979", "--allow-geographic")
    assert res.exit_code == 0, res.output
    geo = laspy.read(tmp_path / "geo3d.laz")
    assert geo.header.parse_crs().to_epsg() == 4979 and geo.header.global_encoding.wkt
    a = laspy.read(src)
    lon, lat, h = pyproj.Transformer.from_crs(2154, 4979, always_xy=True).transform(a.x, a.y, a.z)
    assert np.abs(np.asarray(geo.x) - lon).max() <= geo.header.scales[0]
    assert np.abs(np.asarray(geo.z) - h).max() <= geo.header.scales[2]


def test_feet_become_metres_in_z_too(tmp_path):
    src = shared("als/pdal/autzen_class.las")  # Oregon Lambert in international feet, no vertical CRS
    res = invoke("translate", "-q", src, "-o", tmp_path / "m.laz", "--crs", "EPSG:32610")
    assert res.exit_code == 0, res.output
    a, m = laspy.read(src), laspy.read(tmp_path / "m.laz")
    assert m.header.scales[0] == pytest.approx(0.001)  # 0.01 ft = 3 mm: the next power of ten below, in metres
    np.testing.assert_allclose(np.asarray(m.z), np.asarray(a.z) * 0.3048, atol=m.header.scales[2])


SELECTIONS = {
    "keep 2,6": (["--keep-classes", "2,6"], lambda p: np.isin(p.classification, [2, 6])),
    "drop 1,2": (["--drop-classes", "1,2"], lambda p: ~np.isin(p.classification, [1, 2])),
    "first": (["--returns", "first"], lambda p: p.return_number == 1),
    "last": (["--returns", "last"], lambda p: p.return_number == p.number_of_returns),
    "only": (["--returns", "only"], lambda p: p.number_of_returns == 1),
    "second": (["--returns", "2"], lambda p: p.return_number == 2),
    "z": (["--range", "Z[30:40]"], lambda p: (p.z >= 30) & (p.z <= 40)),
    "intensity open": (["--range", "Intensity(500:]"], lambda p: p.intensity > 500),
    "not ground": (["--range", "Classification![2:2]"], lambda p: p.classification != 2),
    "or within a dimension": (["--range", "Classification[2:2],Classification[6:6]"],
                              lambda p: np.isin(p.classification, [2, 6])),
    "and across": (["--range", "Z[:35],ReturnNumber[2:]", "--keep-classes", "5"],
                   lambda p: (p.z <= 35) & (p.return_number >= 2) & (p.classification == 5)),
}


@pytest.mark.parametrize("name", SELECTIONS)
def test_selection_keeps_the_points_a_laspy_mask_keeps(tmp_path, name):
    src = shared(IGN)
    args, mask = SELECTIONS[name]
    res = invoke("translate", "-q", src, "-o", tmp_path / "s.laz", *args)
    assert res.exit_code == 0, res.output
    a = laspy.read(src)
    keep = np.asarray(mask(a.points), dtype=bool)
    assert 0 < keep.sum() < len(keep), "the selection must keep some points and drop others"
    assert read_raw(tmp_path / "s.laz").records.tobytes() == read_raw(src).records[keep].tobytes()


@pytest.mark.parametrize("chunk", [42, 51, 10_000])
def test_streamed_in_odd_chunks_equals_the_whole_file(tmp_path, chunk):
    cfg = translate_config({"crs": "EPSG:32631", "keep_classes": "2,5,6", "returns": "last", "range_": "Z[25:]"})
    outs = []
    for size in (chunk, 10**7):
        out = tmp_path / f"c{size}.laz"
        cloud = open_cloud(shared(IGN))
        run_pipeline([cloud], str(out), [TranslateStage(cfg)], PipelineOptions(chunk_points=size))
        outs.append(read_raw(out))
    assert outs[0].records.tobytes() == outs[1].records.tobytes() and len(outs[0].records)


@pytest.mark.parametrize("chain", [(".las", ".ply", ".laz"), (".copc.laz", ".las"), (".ply", ".copc.laz", ".laz")])
def test_format_round_trips_keep_every_point_and_attribute(tmp_path, chain):
    src = shared(IGN)
    current = src
    for k, suffix in enumerate(chain):
        out = tmp_path / f"step{k}{suffix}"
        res = invoke("translate", "-q", current, "-o", out)
        assert res.exit_code == 0, res.output
        current = out
    a, b = laspy.read(src), laspy.read(current)
    assert b.header.point_format.id == a.header.point_format.id and len(b.points) == len(a.points)
    # COPC stores points by octree node: compare in a canonical order (the GPS time and position are unique here)
    order = [np.lexsort((np.asarray(p.gps_time), np.asarray(p.Z), np.asarray(p.Y), np.asarray(p.X))) for p in (a, b)]
    for name in a.point_format.dimension_names:
        np.testing.assert_array_equal(np.asarray(b[name])[order[1]], np.asarray(a[name])[order[0]], err_msg=name)
    np.testing.assert_allclose(np.asarray(b.x)[order[1]], np.asarray(a.x)[order[0]], atol=1e-9)
    assert b.header.parse_crs().to_epsg() == 2154


def test_extra_dimensions_survive_a_reprojection(tmp_path):
    src = shared("als/ign/las_with_several_extra_byte_bloc.laz")  # two Extra Bytes VLRs
    res = invoke("translate", "-q", src, "-o", tmp_path / "u.laz", "--crs", "EPSG:32631", "--keep-classes", "2")
    assert res.exit_code == 0, res.output
    a, b = read_raw(src), read_raw(tmp_path / "u.laz")
    keep = laspy.read(src).classification == 2
    # every byte after X/Y/Z (attributes and both extra-bytes blocks) as stored
    assert b.records[:, 12:].tobytes() == a.records[np.asarray(keep)][:, 12:].tobytes()
    eb = [v for v in b.vlrs if v[2:11] == b"LASF_Spec" and v[18:20] == b"\x04\x00"]
    assert eb == [v for v in a.vlrs if v[2:11] == b"LASF_Spec" and v[18:20] == b"\x04\x00"]



def test_range_over_a_dimension_of_the_second_extra_bytes_vlr(tmp_path):
    """IGN's 'confidence' is described by the file's second Extra Bytes VLR, which laspy does not read: --range
    refused it ('the file does not have' it) and offered laspy's 'ExtraBytes' instead."""
    src = shared("als/ign/las_with_several_extra_byte_bloc.laz")
    res = invoke("translate", "-q", src, "-o", tmp_path / "c.laz", "--range", "confidence[5:]")
    assert res.exit_code == 0, res.output
    raw = read_raw(src)
    keep = np.asarray(raw.extra("confidence")) >= 5
    assert 0 < keep.sum() < len(keep)
    assert read_raw(tmp_path / "c.laz").records.tobytes() == raw.records[keep].tobytes()
    res = invoke("translate", "-q", src, "-o", tmp_path / "d.laz", "--range", "Confidence[5:]")  # any case
    assert res.exit_code == 0, res.output
    res = invoke("translate", "-q", src, "-o", tmp_path / "e.laz", "--range", "trust[1:]")
    assert res.exit_code == 2 and "Deviation, confidence" in one_line(res)



def test_one_epsg_code_under_two_names_is_one_crs(tmp_path):
    """IGN files in EPSG:2154 name it 'RGF93 / Lambert-93' or, written with a later EPSG database, 'RGF93 v1 /
    Lambert-93': a catalog, a merge and a preview of two of them were refused ('its CRS differs')."""
    from laspy.vlrs.vlrlist import VLRList

    from fgcloud.preview import render

    files = [shared("io/crop_duplicate.laz"), shared(IGN)]
    clouds = [open_cloud(f) for f in files]
    assert [c.crs.epsg for c in clouds] == [2154, 2154] and clouds[0].crs.name != clouds[1].crs.name
    res = invoke("translate", "-q", *files, "-o", tmp_path / "out")
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "out").glob("*.laz")) == sorted(f.name for f in files)
    assert render(clouds, size=64)[:4] == b"\x89PNG"
    # a merge needs one record layout: the tile again, its CRS written under crop_duplicate's older name
    las = laspy.read(files[1])
    las.header.vlrs = VLRList([v for v in las.header.vlrs if v.record_id not in (2112, 34735, 34736, 34737)]
                              + [v for v in laspy.read(files[0]).header.vlrs if v.record_id == 2112])
    las.write(tmp_path / "old_name.laz")
    assert open_cloud(tmp_path / "old_name.laz").crs.name == clouds[0].crs.name
    res = invoke("translate", "-q", files[1], tmp_path / "old_name.laz", "-o", tmp_path / "merged.laz",
                 "--catalog", "merge")
    assert res.exit_code == 0, res.output
    assert len(laspy.read(tmp_path / "merged.laz").points) == 2 * clouds[1].point_count
    res = invoke("translate", "-q", files[0], shared("io/test1_4.las"), "-o", tmp_path / "other")
    assert res.exit_code == 2 and "differs" in one_line(res)  # another code is still another CRS
    for c in clouds:
        c.close()


def test_a_catalog_and_a_merge(tmp_path):
    files = [shared(f"{TILES}/test_data_77055_627755_LA93_IGN69.laz"),
             shared(f"{TILES}/test_data_77060_627755_LA93_IGN69.laz")]
    (tmp_path / "out").mkdir()
    res = invoke("translate", "-q", *files, "-o", tmp_path / "out", "--crs", "EPSG:32631", "--drop-classes", "1")
    assert res.exit_code == 0, res.output
    for f in files:
        a, b = laspy.read(f), laspy.read(tmp_path / "out" / f.name)
        assert len(b.points) == int((a.classification != 1).sum()) and b.header.parse_crs().to_epsg() == 32631
    res = invoke("translate", "-q", *files, "-o", tmp_path / "merged.laz", "--catalog", "merge")
    assert res.exit_code == 0, res.output
    merged = laspy.read(tmp_path / "merged.laz")
    assert len(merged.points) == sum(laspy.read(f).header.point_count for f in files)


def test_in_crs_assigns_a_crs_without_moving_a_point(tmp_path):
    src = FIXTURES / "warsaw_small.las" if (FIXTURES / "warsaw_small.las").exists() else shared("als/pdal/sample_c.las")
    res = invoke("translate", "-q", src, "-o", tmp_path / "a.las", "--in-crs", "EPSG:2180")
    assert res.exit_code == 0, res.output
    out = laspy.read(tmp_path / "a.las")
    assert out.header.parse_crs().to_epsg() == 2180
    assert read_raw(tmp_path / "a.las").records.tobytes() == read_raw(src).records.tobytes()


@pytest.mark.parametrize("args, message", [
    (["--crs", "EPSG:999999"], "--crs 'EPSG:999999'"),
    (["--range", "Z[0-100]"], "expected DIMENSION[MIN:MAX]"),
    (["--range", "Z[10:0]"], "above the maximum"),
    (["--range", "Colour[0:1]"], "does not have"),
    (["--returns", "middle"], "first, last, only"),
    (["--keep-classes", "2,x"], "--keep-classes"),
])
def test_option_errors_are_one_line_and_write_nothing(tmp_path, args, message):
    res = invoke("translate", shared(IGN), "-o", tmp_path / "o.laz", *args)
    assert res.exit_code == 2
    assert message in one_line(res) and not (tmp_path / "o.laz").exists()


def test_a_file_without_crs_cannot_be_reprojected(tmp_path):
    src = shared("als/pdal/sample_c.las")
    res = invoke("translate", src, "-o", tmp_path / "o.laz", "--crs", "EPSG:32631")
    assert res.exit_code == 2
    line = one_line(res)
    assert str(src) in line and "--in-crs" in line


def test_a_translate_stage_of_run_gives_the_piped_commands(tmp_path):
    """``fgcloud run IN -o OUT ground --hag translate --crs ...``: the bytes of ground then translate piped, but
    for the provenance VLR that names the command (and VLRs in the same order: the CRS where it was)."""
    from tests.lasraw import without_provenance

    src = shared(IGN)
    assert invoke("ground", "-q", src, "-o", tmp_path / "g.laz", "--hag").exit_code == 0
    res = invoke("translate", "-q", tmp_path / "g.laz", "-o", tmp_path / "piped.laz", "--crs", "EPSG:32631",
                 "--drop-classes", "1")
    assert res.exit_code == 0, res.output
    res = invoke("run", src, "-o", tmp_path / "run.laz", "-q", "ground", "--hag", "translate", "--crs", "EPSG:32631",
                 "--drop-classes", "1")
    assert res.exit_code == 0, res.output
    assert without_provenance(tmp_path / "run.laz") == without_provenance(tmp_path / "piped.laz")
