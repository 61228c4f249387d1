"""The robustness matrix's criteria (issue #28) on hand-made confusion matrices: each can fail."""

from __future__ import annotations

import math

from fgcloud.bench.robustness import Criteria, shares, violations

NAMES = ["ground", "vegetation", "building"]


def file_result(cm: list[list[int]]) -> dict:
    """Rows truth, columns prediction, as ``evaluate_clouds`` gives them."""
    return {"confusion": cm, "classes": NAMES}


def test_the_largest_predicted_class_and_its_truth_share():
    # truth: 50 ground, 30 vegetation, 20 building; predicted: 96 building
    s = shares(file_result([[0, 2, 48], [0, 0, 30], [0, 2, 18]]))
    assert s == {"top_class": "building", "top_share": 0.96, "truth_share_of_top": 0.20}


def test_a_collapse_is_a_violation_where_the_truth_has_less_than_70_percent():
    cell = {"miou": 0.2, "top_class": "building", "top_share": 0.96, "truth_share_of_top": 0.20}
    assert violations(cell, None) == ["collapse: 96.0% building where the truth has 20.0%"]
    # a file that is 80% ground may be predicted 96% ground
    assert violations({**cell, "top_class": "ground", "truth_share_of_top": 0.80}, None) == []
    assert violations({**cell, "top_share": 0.95}, None) == []  # "above 95%"


def test_losing_more_than_half_the_clean_miou_is_a_violation():
    cell = {"miou": 0.40, "top_class": "ground", "top_share": 0.5, "truth_share_of_top": 0.5}
    assert violations(cell, 0.80) == []
    assert violations({**cell, "miou": 0.399}, 0.80) == ["mIoU 0.399 below 0.5 x the clean 0.800"]
    assert violations({**cell, "miou": math.nan}, 0.80)  # a file scored as nothing is not a pass
    assert violations({**cell, "miou": 0.5}, 0.80, Criteria(keep=0.7))
