"""What fgcloud writes is read back by an independent reader (numpy on the raw record bytes at the
offsets the Extra Bytes VLRs declare, lazrs for LAZ) and by laspy, on every shared file with extra
bytes, through filter, sample and segment: every original byte of every point, every VLR in
order, and each added dimension where its descriptor says, with values in range."""

from __future__ import annotations

import hashlib
import json

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud import __version__
from fgcloud.cli.main import app
from tests.conftest import FIXTURES, shared
from tests.lasraw import is_subsequence, read_raw

runner = CliRunner()

EXTRA_BYTES_FILES = [
    "io/extrabytes.las",
    "io/crop_duplicate.laz",
    "als/ign/las_with_several_extra_byte_bloc.laz",
    "bad/malformed_extrabytes.las",
    "bad/test_pdalfail_0643_6319_LA93_IGN69.laz",
    "als/forest/MixedConifer.laz",
]
#: files whose own extra dimensions include a name segment adds (crop_duplicate: 'confidence')
NEEDS_PREFIX = {"io/crop_duplicate.laz", "als/ign/las_with_several_extra_byte_bloc.laz",
                "bad/test_pdalfail_0643_6319_LA93_IGN69.laz"}


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def one_line(res) -> str:
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, res.stderr
    return lines[0]


def storage_vlr(v: bytes) -> bool:
    return v[2:18].rstrip(b"\0") in (b"laszip encoded", b"copc")


def drop_provenance(vlrs: list[bytes]) -> list[bytes]:
    """The VLRs without fgcloud's provenance VLR (io/provenance.py), which every output carries once, last
    among the input's (a LASzip VLR the writer appends may follow)."""
    mine = [i for i, v in enumerate(vlrs) if v[2:18].rstrip(b"\0") == b"fgcloud"]
    assert len(mine) == 1, [v[2:18] for v in vlrs]
    assert all(storage_vlr(v) for v in vlrs[mine[0] + 1:])
    return vlrs[:mine[0]] + vlrs[mine[0] + 1:]


def check_vlrs(src, dst, added: bool) -> None:
    """The output's VLRs are the input's, byte for byte and in order; only the LASzip VLR is the
    writer's, and only the Extra Bytes VLR that receives the added structs grows (its input bytes
    a prefix), or one Extra Bytes VLR is appended."""
    a = [v for v in read_raw(src).vlrs if not storage_vlr(v)]
    b = [v for v in drop_provenance(read_raw(dst).vlrs) if not storage_vlr(v)]
    if not added:
        assert a == b
        return
    if len(b) == len(a) + 1:  # appended Extra Bytes VLR
        assert b[:-1] == a and b[-1][2:11] == b"LASF_Spec"
        return
    assert len(a) == len(b)
    grown = [i for i, (x, y) in enumerate(zip(a, b, strict=True)) if x != y]
    assert len(grown) == 1
    x, y = a[grown[0]], b[grown[0]]
    assert x[2:20] == y[2:20] and x[22:54] == y[22:54] and y[54:].startswith(x[54:])


def check_added_ranges(raw, names: dict[str, tuple[float, float]]) -> None:
    layout = raw.extra_layout()
    for name, (lo, hi) in names.items():
        assert name in layout, (name, list(layout))
        values = raw.extra(name)
        assert np.isfinite(values.astype(np.float64)).all(), name
        assert values.min() >= lo and values.max() <= hi, (name, values.min(), values.max())


def laspy_agrees(dst) -> None:
    """laspy reads the output, and every dimension it names sits where the independent reader puts it."""
    las = laspy.read(dst)
    raw = read_raw(dst)
    assert len(las.points) == len(raw.records)
    assert las.points.array.tobytes() == raw.records.tobytes()
    layout = raw.extra_layout()
    for name in las.point_format.extra_dimension_names:
        if name in layout and layout[name][1]:
            np.testing.assert_array_equal(np.asarray(las[name]).reshape(len(raw.records), -1)[:, 0], raw.extra(name))


@pytest.mark.parametrize("rel", EXTRA_BYTES_FILES)
def test_filter_keeps_every_byte_and_describes_its_dimension(tmp_path, rel):
    src = shared(rel)
    out, rej = tmp_path / f"o{src.suffix}", tmp_path / f"r{src.suffix}"
    args = ["filter", "-q", src, "-o", out, "--rejected", rej, "--report", tmp_path / "r.json"]
    malformed = rel == "bad/malformed_extrabytes.las"
    if not malformed:
        args += ["--density-dim", "nr"]
    res = invoke(*args)
    assert res.exit_code == 0, res.output
    a, b, r = read_raw(src), read_raw(out), read_raw(rej)
    width = a.record_length
    assert len(b.records) + len(r.records) == len(a.records)
    assert is_subsequence(b.records[:, :width], a.records)
    assert is_subsequence(r.records[:, :width], a.records)
    check_vlrs(src, out, added=not malformed)
    if not malformed:
        check_added_ranges(b, {"nr": (0, 16)})
        assert b.extra_layout()["nr"][0] == width  # after every input byte
    laspy_agrees(out)
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["kept"] == len(b.records) and report["rejected"] == len(r.records)


@pytest.mark.parametrize("rel", EXTRA_BYTES_FILES)
def test_sample_keeps_every_byte(tmp_path, rel):
    src = shared(rel)
    out = tmp_path / f"o{src.suffix}"
    res = invoke("sample", "-q", src, "-o", out, "--ratio", "0.5", "--method", "random")
    assert res.exit_code == 0, res.output
    a, b = read_raw(src), read_raw(out)
    assert len(b.records) == round(len(a.records) * 0.5)
    assert is_subsequence(b.records, a.records)
    check_vlrs(src, out, added=False)
    laspy_agrees(out)


@pytest.mark.parametrize("rel", [f for f in EXTRA_BYTES_FILES if f != "bad/malformed_extrabytes.las"])
def test_segment_keeps_every_byte_and_adds_dimensions_where_described(tmp_path, rel, tiny_weights):
    src = shared(rel)
    out = tmp_path / f"o{src.suffix}"
    prefix = "fg_" if rel in NEEDS_PREFIX else ""
    res = invoke("segment", "-q", src, "-o", out, "--weights", tiny_weights, "--write", "extra-dim",
                 "--probabilities", "--dim-prefix", prefix)
    assert res.exit_code == 0, res.output
    a, b = read_raw(src), read_raw(out)
    assert (b.records[:, : a.record_length] == a.records).all()  # every input byte of every point
    names = ("ground", "vegetation", "building", "water", "bridge")
    check_added_ranges(b, {f"{prefix}pred_class": (2, 17), f"{prefix}confidence": (0, 1),
                           **{f"{prefix}prob_{n}": (0, 1) for n in names}})
    assert set(np.unique(b.extra(f"{prefix}pred_class"))) <= {2, 3, 4, 5, 6, 9, 17}
    total = sum(b.extra(f"{prefix}prob_{n}").astype(np.float64) for n in names)
    np.testing.assert_allclose(total, 1.0, atol=3e-3)  # stored as float16 while the tiles run
    assert b.extra_layout()[f"{prefix}pred_class"][0] == a.record_length
    for name, where in a.extra_layout().items():  # the input's dimensions have not moved
        assert b.extra_layout()[name] == where
    check_vlrs(src, out, added=True)
    laspy_agrees(out)


def test_several_extra_bytes_vlrs_issue_example(tmp_path, tiny_weights):
    """The issue's example: pred_class used to read back as the input's 'confidence' byte."""
    src = shared("als/ign/las_with_several_extra_byte_bloc.laz")
    out = tmp_path / "o.laz"
    res = invoke("segment", "-q", src, "-o", out, "--weights", tiny_weights, "--write", "extra-dim",
                 "--dim-prefix", "fg_")
    assert res.exit_code == 0, res.output
    b = read_raw(out)
    np.testing.assert_array_equal(b.extra("confidence"), read_raw(src).extra("confidence"))
    assert (b.extra("fg_pred_class") != b.extra("confidence")).any()
    # laspy reads only the first Extra Bytes VLR: it must see the rest as undescribed bytes, not as
    # a dimension in the wrong place
    las = laspy.read(out)
    assert list(las.point_format.extra_dimension_names) == ["Deviation", "ExtraBytes"]


def test_existing_dimension_is_never_overwritten(tmp_path, tiny_weights):
    src = shared("io/crop_duplicate.laz")
    res = invoke("segment", "-q", src, "-o", tmp_path / "o.laz", "--weights", tiny_weights, "--probabilities")
    assert res.exit_code == 2
    assert "confidence" in one_line(res) and "--dim-prefix" in one_line(res)
    assert not (tmp_path / "o.laz").exists()
    res = invoke("filter", "-q", src, "-o", tmp_path / "f.laz", "--density-dim", "Deviation")
    assert res.exit_code == 2 and "Deviation" in one_line(res)
    res = invoke("filter", "-q", src, "-o", tmp_path / "f.laz", "--density-dim", "intensity")
    assert res.exit_code == 2 and "intensity" in one_line(res)
    res = invoke("segment", "-q", src, "-o", tmp_path / "o.laz", "--weights", tiny_weights, "--probabilities",
                 "--dim-prefix", "fg_", "--report", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    np.testing.assert_array_equal(read_raw(tmp_path / "o.laz").extra("confidence"), read_raw(src).extra("confidence"))
    assert "fg_confidence" in json.loads((tmp_path / "r.json").read_text())["added_dims"]


def test_adding_to_a_file_whose_extra_bytes_vlr_lies_is_refused(tmp_path):
    src = shared("bad/malformed_extrabytes.las")
    res = invoke("filter", "-q", src, "-o", tmp_path / "o.las", "--density-dim", "nr")
    assert res.exit_code == 2 and "describe 2 bytes" in one_line(res)
    assert not (tmp_path / "o.las").exists()


def test_declared_vlr_count_too_large_invents_no_vlr(tmp_path):
    src = FIXTURES / "bad_vlr_count.las"
    res = invoke("filter", "-q", src, "-o", tmp_path / "o.las")
    assert res.exit_code == 0, res.output
    assert "declares 3 VLRs but only 2" in res.stderr
    out = read_raw(tmp_path / "o.las")
    vlrs = drop_provenance(out.vlrs)
    assert len(vlrs) == 2 and vlrs == read_raw(src).vlrs[:2]


def test_duplicated_extra_bytes_vlr_reads_the_first(tmp_path):
    """PDAL merges write the same Extra Bytes VLR twice (hawaii: OriginId twice over 4 bytes)."""
    from fgcloud.io import open_cloud

    cloud = open_cloud(shared("als/us/hawaii_5QKB020880_crop300m.laz"))
    assert [d.name for d in cloud.layout.extra] == ["OriginId"]
    assert any("first one alone is read" in w for w in cloud.warnings)


def test_header_bytes_and_strings_kept_as_stored(tmp_path):
    """System identifier and generating software are copied as bytes (a Latin-1 byte used to crash the
    writer after all the work), and only the fields describing the points are rewritten."""
    data = bytearray((FIXTURES / "warsaw_small.las").read_bytes())
    data[26:32] = b"Caf\xe9 1"
    src = tmp_path / "latin1.las"
    src.write_bytes(bytes(data))
    res = invoke("sample", "-q", src, "-o", tmp_path / "o.laz", "--ratio", "1")
    assert res.exit_code == 0, res.output
    out = read_raw(tmp_path / "o.laz")
    # every byte but the generating software, which says fgcloud wrote the file (io/provenance.py)
    assert out.header[:58] == bytes(data[:58]) and out.header[90:94] == bytes(data[90:94])
    assert out.header[58:90].rstrip(b"\0") == f"fgcloud {__version__}".encode()
    a = read_raw(src)
    assert (out.records == a.records).all()
    xyz = out.xyz_int() * np.array(out.scales) + np.array(out.offsets)
    b = out.bounds
    np.testing.assert_allclose([b[0], b[2], b[4]], xyz.max(axis=0))
    np.testing.assert_allclose([b[1], b[3], b[5]], xyz.min(axis=0))


def test_ply_faces_are_reported_and_char_colours_scaled(tmp_path):
    res = invoke("stats", "--json", shared("io/ply/mesh.ply"))
    assert res.exit_code == 0
    assert "2 face elements ignored" in one_line(res)
    res = invoke("sample", "-q", shared("io/ply/text_extradim.ply"), "-o", tmp_path / "o.las", "--ratio", "1")
    assert res.exit_code == 0, res.output
    las = laspy.read(tmp_path / "o.las")
    assert (int(las.red[0]), int(las.green[0]), int(las.blue[0])) == (63 * 257, 200 * 257, 64 * 257)


def test_ply_label_that_does_not_fit_classification_stays_lossless(tmp_path):
    ply = tmp_path / "l.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                   "property int label\nend_header\n0 0 0 2\n1 0 0 300\n0 1 0 -1\n")
    res = invoke("sample", "-q", ply, "-o", tmp_path / "o.las", "--ratio", "1")
    assert res.exit_code == 0, res.output
    assert "'label' does not fit LAS classification" in res.stderr
    las = laspy.read(tmp_path / "o.las")
    assert list(las["label"]) == [2, 300, -1] and list(las.classification) == [0, 0, 0]


def sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("command", ["filter", "sample", "segment"])
def test_report_never_overwrites_an_input_or_an_output(tmp_path, command, tiny_weights):
    src = tmp_path / "in.las"
    src.write_bytes((FIXTURES / "warsaw_small.las").read_bytes())
    before = sha(src)
    extra = {"filter": [], "sample": ["--ratio", "0.5"], "segment": ["--weights", tiny_weights]}[command]
    out = tmp_path / "out.las"
    cases = [(src, "overwrite an input"), (out, "two outputs")]
    for report, message in cases:
        res = invoke(command, "-q", src, "-o", out, "--report", report, *extra)
        assert res.exit_code == 2, res.output
        assert message in one_line(res)
        assert sha(src) == before and not out.exists()
    existing = tmp_path / "r.json"
    existing.write_text("keep")
    res = invoke(command, "-q", src, "-o", out, "--report", existing, *extra)
    assert res.exit_code == 2 and "--force" in one_line(res) and existing.read_text() == "keep"
    assert not out.exists()
    res = invoke(command, "-q", src, "-o", out, "--report", tmp_path / "missing" / "r.json", *extra)
    assert res.exit_code == 2 and "does not exist" in one_line(res) and not out.exists()
    res = invoke(command, "-q", src, "-o", out, "--report", existing, "--force", *extra)
    assert res.exit_code == 0, res.output
    assert json.loads(existing.read_text())["outputs"] == [str(out)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.las", "out.las", "r.json"]


def test_planted_symlink_at_an_old_temporary_name_is_not_followed(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    for name in (".r.json.part", ".o.las.part", "o.part"):
        (tmp_path / name).symlink_to(victim)
    res = invoke("filter", "-q", FIXTURES / "warsaw_small.las", "-o", tmp_path / "o.las", "--report", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    assert victim.read_text() == "precious"
    assert json.loads((tmp_path / "r.json").read_text())["points_in"] == 3000


def test_force_keeps_the_mode_of_the_replaced_file(tmp_path):
    out = tmp_path / "o.las"
    out.write_bytes(b"old")
    out.chmod(0o640)
    res = invoke("filter", "-q", FIXTURES / "warsaw_small.las", "-o", out, "--force")
    assert res.exit_code == 0, res.output
    assert out.stat().st_mode & 0o777 == 0o640 and laspy.read(out).header.point_count > 0


def test_output_that_appears_during_the_run_is_not_replaced(tmp_path, monkeypatch):
    """Two runs on one target: the second to finish must not silently replace the first's result."""
    import fgcloud.runner.pipeline as pipeline

    out = tmp_path / "o.las"
    real = pipeline._write

    def write_then_race(*args, **kwargs):
        written = real(*args, **kwargs)
        out.write_bytes(b"the other run's result")
        return written

    monkeypatch.setattr(pipeline, "_write", write_then_race)
    res = invoke("filter", "-q", FIXTURES / "warsaw_small.las", "-o", out, "--report", tmp_path / "r.json")
    assert res.exit_code == 2 and "appeared while this run was writing it" in one_line(res)
    assert out.read_bytes() == b"the other run's result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.las"]  # no report, no temporary file


def test_evaluate_without_labelled_points_is_an_error(tiny_weights):
    res = invoke("evaluate", shared("io/sample_nc.las"), "--weights", tiny_weights, "--json")
    assert res.exit_code == 2 and "no labelled points" in one_line(res)
    assert res.stdout == ""


def test_evaluate_json_is_strict(tiny_weights):
    res = invoke("evaluate", FIXTURES / "warsaw_small.las", "--weights", tiny_weights, "--json")
    assert res.exit_code == 0, res.output
    assert "NaN" not in res.stdout
    json.loads(res.stdout, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))


def test_coordinates_that_cannot_be_in_the_declared_crs_warn():
    res = invoke("stats", "--json", "--no-duplicates", shared("io/lone-star.copc.laz"))
    assert res.exit_code == 0
    assert "cannot be geocentric" in one_line(res) and one_line(res).startswith("fgcloud stats: warning: ")


def _waveform_file(path, minor: int) -> bytes:
    """A LAS 1.3/1.4 pf4 file with internal waveform data packets (global encoding bit 1)."""
    import struct

    las = laspy.read(FIXTURES / "warsaw_small.las")
    out = laspy.LasData(laspy.LasHeader(point_format=4, version=f"1.{minor}"))
    out.header.scales, out.header.offsets = las.header.scales, las.header.offsets
    out.x, out.y, out.z = las.x, las.y, las.z
    out.write(path)
    data = bytearray(path.read_bytes())
    payload = b"WAVE" * 64
    record = (b"\0\0" + b"LASF_Spec".ljust(16, b"\0") + struct.pack("<HQ", 65535, len(payload))
              + b"waveform".ljust(32, b"\0") + payload)
    struct.pack_into("<H", data, 6, struct.unpack_from("<H", data, 6)[0] | 0x2)
    struct.pack_into("<Q", data, 227, len(data))
    if minor >= 4:
        struct.pack_into("<QI", data, 235, len(data), 1)
    path.write_bytes(bytes(data) + record)
    return record


@pytest.mark.parametrize("minor", [3, 4])
def test_internal_waveform_data_follows_the_points(tmp_path, minor):
    import struct

    src = tmp_path / "wave.las"
    record = _waveform_file(src, minor)
    for fmt in ("las", "laz"):
        out = tmp_path / f"o.{fmt}"
        res = invoke("sample", "-q", src, "-o", out, "--ratio", "0.5", "--method", "random", "--force")
        assert res.exit_code == 0, res.output
        data = out.read_bytes()
        start = struct.unpack_from("<Q", data, 227)[0]
        assert data[start : start + len(record)] == record, "field 227 must point at the waveform record"



def test_a_las13_laz_with_waveforms_gives_them_back(tmp_path):
    """fgcloud writes LAS 1.3's waveform record after the compressed points, but read it back as 'not after the
    points; it is not copied': LAS -> LAZ -> LAS lost the waveforms, and the LAS kept field 227 and bit 1, so its
    header sent a reader into the point records for them."""
    import struct

    src = tmp_path / "wave.las"
    record = _waveform_file(src, 3)
    assert invoke("translate", "-q", src, "-o", tmp_path / "w.laz").exit_code == 0
    res = invoke("translate", tmp_path / "w.laz", "-o", tmp_path / "back.las", "-q")
    assert res.exit_code == 0 and "waveform" not in res.output, res.output
    data = (tmp_path / "back.las").read_bytes()
    start = struct.unpack_from("<Q", data, 227)[0]
    assert data[start:] == record and struct.unpack_from("<H", data, 6)[0] & 0x2
    # a record that cannot be copied (field 227 inside the points) is not claimed by the output
    bad = bytearray(src.read_bytes())
    struct.pack_into("<Q", bad, 227, struct.unpack_from("<I", bad, 96)[0] + 40)
    (tmp_path / "bad.las").write_bytes(bytes(bad))
    res = invoke("translate", tmp_path / "bad.las", "-o", tmp_path / "bad_out.las", "-q")
    assert res.exit_code == 0 and "not copied" in res.output, res.output
    data = (tmp_path / "bad_out.las").read_bytes()
    assert struct.unpack_from("<Q", data, 227)[0] == 0 and not struct.unpack_from("<H", data, 6)[0] & 0x2

@pytest.mark.parametrize("struct, name", [(0, b"intensity"), (2, b"Infrared")])
def test_an_extra_bytes_name_repeating_another_is_one_line(tmp_path, struct, name):
    # found by the full fuzz run: crop_duplicate.laz with its Extra Bytes struct 1 named 'intensity' (a standard
    # dimension) or struct 3 named 'Infrared' (struct 1's name); filter and sample raised numpy's ValueError
    from tests.fuzz.mutate import parse_las

    data = bytearray((FIXTURES / "crop_duplicate.laz").read_bytes())
    pos = parse_las(bytes(data)).eb_structs()[struct] + 4  # the 32-byte name after reserved (2) + type + options
    data[pos : pos + 32] = name.ljust(32, b"\0")
    mutant = tmp_path / "mutant.laz"
    mutant.write_bytes(bytes(data))
    for command in (["filter"], ["sample", "--ratio", "0.5"]):
        res = invoke(command[0], "-q", mutant, "-o", tmp_path / "out.laz", *command[1:])
        assert res.exit_code == 2 and "repeats a dimension name" in res.stderr, res.output
        assert len(res.stderr.splitlines()) == 1 and not (tmp_path / "out.laz").exists()


@pytest.mark.parametrize("start,where", [(10, "header and VLRs"), (None, "point records")])
def test_evlrs_that_start_before_the_points_end_are_refused(tmp_path, start, where):
    """An EVLR offset into the header was accepted and a bogus empty EVLR copied into the output (reviewer)."""
    import struct

    src = tmp_path / "ev.las"
    src.write_bytes((shared("io/test1_4.las")).read_bytes())
    data = bytearray(src.read_bytes())
    offset = struct.unpack_from("<I", data, 96)[0]
    struct.pack_into("<QI", data, 235, 10 if start else offset + 30, 1)  # inside the header, or the first point
    src.write_bytes(bytes(data))
    res = invoke("translate", src, "-o", tmp_path / "o.las")
    assert res.exit_code == 2 and f"before the end of the {where}" in one_line(res), res.output
    assert not (tmp_path / "o.las").exists()
