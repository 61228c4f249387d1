"""Evaluation protocols: the benchmarks' rules on confusion matrices small enough to check by hand."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.datasets import table
from fgcloud.errors import OptionError, RegistryError
from fgcloud.evaluation.protocols import PROTOCOLS, apply, protocol, score
from tests.conftest import shared

runner = CliRunner()


def test_every_protocol_scores_its_dataset_classes():
    assert set(PROTOCOLS) == {"semantickitti", "s3dis-area5", "semantic3d", "npm3d", "toronto3d", "dales"}
    for p in PROTOCOLS.values():
        assert p.classes == tuple(c.name for c in table(p.dataset).scored) and p.metrics[0] == "miou"
    assert len(protocol("semantickitti").classes) == 19 and "unlabeled" not in protocol("semantickitti").classes
    assert protocol("s3dis-area5").metrics == ("miou", "oa", "macc")
    with pytest.raises(RegistryError, match="valid: semantickitti"):
        protocol("kitti")


def test_score_by_hand():
    p = protocol("toronto3d")  # 8 classes
    names = list(p.classes)
    cm = np.zeros((8, 8), dtype=np.int64)
    cm[0, 0], cm[0, 1] = 8, 2  # road: 8 right, 2 as road marking
    cm[1, 1] = 5  # road marking
    cm[3, 3], cm[3, 0] = 9, 1  # building
    res = score(p, cm, names)
    iou_road, iou_mark, iou_building = 8 / (10 + 9 - 8), 5 / (5 + 7 - 5), 9 / 10
    assert res["per_class"]["road"] == pytest.approx(iou_road)
    assert res["per_class"]["road marking"] == pytest.approx(iou_mark)
    assert res["per_class"]["building"] == pytest.approx(iou_building)
    assert res["miou"] == pytest.approx((iou_road + iou_mark + iou_building) / 3)
    assert res["oa"] == pytest.approx(22 / 25) and res["points"] == 25
    assert res["missing"] == ["natural", "utility line", "pole", "car", "fence"]


def test_kitti_api_formula_when_every_class_is_present():
    """semantic-kitti-api: IoU = TP / (TP + FP + FN) per class, mean over the 19 classes."""
    p = protocol("semantickitti")
    rng = np.random.default_rng(0)
    cm = rng.integers(1, 50, size=(19, 19))
    tp = np.diag(cm)
    expected = (tp / (cm.sum(0) + cm.sum(1) - tp)).mean()
    assert apply(p, {"confusion": cm.tolist(), "classes": list(p.classes)})["miou"] == pytest.approx(expected)


def test_model_with_more_classes_and_in_another_order():
    p = protocol("s3dis-area5")
    names = ["extra", *reversed(p.classes)]  # a model class the protocol does not score, classes reversed
    n = len(names)
    cm = np.zeros((n, n), dtype=np.int64)
    k_chair, k_extra = names.index("chair"), 0
    cm[k_chair, k_chair], cm[k_chair, k_extra] = 6, 2  # chair points predicted as the extra class: errors
    cm[k_extra, k_chair] = 50  # truth "extra" is not a protocol class: never counted
    res = score(p, cm, names)
    assert res["per_class"]["chair"] == pytest.approx(6 / 8) and res["oa"] == pytest.approx(6 / 8)
    assert res["macc"] == pytest.approx(6 / 8) and res["points"] == 8


def test_model_without_the_protocol_classes():
    with pytest.raises(OptionError, match="lack .*bicyclist"):
        score(protocol("semantickitti"), np.eye(5), ["ground", "vegetation", "building", "water", "bridge"])


@pytest.fixture(scope="module")
def kitti_weights(tmp_path_factory):
    """A random-initialised FG-Net over the 19 SemanticKITTI classes: the protocol's scoring, not the model's
    quality, is under test."""
    import torch

    from fgcloud.classes import ClassMap
    from fgcloud.models.fgnet import FGNet, FGNetConfig
    from fgcloud.models.weights import save_checkpoint

    torch.manual_seed(0)
    model = FGNet(FGNetConfig(dims=(8, 16, 16, 32, 32), stem=8, k=8, kernel_points=5, num_classes=19)).eval()
    path = tmp_path_factory.mktemp("weights") / "kitti19.pt"
    save_checkpoint(path, model, ClassMap.from_dict(table("semantickitti").class_map()), {"note": "random init"})
    return path


def test_evaluate_protocol_semantickitti_through_the_cli(tmp_path, kitti_weights):
    """The real scan converted, scored by ``evaluate --protocol semantickitti``: 19 classes, the 3 points of
    raw ids 0 and 52 (unlabeled) not counted, mIoU the mean over the classes present."""
    from fgcloud.convert import convert

    convert("semantickitti", [shared("io/kitti")], tmp_path / "kitti")
    scan = tmp_path / "kitti" / "sequences" / "00" / "000000.laz"
    res = runner.invoke(app, ["evaluate", str(scan), "--weights", str(kitti_weights), "--protocol", "semantickitti",
                              "--device", "cpu", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    proto = doc["protocol"]
    assert proto["protocol"] == "semantickitti" and list(proto["per_class"]) == list(protocol("semantickitti").classes)
    assert proto["points"] == 47 == doc["points"]  # 50 points less 3 unlabeled
    # building, vegetation, trunk, pole are in the scan; a class no point has nor is predicted as is left out
    cm = np.asarray(doc["confusion"])
    expected = score(protocol("semantickitti"), cm, doc["classes"])
    assert proto["miou"] == pytest.approx(expected["miou"]) and proto["oa"] == pytest.approx(expected["oa"])
    present = [c for c, n in zip(doc["classes"], cm.sum(axis=1), strict=True) if n]
    assert set(present) == {"building", "vegetation", "trunk", "pole"}
    text = runner.invoke(app, ["evaluate", str(scan), "--weights", str(kitti_weights), "--protocol", "semantickitti",
                               "--device", "cpu"], terminal_width=200)
    assert text.exit_code == 0 and "protocol semantickitti (validation: sequence 08" in text.stdout


def test_evaluate_protocol_refusals(tmp_path, kitti_weights):
    scan = tmp_path / "s.laz"
    from fgcloud.convert import convert

    convert("semantickitti", [shared("io/kitti/sequences/00/velodyne/000000.bin")], scan)
    res = runner.invoke(app, ["evaluate", str(scan), "--protocol", "semantickitti", "--device", "cpu"])
    assert res.exit_code == 2  # the shipped 5-class weights: refused before any point is read
    assert "fgcloud evaluate: error: --protocol semantickitti: the model's classes (ground," in res.stderr
    res = runner.invoke(app, ["evaluate", str(scan), "--weights", str(kitti_weights), "--protocol", "semantickitti",
                              "--source", "asprs", "--device", "cpu"])
    assert res.exit_code == 2 and "--source asprs: --protocol semantickitti reads the files' semantickitti codes" \
        in res.stderr
    res = runner.invoke(app, ["evaluate", str(scan), "--protocol", "kitti"])
    assert res.exit_code == 2 and "'kitti' is not one of" in res.output
