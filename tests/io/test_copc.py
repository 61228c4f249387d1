"""Writing COPC (``-o out.copc.laz``): a valid octree with every point once, every byte kept."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np
import pytest
from laspy.copc import Bounds

from fgcloud.io import copc as copc_writer
from tests.conftest import REPO, SAMPLE, shared


def fgcloud(*args, tmp: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fgcloud", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, env=dict(os.environ, TMPDIR=str(tmp)), timeout=600)


def copclib_says_valid(path: Path) -> None:
    """copc-lib (an independent C++ reader) reads every node and finds every point inside its node."""
    copclib = pytest.importorskip("copclib", reason="copclib (the test extra) validates COPC independently")
    reader = copclib.FileReader(str(path))
    try:
        assert reader.ValidateSpatialBounds()
        assert sum(n.point_count for n in reader.GetAllNodes()) == reader.copc_config.las_header.point_count
    finally:
        reader.Close()


def record_digests(array: np.ndarray) -> list[bytes]:
    """One digest per record: comparing sorted lists compares the records as a multiset."""
    raw = array.view(np.uint8).reshape(len(array), -1)
    return sorted(hashlib.blake2b(r.tobytes(), digest_size=12).digest() for r in raw)


def check_octree(path: Path) -> dict:
    """Every node of the hierarchy decodes, its points lie in its cube, the counts add up, every node's
    parent is there; returns {key: count}."""
    with laspy.CopcReader.open(str(path)) as reader:
        info = reader.copc_info
        root = Bounds(mins=info.center - info.halfsize, maxs=info.center + info.halfsize)
        nodes = copc_writer_nodes(reader)
        total = 0
        for node in nodes:
            pts = reader._fetch_and_decompress_points_of_nodes([node])
            assert len(pts) == node.point_count
            b = node.key.bounds(root)
            xyz = np.stack([pts.x, pts.y, pts.z], axis=1)
            tol = np.asarray(reader.header.scales)
            assert (xyz >= b.mins - tol).all() and (xyz <= b.maxs + tol).all(), node.key
            total += len(pts)
        assert total == reader.header.point_count
        keys = {(n.key.level, n.key.x, n.key.y, n.key.z): n.point_count for n in nodes}
        for d, x, y, z in keys:
            if d:
                assert (d - 1, x // 2, y // 2, z // 2) in keys
        return keys


def copc_writer_nodes(reader) -> list:
    from laspy.copc import load_octree_for_query

    return [n for n in load_octree_for_query(reader.source, reader.copc_info, reader.root_page) if n.point_count]


def test_filter_writes_a_valid_copc_with_the_same_records_as_laz(tmp_path):
    a, b = tmp_path / "out.laz", tmp_path / "out.copc.laz"
    for target in (a, b):
        r = fgcloud("filter", SAMPLE, "-o", target, "--action", "classify", "-q", tmp=tmp_path)
        assert r.returncode == 0, r.stderr
    laz, copc = laspy.read(a), laspy.read(b)
    assert laz.header.point_format.id == copc.header.point_format.id == 8
    assert list(laz.point_format.dimension_names) == list(copc.point_format.dimension_names)
    assert record_digests(laz.points.array) == record_digests(copc.points.array)  # every record, once
    assert copc.header.parse_crs().to_epsg() == 2154
    keys = check_octree(b)
    assert len(keys) >= 1
    copclib_says_valid(b)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith("fgcloud-")]  # the spool is gone


def test_a_dense_file_gets_levels_and_a_bounds_query_reads_part(tmp_path):
    src = shared("io/lone-star.copc.laz")
    out = tmp_path / "lone.copc.laz"
    r = fgcloud("sample", src, "-o", out, "--method", "random", "--ratio", "0.9", "-q", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    keys = check_octree(out)
    copclib_says_valid(out)
    assert max(k[0] for k in keys) >= 2 and all(n <= copc_writer.RESOLUTION ** 3 for n in keys.values())
    with laspy.CopcReader.open(str(out)) as reader:
        part = reader.query(Bounds(mins=np.array([515380.0, 4918350.0]), maxs=np.array([515385.0, 4918355.0])))
        coarse = reader.query(level=0)
    assert 0 < len(part) < reader.header.point_count / 10
    assert 0 < len(coarse) < reader.header.point_count  # level 0 is a thinned view, as viewers expect


def test_streamed_nodes_give_the_same_file_as_in_memory(tmp_path, monkeypatch):
    """Nodes larger than MEMORY_POINTS go through files: same records, same octree, same bytes."""
    from fgcloud.io.reader import open_cloud
    from fgcloud.io.writer import OutputSet, output_header

    def write(target: Path) -> bytes:
        cloud = open_cloud(SAMPLE)
        try:
            out = output_header(cloud)
            with OutputSet() as outputs:
                sink = outputs.open(target, out, "copc")
                for chunk in cloud.chunks(9_973):
                    sink.write_points(chunk)
        finally:
            cloud.close()
        return target.read_bytes()

    monkeypatch.setattr(copc_writer, "LEAF_POINTS", 2_000)  # levels enough to stream in a small file
    memory = write(tmp_path / "a.copc.laz")
    monkeypatch.setattr(copc_writer, "MEMORY_POINTS", 5_000)
    monkeypatch.setattr(copc_writer, "CHUNK", 7_000)
    streamed = write(tmp_path / "b.copc.laz")
    assert memory == streamed
    keys = check_octree(tmp_path / "b.copc.laz")
    assert max(k[0] for k in keys) >= 2
    copclib_says_valid(tmp_path / "b.copc.laz")


def test_las_12_point_format_1_becomes_6_with_the_same_values(tmp_path):
    src = shared("als/pdal/autzen_class.las")
    out = tmp_path / "autzen.copc.laz"
    r = fgcloud("filter", src, "-o", out, "--action", "classify", "-q", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    ref = laspy.read(src)
    got = laspy.read(out)
    assert got.header.version.minor == 4 and got.header.point_format.id in (6, 7)
    check_octree(out)
    copclib_says_valid(out)
    for dim in ("X", "Y", "Z", "intensity", "return_number", "number_of_returns", "gps_time"):
        a = np.sort(np.asarray(ref[dim]).astype(np.float64))
        b = np.sort(np.asarray(got[dim]).astype(np.float64))
        assert np.array_equal(a, b), dim
    # the legacy scan angle rank (degrees) is the 1.4 scan angle (0.006 degree units), not zeroed
    rank = np.sort(np.asarray(ref.scan_angle_rank).astype(np.float64))
    angle = np.sort(np.asarray(got.scan_angle) * 0.006)  # whole degrees to the nearest 0.006 degree
    assert rank.min() < 0 and np.abs(angle - rank).max() <= 0.003
    assert got.header.global_encoding.gps_time_type == ref.header.global_encoding.gps_time_type


def test_extra_dimensions_are_kept_by_name_and_value(tmp_path):
    src = shared("io/extrabytes.las")
    out = tmp_path / "eb.copc.laz"
    r = fgcloud("filter", src, "-o", out, "--action", "classify", "--density-dim", "nr", "-q", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    plain = tmp_path / "eb.laz"
    r = fgcloud("filter", src, "-o", plain, "--action", "classify", "--density-dim", "nr", "-q", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    a, b = laspy.read(plain), laspy.read(out)
    assert list(a.point_format.extra_dimension_names) == list(b.point_format.extra_dimension_names)
    assert "nr" in b.point_format.extra_dimension_names
    check_octree(out)
    if a.header.point_format.id in copc_writer.COPC_FORMAT and a.header.point_format.id >= 6:
        assert record_digests(a.points.array) == record_digests(b.points.array)
    else:
        for name in a.point_format.extra_dimension_names:
            assert np.array_equal(np.sort(np.asarray(a[name]), axis=0), np.sort(np.asarray(b[name]), axis=0)), name


def test_a_failed_copc_run_leaves_nothing(tmp_path):
    out = tmp_path / "x.copc.laz"
    r = fgcloud("filter", shared("bad/Semis_2022_0906_6665_LA93_IGN69_nok.laz"), "-o", out, tmp=tmp_path)
    assert r.returncode == 2 and not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(("fgcloud-", ".fgcloud-"))]


@pytest.mark.parametrize("fmt", [4, 5, 9, 10])
def test_waveform_formats_are_refused(fmt):
    from fgcloud.errors import OutputError

    with pytest.raises(OutputError, match="waveform"):
        copc_writer.copc_point_format(laspy.PointFormat(fmt))


def test_extra_bytes_vlrs_gps_time_type_and_planes_as_stored(tmp_path):
    """Two extra-bytes VLRs (IGN): their bytes as stored (names, no-data, min/max), the adjusted-standard
    GPS time bit, and points on octree split planes inside their node for copc-lib."""
    from fgcloud.io.layout import read_layout

    src = shared("als/ign/las_with_several_extra_byte_bloc.laz")
    outs = {}
    for name in ("x.laz", "x.copc.laz"):
        r = fgcloud("sample", src, "-o", tmp_path / name, "--method", "random", "--ratio", "1", "-q", tmp=tmp_path)
        assert r.returncode == 0, r.stderr
        path = tmp_path / name
        outs[name] = read_layout(path, path.stat().st_size, name)
    eb = {k: [v.data for v in lay.vlrs if v.is_extra_bytes] for k, lay in outs.items()}
    assert len(eb["x.laz"]) == 2 and eb["x.copc.laz"] == eb["x.laz"]
    a, b = laspy.read(tmp_path / "x.laz"), laspy.read(tmp_path / "x.copc.laz")
    assert b.header.global_encoding.gps_time_type == a.header.global_encoding.gps_time_type == 1
    assert record_digests(a.points.array) == record_digests(b.points.array)
    copclib_says_valid(tmp_path / "x.copc.laz")


def test_a_cropped_copc_of_a_copc_is_valid(tmp_path):
    out = tmp_path / "c.copc.laz"
    r = fgcloud("sample", shared("io/lone-star.copc.laz"), "-o", out, "--method", "random", "--ratio", "1",
                "--bounds", "515370,4918345,515395,4918375", "-q", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    check_octree(out)
    copclib_says_valid(out)


def test_the_waveform_refusal_names_the_output(tmp_path):
    from fgcloud.errors import OutputError
    from fgcloud.io.reader import open_cloud
    from fgcloud.io.writer import OutputSet, output_header

    cloud = open_cloud(SAMPLE)
    try:
        out = output_header(cloud)
        object.__setattr__(out, "header", laspy.LasHeader(version="1.4", point_format=4))
        with pytest.raises(OutputError, match=r"w\.copc\.laz: point format 4 has waveform packets"):
            with OutputSet() as outputs:
                outputs.open(tmp_path / "w.copc.laz", out, "copc")
    finally:
        cloud.close()
    assert list(tmp_path.iterdir()) == []
