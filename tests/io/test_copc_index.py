"""Reading COPC by node (``--bounds``/``--polygon``): a lying info VLR or hierarchy is a one-line error, never a
wrong crop (issue 32, items 5 and 9). The hostile files are ``io/lone-star.copc.laz`` with bytes patched
as the COPC 1.0 specification lays them out."""

from __future__ import annotations

import signal
import struct
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.errors import InputError
from fgcloud.io import copc as copc_writer
from fgcloud.io import open_cloud
from fgcloud.io.copc_index import CopcIndex
from fgcloud.io.crop import crop_cloud, parse_crop
from tests.conftest import SAMPLE, shared

LONE_STAR = "io/lone-star.copc.laz"  # 518,862 points in 15 nodes, one hierarchy page
BOX = "515370,4918345,515395,4918375"  # 295,759 of its points
INFO = "<5d2Q2d"  # centre x, y, z, half size, spacing, root page offset, size, GPS time min, max
ENTRY = struct.Struct("<4iQii")  # key (level, x, y, z), offset, byte size, point count


class Copc:
    """The bytes of a COPC file and where its info VLR and root hierarchy page are, for patching."""

    def __init__(self, data: bytes) -> None:
        self.data = bytearray(data)
        self.info_at = struct.unpack_from("<H", self.data, 94)[0] + 54  # after the header and the VLR's header
        info = struct.unpack_from(INFO, self.data, self.info_at)
        self.centre, self.half = list(info[:3]), info[3]
        self.root, self.root_size = info[5], info[6]

    def entries(self) -> list[list[int]]:
        return [list(e) for e in ENTRY.iter_unpack(self.data[self.root:self.root + self.root_size])]

    def set_entries(self, entries: list[list[int]]) -> None:
        for i, e in enumerate(entries):
            ENTRY.pack_into(self.data, self.root + i * ENTRY.size, *e)

    def set_centre(self, centre) -> None:
        struct.pack_into("<3d", self.data, self.info_at, *centre)

    def write(self, path: Path) -> Path:
        path.write_bytes(bytes(self.data))
        return path


@pytest.fixture
def lone_star() -> Copc:
    return Copc(shared(LONE_STAR).read_bytes())


def crop_count(path: Path, box: str = BOX) -> int:
    cloud = open_cloud(path)
    try:
        cropped = crop_cloud(cloud, parse_crop(box, None))
        cropped.close()
        return cropped.point_count
    finally:
        cloud.close()


def full_scan(path: Path, box: str) -> np.ndarray:
    """The records inside ``box`` by a read of every point (no octree), in file order."""
    crop = parse_crop(box, None)
    cloud = open_cloud(path)
    try:
        return np.concatenate([r.array[crop.mask(np.asarray(r.x), np.asarray(r.y))] for r in cloud.chunks()])
    finally:
        cloud.close()


def octree_crop(path: Path, box: str) -> np.ndarray:
    cloud = open_cloud(path)
    try:
        cropped = crop_cloud(cloud, parse_crop(box, None))
        try:
            return np.concatenate([r.array for r in cropped.chunks()] or [np.empty(0, cloud.header.point_format.dtype())])
        finally:
            cropped.close()
    finally:
        cloud.close()


@contextmanager
def deadline(seconds: float):
    """Fail instead of hanging (the unfixed reader looped forever on a cyclic hierarchy)."""
    def expire(*_):
        raise TimeoutError(f"still running after {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# -- honest files ------------------------------------------------------------------------------------------
def test_the_checked_octree_crops_what_a_full_scan_keeps(tmp_path, lone_star):
    path = lone_star.write(tmp_path / "ok.copc.laz")
    got = octree_crop(path, BOX)
    assert len(got) == 295_759
    assert got.tobytes() == full_scan(path, BOX).tobytes()


def test_a_many_level_fgcloud_copc_crops_like_a_full_scan_on_odd_boxes(tmp_path, monkeypatch):
    """Points on split planes and on the cube's faces are inside their node, give or take a scale step."""
    from fgcloud.io.writer import OutputSet, output_header

    monkeypatch.setattr(copc_writer, "LEAF_POINTS", 997)
    target = tmp_path / "s.copc.laz"
    cloud = open_cloud(SAMPLE)
    try:
        with OutputSet() as outputs:
            sink = outputs.open(target, output_header(cloud), "copc")
            for chunk in cloud.chunks(50_000):
                sink.write_points(chunk)
    finally:
        cloud.close()
    cloud = open_cloud(target)
    with CopcIndex.open(cloud) as index:
        assert max(n.key[0] for n in index.nodes) >= 2
    mins, maxs = cloud.header.mins, cloud.header.maxs
    cloud.close()
    for fx0, fy0, fx1, fy1 in [(0, 0, 1, 1), (0.13, 0.41, 0.5, 0.5), (0.5, 0.5, 0.77, 0.99), (0, 0, 0, 0)]:
        box = ",".join(f"{v:.3f}" for v in (mins[0] + fx0 * (maxs[0] - mins[0]), mins[1] + fy0 * (maxs[1] - mins[1]),
                                            mins[0] + fx1 * (maxs[0] - mins[0]), mins[1] + fy1 * (maxs[1] - mins[1])))
        want = full_scan(target, box)
        assert octree_crop(target, box).tobytes() == want.tobytes(), box


# -- a lying info VLR (item 5) -----------------------------------------------------------------------------
def test_a_shifted_centre_is_an_error_not_a_smaller_crop(tmp_path, lone_star):
    """Shifted by 0.3 x the half size, the unchecked reader kept 137,133 of the 295,759 points, exit 0."""
    lone_star.set_centre([lone_star.centre[0] + 0.3 * lone_star.half, *lone_star.centre[1:]])
    path = lone_star.write(tmp_path / "shifted.copc.laz")
    with pytest.raises(InputError, match=r"shifted\.copc\.laz: the COPC info VLR lies: its cube .* does not hold the "
                                         "header's box"):
        crop_count(path)


def test_a_shifted_centre_with_a_matching_header_box_is_caught_by_the_points(tmp_path, lone_star):
    """The header box shifted with the cube: the chunks' first points are outside their nodes' cubes."""
    shift = 0.3 * lone_star.half
    lone_star.set_centre([lone_star.centre[0] + shift, *lone_star.centre[1:]])
    for at in (179, 187):  # max x, min x (LAS 1.4 header)
        struct.pack_into("<d", lone_star.data, at, struct.unpack_from("<d", lone_star.data, at)[0] + shift)
    path = lone_star.write(tmp_path / "shifted.copc.laz")
    with pytest.raises(InputError, match=r"shifted\.copc\.laz: the COPC info VLR or hierarchy lies: node .*'s first "
                                         "point .* is outside its cube"):
        crop_count(path)


def test_every_decoded_point_is_checked_against_its_cube(tmp_path, lone_star, monkeypatch):
    """The last line of defence, shown alone: with the first-point check switched off, decoding catches it."""
    shift = 0.3 * lone_star.half
    lone_star.set_centre([lone_star.centre[0] + shift, *lone_star.centre[1:]])
    for at in (179, 187):
        struct.pack_into("<d", lone_star.data, at, struct.unpack_from("<d", lone_star.data, at)[0] + shift)
    path = lone_star.write(tmp_path / "shifted.copc.laz")
    monkeypatch.setattr(CopcIndex, "_check_chunks", lambda self: None)
    with pytest.raises(InputError, match=r"node .*'s point .* is outside its cube"):
        crop_count(path)


def test_a_catalog_names_the_lying_file_instead_of_skipping_it(tmp_path, lone_star):
    """In a catalog the unchecked file was left out as 'no point inside', exit 0."""
    lone_star.set_centre([lone_star.centre[0] + 0.3 * lone_star.half, *lone_star.centre[1:]])
    folder = tmp_path / "in"
    folder.mkdir()
    lone_star.write(folder / "shifted.copc.laz")
    (folder / "ok.copc.laz").write_bytes(shared(LONE_STAR).read_bytes())
    box = "515369,4918345,515373,4918375"  # real points, outside the shifted cube
    res = CliRunner().invoke(app, ["sample", str(folder), "-o", str(tmp_path / "out"), "--method", "random",
                                   "--ratio", "1", "--bounds", box, "-q"])
    assert res.exit_code == 2, res.output
    assert "shifted.copc.laz: the COPC info VLR lies" in res.stderr
    assert (tmp_path / "out" / "ok.copc.laz").exists()  # the batch goes on past the failed file


# -- a lying hierarchy (item 5) ----------------------------------------------------------------------------
def test_halved_counts_are_an_error(tmp_path, lone_star):
    """Halved, the unchecked reader decoded half of every chunk: 157,567 points instead of 295,759."""
    lone_star.set_entries([[*e[:6], e[6] // 2] for e in lone_star.entries()])
    with pytest.raises(InputError, match="hierarchy lies: its nodes hold 259,427 points, the header declares 518,862"):
        crop_count(lone_star.write(tmp_path / "half.copc.laz"))


def test_counts_moved_between_nodes_are_an_error(tmp_path, lone_star):
    """The total kept: each chunk's own count (after its raw first point) says which node lies."""
    entries = lone_star.entries()
    entries[0][6] -= 1000
    entries[5][6] += 1000
    lone_star.set_entries(entries)
    with pytest.raises(InputError, match=r"hierarchy lies: it says node \(2, 1, 2, 0\) holds 43,862 points, its "
                                         "chunk holds 42,862"):
        crop_count(lone_star.write(tmp_path / "moved.copc.laz"))


@pytest.mark.parametrize("patch, message", [
    (lambda e, size: e.__setitem__(4, size + 10), "not inside the point data"),  # offset past the end
    (lambda e, size: e.__setitem__(5, -5), "not inside the point data"),  # negative byte size
    (lambda e, size: e.__setitem__(5, size), "not inside the point data"),  # runs past the end
    (lambda e, size: e.__setitem__(4, 100), "not inside the point data"),  # inside the header
    (lambda e, size: e.__setitem__(6, -7), "has -7 points"),
    (lambda e, size: e.__setitem__(1, 9), "is not an octree key"),  # x = 9 at level 2
])
def test_entries_outside_the_file_or_the_octree_are_errors(tmp_path, lone_star, patch, message):
    entries = lone_star.entries()
    patch(entries[4], len(lone_star.data))
    lone_star.set_entries(entries)
    with pytest.raises(InputError, match=message):
        crop_count(lone_star.write(tmp_path / "bad.copc.laz"))


def test_overlapping_chunks_and_repeated_keys_are_errors(tmp_path, lone_star):
    entries = lone_star.entries()
    entries[5][4] = entries[4][4]  # node 5 points at node 4's chunk
    lone_star.set_entries(entries)
    with pytest.raises(InputError, match="overlap"):
        crop_count(lone_star.write(tmp_path / "overlap.copc.laz"))
    entries = lone_star.entries()
    entries[5][:4] = entries[4][:4]
    lone_star.set_entries(entries)
    with pytest.raises(InputError, match="listed twice"):
        crop_count(lone_star.write(tmp_path / "twice.copc.laz"))


# -- pages visited once (item 9) ---------------------------------------------------------------------------
def test_a_page_pointing_at_itself_is_an_error_not_a_hang(tmp_path, lone_star):
    entries = lone_star.entries()
    entries[0][4:] = [lone_star.root, lone_star.root_size, -1]  # the root node's entry: "see this page"
    lone_star.set_entries(entries)
    with deadline(20), pytest.raises(InputError, match="referred to twice"):
        crop_count(lone_star.write(tmp_path / "self.copc.laz"))


def second_page(copc: Copc, *extra: list[int]) -> None:
    """Node (1, 0, 0, 0)'s entry moved to a second page appended to the file (with ``extra`` entries), the root
    page's entry for it pointing there, as COPC writers split a hierarchy."""
    entries = copc.entries()
    moved = next(e for e in entries if e[:4] == [1, 0, 0, 0])
    second = len(copc.data)
    for e in [list(moved), *extra]:
        copc.data += ENTRY.pack(*e)
    moved[4:] = [second, ENTRY.size * (1 + len(extra)), -1]
    copc.set_entries(entries)


def test_a_second_page_is_read(tmp_path, lone_star):
    second_page(lone_star)
    path = lone_star.write(tmp_path / "pages.copc.laz")
    box = "515368,4918340,515380,4918355"  # in node (1, 0, 0, 0)'s cube
    got = octree_crop(path, box)
    assert len(got) > 1000 and got.tobytes() == full_scan(path, box).tobytes()


def test_a_cycle_of_two_pages_is_an_error(tmp_path, lone_star):
    second_page(lone_star, [2, 0, 0, 0, lone_star.root, lone_star.root_size, -1])  # and back to the root page
    with deadline(20), pytest.raises(InputError, match="the page at byte .* is referred to twice"):
        crop_count(lone_star.write(tmp_path / "cycle.copc.laz"))


@pytest.mark.parametrize("size", [lambda n: n, lambda n: 31])
def test_a_page_outside_the_file_or_of_part_entries_is_an_error(tmp_path, lone_star, size):
    entries = lone_star.entries()
    entries[0][4:] = [len(lone_star.data) - 16, size(len(lone_star.data)), -1]
    lone_star.set_entries(entries)
    with deadline(20), pytest.raises(InputError, match="not whole 32-byte entries inside the file"):
        crop_count(lone_star.write(tmp_path / "page.copc.laz"))
