"""Metrics against a hand-computed confusion matrix."""

from __future__ import annotations

import numpy as np
import pytest

from fgcloud.evaluation.metrics import confusion, scores


def test_confusion_and_scores_by_hand():
    truth = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2, -1])
    pred = np.array([0, 0, 1, 1, 2, 2, 2, 2, 0, 1])
    cm = confusion(truth, pred, 3)
    assert cm.tolist() == [[2, 1, 0], [0, 1, 1], [1, 0, 3]]
    res = scores(cm, ["a", "b", "c"])
    assert res["oa"] == pytest.approx(6 / 9)
    # IoU: a = 2/(3+3-2) = 0.5 ; b = 1/(2+2-1) = 1/3 ; c = 3/(4+4-3) = 0.6
    assert res["per_class"]["a"]["iou"] == pytest.approx(0.5)
    assert res["per_class"]["b"]["iou"] == pytest.approx(1 / 3)
    assert res["per_class"]["c"]["iou"] == pytest.approx(0.6)
    assert res["miou"] == pytest.approx((0.5 + 1 / 3 + 0.6) / 3)
    assert res["per_class"]["c"]["recall"] == pytest.approx(0.75)


def test_absent_class_is_not_averaged():
    cm = confusion(np.array([0, 0, 1]), np.array([0, 0, 1]), 3)
    res = scores(cm, ["a", "b", "c"])
    assert res["per_class"]["c"]["iou"] is None and res["miou"] == 1.0
