"""``ground --method csf``: the cloth simulation filter on the DTM's minimum surface (issue #31 item 3)."""

from __future__ import annotations

import subprocess
import sys

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.ground import csf
from tests.conftest import shared
from tests.ground.test_ground import ground_iou

pytestmark = pytest.mark.skipif(not csf.available(), reason="cloth-simulation-filter is not installed ([csf] extra)")
runner = CliRunner()
FOREST = "als/ign/Semis_2022_0906_6665_LA93_IGN69_ok.laz"  # 0.07 pt/m2 of forest: SMRF's worst file (IoU 0.20)


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.mark.parametrize("rel,smrf_below,csf_above", [(FOREST, 0.3, 0.5), ("als/au/fusa.laz", 1.01, 0.95)])
def test_csf_ground_on_real_files(tmp_path, rel, smrf_below, csf_above):
    src = shared(rel)
    truth = np.asarray(laspy.read(src).classification)
    got = {}
    for method in ("smrf", "csf"):
        out = tmp_path / f"{method}{src.suffix}"
        res = invoke("ground", "-q", src, "-o", out, "--method", method)
        assert res.exit_code == 0, res.output
        got[method] = ground_iou(truth, np.asarray(laspy.read(out).classification))
    assert got["smrf"] < smrf_below and got["csf"] > csf_above, got


def test_csf_keeps_stdout_a_point_stream(tmp_path):
    """The package prints its progress on the C stdout: none of it may reach a LAS written to stdout."""
    src = shared(FOREST)
    res = subprocess.run([sys.executable, "-m", "fgcloud", "ground", "-q", str(src), "-o", "-", "--method", "csf"],
                         capture_output=True, timeout=300)
    assert res.returncode == 0, res.stderr.decode()
    assert res.stdout[:4] == b"LASF" and b"Simulating" not in res.stdout + res.stderr
    (tmp_path / "out.laz").write_bytes(res.stdout)
    assert len(laspy.read(tmp_path / "out.laz").points) == len(laspy.read(src).points)


def test_csf_without_the_package_is_a_one_line_error(tmp_path, monkeypatch):
    monkeypatch.setattr(csf, "available", lambda: False)
    res = invoke("ground", "-q", shared(FOREST), "-o", tmp_path / "g.laz", "--method", "csf")
    assert res.exit_code != 0 and "pip install 'fgcloud[csf]'" in res.output
    assert not (tmp_path / "g.laz").exists()


def test_csf_is_deterministic_and_works_in_the_tmp_dir(tmp_path):
    """The package's OpenMP loops moved a few points from run to run; one thread in the child does not."""
    src = shared("als/ign/test_semis_2023_0292_6833_LA93_IGN69.laz")
    (tmp_path / "work").mkdir()
    got = []
    for i in range(2):
        res = invoke("ground", "-q", src, "-o", tmp_path / f"{i}.laz", "--method", "csf", "--tmp-dir", tmp_path / "work")
        assert res.exit_code == 0, res.output
        got.append(np.asarray(laspy.read(tmp_path / f"{i}.laz").classification))
    assert (got[0] == got[1]).all()
    assert list((tmp_path / "work").iterdir()) == []  # its arrays were in the run's work folder, removed with it
