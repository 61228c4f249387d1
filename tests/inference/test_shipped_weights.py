"""The shipped model: loads strictly, segments the shipped sample, and is not a stub."""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest

from fgcloud.evaluation.metrics import evaluate_clouds
from fgcloud.inference.segment import DEFAULT_WEIGHTS, SegmentRun, run_segment
from fgcloud.io import open_cloud
from fgcloud.models.forest import forest_of
from fgcloud.models.weights import load_model
from tests.conftest import SAMPLE, shared


def card(test):
    """A check of a figure the model card states (weights/README.md): several models on several real files,
    so slow; ``pytest -m card`` runs them, the fast suite (``-m "not slow"``) does not."""
    return pytest.mark.slow(pytest.mark.card(test))


def test_shipped_weights_load_and_describe_themselves():
    from fgcloud.models.pretrained import resolve_weights

    path = resolve_weights("fgnet-v0-ign-dtm")
    model, cmap, state = load_model(path)
    assert cmap.names == ("ground", "vegetation", "building", "water", "bridge")
    assert state["config"]["use_global"] is True  # FG-Net-v0
    assert "train_config" in state and state["history"]
    assert DEFAULT_WEIGHTS.stat().st_size < 10 * 2**20
    # what segment's out-of-range warning compares inputs with: its five training files' range
    assert state["inputs"]["domain"]["density"] == [8.25, 39.0] and len(state["training_data"]) == 5
    assert state["inputs"]["feature_set"] == state["config"]["feature_set"] == "v3"  # the height above the DTM


@card
def test_the_default_transfers_better_than_the_first_ign_model():
    """fgnet-v0-ign-dtm (the default in session 11) and fgnet-v0-ign come from the same five IGN files; the
    height above the DTM instead of the 10 m cell minimum holds the IGN tile and does better elsewhere (card:
    DK 0.455 vs 0.115, house 0.868 vs 0.730, IGN 77060_627755 0.920 vs 0.916)."""
    from fgcloud.models.pretrained import resolve_weights

    files = {"dk": (shared("als/dk/1km_6171_727_decimated.las"), "asprs"), "house": (shared("als/au/house.laz"), "asprs"),
             "ign": (shared("als/ign/tiles_770500_6277500/test_data_77060_627755_LA93_IGN69.laz"), "ign")}
    scores = {}
    for name in ("fgnet-v0-ign-dtm", "fgnet-v0-ign"):
        model, cmap, state = load_model(resolve_weights(name))
        ground = (state.get("inputs") or {}).get("ground")
        scores[name] = {k: evaluate_clouds(model, cmap, [open_cloud(p)], sources=[src], ground=ground)["miou"]
                        for k, (p, src) in files.items()}
    new, old = scores["fgnet-v0-ign-dtm"], scores["fgnet-v0-ign"]
    assert new["dk"] > old["dk"] + 0.25 and new["house"] > old["house"] + 0.1, scores
    assert new["ign"] >= 0.91 and old["ign"] >= 0.91, scores


def test_sample_segmented_with_default_weights(tmp_path):
    """The sample is one of the training tiles: this checks the model works, not how it generalises."""
    rep = run_segment([open_cloud(SAMPLE)], str(tmp_path / "o.laz"), SegmentRun(device="cpu"))
    las, src = laspy.read(tmp_path / "o.laz"), laspy.read(SAMPLE)
    assert len(las.points) == len(src.points) == rep.points
    pred, truth = np.asarray(las.classification), np.asarray(src.classification)
    for code, group in ((2, {2}), (6, {6}), (5, {3, 4, 5})):
        sel = truth == code
        assert np.isin(pred[sel], list(group)).mean() > 0.7, code


@card
def test_validation_tile_scores():
    """A held-out IGN tile (it borders training tiles; see weights/README.md): the default (fgnet-v0-multi since
    session 12) 0.880, the IGN specialist 0.920."""
    from fgcloud.models.pretrained import resolve_weights

    path = shared("als/ign/tiles_770500_6277500/test_data_77060_627755_LA93_IGN69.laz")
    for weights, floor in ((DEFAULT_WEIGHTS, 0.86), (resolve_weights("fgnet-v0-ign-dtm"), 0.91)):
        model, cmap, state = load_model(weights)
        res = evaluate_clouds(model, cmap, [open_cloud(path)], ground=state["inputs"]["ground"],
                              forest=forest_of(state, str(weights)))
        assert res["oa"] > 0.9 and res["per_class"]["ground"]["iou"] > 0.9 and res["miou"] > floor, (weights, res)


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


def test_multi_country_weights_load_and_describe_themselves():
    from fgcloud.models.pretrained import PRETRAINED, resolve_weights

    path = resolve_weights("fgnet-v0-multi")
    model, cmap, state = load_model(path)
    assert cmap.names == PRETRAINED["fgnet-v0-multi"].classes
    assert state["config"]["feature_set"] == PRETRAINED["fgnet-v0-multi"].feature_set == "v3"
    assert len(state["train_config"]["train"]) == 29 and state["inputs"]["domain"]["density"][0] < 0.2
    assert state["history"][-1]["epoch"] == state["train_config"]["epochs"] - 1  # the run's last epoch


@card
def test_multi_country_weights_transfer_where_the_ign_weights_do_not(tmp_path):
    """Two validation files from other countries (never trained on): the Danish 1 km tile (1 pt/m2) and
    the Australian house scanned as a single-return sensor would (every return 1 of 1). Measured with
    benchmarks/eval_sensor.py: Danish 0.115 (IGN weights) vs 0.65; house, single return: vegetation IoU
    0.39 vs 0.96."""
    from fgcloud.models.pretrained import resolve_weights

    dk = shared("als/dk/1km_6171_727_decimated.las")
    house = shared("als/au/house.laz")
    las = laspy.read(house)
    las.return_number = np.ones(len(las.points), np.uint8)
    las.number_of_returns = np.ones(len(las.points), np.uint8)
    single = tmp_path / "house_single_return.las"
    las.write(single)
    scores = {}
    for name in ("fgnet-v0-ign", "fgnet-v0-multi"):
        model, cmap, state = load_model(resolve_weights(name))
        ground = (state.get("inputs") or {}).get("ground")
        scores[name] = (evaluate_clouds(model, cmap, [open_cloud(dk)], ground=ground)["miou"],
                        evaluate_clouds(model, cmap, [open_cloud(single)], ground=ground)
                        ["per_class"]["vegetation"]["iou"])
    assert scores["fgnet-v0-multi"][0] > scores["fgnet-v0-ign"][0] + 0.3, scores
    assert scores["fgnet-v0-multi"][1] > 0.9 and scores["fgnet-v0-ign"][1] < 0.6, scores


def test_out_of_domain_warning_points_to_the_multi_country_weights(tmp_path):
    """The IGN weights (trained on 8-39 pt/m2) on a real 2.4 pt/m2 US file: the warning names the shipped
    model whose training ranges cover it, which then runs without one (the file is one of its training files)."""
    from typer.testing import CliRunner

    from fgcloud.cli.main import app as cli

    src = shared("als/us/lake.laz")
    res = CliRunner().invoke(cli, ["segment", "-q", str(src), "-o", str(tmp_path / "o.laz"),
                                   "--weights", "fgnet-v0-ign"])
    assert res.exit_code == 0, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "outside the model's training data" in lines[0], lines
    assert "try --weights fgnet-v0-multi" in lines[0]
    res = CliRunner().invoke(cli, ["segment", "-q", str(src), "-o", str(tmp_path / "m.laz"),
                                   "--weights", "fgnet-v0-multi"])
    assert res.exit_code == 0 and res.stderr.strip() == "", res.stderr
    # the advice follows the model, not its path: a copy of the IGN weights gets it too
    from fgcloud.models.pretrained import resolve_weights

    copy = tmp_path / "my-ign.pt"
    copy.write_bytes(Path(resolve_weights("fgnet-v0-ign-dtm")).read_bytes())
    res = CliRunner().invoke(cli, ["segment", "-q", str(src), "-o", str(tmp_path / "c.laz"), "--weights", str(copy)])
    assert res.exit_code == 0 and "try --weights fgnet-v0-multi" in res.stderr, res.stderr
    # an input outside the multi-country model's ranges too (0.017 pt/m2) is not sent there
    dk = shared("als/dk/1km_6171_727_decimated.las")
    res = CliRunner().invoke(cli, ["segment", "-q", str(dk), "-o", str(tmp_path / "d.laz"), "-w", "fgnet-v0-ign-dtm"])
    assert res.exit_code == 0 and "outside the model's training data" in res.stderr, res.stderr
    assert "fgnet-v0-multi" not in res.stderr


def test_a_misspelt_model_name_lists_the_shipped_ones(tmp_path):
    from typer.testing import CliRunner

    from fgcloud.cli.main import app as cli

    res = CliRunner().invoke(cli, ["segment", str(SAMPLE), "-o", str(tmp_path / "o.laz"), "-w", "fgnet-v0-mult"])
    assert res.exit_code == 2 and not (tmp_path / "o.laz").exists()
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "fgnet-v0-ign, fgnet-v0-ign-dtm, fgnet-v0-multi" in lines[0], lines


@pytest.mark.parametrize("command", ["segment", "evaluate"])
def test_an_empty_weights_option_is_an_error_not_the_current_folder(tmp_path, command):
    """``-w "$UNSET"`` used to say ": is a directory, not a weights file"."""
    from typer.testing import CliRunner

    from fgcloud.cli.main import app as cli

    args = [command, str(SAMPLE), "-w", ""] + (["-o", str(tmp_path / "o.laz")] if command == "segment" else [])
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2 and list(tmp_path.iterdir()) == []
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--weights is empty" in lines[0] and "fgnet-v0-multi" in lines[0], lines
