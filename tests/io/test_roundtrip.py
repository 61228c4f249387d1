"""Round trips keep every record byte, VLR, EVLR and extra dimension; outputs are atomic."""

from __future__ import annotations

import laspy
import numpy as np
import pytest
from laspy.vlrs.vlrlist import VLRList

from fgcloud.errors import OutputError
from fgcloud.io import check_target, open_cloud, output_header, write_cloud
from tests.conftest import FIXTURES, shared
from tests.lasraw import read_raw


def copy_file(src, dst, fmt, chunk=777):
    cloud = open_cloud(src)
    with write_cloud(dst, output_header(cloud), fmt) as sink:
        for points in cloud.chunks(chunk):
            sink.write_points(points)


def raw_vlrs(path):
    """Every VLR's bytes, in order, except the ones that describe the storage (LASzip, COPC) and fgcloud's
    provenance (io/provenance.py; tests/io/test_provenance.py)."""
    return [v for v in read_raw(path).vlrs if v[2:18].rstrip(b"\0") not in (b"laszip encoded", b"copc", b"fgcloud")]


def vlr_set(header):
    return [(v.user_id, v.record_id, v.record_data_bytes()) for v in header.vlrs
            if v.user_id not in ("laszip encoded", "copc", "fgcloud")]  # fgcloud: provenance (io/provenance.py)


def extra_dims(header):
    return [(d.name, d.dtype, d.description) for d in header.point_format.extra_dimensions]


@pytest.mark.parametrize("name,fmt", [("warsaw_small.las", "las"), ("crop_duplicate.laz", "laz"),
                                      ("warsaw_small.las", "laz"), ("crop_duplicate.laz", "las"),
                                      ("1.0_0.las", "las"), ("no-points.las", "laz")])
def test_las_laz_round_trip_identical_records(tmp_path, name, fmt):
    src = FIXTURES / name
    dst = tmp_path / f"out.{fmt}"
    copy_file(src, dst, fmt)
    a, b = laspy.read(src), laspy.read(dst)
    assert a.points.array.tobytes() == b.points.array.tobytes()
    assert a.header.version == b.header.version and a.header.point_format == b.header.point_format
    np.testing.assert_array_equal(a.header.scales, b.header.scales)
    np.testing.assert_array_equal(a.header.offsets, b.header.offsets)
    assert vlr_set(a.header) == vlr_set(b.header)
    assert extra_dims(a.header) == extra_dims(b.header)
    ra, rb = read_raw(src), read_raw(dst)
    assert raw_vlrs(src) == raw_vlrs(dst)  # byte for byte, in order
    # signature .. system identifier, date: as stored; the generating software says fgcloud (io/provenance.py)
    assert ra.header[:58] == rb.header[:58] and ra.header[90:94] == rb.header[90:94]
    assert (ra.records == rb.records).all()


def test_round_trip_real_extra_bytes_file(tmp_path):
    src = shared("als/ign/las_with_several_extra_byte_bloc.laz")
    copy_file(src, tmp_path / "o.laz", "laz", chunk=100_003)
    a, b = laspy.read(src), laspy.read(tmp_path / "o.laz")
    assert a.points.array.tobytes() == b.points.array.tobytes()
    assert a.header.parse_crs() == b.header.parse_crs()
    assert raw_vlrs(src) == raw_vlrs(tmp_path / "o.laz")  # both Extra Bytes VLRs, in place
    assert read_raw(tmp_path / "o.laz").extra_layout() == read_raw(src).extra_layout()


def test_evlrs_survive(tmp_path):
    src = FIXTURES / "crop_duplicate.laz"
    las = laspy.read(src)
    las.evlrs = VLRList([laspy.VLR("fgcloud_test", 42, "an evlr", b"payload")])
    with_evlr = tmp_path / "evlr.las"
    las.write(with_evlr)
    copy_file(with_evlr, tmp_path / "copy.laz", "laz")
    out = laspy.read(tmp_path / "copy.laz")
    assert [(v.user_id, v.record_id, v.record_data_bytes()) for v in out.evlrs] == [("fgcloud_test", 42, b"payload")]


def test_ply_las_ply_round_trip(tmp_path):
    copy_file(FIXTURES / "warsaw_small.las", tmp_path / "a.ply", "ply")
    copy_file(tmp_path / "a.ply", tmp_path / "b.las", "las")
    a, b = laspy.read(FIXTURES / "warsaw_small.las"), laspy.read(tmp_path / "b.las")
    assert a.header.point_format.id == b.header.point_format.id
    assert a.points.array.tobytes() == b.points.array.tobytes()


def test_ply_input_to_las_keeps_properties(tmp_path):
    copy_file(FIXTURES / "simple_binary.ply", tmp_path / "p.las", "las")
    las = laspy.read(tmp_path / "p.las")
    assert len(las.points) == 3


def test_failed_write_leaves_nothing(tmp_path):
    cloud = open_cloud(FIXTURES / "warsaw_small.las")
    target = tmp_path / "out.laz"
    with pytest.raises(RuntimeError):
        with write_cloud(target, output_header(cloud), "laz") as sink:
            for i, points in enumerate(cloud.chunks(500)):
                sink.write_points(points)
                if i == 2:
                    raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_interrupt_leaves_nothing(tmp_path):
    cloud = open_cloud(FIXTURES / "warsaw_small.las")
    with pytest.raises(KeyboardInterrupt):
        with write_cloud(tmp_path / "o.las", output_header(cloud), "las") as sink:
            sink.write_points(next(cloud.chunks(10)))
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_check_target(tmp_path):
    src = tmp_path / "in.las"
    src.write_bytes((FIXTURES / "warsaw_small.las").read_bytes())
    cloud = open_cloud(src)
    with pytest.raises(OutputError, match="overwrite an input"):
        check_target(src, [cloud], force=True)
    existing = tmp_path / "exists.las"
    existing.write_bytes(b"x")
    with pytest.raises(OutputError, match="--force"):
        check_target(existing, [cloud], force=False)
    check_target(existing, [cloud], force=True)
    with pytest.raises(OutputError, match="does not exist"):
        check_target(tmp_path / "nofolder" / "o.las", [cloud], force=False)


@pytest.mark.parametrize("rel", ["bad/test_pdalfail_0643_6319_LA93_IGN69.laz", "io/extrabytes.las",
                                 "io/lone-star.copc.laz", "bad/malformed_extrabytes.las", "io/test1_4.las"])
def test_round_trip_shared_edge_cases(tmp_path, rel):
    src = shared(rel)
    for fmt in ("las", "laz"):
        dst = tmp_path / f"o.{fmt}"
        copy_file(src, dst, fmt, chunk=50_001)
        a, b = laspy.read(src), laspy.read(dst)
        assert a.points.array.tobytes() == b.points.array.tobytes()
        assert extra_dims(a.header) == extra_dims(b.header)
        assert raw_vlrs(src) == raw_vlrs(dst)
        assert (read_raw(src).records == read_raw(dst).records).all()


def test_output_gets_normal_file_mode(tmp_path):
    import os

    copy_file(FIXTURES / "warsaw_small.las", tmp_path / "o.las", "las")
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "o.las").stat().st_mode & 0o777 == 0o666 & ~mask


def invoke_ok(*args) -> bool:
    from typer.testing import CliRunner

    from fgcloud.cli.main import app

    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, res.output
    return True


def test_ply_outputs_keep_the_crs_in_a_comment(tmp_path):
    # PLY has no CRS: fgcloud writes the input's as one WKT comment line and reads it back into a WKT VLR
    from tests.conftest import SAMPLE

    ply = tmp_path / "sample.ply"
    assert invoke_ok("filter", "-q", SAMPLE, "-o", ply)
    head = ply.read_bytes()[:4096].split(b"end_header")[0].decode()
    crs_lines = [line for line in head.splitlines() if line.startswith("comment fgcloud crs_wkt ")]
    assert len(crs_lines) == 1 and "Lambert-93" in crs_lines[0]
    back = tmp_path / "back.las"
    assert invoke_ok("filter", "-q", ply, "-o", back)
    assert laspy.read(back).header.parse_crs().to_epsg() == 2154
    bare = tmp_path / "bare.ply"  # a file without a CRS gets no comment
    assert invoke_ok("filter", "-q", FIXTURES / "test_noepsg_043500_629205_IGN69.laz", "-o", bare)
    assert b"crs_wkt" not in bare.read_bytes()[:4096]
