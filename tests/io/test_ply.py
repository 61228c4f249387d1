"""PLY reading and writing (issue 32): a value that does not fit a LAS field stays an extra dimension,
unchanged, under a name that clashes with nothing; scaled extra dimensions survive LAS → PLY → LAS
exactly; what fgcloud's comments claim is checked against the data; errors name the file."""

from __future__ import annotations

import tempfile
from pathlib import Path

import laspy
import numpy as np
import plyfile
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.errors import InputError, OutputError
from fgcloud.io import open_cloud, output_header, write_cloud
from tests.conftest import FIXTURES, shared

runner = CliRunner()
XYZ = {"x": np.array([1.0, 2.0, 3.0]), "y": np.array([4.0, 5.0, 6.0]), "z": np.array([7.0, 8.0, 9.0])}


def write_ply(path: Path, fields: dict[str, np.ndarray], comments: tuple[str, ...] = ()) -> Path:
    """A binary PLY with one vertex property per field, in order, and the given comment lines."""
    n = len(next(iter(fields.values())))
    data = np.empty(n, dtype=[(k, np.asarray(v).dtype) for k, v in fields.items()])
    for k, v in fields.items():
        data[k] = v
    plyfile.PlyData([plyfile.PlyElement.describe(data, "vertex")], comments=list(comments)).write(str(path))
    return path


def read(path: Path):
    cloud = open_cloud(path)
    return cloud, next(cloud.chunks())


def copy_file(src: Path, dst: Path, fmt: str, chunk: int = 777) -> None:
    cloud = open_cloud(src)
    with write_cloud(dst, output_header(cloud), fmt) as sink:
        for points in cloud.chunks(chunk):
            sink.write_points(points)


def extra_layout(header: laspy.LasHeader) -> list[tuple]:
    """Each extra dimension's name, type, scale and offset (what the values mean)."""
    return [(d.name, d.dtype, None if d.scales is None else list(d.scales), None if d.offsets is None else
             list(d.offsets)) for d in header.point_format.extra_dimensions]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


# -- item 3: an intensity that is not an integer in 0..65535 -----------------------------------------

@pytest.mark.parametrize("values", [np.array([1234.5, 70000, -5]), np.array([70000, -5, 3], dtype="i4"),
                                    np.array([1.0, np.nan, 3.0], dtype="f4")], ids=["float", "int32", "nan"])
def test_odd_intensity_is_kept_exactly_as_an_extra_dimension(tmp_path, values):
    cloud, points = read(write_ply(tmp_path / "i.ply", {**XYZ, "intensity": values}))
    assert list(points.intensity) == [0, 0, 0]  # never a wrapped or truncated value
    kept = np.asarray(points["ply_intensity"])
    assert kept.dtype == values.dtype
    np.testing.assert_array_equal(kept, values)  # every value, NaN included
    assert any("'intensity'" in w and "'ply_intensity'" in w and "left 0" in w for w in cloud.warnings)


def test_odd_intensity_reaches_a_las_output_exactly(tmp_path):
    ply = write_ply(tmp_path / "i.ply", {**XYZ, "intensity": np.array([1234.5, 70000, -5])})
    res = invoke("sample", "-q", ply, "-o", tmp_path / "o.las", "--ratio", "1")
    assert res.exit_code == 0, res.output
    las = laspy.read(tmp_path / "o.las")
    assert list(las["ply_intensity"]) == [1234.5, 70000, -5] and list(las.intensity) == [0, 0, 0]


def test_intensity_that_fits_is_still_mapped(tmp_path):
    cloud, points = read(write_ply(tmp_path / "i.ply", {**XYZ, "intensity": np.array([0, 65535, 7], "u2")}))
    assert list(points.intensity) == [0, 65535, 7] and not list(points.point_format.extra_dimension_names)


# -- item 12: a standard LAS name whose values do not fit its field --------------------------------

@pytest.mark.parametrize("prop,values", [("gps_time", np.array([1.0, np.nan, 3.0])),
                                         ("scan_angle", np.array([1.5, 2.0, -3.25], "f4")),
                                         ("user_data", np.array([1, 256, 3], "i4")),
                                         ("bit_fields", np.array([1, 2, 3], "u1"))])
def test_standard_named_property_that_does_not_fit_stays_an_extra_dimension(tmp_path, prop, values):
    cloud, points = read(write_ply(tmp_path / "p.ply", {**XYZ, prop: values}))
    np.testing.assert_array_equal(np.asarray(points[f"ply_{prop}"]), values)
    if prop != "bit_fields":  # laspy's packed field: not a dimension, only its name is taken
        assert not np.asarray(points[prop]).any()
        assert any(f"'{prop}'" in w and f"'ply_{prop}'" in w for w in cloud.warnings)


def test_renamed_property_does_not_clash_with_an_existing_one(tmp_path):
    fields = {**XYZ, "gps_time": np.array([np.nan, 1.0, 2.0]), "ply_gps_time": np.array([5, 6, 7], "i2")}
    _, points = read(write_ply(tmp_path / "p.ply", fields))
    assert list(points["ply_gps_time"]) == [5, 6, 7]
    np.testing.assert_array_equal(np.asarray(points["ply_ply_gps_time"]), fields["gps_time"])


def test_label_that_does_not_fit_the_stored_point_format(tmp_path):
    # point formats 0-5 hold classes 0..31: code 64 must not be cut to 5 bits
    fields = {**XYZ, "classification": np.array([2, 64, 6], "u1")}
    cloud, points = read(write_ply(tmp_path / "c.ply", fields, ("fgcloud point_format 1",)))
    assert cloud.header.point_format.id == 1
    assert list(points["ply_classification"]) == [2, 64, 6] and list(points.classification) == [0, 0, 0]


# -- item 13: a stored point format without the colours the file has --------------------------------

def test_point_format_without_colour_is_widened_with_a_note(tmp_path):
    rgb = {c: np.array([1, 2, 255], "u1") for c in ("red", "green", "blue")}
    cloud, points = read(write_ply(tmp_path / "f.ply", {**XYZ, **rgb}, ("fgcloud point_format 0",)))
    assert cloud.header.point_format.id == 2
    assert list(points.red) == [257, 514, 65535]
    assert any("point format 0" in w and "point format 2" in w for w in cloud.warnings)


def test_point_format_with_colour_the_file_lacks_is_narrowed(tmp_path):
    cloud, _ = read(write_ply(tmp_path / "f.ply", XYZ, ("fgcloud point_format 7",)))
    assert cloud.header.point_format.id == 6
    assert any("point format 7" in w and "point format 6" in w for w in cloud.warnings)


# -- item 7: comments are claims, checked against the data -------------------------------------------

@pytest.mark.parametrize("comments", [("fgcloud las_scale 1000 1000 1000",),
                                      ("fgcloud las_scale 0.002 0.002 0.002", "fgcloud las_offset 0 0 0"),
                                      ("fgcloud las_scale 0.001 0.001 0.001", "fgcloud las_offset 0.0005 0 0")])
def test_scale_comment_that_changes_coordinates_is_an_error(tmp_path, comments):
    ply = write_ply(tmp_path / "s.ply", {"x": np.array([1.001, 2.0, 3.0]), "y": XYZ["y"], "z": XYZ["z"]}, comments)
    with pytest.raises(InputError, match=r"s\.ply: .*las_scale.*x = 1\.001"):
        open_cloud(ply)
    res = invoke("stats", ply)
    assert res.exit_code == 2 and "s.ply" in res.stderr and len(res.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("comment,what", [("fgcloud las_scale 0 0 0", "las_scale"),
                                          ("fgcloud las_scale 0.01 nan 0.01", "las_scale"),
                                          ("fgcloud las_offset 1 2", "las_offset"),
                                          ("fgcloud point_format 11", "point_format"),
                                          ("fgcloud point_format six", "point_format"),
                                          ("fgcloud scaled a u2 0.01", "scaled")])
def test_malformed_fgcloud_comment_is_an_error(tmp_path, comment, what):
    ply = write_ply(tmp_path / "m.ply", {**XYZ, "a": np.array([1.0, 2.0, 3.0])}, (comment,))
    with pytest.raises(InputError, match=rf"m\.ply: .*{what}"):
        open_cloud(ply)


def test_scale_comment_that_fits_is_used(tmp_path):
    comments = ("fgcloud las_scale 0.25 0.5 1", "fgcloud las_offset 0.5 0 -1")
    cloud, points = read(write_ply(tmp_path / "s.ply", XYZ, comments))
    np.testing.assert_array_equal(cloud.header.scales, [0.25, 0.5, 1])
    np.testing.assert_array_equal(points.x, XYZ["x"])



def test_coordinates_finer_than_the_grid_are_said(tmp_path):
    """x/y/z become LAS integers at 1 mm: PDAL's text_extradim.ply (z = 0.00640115, a float32) came out as 0.006,
    and segment PLY -> PLY moved every such point without a word. Coordinates whose own precision is coarser
    than the grid (float32 at 10^5 m, integers, an fgcloud PLY) are not worth a warning."""
    cloud = open_cloud(shared("io/ply/text_extradim.ply"))
    assert any("1 mm grid: 1 point moved, by up to 0.0005" in w for w in cloud.warnings), cloud.warnings
    for quiet in ("io/ply/simple_binary.ply", "io/ply/mesh.ply"):
        assert not any("grid" in w for w in open_cloud(shared(quiet)).warnings)
    big = {"x": np.array([652000.1, 652000.3], "f4"), "y": np.array([6862000.2, 6862000.9], "f4"),
           "z": np.array([35.5, 36.25], "f4")}  # float32 spacing 0.0625 m and 0.5 m: the grid keeps them
    assert not any("grid" in w for w in read(write_ply(tmp_path / "big.ply", big))[0].warnings)
    fine = {**XYZ, "x": np.array([1.0, 2.0004, 3.0])}
    assert any("1 mm grid" in w for w in read(write_ply(tmp_path / "fine.ply", fine))[0].warnings)
    copy_file(shared("io/ply/text_extradim.ply"), tmp_path / "back.ply", "ply")  # fgcloud's own PLY: on its grid
    assert not any("grid" in w for w in open_cloud(tmp_path / "back.ply").warnings)


def test_rows_past_the_declared_count_are_said(tmp_path):
    """A PLY whose vertex count was not updated: every PLY reader reads the declared rows only, so the rest is
    lost without a word unless it is said (ascii: lines past the rows; binary: bytes past them). Files whose
    body is what their header declares (real ones, fgcloud's own, a mesh with faces) stay quiet."""
    text = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n" \
           b"end_header\n1 2 3\n4 5 6\n7 8 9\n"
    (tmp_path / "more.ply").write_bytes(text)
    cloud = open_cloud(tmp_path / "more.ply")
    assert cloud.header.point_count == 2
    assert any("1 line after the 2 rows its header declares not read" in w for w in cloud.warnings), cloud.warnings
    binary = write_ply(tmp_path / "b.ply", XYZ)
    binary.write_bytes(binary.read_bytes() + np.zeros(3, "<f4").tobytes())  # a fourth vertex, undeclared
    assert any("12 bytes after the 3 rows" in w for w in open_cloud(binary).warnings)
    copy_file(shared("io/ply/text_extradim.ply"), tmp_path / "back.ply", "ply")
    for quiet in (shared("io/ply/simple_binary.ply"), shared("io/ply/mesh.ply"), shared("io/ply/text_extradim.ply"),
                  tmp_path / "back.ply", write_ply(tmp_path / "plain.ply", XYZ)):
        assert not any("not read" in w for w in open_cloud(quiet).warnings), quiet


# -- item 4: scaled extra dimensions --------------------------------------------------------------------

def with_scaled_dims(src: Path, dst: Path) -> laspy.LasData:
    """A copy of a real file with scaled extra dimensions added (u2 at 0.01 + 100, i4 at 0.001, i1 x3)."""
    las = laspy.read(src)
    las.add_extra_dims([
        laspy.ExtraBytesParams("u2_scaled", "u2", scales=np.array([0.01]), offsets=np.array([100.0])),
        laspy.ExtraBytesParams("i4_scaled", "i4", scales=np.array([0.001]), offsets=np.array([0.0])),
        laspy.ExtraBytesParams("triple", "3i1", scales=np.array([0.5, 0.25, 2.0]), offsets=np.array([1.0, 0, -3])),
    ])
    rng = np.random.default_rng(0)
    n = len(las.points)
    las.points.array["u2_scaled"] = rng.integers(0, 65536, n)
    las.points.array["i4_scaled"] = rng.integers(-2**31, 2**31, n)
    las.points.array["triple"] = rng.integers(-128, 128, (n, 3))
    las.write(dst)
    return laspy.read(dst)


def test_scaled_extra_dims_survive_las_ply_las(tmp_path):
    src = with_scaled_dims(FIXTURES / "warsaw_small.las", tmp_path / "s.las")
    copy_file(tmp_path / "s.las", tmp_path / "s.ply", "ply")
    ply = plyfile.PlyData.read(str(tmp_path / "s.ply"))["vertex"].data  # other tools see the true values
    np.testing.assert_array_equal(ply["u2_scaled"], np.asarray(src["u2_scaled"]))
    np.testing.assert_array_equal(ply["triple_2"], np.asarray(src["triple"])[:, 2])
    copy_file(tmp_path / "s.ply", tmp_path / "b.las", "las")
    back = laspy.read(tmp_path / "b.las")
    for name in ("u2_scaled", "i4_scaled"):
        np.testing.assert_array_equal(back.points.array[name], src.points.array[name])
        np.testing.assert_array_equal(np.asarray(back[name]), np.asarray(src[name]))
    for k in range(3):  # an array dimension comes back as one dimension per element, each exact
        np.testing.assert_array_equal(back.points.array[f"triple_{k}"], src.points.array["triple"][:, k])
    assert ("u2_scaled", np.dtype("u2"), [0.01], [100.0]) in extra_layout(back.header)


def test_real_scaled_extra_dims_survive_las_ply_las(tmp_path):
    src = shared("als/dk/1km_6076_548.laz")  # Amplitude u2 and Reflectance i2, both at 0.01 dB
    copy_file(src, tmp_path / "dk.ply", "ply", chunk=10_007)
    copy_file(tmp_path / "dk.ply", tmp_path / "dk.las", "las")
    a, b = laspy.read(src), laspy.read(tmp_path / "dk.las")
    assert extra_layout(a.header) == extra_layout(b.header)
    assert a.points.array.tobytes() == b.points.array.tobytes()


def test_scaled_comment_that_does_not_fit_the_values_keeps_them_as_floats(tmp_path):
    fields = {**XYZ, "a": np.array([657.45, 657.455, 100.0])}  # 657.455 is not on the 0.01 grid
    cloud, points = read(write_ply(tmp_path / "a.ply", fields, ("fgcloud scaled a u2 0.01 100.0",)))
    np.testing.assert_array_equal(np.asarray(points["a"]), fields["a"])
    assert np.asarray(points["a"]).dtype == np.float64
    assert any("'a'" in w and "scaled" in w for w in cloud.warnings)


def test_scaled_comment_out_of_the_types_range_keeps_floats(tmp_path):
    fields = {**XYZ, "a": np.array([50.0, 100.0, 100.01])}  # 50 would be -5000 in a u2
    cloud, points = read(write_ply(tmp_path / "a.ply", fields, ("fgcloud scaled a u2 0.01 100.0",)))
    np.testing.assert_array_equal(np.asarray(points["a"]), fields["a"])


# -- item 22: the writer's errors name the output --------------------------------------------------------

@pytest.mark.parametrize("dim,type,problem", [("big", "i8", "64-bit"), ("a b", "u2", "spaces")])
def test_writer_errors_name_the_output(tmp_path, dim, type, problem):
    las = laspy.LasData(laspy.LasHeader(point_format=6, version="1.4"))
    las.add_extra_dims([laspy.ExtraBytesParams(dim, type)])
    las.x, las.y, las.z = [1.0], [2.0], [3.0]
    las.write(tmp_path / "in.las")
    cloud = open_cloud(tmp_path / "in.las")
    with pytest.raises(OutputError, match=rf"out\.ply: .*{dim!r}.*{problem}"):
        with write_cloud(tmp_path / "out.ply", output_header(cloud), "ply"):
            pass
    assert not (tmp_path / "out.ply").exists()


# -- property: LAS → PLY → LAS over scaled extra dimensions and odd intensities ---------------------------

TYPES = ["u1", "i1", "u2", "i2", "u4", "i4"]
scales = st.sampled_from([0.01, 0.001, 0.1, 0.5, 2.0, 1e-7, 0.0025, 3.0])
offsets = st.one_of(st.just(0.0), st.floats(-1e6, 1e6, allow_nan=False).map(lambda v: round(v, 3)))


@st.composite
def scaled_cloud(draw):
    n = draw(st.integers(1, 40))
    dims = [(f"d{i}", draw(st.sampled_from(TYPES)), draw(scales), draw(offsets))
            for i in range(draw(st.integers(1, 4)))]
    seed = draw(st.integers(0, 2**32 - 1))
    return n, dims, seed


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scaled_cloud())
def test_property_scaled_extra_dims_las_ply_las(case):
    n, dims, seed = case
    rng = np.random.default_rng(seed)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = np.array([0.01, 0.01, 0.001]), np.array([1000.0, -20.0, 0.0])
    header.add_extra_dims([laspy.ExtraBytesParams(d, t, scales=np.array([s]), offsets=np.array([o]))
                           for d, t, s, o in dims])
    las = laspy.LasData(header)
    las.points = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    las.points.array["X"] = rng.integers(-2**31, 2**31, n)
    las.points.array["intensity"] = rng.integers(0, 65536, n)
    for d, t, _, _ in dims:
        info = np.iinfo(t)
        las.points.array[d] = rng.integers(info.min, int(info.max) + 1, n)
    with tempfile.TemporaryDirectory() as tmp:
        las.write(Path(tmp) / "a.las")
        copy_file(Path(tmp) / "a.las", Path(tmp) / "a.ply", "ply", chunk=7)
        copy_file(Path(tmp) / "a.ply", Path(tmp) / "b.las", "las", chunk=11)
        back = laspy.read(Path(tmp) / "b.las")
    assert extra_layout(back.header) == extra_layout(las.header)
    assert back.points.array.tobytes() == las.points.array.tobytes()


odd_intensity = st.lists(st.one_of(st.integers(-2**31, 2**31 - 1).map(float),
                                   st.floats(allow_nan=True, allow_infinity=True, width=64)), min_size=1, max_size=30)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(odd_intensity, st.sampled_from(["f8", "f4", "i4"]))
def test_property_ply_intensity_is_mapped_exactly_or_kept(values, dtype):
    values = np.array(values)
    if dtype == "i4":
        values = np.nan_to_num(values, posinf=0, neginf=0).round().clip(-2**31, 2**31 - 1)
    with np.errstate(over="ignore"):  # a float64 beyond float32's range becomes inf: an odd value too
        values = values.astype(dtype)
    with tempfile.TemporaryDirectory() as tmp:
        xyz = {a: np.zeros(len(values)) for a in "xyz"}
        _, points = read(write_ply(Path(tmp) / "i.ply", {**xyz, "intensity": values}))
    names = list(points.point_format.extra_dimension_names)
    if names:  # kept as it was, intensity left 0
        assert names == ["ply_intensity"] and not points.intensity.any()
        np.testing.assert_array_equal(np.asarray(points["ply_intensity"]), values)
    elif dtype == "i4":  # integers in 0..65535: as they are
        np.testing.assert_array_equal(points.intensity, values)
    else:  # floats in [0, 1]: the documented x 65535
        assert ((values >= 0) & (values <= 1)).all()
        np.testing.assert_array_equal(points.intensity, np.round(values * 65535))
