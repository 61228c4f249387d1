"""Class codes the output's point format cannot hold are refused before inference (issue 32, item 17): a
model writing IGN's 64/67 on a point format 0-5 file (5-bit classification) raised OverflowError after all
the inference work."""

from __future__ import annotations

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

import fgcloud.inference.segment as segment_module
from fgcloud.cli.main import app
from tests.conftest import FIXTURES

runner = CliRunner()


@pytest.fixture(scope="module")
def wide_code_weights(tmp_path_factory):
    """A tiny random model whose class map writes 67 (IGN's *divers bâtis*) for building."""
    import torch

    from fgcloud.classes import ClassMap
    from fgcloud.models.fgnet import FGNet, FGNetConfig
    from fgcloud.models.weights import save_checkpoint

    torch.manual_seed(0)
    model = FGNet(FGNetConfig(dims=(8, 16, 16, 32, 32), stem=8, k=8, kernel_points=5, num_classes=5)).eval()
    cmap = ClassMap(("ground", "vegetation", "building", "water", "bridge"),
                    {2: 0, 3: 1, 4: 1, 5: 1, 6: 2, 67: 2, 9: 3, 17: 4}, (2, 5, 67, 9, 64))
    path = tmp_path_factory.mktemp("weights") / "wide.pt"
    save_checkpoint(path, model, cmap, {"note": "random init, codes 64 and 67 written"})
    return path


@pytest.fixture
def no_inference(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("inference ran before the class codes were checked")

    monkeypatch.setattr(segment_module, "predict_tiles", refuse)


def test_codes_past_31_on_point_format_3_are_refused_before_inference(tmp_path, wide_code_weights, no_inference):
    src = FIXTURES / "warsaw_small.las"  # point format 3
    res = runner.invoke(app, ["segment", str(src), "-o", str(tmp_path / "o.las"), "--weights",
                              str(wide_code_weights), "-q"])
    assert res.exit_code == 2, (res.output, res.exception)
    line = res.stderr.strip()
    assert len(line.splitlines()) == 1 and str(src) in line, line
    for word in ("point format 3", "0-31", "64", "67", "--write extra-dim"):
        assert word in line, line
    assert not (tmp_path / "o.las").exists()
    res = runner.invoke(app, ["run", str(src), "-o", str(tmp_path / "o.las"), "segment", "--weights",
                              str(wide_code_weights)])
    assert res.exit_code == 2 and "0-31" in res.stderr, res.output


def test_extra_dim_and_format_6_take_the_codes(tmp_path, wide_code_weights):
    src = FIXTURES / "warsaw_small.las"
    res = runner.invoke(app, ["segment", str(src), "-o", str(tmp_path / "e.las"), "--weights", str(wide_code_weights),
                              "--write", "extra-dim", "--no-split-vegetation", "-q"])
    assert res.exit_code == 0, (res.output, res.exception)
    assert set(np.unique(laspy.read(tmp_path / "e.las")["pred_class"])) <= {2, 5, 67, 9, 64}
    src8 = FIXTURES / "crop_duplicate.laz"  # point format 8: 8-bit classification
    res = runner.invoke(app, ["segment", str(src8), "-o", str(tmp_path / "f.laz"), "--weights",
                              str(wide_code_weights), "--no-split-vegetation", "-q"])
    assert res.exit_code == 0, (res.output, res.exception)
