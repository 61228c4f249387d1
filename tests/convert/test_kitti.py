"""SemanticKITTI: the one real scan of ../shared/data (50 points), and bad scans made from it."""

from __future__ import annotations

import shutil

import laspy
import numpy as np
import pytest

from fgcloud.convert import convert
from fgcloud.convert.kitti import SCALE, find
from fgcloud.datasets import table
from fgcloud.errors import InputError
from tests.conftest import shared
from tests.convert.util import leftovers, xyz

SCAN = "io/kitti/sequences/00/velodyne/000000.bin"
LABEL = "io/kitti/sequences/00/labels/000000.label"


@pytest.fixture
def real():
    """(bin path, label path, (n, 4) float32 points, (n,) uint32 label words) of the real scan."""
    bin_path, label_path = shared(SCAN), shared(LABEL)
    return (bin_path, label_path, np.fromfile(bin_path, "<f4").reshape(-1, 4),
            np.fromfile(label_path, "<u4"))


def copy_sequence(tmp_path, bin_bytes=None, label_bytes=None):
    """A sequences/00 tree in tmp_path holding the real scan (or the given bytes)."""
    seq = tmp_path / "kitti" / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (seq / "labels").mkdir()
    (seq / "velodyne" / "000000.bin").write_bytes(bin_bytes if bin_bytes is not None else shared(SCAN).read_bytes())
    if label_bytes is not False:
        (seq / "labels" / "000000.label").write_bytes(label_bytes if label_bytes is not None
                                                      else shared(LABEL).read_bytes())
    return tmp_path / "kitti"


def test_real_scan_keeps_every_id_bit_for_bit(tmp_path, real):
    bin_path, _, pts, words = real
    report = convert("semantickitti", [shared("io/kitti")], tmp_path / "out")
    assert not report.failed and report.points == 50
    out = tmp_path / "out" / "sequences" / "00" / "000000.laz"
    assert report.files[0]["output"] == str(out)
    las = laspy.read(out)
    assert las.header.version.minor == 4 and las.header.point_format.id == 6 and len(las.points) == 50
    assert list(las.point_format.extra_dimension_names) == ["label", "instance", "remission"]
    # the label word comes back bit for bit from the two uint16 dimensions
    back = (np.asarray(las["instance"]).astype(np.uint32) << 16) | np.asarray(las["label"]).astype(np.uint32)
    assert np.array_equal(back, words)
    assert las["label"].dtype == np.uint16 and las["instance"].dtype == np.uint16
    # remission exactly, and as 16-bit intensity
    assert np.array_equal(np.asarray(las["remission"]), pts[:, 3])
    assert np.array_equal(las.intensity, np.round(pts[:, 3].astype(np.float64) * 65535).astype(np.uint16))
    # coordinates within half the LAS scale of the float32 input
    assert np.abs(xyz(las) - pts[:, :3]).max() <= SCALE / 2 + 1e-9
    assert np.array_equal(las.return_number, np.ones(50)) and np.array_equal(las.number_of_returns, np.ones(50))


def test_real_scan_classes_follow_the_learning_map(tmp_path, real):
    _, _, _, words = real
    convert("semantickitti", [shared(SCAN)], tmp_path / "x.laz")
    las = laspy.read(tmp_path / "x.laz")
    t = table("semantickitti")
    sem = words & 0xFFFF
    expected = [t.classes[t.learning_map[int(s)]].code for s in sem]
    assert np.array_equal(las.classification, expected)
    # the sample's ids (MANIFEST: 0, 50, 52, 70, 71, 80): unlabeled and other-structure -> 1 (unclassified),
    # building 6, vegetation 5, trunk and pole user codes 116 and 118
    assert dict(zip(*np.unique(las.classification, return_counts=True), strict=True)) == \
        {1: 3, 5: 17, 6: 25, 116: 3, 118: 2}
    # the lookup VLR names the codes; the description VLR records dataset and sources
    lookup = next(v for v in las.header.vlrs if v.user_id == "LASF_Spec" and v.record_id == 0)
    entry = lookup.record_data_bytes()[116 * 16 : 117 * 16]
    assert entry[0] == 116 and entry[1:].rstrip(b"\0") == b"trunk"
    text = next(v for v in las.header.vlrs if v.user_id == "LASF_Spec" and v.record_id == 3).record_data_bytes()
    assert b'"dataset": "semantickitti"' in text and b"000000.label" in text


@pytest.mark.parametrize("chunk", [1, 7, 16, 49])
def test_chunk_size_does_not_change_a_byte(tmp_path, chunk):
    convert("semantickitti", [shared(SCAN)], tmp_path / "whole.laz", chunk_points=1_000_000)
    convert("semantickitti", [shared(SCAN)], tmp_path / f"c{chunk}.laz", chunk_points=chunk)
    assert (tmp_path / "whole.laz").read_bytes() == (tmp_path / f"c{chunk}.laz").read_bytes()


def test_las_output_and_same_bytes_twice(tmp_path):
    convert("semantickitti", [shared(SCAN)], tmp_path / "a.las")
    convert("semantickitti", [shared(SCAN)], tmp_path / "b.las")
    assert (tmp_path / "a.las").read_bytes() == (tmp_path / "b.las").read_bytes()
    assert laspy.read(tmp_path / "a.las").header.point_count == 50


def test_layouts_found_from_any_level(tmp_path):
    root = copy_sequence(tmp_path)
    for given in (root, root / "sequences", root / "sequences" / "00", root / "sequences" / "00" / "velodyne",
                  root / "sequences" / "00" / "velodyne" / "000000.bin"):
        (scan,) = find([given])
        assert str(scan.relative) == "sequences/00/000000" and scan.label is not None


def test_truncated_scan_one_line_error_no_output(tmp_path):
    root = copy_sequence(tmp_path, bin_bytes=shared(SCAN).read_bytes()[:-3], label_bytes=False)
    report = convert("semantickitti", [root], tmp_path / "out")
    (failure,) = report.failed
    assert "000000.bin" in failure["error"] and "not a multiple of 16" in failure["error"]
    assert "\n" not in failure["error"]
    assert not list((tmp_path / "out").rglob("*.la[sz]")) and not leftovers(tmp_path)


@pytest.mark.parametrize("cut", [4, 3])
def test_label_file_of_the_wrong_length(tmp_path, cut):
    root = copy_sequence(tmp_path, label_bytes=shared(LABEL).read_bytes()[:-cut])
    with pytest.raises(InputError, match=r"000000\.label: .* labels .* 50 points"):
        find([root])[0].schema()
    report = convert("semantickitti", [root], tmp_path / "out")
    assert "000000.label" in report.failed[0]["error"] and not list((tmp_path / "out").rglob("*.laz"))


def test_unknown_class_id_names_the_label_file_and_point(tmp_path):
    words = np.fromfile(shared(LABEL), "<u4").copy()
    words[17] = (7 << 16) | 33  # 33 is no SemanticKITTI id
    root = copy_sequence(tmp_path, label_bytes=words.tobytes())
    report = convert("semantickitti", [root], tmp_path / "out", chunk_points=10)  # the bad id is in chunk 2
    error = report.failed[0]["error"]
    assert "000000.label: point 17: label 33 is not a SemanticKITTI class id" in error
    assert not list((tmp_path / "out").rglob("*.laz")) and not leftovers(tmp_path)


def test_scan_without_labels_is_unclassified(tmp_path):
    root = copy_sequence(tmp_path, label_bytes=False)
    report = convert("semantickitti", [root], tmp_path / "out")
    las = laspy.read(report.files[0]["output"])
    assert not report.files[0]["labelled"] and (las.classification == 0).all()
    assert list(las.point_format.extra_dimension_names) == ["remission"]


def test_empty_scan_and_non_scan_inputs(tmp_path):
    root = copy_sequence(tmp_path, bin_bytes=b"", label_bytes=False)
    assert "empty scan" in convert("semantickitti", [root], tmp_path / "out").failed[0]["error"]
    other = tmp_path / "x.txt"
    other.write_text("1 2 3")
    with pytest.raises(InputError, match="not a SemanticKITTI scan"):
        find([other])
    with pytest.raises(InputError, match="no SemanticKITTI scans"):
        find([tmp_path / "kitti" / "sequences" / "00" / "labels"])


def test_existing_output_refused_before_any_work(tmp_path):
    root = copy_sequence(tmp_path)
    convert("semantickitti", [root], tmp_path / "out")
    from fgcloud.errors import OutputError

    with pytest.raises(OutputError, match="exists; use --force"):
        convert("semantickitti", [root], tmp_path / "out")
    assert convert("semantickitti", [root], tmp_path / "out", force=True).points == 50


def test_two_scans_of_one_name_refused(tmp_path):
    a, b = tmp_path / "a" / "000000.bin", tmp_path / "b" / "000000.bin"
    for p in (a, b):
        p.parent.mkdir()
        shutil.copy(shared(SCAN), p)
    from fgcloud.errors import OptionError

    with pytest.raises(OptionError, match="two outputs"):
        convert("semantickitti", [a, b], tmp_path / "out")
    with pytest.raises(OptionError, match="give a folder"):
        convert("semantickitti", [a, b], tmp_path / "one.laz")
