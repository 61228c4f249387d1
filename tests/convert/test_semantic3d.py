"""Semantic3D: small scans in the dataset's layout (<scan>.txt: x y z intensity r g b; <scan>.labels)."""

from __future__ import annotations

import sys

import laspy
import numpy as np
import pytest

from fgcloud.convert import convert
from fgcloud.convert.semantic3d import find
from fgcloud.convert.text import TextColumns
from fgcloud.datasets import table
from fgcloud.errors import InputError
from tests.convert.util import leftovers, xyz


def write_scan(folder, stem="sg27_station9_intensity_rgb", n=40, labels=True, seed=1):
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    pts = np.round(rng.uniform(-80, 80, size=(n, 3)), 3)
    inten = rng.integers(-2048, 2048, size=n)
    inten[:2] = (-2048, 2047)  # both ends of the 12-bit range
    rgb = rng.integers(0, 256, size=(n, 3))
    ids = rng.integers(0, 9, size=n)
    txt = folder / f"{stem}.txt"
    txt.write_text("".join(f"{x:.3f} {y:.3f} {z:.3f} {i} {r} {g} {b}\n"
                           for (x, y, z), i, (r, g, b) in zip(pts, inten, rgb, strict=True)))
    if labels:
        (folder / f"{stem}.labels").write_text("".join(f"{k}\n" for k in ids))
    return txt, pts, inten, rgb, ids


def test_round_trip(tmp_path):
    txt, pts, inten, rgb, ids = write_scan(tmp_path / "sem8")
    report = convert("semantic3d", [tmp_path / "sem8"], tmp_path / "out")
    las = laspy.read(tmp_path / "out" / f"{txt.stem}.laz")
    assert report.points == 40 and las.header.point_format.id == 7
    assert np.allclose(xyz(las), pts, atol=1e-9, rtol=0)
    assert np.array_equal(las.intensity, (inten + 2048) * 16)  # exact: i = I / 16 - 2048
    assert np.array_equal(las.intensity.astype(np.int64) // 16 - 2048, inten)
    assert np.array_equal(np.stack([las.red, las.green, las.blue], axis=1), rgb * 257)
    assert np.array_equal(las["label"], ids)
    codes = [c.code for c in table("semantic3d").classes]
    assert np.array_equal(las.classification, np.take(codes, ids))
    # the ASPRS codes where one fits: man-made terrain 11, natural terrain 2, high/low vegetation 5/3, buildings 6
    assert codes == [1, 11, 2, 5, 3, 6, 146, 147, 148]
    assert list(las.point_format.extra_dimension_names) == ["label"]


@pytest.mark.parametrize("chunk", [1, 6, 39, 41])
def test_chunk_size_does_not_change_a_byte(tmp_path, chunk):
    txt, *_ = write_scan(tmp_path / "sem8")
    convert("semantic3d", [txt], tmp_path / "whole.laz")
    convert("semantic3d", [txt], tmp_path / "chunked.laz", chunk_points=chunk)
    assert (tmp_path / "whole.laz").read_bytes() == (tmp_path / "chunked.laz").read_bytes()


@pytest.mark.parametrize("change,expected", [
    (lambda lines: lines[:-1], "has 39 labels, its scan sg27_station9_intensity_rgb.txt has more points"),
    (lambda lines: lines + ["3"], "has more labels than its scan sg27_station9_intensity_rgb.txt has points (40)"),
    (lambda lines: lines[:5] + ["9"] + lines[6:], "line 6: label 9 is not a Semantic3D class id"),
    (lambda lines: lines[:5] + ["2.5"] + lines[6:], "line 6: label 2.5 is not an integer Semantic3D class id"),
])
def test_bad_labels_name_the_labels_file(tmp_path, change, expected):
    txt, *_ = write_scan(tmp_path / "sem8")
    labels = txt.with_suffix(".labels")
    labels.write_text("\n".join(change(labels.read_text().splitlines())) + "\n")
    report = convert("semantic3d", [txt], tmp_path / "out", chunk_points=4)
    error = report.failed[0]["error"]
    assert error.startswith(f"{labels}: ") and expected in error, error
    assert not list((tmp_path / "out").rglob("*.laz")) and not leftovers(tmp_path)


def test_bad_intensity_and_columns_name_the_line(tmp_path):
    txt, *_ = write_scan(tmp_path / "sem8")
    lines = txt.read_text().splitlines()
    bad = lines[7].split()
    bad[3] = "2048"
    txt.write_text("\n".join(lines[:7] + [" ".join(bad)] + lines[8:]) + "\n")
    error = convert("semantic3d", [txt], tmp_path / "o.laz").failed[0]["error"]
    assert error == f"{txt}: line 8: intensity 2048 is not a 12-bit integer (-2048..2047)"
    txt.write_text("\n".join(lines[:7] + [" ".join(lines[7].split()[:6])] + lines[8:]) + "\n")
    error = convert("semantic3d", [txt], tmp_path / "o.laz").failed[0]["error"]
    assert error.startswith(f"{txt}: line 8: expected 7 numbers (x y z intensity r g b), found 6")
    assert not (tmp_path / "o.laz").exists()


def test_scan_without_labels_and_the_batch_goes_on(tmp_path):
    good, *_ = write_scan(tmp_path / "sem8", "MarketplaceFeldkirch_Station4_rgb_intensity-reduced", labels=False)
    bad, *_ = write_scan(tmp_path / "sem8", "bildstein_station1_xyz_intensity_rgb")
    bad.with_suffix(".labels").write_text("1\n")
    report = convert("semantic3d", [tmp_path / "sem8"], tmp_path / "out")
    assert [f["input"] for f in report.failed] == [str(bad)]
    (done,) = report.files
    las = laspy.read(done["output"])
    assert not done["labelled"] and (las.classification == 0).all() and len(las.points) == 40
    with pytest.raises(InputError, match="give the scan"):
        find([bad.with_suffix(".labels")])


def test_text_blocks_agree_with_the_whole_file(tmp_path):
    path = tmp_path / "t.txt"
    rows = np.arange(60, dtype=np.float64).reshape(20, 3)
    text = "".join(" ".join(f"{v:g}" for v in r) + ("\r\n" if k % 3 else "\n") for k, r in enumerate(rows))
    path.write_text("\n" + text.replace("\n", "\n\n", 4))  # blank lines and CRLF
    for n in (1, 2, 7, 100):
        with TextColumns(path, 3, "a b c") as t:
            blocks = []
            while len(b := t.read(n)):
                blocks.append(b)
        assert np.array_equal(np.concatenate(blocks), rows) and t.rows == 20
    with TextColumns(path, 3, "a b c") as t:
        assert np.array_equal(t.read_rows(5), rows[:5]) and np.array_equal(t.read_rows(100), rows[5:])
        assert len(t.read_rows(3)) == 0


def test_reads_blocks_of_at_most_chunk_lines(tmp_path, monkeypatch):
    txt, *_ = write_scan(tmp_path / "sem8", n=100)
    seen = []
    real = TextColumns._parse

    def parse(self, lines, first_line):
        seen.append(len(lines))
        return real(self, lines, first_line)

    monkeypatch.setattr(TextColumns, "_parse", parse)
    assert convert("semantic3d", [txt], tmp_path / "o.laz", chunk_points=16).points == 100
    assert max(seen) == 16 and sum(seen) == 200  # the scan's 100 lines and its 100 labels, 16 at a time


#: run in a fresh interpreter: converts a scan and prints the process's peak RSS in kB (VmHWM: ru_maxrss would
#: carry the forking pytest process's peak across exec, and measure that); with ``keep`` the
#: converter is made to hold every chunk's coordinates ((n, 3) float64: 24 bytes a point), the leak the bound
#: below must catch
MEASURE = """
import sys
from pathlib import Path

import fgcloud.convert.points as points
from fgcloud.convert import convert

kept = []
if sys.argv[3] == "keep":
    real = points.to_records

    def keeping(chunk, *args, **kwargs):
        kept.append(chunk.xyz.copy())
        return real(chunk, *args, **kwargs)

    points.to_records = keeping
report = convert("semantic3d", [sys.argv[1]], sys.argv[2], chunk_points=20_000)
assert not report.failed, report.failed
print(Path("/proc/self/status").read_text().split("VmHWM:")[1].split()[0])
"""
#: growth of the peak per added point that the streamed conversion must stay under: less than one float64 a
#: point, so holding any per-point column of coordinates, records or text fails; measured: below 0.5
BYTES_PER_POINT = 4


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="reads the peak RSS from /proc/self/status")
def test_peak_memory_does_not_grow_with_the_scan(tmp_path):
    """Peak RSS of a whole conversion grows by less than BYTES_PER_POINT per point from 2e5 to 1.6e6 points,
    and the same measurement sees a converter that keeps 24 bytes a point (so the bound can fail).

    Both sizes are many chunks long (20,000 points each), so what differs between them is only the scan's
    length, not the one-off cost of the first chunks, the imports or the LAZ compressor's threads."""
    import subprocess

    txt, *_ = write_scan(tmp_path / "block", n=10_000)
    block, labels = txt.read_bytes(), txt.with_suffix(".labels").read_bytes()
    sizes = {"small": 20, "large": 160}  # copies of the block: 2e5 and 1.6e6 points (8 and 65 MB of text)
    scans = {}
    for name, copies in sizes.items():
        scan = tmp_path / name / "scan.txt"
        scan.parent.mkdir()
        scan.write_bytes(block * copies)
        scan.with_suffix(".labels").write_bytes(labels * copies)
        scans[name] = scan

    def peak(name: str, mode: str = "stream") -> float:
        out = scans[name].with_name(f"{mode}.laz")
        run = subprocess.run([sys.executable, "-c", MEASURE, str(scans[name]), str(out), mode],
                             capture_output=True, text=True, check=True)
        out.unlink()
        return int(run.stdout.strip()) * 1024  # bytes

    added = (sizes["large"] - sizes["small"]) * 10_000
    small = peak("small")
    per_point = (peak("large") - small) / added
    assert per_point < BYTES_PER_POINT, f"{per_point:.1f} bytes a point"
    leaking = (peak("large", "keep") - small) / added
    assert leaking > 4 * BYTES_PER_POINT, f"the measurement misses a 24-byte-a-point leak ({leaking:.1f})"
