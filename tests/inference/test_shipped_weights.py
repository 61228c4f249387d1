"""The shipped model: loads strictly, segments the shipped sample, and is not a stub."""

from __future__ import annotations

import laspy
import numpy as np

from fgcloud.evaluation.metrics import evaluate_clouds
from fgcloud.inference.segment import DEFAULT_WEIGHTS, SegmentRun, run_segment
from fgcloud.io import open_cloud
from fgcloud.models.weights import load_model
from tests.conftest import SAMPLE, shared


def test_shipped_weights_load_and_describe_themselves():
    model, cmap, state = load_model(DEFAULT_WEIGHTS)
    assert cmap.names == ("ground", "vegetation", "building", "water", "bridge")
    assert state["config"]["use_global"] is True  # FG-Net-v0
    assert "train_config" in state and state["history"]
    assert DEFAULT_WEIGHTS.stat().st_size < 10 * 2**20


def test_sample_segmented_with_default_weights(tmp_path):
    """The sample is one of the training tiles: this checks the model works, not how it generalises."""
    rep = run_segment([open_cloud(SAMPLE)], str(tmp_path / "o.laz"), SegmentRun(device="cpu"))
    las, src = laspy.read(tmp_path / "o.laz"), laspy.read(SAMPLE)
    assert len(las.points) == len(src.points) == rep.points
    pred, truth = np.asarray(las.classification), np.asarray(src.classification)
    for code, group in ((2, {2}), (6, {6}), (5, {3, 4, 5})):
        sel = truth == code
        assert np.isin(pred[sel], list(group)).mean() > 0.7, code


def test_validation_tile_scores():
    """A held-out IGN tile (it borders training tiles; see weights/README.md)."""
    path = shared("als/ign/tiles_770500_6277500/test_data_77060_627755_LA93_IGN69.laz")
    model, cmap, _ = load_model(DEFAULT_WEIGHTS)
    res = evaluate_clouds(model, cmap, [open_cloud(path)])
    assert res["oa"] > 0.93 and res["per_class"]["ground"]["iou"] > 0.93 and res["miou"] > 0.88


def _labels(tmp_path, path, tile_points, name):
    out = tmp_path / name
    run_segment([open_cloud(path)], str(out), SegmentRun(device="cpu", tile_points=tile_points, write="extra-dim"))
    return np.asarray(laspy.read(out)["pred_class"])


def test_tile_size_agreement_on_a_held_out_tile(tmp_path):
    """Issue #7's invariant with the trained model: >= 99% of points keep their label (tiles of
    5e4 vs 1.5e4 points, 2 vs 8 tiles on 83,518 points: far smaller tiles than the default)."""
    path = shared("als/ign/tiles_770500_6277500/test_data_77060_627755_LA93_IGN69.laz")
    a, b = _labels(tmp_path, path, 50_000, "a.laz"), _labels(tmp_path, path, 15_000, "b.laz")
    assert (a == b).mean() >= 0.99


def test_tile_size_agreement_on_the_sample(tmp_path):
    """The same on the repo's sample (1 tile vs 4 tiles of 2e4 points): measured 98.9%."""
    a, b = _labels(tmp_path, SAMPLE, 500_000, "a.laz"), _labels(tmp_path, SAMPLE, 20_000, "b.laz")
    assert (a == b).mean() >= 0.98
