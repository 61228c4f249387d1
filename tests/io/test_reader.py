"""Reading every format and every broken file: correct points or a one-line InputError."""

from __future__ import annotations

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.errors import InputError
from fgcloud.io import open_cloud
from fgcloud.io.layout import check_stream_header
from tests.conftest import FIXTURES, SHARED, shared, shared_files

READABLE_SHARED = [
    p for p in shared_files("**/*.la[sz]")
    if "bad/" not in str(p.relative_to(SHARED)) or p.name in {
        "bad_vlr_count.las", "bad-geotiff-keys.las", "gps-time-nan.las", "las14_pdrf6.laz",
        "malformed_extrabytes.las", "test_pdalfail_0643_6319_LA93_IGN69.laz"}
]
BROKEN = {
    "garbage_nVariableLength.las": "claims 1069128089 VLRs",
    "Semis_2022_0906_6665_LA93_IGN69_nok.laz": "corrupt header",
    "simple-laszip-compressor-version-1.2r0.laz": "unsupported LAZ",
    "no_vertex.ply": "no 'vertex' element",
}


@pytest.mark.parametrize("path", READABLE_SHARED, ids=lambda p: str(p.relative_to(SHARED)))
def test_chunks_agree_with_laspy(path):
    cloud = open_cloud(path)
    expected = laspy.read(path)
    got = np.concatenate([c.array for c in cloud.chunks(51_001)]) if len(expected.points) else None
    assert cloud.point_count == len(expected.points)
    if got is not None:
        assert got.tobytes() == expected.points.array.tobytes()


def test_odd_chunk_sizes_on_fixture():
    cloud = open_cloud(FIXTURES / "warsaw_small.las")
    whole = laspy.read(FIXTURES / "warsaw_small.las").points.array
    for size in (1, 42, 50, 51, 2999, 3000, 10_000):
        got = np.concatenate([c.array for c in cloud.chunks(size)])
        assert got.tobytes() == whole.tobytes()


@pytest.mark.parametrize("name,message", sorted(BROKEN.items()))
def test_broken_files_raise_one_line_errors(name, message):
    path = FIXTURES / name
    if not path.exists():
        matches = shared_files(f"bad/**/{name}")
        if not matches:
            pytest.skip(f"{name} not in fixtures and ../shared/data absent")
        path = matches[0]
    with pytest.raises(InputError) as info:
        cloud = open_cloud(path)
        for _ in cloud.chunks(1000):
            pass
    text = str(info.value)
    assert message in text and str(path) in text and "\n" not in text


def test_missing_empty_and_wrong_format(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        open_cloud(tmp_path / "nope.las")
    (tmp_path / "empty.las").write_bytes(b"")
    with pytest.raises(InputError, match="empty file"):
        open_cloud(tmp_path / "empty.las")
    (tmp_path / "text.laz").write_text("hello world, not a point cloud")
    with pytest.raises(InputError, match="not a LAS, LAZ or PLY"):
        open_cloud(tmp_path / "text.laz")
    with pytest.raises(InputError, match="is a directory"):
        open_cloud(tmp_path)


def test_truncated_las_is_rejected(tmp_path):
    data = (FIXTURES / "warsaw_small.las").read_bytes()
    cut = tmp_path / "cut.las"
    cut.write_bytes(data[: len(data) - 1000])
    with pytest.raises(InputError, match="truncated"):
        open_cloud(cut)


def test_truncated_laz_is_rejected(tmp_path):
    data = (FIXTURES / "crop_duplicate.laz").read_bytes()
    cut = tmp_path / "cut.laz"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError):
        cloud = open_cloud(cut)
        for _ in cloud.chunks(100):
            pass


@pytest.mark.parametrize("rel, at", [("io/sample_nc.las", 107), ("io/test1_4.las", 247)])
def test_records_past_the_header_count_are_said(tmp_path, rel, at):
    """A header that declares fewer points than the file holds (a writer that did not patch its count): the
    declared points are read, as laspy and PDAL read them, but the records left unread are said, on one line
    (translate dropped 10 of 14,408 points silently, exit 0). LAS 1.4's count is the 64-bit one."""
    import struct

    data = bytearray(shared(rel).read_bytes())
    fmt = "<Q" if at == 247 else "<I"
    (count,) = struct.unpack_from(fmt, data, at)
    struct.pack_into(fmt, data, at, count - 10)
    short = tmp_path / f"short{shared(rel).suffix}"
    short.write_bytes(bytes(data))
    assert open_cloud(shared(rel)).warnings == []
    res = CliRunner().invoke(app, ["translate", str(short), "-o", str(tmp_path / "out.las"), "-q"])
    assert res.exit_code == 0, res.output
    line = next(w for w in res.stderr.splitlines() if "warning" in w)
    assert f"10 point records past the {count - 10:,} the header declares" in line, line
    assert laspy.read(tmp_path / "out.las").header.point_count == count - 10


def test_laz_chunks_past_the_header_count_are_said(tmp_path):
    """The LAZ form: 100,000 points in two chunks of 50,000, the header patched to 30,000. The chunk table's
    tolerated extra chunk (an empty last one, from some writers) held 50,000 points; 70,000 were dropped
    silently. An empty last chunk stays quiet."""
    import struct

    las = laspy.read(shared("bench/bcts/bcts_1.laz"))
    las.points = las.points[:100_000]
    las.write(tmp_path / "full.laz")
    data = bytearray((tmp_path / "full.laz").read_bytes())
    struct.pack_into("<I", data, 107, 30_000)
    (tmp_path / "short.laz").write_bytes(bytes(data))
    cloud = open_cloud(tmp_path / "short.laz")
    assert sum(len(c) for c in cloud.chunks()) == 30_000
    assert any("points past the 30,000 the header declares (up to 70,000 more)" in w for w in cloud.warnings), \
        cloud.warnings
    assert not any("header declares" in w for w in open_cloud(tmp_path / "full.laz").warnings)


def test_bad_vlr_count_still_reads_its_points():
    cloud = open_cloud(FIXTURES / "bad_vlr_count.las")
    assert sum(len(c) for c in cloud.chunks(4)) == 10


def test_ply_lenient_header_and_label_mapping(tmp_path):
    cloud = open_cloud(FIXTURES / "simple_text.ply")
    assert cloud.point_count == 3 and cloud.format == "ply"
    ply = tmp_path / "labels.ply"
    ply.write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty int class\n"
        "property float curvature\nend_header\n1 2 3 255 0 10 6 0.5\n4 5 6 0 128 255 2 0.25\n"
    )
    points = next(open_cloud(ply).chunks())
    np.testing.assert_allclose(points.x, [1, 4])
    assert list(points.classification) == [6, 2]
    assert list(points.red) == [255 * 257, 0]
    np.testing.assert_allclose(points["curvature"], [0.5, 0.25])


def test_ply_nan_coordinates_rejected(tmp_path):
    ply = tmp_path / "nan.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                   "property float z\nend_header\n1 2 3\nnan 5 6\n")
    with pytest.raises(InputError, match="NaN"):
        open_cloud(ply)


def test_crs_units():
    feet = shared_files("als/pdal/autzen_class.las")
    if not feet:
        pytest.skip("../shared/data absent")
    assert open_cloud(feet[0]).crs.metres_per_unit == pytest.approx(0.3048)
    degrees = open_cloud(FIXTURES / "no-points.las").crs
    assert degrees.geographic and degrees.metres_per_unit is None
    assert open_cloud(FIXTURES / "test_noepsg_043500_629205_IGN69.laz").crs.assumed_metres


@pytest.mark.parametrize("byte", [99, 35, 0x80 | 35, 0xC0 | 11])
def test_a_point_format_outside_0_to_10_is_named_as_the_header_holds_it(tmp_path, byte):
    """A header whose point format byte is 99 was reported as "point format 35" (the byte less LAZ's
    compression bits 6 and 7): the one line now gives the byte itself, for a file and for stdin."""
    data = bytearray(shared("als/pdal/warsaw_small.las").read_bytes())
    assert data[104] == 3
    data[104] = byte
    bad = tmp_path / "pf.las"
    bad.write_bytes(bytes(data))
    res = CliRunner().invoke(app, ["stats", str(bad)])
    err = res.stderr.strip()
    assert res.exit_code == 2 and len(err.splitlines()) == 1, err
    assert f"{bad}: point format {byte} " in err and "0 to 10" in err, err
    with pytest.raises(InputError, match=rf"^<stdin>: .*point format {byte} "):
        check_stream_header(bytes(data[:375]), "<stdin>")
