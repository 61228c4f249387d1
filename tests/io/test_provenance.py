"""Provenance (io/provenance.py): every output says fgcloud wrote it, with which version, command and
model, in the header's generating software and one fgcloud VLR; everything else stays as stored."""

from __future__ import annotations

import hashlib
import json

import pytest
from typer.testing import CliRunner

from fgcloud import __version__
from fgcloud.cli.main import app
from fgcloud.io import provenance
from tests.conftest import SAMPLE, shared
from tests.lasraw import read_raw

runner = CliRunner()
IGN = "als/ign/tiles_770500_6277500/test_data_77050_627755_LA93_IGN69.laz"


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def fgcloud_vlrs(raw) -> list[dict]:
    return [json.loads(v[54:].rstrip(b"\0")) for v in raw.vlrs if v[2:18].rstrip(b"\0") == b"fgcloud"]


def others(raw) -> list[bytes]:
    return [v for v in raw.vlrs if v[2:18].rstrip(b"\0") not in (b"fgcloud", b"laszip encoded")]


@pytest.fixture
def command():
    provenance.use_command("fgcloud sample IN -o OUT --ratio 1")
    yield "fgcloud sample IN -o OUT --ratio 1"
    provenance.use_command(None)


@pytest.mark.parametrize("suffix", [".laz", ".las", ".copc.laz"])
def test_output_says_fgcloud_wrote_it_and_keeps_everything_else(tmp_path, command, suffix):
    src = shared(IGN)
    out = tmp_path / f"o{suffix}"
    res = invoke("sample", "-q", src, "-o", out, "--ratio", "1")
    assert res.exit_code == 0, res.output
    a, b = read_raw(src), read_raw(out)
    records = fgcloud_vlrs(b)
    assert records == [{"software": "fgcloud", "version": __version__, "command": command}]
    assert b.header[58:90].rstrip(b"\0") == f"fgcloud {__version__}".encode()
    if suffix != ".copc.laz":  # COPC rewrites its header and VLR list (io/copc.py); LAS/LAZ keep every byte
        assert others(b) == others(a)
        assert b.header[:58] == a.header[:58]
        assert b.records.tobytes() == a.records.tobytes()


def test_a_second_command_keeps_the_first_in_history(tmp_path):
    src = shared(IGN)
    provenance.use_command("fgcloud first")
    try:
        assert invoke("sample", "-q", src, "-o", tmp_path / "a.laz", "--ratio", "0.5").exit_code == 0
        provenance.use_command("fgcloud second")
        assert invoke("sample", "-q", tmp_path / "a.laz", "-o", tmp_path / "b.laz", "--ratio", "0.5").exit_code == 0
    finally:
        provenance.use_command(None)
    (rec,) = fgcloud_vlrs(read_raw(tmp_path / "b.laz"))
    assert rec["command"] == "fgcloud second"
    assert [h["command"] for h in rec["history"]] == ["fgcloud first"]
    # and the VLR is replaced, not added: one fgcloud VLR, the input's other VLRs once each
    assert others(read_raw(tmp_path / "b.laz")) == others(read_raw(src))


def test_segment_names_the_model_and_the_weights_digest(tmp_path, tiny_weights):
    src = shared(IGN)
    res = invoke("segment", "-q", src, "-o", tmp_path / "s.laz", "--weights", tiny_weights, "--device", "cpu")
    assert res.exit_code == 0, res.output
    (rec,) = fgcloud_vlrs(read_raw(tmp_path / "s.laz"))
    assert rec["model"] == str(tiny_weights)
    assert rec["weights_sha256"] == hashlib.sha256(open(tiny_weights, "rb").read()).hexdigest()
    res = invoke("stats", "--json", "--no-duplicates", tmp_path / "s.laz")
    assert res.exit_code == 0, res.output
    (st,) = json.loads(res.stdout)
    assert st["provenance"]["weights_sha256"] == rec["weights_sha256"]
    assert st["generating_software"] == f"fgcloud {__version__}"
    text = invoke("stats", "--no-duplicates", tmp_path / "s.laz")
    assert "fgcloud " + __version__ in text.stdout


def test_segment_with_the_default_model_records_its_name(tmp_path):
    from fgcloud.models.pretrained import DEFAULT

    res = invoke("segment", "-q", SAMPLE, "-o", tmp_path / "s.laz", "--device", "cpu")
    assert res.exit_code == 0, res.output
    (rec,) = fgcloud_vlrs(read_raw(tmp_path / "s.laz"))
    assert rec["model"] == DEFAULT and len(rec["weights_sha256"]) == 64


def test_stats_of_a_file_fgcloud_did_not_write_has_no_provenance():
    res = invoke("stats", "--json", "--no-duplicates", shared(IGN))
    (st,) = json.loads(res.stdout)
    assert st["provenance"] is None and "fgcloud" not in st["generating_software"]


def test_the_command_line_is_the_cli_argv(tmp_path):
    """Run as the console script, the command recorded is the command typed."""
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).parent / "fgcloud"
    out = tmp_path / "o.laz"
    subprocess.run([str(exe), "sample", "-q", str(shared(IGN)), "-o", str(out), "--ratio", "0.5"], check=True)
    (rec,) = fgcloud_vlrs(read_raw(out))
    assert rec["command"] == f"fgcloud sample -q {shared(IGN)} -o {out} --ratio 0.5"


def test_a_ply_output_says_it_in_a_comment_and_reads_back(tmp_path, command):
    res = invoke("translate", "-q", shared(IGN), "-o", tmp_path / "o.ply")
    assert res.exit_code == 0, res.output
    head = (tmp_path / "o.ply").read_bytes().split(b"end_header")[0].decode()
    (line,) = [x for x in head.splitlines() if x.startswith("comment fgcloud provenance ")]
    assert json.loads(line.split(" ", 3)[3])["command"] == command
    assert invoke("translate", "-q", tmp_path / "o.ply", "-o", tmp_path / "o.laz").exit_code == 0
