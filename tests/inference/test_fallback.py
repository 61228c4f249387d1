"""The collapse guard's fallback (``inference.fallback``): a file whose labels fail the guard is labelled again,
the network without intensity first, then the forest alone, then the forest alone reading no intensity, and the
first labels the guard passes are written.

The broken networks are the shipped default's, changed: its stem's intensity weights x50 (a network that
misreads a sensor's intensity: what the FR fold's network did on IGN's dense tiles, docs/model-selection.md,
"France's second cause"), or every head's building bias +30 (a network that writes building everywhere); and
the broken forest is the default's with a new root on each tree that sends every point with an intensity to a
building leaf (a forest that misreads a sensor's intensity: D1's fold on the same tiles, "L3")."""

from __future__ import annotations

import json

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.models.pretrained import resolve_weights
from tests.conftest import SAMPLE, mutated_checkpoint

runner = CliRunner()


def intensity_misread(state) -> None:
    state["model"]["stem.0.weight"][:, 0] *= 50


def building_everywhere(state) -> None:
    for k in state["model"]:
        if k.startswith("heads.") and k.endswith(".bias"):
            state["model"][k][2] += 30


@pytest.fixture(scope="module")
def broken(tmp_path_factory):
    d = tmp_path_factory.mktemp("broken")
    src = resolve_weights("fgnet-v0-multi-rf")
    out = {"intensity": mutated_checkpoint(src, d / "intensity.pt", intensity_misread),
           "building": mutated_checkpoint(src, d / "building.pt", building_everywhere)}

    def without_intensity(state) -> None:  # what the ladder's first rung runs, as a checkpoint
        intensity_misread(state)
        state["forest"]["network_without"] = ["intensity"]

    out["intensity_noint"] = mutated_checkpoint(src, d / "intensity_noint.pt", without_intensity)

    def both_misread(state) -> None:  # building everywhere, and a forest that calls anything with an intensity roof
        building_everywhere(state)
        intensity_sighted_forest(state["forest"], state["forest"]["classes"].index("building"))

    def last_rung(state) -> None:  # what the ladder's third rung runs, as a checkpoint
        both_misread(state)
        state["forest"].update(weight=1.0, forest_without=["intensity"])

    out["both"] = mutated_checkpoint(src, d / "both.pt", both_misread)
    out["both_last_rung"] = mutated_checkpoint(src, d / "both_last_rung.pt", last_rung)
    return out


def intensity_sighted_forest(table: dict, building: int) -> None:
    """Each tree of the checkpoint's forest ``table`` gets a new root: intensity > 0 goes to a building leaf, the
    rest to the tree as it was (nodes stay in depth-first order, a split's left child next)."""
    import torch

    from fgcloud.models.inputs import INTENSITY_COLUMN

    feature, threshold, right = (table[k].numpy() for k in ("feature", "threshold", "right"))
    roots, leaves = table["roots"].numpy(), table["leaf_value"].numpy()
    row = len(leaves)  # the building leaf's row
    ends = np.append(roots[1:], len(feature))
    out_f, out_t, out_r, out_roots = [], [], [], []
    at = 0
    for s, e in zip(roots, ends, strict=True):
        shift = at + 1 - s
        r = right[s:e].astype(np.int64)
        r = np.where(feature[s:e] >= 0, r + shift, r)  # a split's right child moves with the tree; a leaf's row stays
        out_roots.append(at)
        out_f += [np.int8([INTENSITY_COLUMN]), feature[s:e], np.int8([-1])]
        out_t += [np.float32([0.0]), threshold[s:e], np.float32([0.0])]
        out_r += [np.int64([at + 1 + (e - s)]), r, np.int64([row])]
        at += e - s + 2
    value = np.zeros((1, leaves.shape[1]), np.uint8)
    value[0, building] = 255
    table.update(feature=torch.from_numpy(np.concatenate(out_f)), threshold=torch.from_numpy(np.concatenate(out_t)),
                 right=torch.from_numpy(np.concatenate(out_r).astype(np.int32)),
                 roots=torch.from_numpy(np.int64(out_roots)),
                 leaf_value=torch.from_numpy(np.concatenate([leaves, value])))


def segment(tmp_path, name, weights, *extra):
    out, rep = tmp_path / f"{name}.laz", tmp_path / f"{name}.json"
    res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(out), "-w", str(weights), "--report", str(rep),
                              *extra])
    assert res.exit_code == 0, res.output
    return laspy.read(out), json.loads(rep.read_text()), res.stderr


def test_a_network_that_misreads_intensity_is_run_without_it(tmp_path, broken):
    las, rep, err = segment(tmp_path, "fallback", broken["intensity"])
    fb = rep["fallback"]
    assert fb["kept"] == "the network without intensity" and len(fb["tried"]) == 1 and fb["tried"][0]["plausible"]
    assert any("labelled vegetation" in f for f in fb["failed"]), fb  # the first labels: 98% vegetation
    assert rep["plausibility"]["plausible"]  # the guard's verdict is on the labels written
    lines = [x for x in err.splitlines() if "labelled again with the network without intensity" in x]
    assert len(lines) == 1 and SAMPLE.name in lines[0] and "--no-fallback keeps the first labels" in lines[0], err
    assert any("the collapse guard failed the first labels: 98" in w for w in rep["warnings"]), rep["warnings"]
    assert "implausible labels" not in err
    # what is written is exactly what that rung gives, and nothing else of the file changed
    same, _, _ = segment(tmp_path, "rung", broken["intensity_noint"], "--no-fallback")
    assert np.array_equal(las.classification, same.classification)
    src = laspy.read(SAMPLE)
    assert np.array_equal(las.points.array[["X", "Y", "Z", "intensity"]], src.points.array[["X", "Y", "Z", "intensity"]])
    # --no-fallback keeps the first labels, with the guard's warning, and --strict refuses them
    first, rep0, err0 = segment(tmp_path, "first", broken["intensity"], "--no-fallback")
    assert rep0["fallback"] is None and not rep0["plausibility"]["plausible"] and "implausible labels" in err0
    assert (first.classification != las.classification).mean() > 0.3
    res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(tmp_path / "s.laz"), "-w", str(broken["intensity"]),
                              "--strict", "--no-fallback"])
    assert res.exit_code == 3 and not (tmp_path / "s.laz").exists()
    # with the fallback, --strict passes: the labels written are plausible
    res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(tmp_path / "s.laz"), "-w", str(broken["intensity"]),
                              "--strict"])
    assert res.exit_code == 0, res.output


def test_the_forest_alone_when_the_network_fails_either_way(tmp_path, broken):
    las, rep, err = segment(tmp_path, "forest", broken["building"])
    fb = rep["fallback"]
    assert [t["labels"] for t in fb["tried"]] == ["the network without intensity", "the forest alone"]
    assert [t["plausible"] for t in fb["tried"]] == [False, True] and fb["kept"] == "the forest alone"
    alone, _, _ = segment(tmp_path, "alone", broken["building"], "--forest-weight", "1", "--no-fallback")
    assert np.array_equal(las.classification, alone.classification)
    # evaluate scores the labels segment writes (and the first ones with --no-fallback)
    scored = {}
    for flag in ("--fallback", "--no-fallback"):
        res = runner.invoke(app, ["evaluate", str(SAMPLE), "-w", str(broken["building"]), "--source", "ign", "--json",
                                  flag])
        assert res.exit_code == 0, res.output
        scored[flag] = json.loads(res.stdout)
        assert ("labelled again with the forest alone" in res.stderr) == (flag == "--fallback"), res.stderr
    assert scored["--fallback"]["files"][0]["fallback"]["kept"] == "the forest alone"
    assert "fallback" not in scored["--no-fallback"]["files"][0]
    assert scored["--fallback"]["miou"] > scored["--no-fallback"]["miou"] + 0.3


def test_the_forest_alone_without_intensity_when_both_models_misread_it(tmp_path, broken):
    from fgcloud.models.forest import forest_of
    from fgcloud.models.weights import load_model

    model, cmap, state = load_model(broken["both"])  # the broken forest is a valid one
    assert forest_of(state, "w", tuple(cmap.names), model.cfg.feature_set).n_trees == 32
    las, rep, err = segment(tmp_path, "both", broken["both"])
    fb = rep["fallback"]
    assert [t["labels"] for t in fb["tried"]] == ["the network without intensity", "the forest alone",
                                                  "the forest alone reading no intensity"]
    assert [t["plausible"] for t in fb["tried"]] == [False, False, True], fb
    assert fb["kept"] == "the forest alone reading no intensity" and rep["plausibility"]["plausible"]
    assert "labelled again with the forest alone reading no intensity" in err
    # what is written is that rung's labels (a checkpoint whose forest reads no intensity, stored, round-trips)
    same, rep1, _ = segment(tmp_path, "last", broken["both_last_rung"], "--no-fallback")
    assert np.array_equal(las.classification, same.classification) and rep1["plausibility"]["plausible"]
    # and they are the default forest's own labels without intensity, not the broken roots' building
    truth = laspy.read(SAMPLE).classification
    assert (las.classification == 6).mean() < 0.5 and (las.classification == truth).mean() > 0.7


def test_plausible_labels_are_not_run_again(tmp_path):
    _, rep, err = segment(tmp_path, "default", "fgnet-v0-multi-rf")
    assert rep["fallback"] is None and rep["plausibility"]["plausible"] and "labelled again" not in err


def test_the_ladder_runs_only_what_would_change_the_labels(broken):
    from dataclasses import replace

    from fgcloud.inference.fallback import can_fall_back, label_with_fallback
    from fgcloud.inference.predict import Predictor
    from fgcloud.models.forest import forest_of
    from fgcloud.models.weights import load_model

    model, cmap, state = load_model(broken["building"])
    forest = forest_of(state, "w", tuple(cmap.names), model.cfg.feature_set)
    p = Predictor(model, cmap, forest=forest, dtm=object())
    assert can_fall_back(p)
    assert not can_fall_back(replace(p, forest=replace(forest, weight=1.0)))  # --forest-weight 1: the last rung
    assert not can_fall_back(replace(p, forest=None)) and not can_fall_back(replace(p, dtm=None))
    # a forest whose network already reads no intensity goes straight to the forest alone
    seen = []

    def label(suffix):  # every pass "writes" building everywhere: the guard fails each
        seen.append((suffix, p.forest.network_without, p.forest.weight))
        p.tally.add(np.full(100, 2), np.r_[np.zeros(50), np.full(50, 5.0)], np.ones(100, bool))
        return suffix

    p.forest = replace(forest, network_without=("intensity",))
    kept, report = label_with_fallback(p, label)
    assert [s for s, _, _ in seen] == ["", "_fallback2", "_fallback3"] and seen[1][2] == seen[2][2] == 1.0
    assert kept == "" and report["kept"] is None
    assert [t["labels"] for t in report["tried"]] == ["the forest alone", "the forest alone reading no intensity"]
    assert p.forest.forest_without == ()
    assert p.tally is None and p.forest.weight == forest.weight  # the predictor is left as it was
    # a rung whose pass fails on the input (a network output that is not finite) counts as failed: the next is run
    from fgcloud.errors import InputError

    p.forest, seen[:] = forest, []

    def raising(suffix):
        seen.append(suffix)
        if suffix == "_fallback1":
            raise InputError("the network's output is not finite")
        if suffix == "":
            p.tally.add(np.full(100, 2), np.r_[np.zeros(50), np.full(50, 5.0)], np.ones(100, bool))
        else:  # the forest alone: ground on the terrain, building above
            p.tally.add(np.r_[np.zeros(50, int), np.full(50, 2)], np.r_[np.zeros(50), np.full(50, 5.0)],
                        np.ones(100, bool))
        return suffix

    kept, report = label_with_fallback(p, raising)
    assert seen == ["", "_fallback1", "_fallback2"] and kept == "_fallback2" and report["kept"] == "the forest alone"
    assert report["tried"][0] == {"labels": "the network without intensity", "plausible": False,
                                  "failed": ["the network's output is not finite"]}
    assert p.forest is forest and p.tally is None


@pytest.mark.slow  # two exports and four segment runs: ~2 min
def test_the_onnx_backend_falls_back_as_torch_does(tmp_path, broken):
    """An exported checkpoint (``--weights x.onnx``) goes down the same ladder: the intensity-misreading network is
    relabelled without intensity, the building-everywhere one by its forest alone, with the labels torch writes."""
    pytest.importorskip("onnxruntime", reason="onnxruntime is the [onnx] extra")
    for name, rung in (("intensity", "the network without intensity"), ("building", "the forest alone")):
        onnx_file = tmp_path / f"{name}.onnx"
        res = runner.invoke(app, ["export", "--weights", str(broken[name]), "-o", str(onnx_file)])
        assert res.exit_code == 0, res.output
        on_onnx, rep, err = segment(tmp_path, f"{name}_onnx", onnx_file)
        assert rep["fallback"]["kept"] == rung and rep["plausibility"]["plausible"], rep["fallback"]
        assert f"labelled again with {rung}" in err
        on_torch, _, _ = segment(tmp_path, f"{name}_torch", broken[name])
        agree = (on_onnx.classification == on_torch.classification).mean()
        assert agree == 1.0 if name == "building" else agree > 0.999, agree  # the forest alone runs no network
