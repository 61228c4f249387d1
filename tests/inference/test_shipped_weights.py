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
    assert res["oa"] > 0.85 and res["per_class"]["ground"]["iou"] > 0.85
