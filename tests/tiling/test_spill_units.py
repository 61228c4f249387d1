"""Disk shortfalls are printed in a unit that shows them (issue 32, item 22): "tiling needs 0.00 GB of spill
here and 0.00 GB are free" rounded a real shortfall to zero."""

from __future__ import annotations

import re
import shutil
from collections import namedtuple

import pytest
from typer.testing import CliRunner

import fgcloud.tiling.tiled as tiled_module
from fgcloud.cli.main import app
from tests.conftest import FIXTURES

runner = CliRunner()


@pytest.mark.parametrize("size, text", [(0, "0 bytes"), (999, "999 bytes"), (4_000, "4.0 KB"), (72_000, "72.0 KB"),
                                        (250_000, "250.0 KB"), (3_400_000, "3.4 MB"), (2.5e9, "2.5 GB")])
def test_sizes_keep_their_digits(size, text):
    assert tiled_module._gb(size) == text


def test_a_small_spill_shortfall_is_not_zero(tmp_path, monkeypatch):
    usage = namedtuple("usage", "total used free")
    real = shutil.disk_usage

    def tiny(path):  # the work folder holds 1 KB; every other folder as it is
        return usage(1, 1, 1000) if str(path).startswith(str(tmp_path / "work")) else real(path)

    (tmp_path / "work").mkdir()
    monkeypatch.setattr(shutil, "disk_usage", tiny)
    res = runner.invoke(app, ["sample", str(FIXTURES / "warsaw_small.las"), "-o", str(tmp_path / "o.las"),
                              "--ratio", "0.5", "--tmp-dir", str(tmp_path / "work")])
    assert res.exit_code == 2, (res.output, res.exception)
    line = res.stderr.strip()
    assert "tiling needs" in line and "0.00 GB" not in line, line
    need, free = re.search(r"needs (.+?) of spill here and (.+?) are free", line).groups()
    assert free == "1.0 KB" and need.endswith("KB") and float(need.split()[0]) > 1, line
