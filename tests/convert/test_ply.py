"""NPM3D, Toronto-3D and DALES: small binary PLY files with each dataset's properties."""

from __future__ import annotations

import laspy
import numpy as np
import plyfile
import pytest

from fgcloud.convert import convert
from fgcloud.datasets import table
from tests.convert.util import leftovers, xyz


def write_ply(path, fields, element="vertex", text=False):
    """fields: name -> 1-D array (its dtype is the property's)."""
    n = len(next(iter(fields.values())))
    data = np.empty(n, dtype=[(k, v.dtype) for k, v in fields.items()])
    for k, v in fields.items():
        data[k] = v
    plyfile.PlyData([plyfile.PlyElement.describe(data, element)], text=text, byte_order="<").write(str(path))
    return path


def codes(dataset, ids):
    return np.take([c.code for c in table(dataset).classes], ids)


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_npm3d(tmp_path, rng):
    n = 60
    f = {"x": rng.uniform(-100, 100, n).astype("f4"), "y": rng.uniform(-100, 100, n).astype("f4"),
         "z": rng.uniform(30, 60, n).astype("f4"), "reflectance": rng.integers(0, 256, n).astype("u1"),
         "class": rng.integers(0, 10, n).astype("i4"), "x_origin": rng.uniform(0, 1, n)}
    write_ply(tmp_path / "Lille1_1.ply", f)
    report = convert("npm3d", [tmp_path], tmp_path / "out")
    las = laspy.read(tmp_path / "out" / "Lille1_1.laz")
    assert report.points == n and las.header.point_format.id == 6
    assert np.abs(xyz(las) - np.stack([f["x"], f["y"], f["z"]], axis=1)).max() <= 5e-5 + 1e-9
    assert np.array_equal(las.intensity, f["reflectance"])  # 8-bit integers: kept as they are, no raw copy
    assert np.array_equal(las["label"], f["class"]) and np.array_equal(las.classification, codes("npm3d", f["class"]))
    assert list(las.point_format.extra_dimension_names) == ["label", "x_origin"]
    assert np.array_equal(las["x_origin"], f["x_origin"])  # any other property: kept, its own type


def test_toronto3d_utm_rgb_float_labels_and_intensity(tmp_path, rng):
    n = 50
    f = {"x": 627285 + rng.uniform(0, 500, n), "y": 4841948 + rng.uniform(0, 500, n), "z": rng.uniform(0, 30, n),
         "red": rng.integers(0, 256, n).astype("u1"), "green": rng.integers(0, 256, n).astype("u1"),
         "blue": rng.integers(0, 256, n).astype("u1"), "scalar_Intensity": rng.uniform(0, 1500, n).astype("f4"),
         "scalar_GPSTime": rng.uniform(3e5, 4e5, n), "scalar_ScanAngleRank": rng.uniform(-90, 90, n).astype("f4"),
         "scalar_Label": rng.integers(0, 9, n).astype("f4")}
    write_ply(tmp_path / "L002.ply", f)
    convert("toronto3d", [tmp_path / "L002.ply"], tmp_path / "L002.laz")
    las = laspy.read(tmp_path / "L002.laz")
    assert las.header.point_format.id == 7 and (las.header.offsets[:2] > 0).all()  # UTM through the offset
    assert np.abs(xyz(las) - np.stack([f["x"], f["y"], f["z"]], axis=1)).max() <= 5e-5 + 1e-9
    assert np.array_equal(las.red, f["red"].astype(np.uint16) * 257)
    assert np.array_equal(las.gps_time, f["scalar_GPSTime"])
    assert np.array_equal(las["label"], f["scalar_Label"].astype(int))
    assert np.array_equal(las.classification, codes("toronto3d", f["scalar_Label"].astype(int)))
    # float intensity: mapped monotonically into 16 bits, and kept raw
    assert np.array_equal(np.argsort(las.intensity, kind="stable"), np.argsort(f["scalar_Intensity"], kind="stable"))
    assert las.intensity.max() == 65535 and las.intensity.min() == 0
    assert np.array_equal(las["scalar_Intensity"], f["scalar_Intensity"])
    assert np.array_equal(las["scalar_ScanAngleRank"], f["scalar_ScanAngleRank"])


def test_dales_objects_element_instances(tmp_path, rng):
    n = 40
    f = {"x": 5080e3 + rng.uniform(0, 500, n), "y": 54435e2 + rng.uniform(0, 500, n), "z": rng.uniform(0, 80, n),
         "intensity": rng.integers(0, 3000, n).astype("f4"), "sem_class": rng.integers(0, 9, n).astype("i4"),
         "ins_class": rng.integers(0, 400, n).astype("i4")}
    write_ply(tmp_path / "5080_54435_new.ply", f, element="testing")
    convert("dales", [tmp_path / "5080_54435_new.ply"], tmp_path / "t.laz")
    las = laspy.read(tmp_path / "t.laz")
    assert np.array_equal(las["label"], f["sem_class"]) and np.array_equal(las["instance"], f["ins_class"])
    assert np.array_equal(las.classification, codes("dales", f["sem_class"]))
    assert codes("dales", [0, 1, 2, 5, 8]).tolist() == [1, 2, 5, 14, 6]  # unknown, ground, vegetation, wires, buildings
    # float intensity: kept raw, under a prefix (``intensity`` is LAS's own dimension)
    assert list(las.point_format.extra_dimension_names) == ["label", "instance", "ply_intensity"]
    assert np.array_equal(las["ply_intensity"], f["intensity"])


@pytest.mark.parametrize("chunk", [1, 9, 40])
def test_chunk_size_does_not_change_a_byte(tmp_path, rng, chunk):
    n = 40
    f = {"x": rng.uniform(0, 9, n), "y": rng.uniform(0, 9, n), "z": rng.uniform(0, 9, n),
         "scalar_Intensity": rng.uniform(0, 1, n).astype("f4"), "scalar_Label": rng.integers(0, 9, n).astype("f4")}
    write_ply(tmp_path / "a.ply", f)
    convert("toronto3d", [tmp_path / "a.ply"], tmp_path / "whole.laz")
    convert("toronto3d", [tmp_path / "a.ply"], tmp_path / "chunked.laz", chunk_points=chunk)
    assert (tmp_path / "whole.laz").read_bytes() == (tmp_path / "chunked.laz").read_bytes()


@pytest.mark.parametrize("label,expected", [(10, "point 3: label 10 is not a NPM3D class id"),
                                            (2.5, "point 3: label 2.5 is not an integer NPM3D class id")])
def test_bad_labels(tmp_path, label, expected):
    ids = np.array([1, 2, 3, 0, 9], dtype="f4")
    ids[3] = label
    path = write_ply(tmp_path / "Paris.ply", {"x": np.arange(5.0), "y": np.arange(5.0), "z": np.arange(5.0),
                                              "class": ids})
    report = convert("npm3d", [path], tmp_path / "out", chunk_points=2)
    assert report.failed[0]["error"].startswith(f"{path}: {expected}")
    assert not list((tmp_path / "out").rglob("*.laz")) and not leftovers(tmp_path)


def test_test_split_without_labels_and_ascii_ply(tmp_path):
    path = write_ply(tmp_path / "ajaccio_2.ply", {"x": np.arange(3.0), "y": np.zeros(3), "z": np.ones(3)}, text=True)
    report = convert("npm3d", [path], tmp_path / "o.laz")
    las = laspy.read(tmp_path / "o.laz")
    assert not report.files[0]["labelled"] and (las.classification == 0).all() and len(las.points) == 3


def test_not_a_ply(tmp_path):
    bad = tmp_path / "x.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000\nproperty float x\nend_header\n")
    error = convert("dales", [bad], tmp_path / "o.laz").failed[0]["error"]
    assert error.startswith(f"{bad}: ") and "\n" not in error


def test_a_far_outlier_is_named_not_a_valid_point(tmp_path, rng):
    # Toronto-3D in UTM with one point at x = -1e9: the error named point 0 (the offsets come from the chunk)
    n = 500
    f = {"x": 627285 + rng.uniform(0, 500, n), "y": 4841948 + rng.uniform(0, 500, n), "z": rng.uniform(0, 30, n),
         "scalar_Label": rng.integers(0, 9, n).astype("f4")}
    f["x"][350] = -1e9
    write_ply(tmp_path / "far.ply", f)
    report = convert("toronto3d", [tmp_path / "far.ply"], tmp_path / "far.laz")
    assert len(report.failed) == 1 and "point 350: coordinates" in str(report.failed[0])
    assert not (tmp_path / "far.laz").exists() and not leftovers(tmp_path)
