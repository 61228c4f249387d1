"""The spill on disk: raw integer coordinates that decode to the same bits, and runs without a record cache."""

from __future__ import annotations

import hashlib
import os

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

import fgcloud.tiling.records as records_module
import fgcloud.tiling.spill as spill_module
import fgcloud.tiling.tiled as tiled_module
from fgcloud.cli.main import app
from fgcloud.io import open_cloud
from fgcloud.tiling import BLOCK_DTYPE, TiledCloud
from fgcloud.tiling.tiled import SPILL_DTYPE, RecordStore
from tests.conftest import FIXTURES, shared

runner = CliRunner()
IGN_GRID = "als/ign/tiles_770500_6277500"


def reference_blocks(tiled: TiledCloud) -> np.ndarray:
    """Every point as BLOCK_DTYPE by laspy's own scaled coordinates (the arithmetic the spill used to store)."""
    out = np.empty(tiled.n_points, dtype=BLOCK_DTYPE)
    for k, cloud in enumerate(tiled.clouds):
        f = tiled.factors[k]
        start = int(tiled.offsets[k])
        for rec in cloud.chunks(100_000):
            part = out[start : start + len(rec)]
            part["x"] = np.asarray(rec.x) * f[0] - tiled.origin[0]
            part["y"] = np.asarray(rec.y) * f[0] - tiled.origin[1]
            part["z"] = np.asarray(rec.z) * f[1] - tiled.origin[2]
            names = set(rec.point_format.dimension_names)
            for name in BLOCK_DTYPE.names[3:-1]:
                part[name] = np.asarray(rec[name]) if name in names else 0
            part["index"] = np.arange(start, start + len(rec))
            start += len(rec)
    return out


def rescaled_copy(src, dest, scale: float, offset: tuple[float, float, float]):
    """A real file with other scales and offsets (coordinates re-quantised by laspy)."""
    las = laspy.read(src)
    las.change_scaling(scales=[scale] * 3, offsets=list(offset))
    las.write(dest)
    return dest


@pytest.mark.parametrize("case", ["ign_pair", "feet", "copc_offsets", "ply", "mixed_scales"])
def test_spill_decodes_to_the_bits_of_laspy_coordinates(tmp_path, case):
    """Every tile's core and halo, decoded from the 31-byte spill records, equal byte for byte what laspy's
    scaled coordinates give (the old 43-byte spill stored those), for one file, feet, odd scales and offsets,
    PLY, and two files of different scales in one cloud."""
    if case == "ign_pair":
        paths = sorted(shared(IGN_GRID).glob("*.laz"))[:2]
    elif case == "feet":
        paths = [shared("io/autzen_trim.laz")]
    elif case == "copc_offsets":
        paths = [shared("io/lone-star.copc.laz")]
    elif case == "ply":
        paths = [FIXTURES / "simple_binary.ply"]
    else:
        first = sorted(shared(IGN_GRID).glob("*.laz"))[0]
        paths = [first, rescaled_copy(sorted(shared(IGN_GRID).glob("*.laz"))[1], tmp_path / "rescaled.laz", 0.001,
                                      (770_000.123, 6_277_000.456, -12.5))]
    clouds = [open_cloud(p) for p in paths]
    (tmp_path / "work").mkdir()
    tiled = TiledCloud.build(clouds, tmp_path / "work", tile_points=20_000, halo=2.0)
    ref = reference_blocks(tiled)
    assert len(tiled.tiles) > 1 or case == "ply"
    seen = 0
    for tile in tiled.tiles:
        assert os.path.getsize(tile.core_path) == tile.n_core * SPILL_DTYPE.itemsize
        core, halo = tile.load()
        for block in (core, halo):
            assert block.dtype == BLOCK_DTYPE
            assert block.tobytes() == ref[block["index"]].tobytes()
        seen += len(core)
    assert seen == tiled.n_points
    tiled.close()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("command", [["filter"], ["sample", "--ratio", "0.3"]])
def test_without_record_cache_the_output_is_the_same(tmp_path, monkeypatch, command):
    """A disk too small for the record cache: the LAZ is decoded again in each pass, the output is the same
    bytes, the user is told, and no cache file is written."""
    src = shared(IGN_GRID) / "test_data_77055_627760_LA93_IGN69.laz"
    res = run(*command, src, "-o", tmp_path / "cached.laz", "--tile-points", "20000")
    assert res.exit_code == 0, res.output
    made = []
    real_open = open

    def spy(path, mode="r", *a, **kw):
        if "records_" in str(path) and "w" in mode:
            made.append(path)
        return real_open(path, mode, *a, **kw)

    monkeypatch.setattr(tiled_module, "LATER_BYTES_PER_POINT", 10**15)
    monkeypatch.setattr("builtins.open", spy)
    res = run(*command, src, "-o", tmp_path / "decoded.laz", "--tile-points", "20000")
    assert res.exit_code == 0, res.output
    assert "decoding the file again in each pass" in res.stderr
    assert not made
    assert sha(tmp_path / "decoded.laz") == sha(tmp_path / "cached.laz")


def test_a_file_changed_between_passes_is_an_error(tmp_path):
    """Without a cache, each pass reads the input again: a file changed in between is refused, not mixed."""
    src = tmp_path / "in.laz"
    src.write_bytes((FIXTURES / "test_noepsg_043500_629205_IGN69.laz").read_bytes())
    store = RecordStore(open_cloud(src), None)
    assert store.decodes
    assert sum(len(r) for _, r in store.chunks(1000)) == store.cloud.point_count
    st = os.stat(src)
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    with pytest.raises(Exception, match="changed while being read"):
        next(iter(store.chunks(1000)))


def test_a_las_file_changed_between_passes_is_an_error(tmp_path):
    """LAS is read in place in every pass: the same check applies (a rewrite of the same size included)."""
    src = tmp_path / "in.las"
    src.write_bytes((FIXTURES / "warsaw_small.las").read_bytes())
    store = RecordStore(open_cloud(src), None)
    assert store.rereads and not store.decodes
    assert sum(len(r) for _, r in store.chunks(1000)) == store.cloud.point_count
    st = os.stat(src)
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    with pytest.raises(Exception, match="changed while being read"):
        next(iter(store.chunks(1000)))


def test_ply_points_in_memory_get_no_cache_and_no_warning(tmp_path, monkeypatch):
    """PLY points are held in memory: no record cache is written for them, and a short disk says nothing."""
    monkeypatch.setattr(tiled_module, "LATER_BYTES_PER_POINT", 10**15)
    cloud = open_cloud(FIXTURES / "simple_binary.ply")
    tiled = TiledCloud.build([cloud], tmp_path, tile_points=1000, halo=1.0)
    assert not list(tmp_path.glob("records_*")) and not cloud.warnings
    assert sum(len(r) for _, r in tiled.stores[0].chunks(100)) == cloud.point_count


def test_tile_load_memory_is_the_result(tmp_path, monkeypatch):
    """A tile load holds little more than its result: the spill is decoded in chunks into it (decoding it whole
    held 99 bytes a point: the raw records, the result and float64 temporaries)."""
    import tracemalloc

    monkeypatch.setattr(spill_module, "LOAD_CHUNK", 4096)
    cloud = open_cloud(shared(IGN_GRID) / "test_data_77050_627755_LA93_IGN69.laz")
    tiled = TiledCloud.build([cloud], tmp_path, tile_points=10**6, halo=0.0)
    tile = tiled.tiles[0]
    tracemalloc.start()
    core, halo = tile.load()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert len(core) == cloud.point_count > 70_000
    assert peak < 1.1 * (core.nbytes + halo.nbytes) + 4 * 4096 * BLOCK_DTYPE.itemsize


def test_a_file_rewritten_during_a_pass_is_named_as_changed(tmp_path):
    """Rewritten in place while a pass decodes it: "changed while being read", not a decoder's error."""
    src = tmp_path / "in.laz"
    data = (shared(IGN_GRID) / "test_data_77050_627755_LA93_IGN69.laz").read_bytes()  # two LAZ chunks
    src.write_bytes(data)
    store = RecordStore(open_cloud(src), None)
    chunks = store.chunks(500)
    next(chunks)
    with open(src, "r+b") as f:  # garbage over the second LAZ chunk, same size
        f.seek(len(data) * 2 // 3)
        f.write(np.random.default_rng(0).bytes(len(data) // 4))
    st = os.stat(src)
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    with pytest.raises(Exception, match="changed while being read"):
        for _ in chunks:
            pass


# -- a file replaced by one of the same size and modification time (issue 32, item 6) ------------------------
def _same_size_and_mtime(src, data: bytes, at: int, in_place: bool) -> None:
    """Change one byte of ``src`` at ``at``, keeping its size and modification time: renamed over it (a new
    inode) or rewritten in place."""
    st = os.stat(src)
    changed = bytearray(data)
    changed[at] ^= 0xFF
    if in_place:
        with open(src, "r+b") as f:
            f.seek(at)
            f.write(changed[at:at + 1])
    else:
        other = src.with_name("other" + src.suffix)
        other.write_bytes(bytes(changed))
        os.replace(other, src)
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert os.stat(src).st_size == st.st_size and os.stat(src).st_mtime_ns == st.st_mtime_ns


@pytest.mark.parametrize("in_place", [False, True])
def test_a_file_replaced_by_one_of_the_same_size_and_mtime_is_an_error(tmp_path, in_place):
    """Renamed over the input (another inode) or rewritten in place past its first 64 KiB (another ctime):
    size and modification time alone said it was the same file, and its points were mixed into the output."""
    import time

    src = tmp_path / "in.las"
    data = (FIXTURES / "warsaw_small.las").read_bytes()
    assert len(data) > (64 << 10) + 1000  # the change lies past the hashed head
    src.write_bytes(data)
    store = RecordStore(open_cloud(src), None)
    assert sum(len(r) for _, r in store.chunks(1000)) == store.cloud.point_count
    time.sleep(0.05)  # past the kernel's timestamp granularity (a jiffy): the rewrite gets another ctime
    _same_size_and_mtime(src, data, len(data) - 7, in_place)
    with pytest.raises(Exception, match="changed while being read"):
        next(iter(store.chunks(1000)))


def test_a_rewrite_that_keeps_every_stat_field_is_caught_by_the_content_hash(tmp_path, monkeypatch):
    """A filesystem whose times are too coarse to differ: the hash of the header and first points still does."""
    import types

    src = tmp_path / "in.las"
    data = (FIXTURES / "warsaw_small.las").read_bytes()
    src.write_bytes(data)
    frozen = os.stat(src)
    monkeypatch.setattr(records_module, "os", types.SimpleNamespace(fstat=lambda fd: frozen))  # every stat the same
    store = RecordStore(open_cloud(src), None)
    assert sum(len(r) for _, r in store.chunks(1000)) == store.cloud.point_count
    _same_size_and_mtime(src, data, 1000, in_place=True)  # a point record inside the first 64 KiB
    with pytest.raises(Exception, match="changed while being read"):
        next(iter(store.chunks(1000)))


def test_a_file_rewritten_during_the_caching_pass_is_an_error(tmp_path, monkeypatch):
    """The pass that writes the record cache is checked too: a rewrite during it would be in the cache."""
    from fgcloud.io.reader import PointCloud

    src = tmp_path / "in.laz"
    data = (FIXTURES / "test_noepsg_043500_629205_IGN69.laz").read_bytes()
    src.write_bytes(data)
    cloud = open_cloud(src)
    original = PointCloud.chunks

    def rewritten_after_the_first(self, chunk_size=1_000_000):
        for k, records in enumerate(original(self, 1000)):
            yield records
            if k == 0:
                _same_size_and_mtime(src, data, 30, in_place=True)  # the header's system identifier

    monkeypatch.setattr(PointCloud, "chunks", rewritten_after_the_first)
    with pytest.raises(Exception, match="changed while being read"):
        TiledCloud.build([cloud], tmp_path, tile_points=1000, halo=1.0)
