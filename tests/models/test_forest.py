"""The forest shipped beside the network (models.forest): the same probabilities as scikit-learn's on real
features, stored without pickle, refused when hostile, and blended into segment's labels as documented."""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from fgcloud.classes import DEFAULT_CLASS_MAP
from fgcloud.cli.main import app
from fgcloud.errors import InputError
from fgcloud.models.forest import Forest, forest_of, from_sklearn
from fgcloud.models.weights import load_model, read_checkpoint, save_checkpoint
from fgcloud.training.forest import file_features, fit_forest
from tests.conftest import SAMPLE

pytest.importorskip("sklearn")
runner = CliRunner()


@pytest.fixture(scope="module")
def sample_features(tiny_weights):
    model, cmap, _ = load_model(tiny_weights)
    return file_features(str(SAMPLE), "ign", cmap, model.cfg, {})


def small_forest(sample_features, weight=0.5, trees=6, gate=False):
    x, y = sample_features
    return fit_forest([(x, y)], tuple(DEFAULT_CLASS_MAP.names), "v2", points=20_000, params={"n_estimators": trees},
                      weight=weight, gate=gate)


def test_arrays_give_scikit_learns_probabilities_on_real_features(sample_features):
    from sklearn.ensemble import RandomForestClassifier

    x, y = sample_features
    ok = y >= 0
    rf = RandomForestClassifier(n_estimators=6, max_depth=18, min_samples_leaf=10, random_state=0)
    rf.fit(x[ok][::3], y[ok][::3])
    forest = from_sklearn(rf, tuple(DEFAULT_CLASS_MAP.names), "v2")
    ours = forest.predict_proba(x)
    theirs = np.zeros_like(ours)
    theirs[:, rf.classes_] = rf.predict_proba(x)
    assert ours.shape == (len(x), 5) and len(x) > 50_000
    assert np.abs(ours - theirs).max() <= 0.5 / 255 + 1e-6  # leaf values are stored as bytes
    assert (ours.argmax(1) == theirs.argmax(1)).mean() > 0.999


def test_a_checkpoint_keeps_its_forest_as_plain_tensors(tmp_path, tiny_weights, sample_features):
    forest = small_forest(sample_features)
    model, cmap, state = load_model(tiny_weights)
    out = tmp_path / "with-forest.pt"
    save_checkpoint(out, model, cmap, {}, extra={"forest": forest.to_state()})
    back = forest_of(read_checkpoint(out), str(out), tuple(cmap.names), model.cfg.feature_set)  # weights_only load
    x = sample_features[0][:5000]
    assert back.n_trees == 6 and back.weight == 0.5
    assert np.array_equal(back.predict_proba(x), forest.predict_proba(x))
    assert forest_of(state, str(tiny_weights)) is None  # a network alone has none


def hostile(forest: Forest, change: str) -> dict:
    table = forest.to_state()
    split = int(np.flatnonzero(forest.feature >= 0)[0])
    leaf = int(np.flatnonzero(forest.feature < 0)[0])
    if change == "loop":
        table["right"] = table["right"].clone()
        table["right"][split] = split  # a node that is its own child
    elif change == "outside its tree":
        table["right"] = table["right"].clone()
        table["right"][split] = len(forest.feature) + 10
    elif change == "feature":
        table["feature"] = table["feature"].clone()
        table["feature"][split] = 99
    elif change == "leaf row":
        table["right"] = table["right"].clone()
        table["right"][leaf] = 10**6
    elif change == "dtype":
        table["threshold"] = table["threshold"].double()
    elif change == "weight":
        table["weight"] = 2.0
    elif change == "format":
        table["format"] = "sklearn-pickle"
    return table


@pytest.mark.parametrize("change", ["loop", "outside its tree", "feature", "leaf row", "dtype", "weight", "format"])
def test_a_hostile_forest_is_refused_in_one_line(tmp_path, tiny_weights, sample_features, change):
    forest = small_forest(sample_features)
    model, cmap, _ = load_model(tiny_weights)
    bad = tmp_path / "bad.pt"
    save_checkpoint(bad, model, cmap, {}, extra={"forest": hostile(forest, change)})
    with pytest.raises(InputError, match="forest is not valid"):
        forest_of(read_checkpoint(bad), str(bad))
    out = tmp_path / "out.laz"
    res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(out), "--weights", str(bad)])
    assert res.exit_code != 0 and not out.exists(), res.output
    assert "forest is not valid" in res.stderr and "Traceback" not in res.output


def test_a_forest_for_other_classes_is_refused(tmp_path, tiny_weights, sample_features):
    x, y = sample_features
    forest = fit_forest([(x, np.minimum(y, 3))], ("a", "b", "c", "d"), "v2", points=5000, params={"n_estimators": 2})
    model, cmap, _ = load_model(tiny_weights)
    bad = tmp_path / "bad.pt"
    save_checkpoint(bad, model, cmap, {}, extra={"forest": forest.to_state()})
    with pytest.raises(InputError, match="forest has classes a, b, c, d"):
        forest_of(read_checkpoint(bad), str(bad), tuple(cmap.names), model.cfg.feature_set)


def classes_of(path: Path) -> np.ndarray:
    return np.asarray(laspy.read(path).classification)


def test_segment_blends_the_network_and_the_forest(tmp_path, tiny_weights, sample_features):
    """Weight 0 writes the network's labels byte for byte, weight 1 the forest's, 0.5 their mean's argmax."""
    model, cmap, _ = load_model(tiny_weights)
    outs = {}
    for name, weight in (("net", None), ("w0", 0.0), ("w1", 1.0), ("w05", 0.5)):
        weights = tiny_weights
        if weight is not None:
            weights = tmp_path / f"{name}.pt"
            save_checkpoint(weights, model, cmap, {}, extra={"forest": small_forest(sample_features, weight).to_state()})
        outs[name] = tmp_path / f"{name}.laz"
        res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(outs[name]), "--weights", str(weights),
                                  "--keep-classes", "none", "--no-split-vegetation", "--report", str(tmp_path / f"{name}.json")])
        assert res.exit_code in (0, 3), res.output
    assert np.array_equal(classes_of(outs["net"]), classes_of(outs["w0"]))
    forest_codes = DEFAULT_CLASS_MAP.to_asprs(small_forest(sample_features).predict_proba(sample_features[0]).argmax(1))
    assert (classes_of(outs["w1"]) == forest_codes).mean() > 0.995  # features of one whole-file tile, as here
    w05 = classes_of(outs["w05"])
    assert not np.array_equal(w05, classes_of(outs["net"])) and not np.array_equal(w05, classes_of(outs["w1"]))
    import json

    timings = json.loads((tmp_path / "w05.json").read_text())
    assert "forest" in json.dumps(timings)


def test_train_fits_a_forest_beside_a_network(tmp_path, tiny_weights):
    config = tmp_path / "c.toml"
    config.write_text(f'[data]\ntrain = [{{ path = "{SAMPLE}", source = "ign" }}]\n[model]\nname = "fgnet-v0"\n'
                      '[train]\nepochs = 1\nout_dir = "run"\nsingle_return = 0.3\nintensity_drop = 0.2\n')
    out = tmp_path / "with-forest.pt"
    res = runner.invoke(app, ["train", "--config", str(config), "--forest", str(tiny_weights), "-o", str(out)])
    assert res.exit_code == 0, (res.output, res.exception)
    state = read_checkpoint(out)
    forest = forest_of(state, str(out), tuple(DEFAULT_CLASS_MAP.names), "v2")
    assert forest.n_trees == 32 and forest.meta["points"] > 50_000
    assert forest.meta["channel_dropout"] == {"single_return": 0.3, "intensity_drop": 0.2}  # the config's, as shipped
    assert all(torch.equal(a, b) for a, b in zip(state["model"].values(), read_checkpoint(tiny_weights)["model"].values(),
                                                  strict=True))
    again = runner.invoke(app, ["train", "--config", str(config), "--forest", str(tiny_weights), "-o", str(out)])
    assert again.exit_code != 0 and "exists" in again.stderr  # never overwritten without --force
    alone = runner.invoke(app, ["train", "--config", str(config), "-o", str(out)])
    assert alone.exit_code == 2 and "go together" in alone.stderr


def test_forest_weight_overrides_the_checkpoints_share(tmp_path, tiny_weights, sample_features):
    """--forest-weight 0 is the network alone, byte for byte; 1 the forest alone, without running the network;
    a checkpoint without a forest refuses a share above 0."""
    import json

    model, cmap, _ = load_model(tiny_weights)
    both = tmp_path / "both.pt"
    save_checkpoint(both, model, cmap, {}, extra={"forest": small_forest(sample_features).to_state()})
    runs = {}
    for name, weights, extra in (("net", tiny_weights, []), ("w0", both, ["--forest-weight", "0"]),
                                 ("w1", both, ["--forest-weight", "1"]), ("fw1", tmp_path / "fw1.pt", [])):
        if name == "fw1":
            save_checkpoint(weights, model, cmap, {}, extra={"forest": small_forest(sample_features, 1.0).to_state()})
        out = tmp_path / f"{name}.laz"
        res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(out), "--weights", str(weights), "--keep-classes",
                                  "none", "--report", str(tmp_path / f"{name}.json"), *extra])
        assert res.exit_code in (0, 3), res.output
        runs[name] = (classes_of(out), json.loads((tmp_path / f"{name}.json").read_text()))
    assert np.array_equal(runs["net"][0], runs["w0"][0])
    assert np.array_equal(runs["w1"][0], runs["fw1"][0])
    assert "forest" not in runs["w0"][1]["timings_s"] and runs["w0"][1]["forest"] is None
    assert runs["w1"][1]["timings_s"]["network"] == 0.0
    assert runs["w1"][1]["forest"] == {"trees": 6, "weight": 1.0, "network_run": False, "sparse": None}
    out = tmp_path / "refused.laz"
    res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(out), "--weights", str(tiny_weights),
                              "--forest-weight", "0.5"])
    assert res.exit_code == 2 and "holds no forest" in res.stderr and not out.exists()
    res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(out), "--forest-weight", "1.5"])
    assert res.exit_code == 2 and "--forest-weight" in res.stderr and not out.exists()


def _raw(feature, right, threshold=None, leaves=4, roots=(0,)):
    n = len(feature)
    return Forest(np.array(feature, np.int8), np.array(threshold or [0.0] * n, np.float32), np.array(right, np.int32),
                  np.full((leaves, 5), 51, np.uint8), np.array(roots, np.int64), tuple(DEFAULT_CLASS_MAP.names), "v2", 10)


def test_a_node_with_two_parents_or_a_tree_too_deep_is_refused():
    """A node reached from two splits passed the first check and made the lock-step depth short: the traversal
    stopped on a split and read a node index as a leaf row (a reviewer's crafted file; a segfault at scale)."""
    #          0  1  2   3  4   5  6  7  8
    two = _raw([0, 0, 0, -1, 0, -1, 0, -1, -1], [4, 3, 6, 0, 6, 1, 8, 2, 3])
    assert two.problem() == "a node with no parent or with two"
    chain_f, chain_r = [], []
    for i in range(60):  # a valid tree 60 levels deep: each split's left child a leaf
        chain_f += [0, -1]
        chain_r += [2 * i + 2, i]
    chain_f.append(-1)
    chain_r.append(60)
    deep = _raw(chain_f, chain_r, leaves=61)
    assert "60 levels deep" in deep.problem()
    ok = _raw([0, -1, -1], [2, 0, 1], leaves=2)
    assert ok.problem() is None and np.allclose(ok.predict_proba(np.zeros((2, 10), np.float32)).sum(1), 1.0)
    skew = Forest(ok.feature, ok.threshold, ok.right, np.full((2, 5), 200, np.uint8), ok.roots, ok.classes, "v2", 10)
    assert skew.problem() == "a leaf whose class probabilities do not sum to 1"


@pytest.mark.parametrize("change", ["bfloat16", "meta"])
def test_odd_tensor_types_and_meta_are_one_line_errors(tmp_path, tiny_weights, sample_features, change):
    table = small_forest(sample_features).to_state()
    if change == "bfloat16":
        table["threshold"] = table["threshold"].to(torch.bfloat16)
    else:
        table["meta"] = [1, 2]
    model, cmap, _ = load_model(tiny_weights)
    bad = tmp_path / "bad.pt"
    save_checkpoint(bad, model, cmap, {}, extra={"forest": table})
    out = tmp_path / "o.laz"
    res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(out), "--weights", str(bad)])
    assert res.exit_code == 2 and "forest is not valid" in res.stderr and not out.exists(), res.output
    assert len(res.stderr.strip().splitlines()) == 1


def test_an_onnx_export_carries_the_forest(tmp_path, tiny_weights, sample_features):
    """The export labels as its checkpoint does: the forest rides in its metadata (arrays as base64 of fixed
    dtypes), so --weights x.onnx is not silently the network alone."""
    pytest.importorskip("onnxruntime")
    model, cmap, _ = load_model(tiny_weights)
    both = tmp_path / "both.pt"
    save_checkpoint(both, model, cmap, {}, extra={"forest": small_forest(sample_features).to_state()})
    onnx_file = tmp_path / "both.onnx"
    res = runner.invoke(app, ["export", "--weights", str(both), "-o", str(onnx_file)])
    assert res.exit_code == 0 and "forest of 6 trees" in res.stderr, res.output
    outs = {}
    for name, weights in (("pt", both), ("onnx", onnx_file)):
        outs[name] = tmp_path / f"{name}.laz"
        res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(outs[name]), "--weights", str(weights),
                                  "--keep-classes", "none", "--report", str(tmp_path / f"{name}.json")])
        assert res.exit_code in (0, 3), res.output
    import json

    assert json.loads((tmp_path / "onnx.json").read_text())["forest"]["trees"] == 6
    assert (classes_of(outs["pt"]) == classes_of(outs["onnx"])).mean() > 0.999


def test_the_provenance_names_the_forests_share(tmp_path, tiny_weights, sample_features):
    """The output file says how it was labelled: the forest's share as run (0 when --forest-weight 0 dropped it),
    nothing for a network-only checkpoint."""
    from fgcloud.io.provenance import find

    model, cmap, _ = load_model(tiny_weights)
    both = tmp_path / "both.pt"
    save_checkpoint(both, model, cmap, {}, extra={"forest": small_forest(sample_features).to_state()})
    seen = {}
    for name, weights, extra in (("net", tiny_weights, []), ("both", both, []), ("w0", both, ["--forest-weight", "0"]),
                                 ("w1", both, ["--forest-weight", "1"])):
        out = tmp_path / f"{name}.laz"
        res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(out), "--weights", str(weights), *extra])
        assert res.exit_code in (0, 3), res.output
        seen[name] = find(laspy.read(out).vlrs).get("forest_weight")
    assert seen == {"net": None, "both": 0.5, "w0": 0.0, "w1": 1.0}


def test_the_gate_weighs_a_tile_by_how_much_the_two_models_agree():
    """The forest keeps its share at 85% agreement or more, labels the tile alone at 65% or less, linear between
    (docs/model-selection.md, "The agreement gate")."""
    from fgcloud.models.forest import gated_weight

    def tile(agree: float, n: int = 1000):
        net = np.zeros((n, 5), np.float32)
        net[:, 0] = 1
        forest = net.copy()
        forest[int(round(agree * n)):] = np.eye(5, dtype=np.float32)[2]
        return net, forest

    for agree, share in ((1.0, 0.5), (0.9, 0.5), (0.85, 0.5), (0.8, 0.625), (0.75, 0.75), (0.7, 0.875), (0.65, 1.0),
                         (0.2, 1.0)):
        assert gated_weight(*tile(agree), 0.5) == pytest.approx(share), agree
    assert gated_weight(*tile(0.75), 0.2) == pytest.approx(0.6)  # from the share asked for, up to 1
    assert gated_weight(np.zeros((0, 5)), np.zeros((0, 5)), 0.5) == 0.5


def test_a_gated_forest_labels_a_tile_the_network_disagrees_on(tmp_path):
    """The shipped network beside a forest fitted on the sample with ground and building swapped: the two disagree on
    most points. With the gate the tile is the forest's (its labels, the report and the provenance say so); without
    it the plain mean, where the network keeps the points it is surer of than the forest."""
    import json

    from fgcloud.io.provenance import find
    from fgcloud.models.pretrained import resolve_weights

    model, cmap, state = load_model(resolve_weights("fgnet-v0-multi"))
    ground = (state.get("inputs") or {}).get("ground") or {}
    x, y = file_features(str(SAMPLE), "ign", cmap, model.cfg, ground)
    g, b = cmap.names.index("ground"), cmap.names.index("building")
    swapped = np.where(y == g, b, np.where(y == b, g, y))
    meta = {k: v for k, v in state.items() if k not in ("format", "model", "config", "class_map", "forest")}
    outs, reports, forests = {}, {}, {}
    for name, gate in (("gate", True), ("plain", False)):
        forests[name] = fit_forest([(x, swapped)], tuple(cmap.names), "v3", points=20_000, params={"n_estimators": 6},
                                   gate=gate)
        weights = tmp_path / f"{name}.pt"
        save_checkpoint(weights, model, cmap, meta, extra={"forest": forests[name].to_state()})
        outs[name] = tmp_path / f"{name}.laz"
        res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(outs[name]), "--weights", str(weights),
                                  "--keep-classes", "none", "--no-split-vegetation", "--report", str(tmp_path / f"{name}.json")])
        assert res.exit_code in (0, 3), res.output
        reports[name] = json.loads((tmp_path / f"{name}.json").read_text())["forest"]
    forest_codes = cmap.to_asprs(forests["gate"].predict_proba(x).argmax(1))
    assert reports["gate"]["gate"] and reports["gate"]["tiles_raised"] == reports["gate"]["tiles"] >= 1
    assert reports["gate"]["mean_weight"] == 1.0 and reports["plain"]["gate"] is False
    assert (classes_of(outs["gate"]) == forest_codes).mean() > 0.99
    assert (classes_of(outs["plain"]) == forest_codes).mean() < 0.95  # the mean keeps the network's where it is surer
    assert find(laspy.read(outs["gate"]).vlrs).get("forest_gate") is True
    assert "forest_gate" not in find(laspy.read(outs["plain"]).vlrs)


def test_a_forest_saved_without_a_gate_has_none(tiny_weights, sample_features):
    """The shipped default's forest (session 15) has no gate: the gate passed the LOCO rule but lost up to 0.39
    mIoU in the robustness matrix (docs/model-selection.md); a gate that is not true or false is refused."""
    from fgcloud.models.pretrained import resolve_weights

    shipped = resolve_weights(None)
    assert forest_of(read_checkpoint(shipped), shipped).gate is False
    table = small_forest(sample_features).to_state()
    del table["gate"]  # a forest saved before the gate (session 15)
    assert Forest.from_state(table).gate is False
    table["gate"] = np.bool_(True)  # numpy's bool is a yes or no too
    assert Forest.from_state(table).gate is True
    table["gate"] = "yes"
    with pytest.raises(InputError, match="gate is of type str"):
        Forest.from_state(table)


def test_channel_dropout_makes_single_return_and_intensity_free_points():
    """Point by point, at the asked rates: return ratio 1 and number of returns 1/5 together, intensity 0; nothing
    else changes."""
    from fgcloud.training.forest import drop_feature_channels

    rng = np.random.default_rng(0)
    x = rng.uniform(0.3, 0.9, (20_000, 10)).astype(np.float32)
    before = x.copy()
    out = drop_feature_channels(x, {"single_return": 0.2, "intensity_drop": 0.1}, np.random.default_rng(1))
    single = (out[:, 1] == 1.0) & (out[:, 2] == np.float32(0.2))
    assert abs(single.mean() - 0.2) < 0.01 and ((out[:, 1] == 1.0) == single).all()
    assert abs((out[:, 0] == 0).mean() - 0.1) < 0.01
    assert np.array_equal(out[:, 3:], x[:, 3:]) and np.array_equal(out[~single, 1:3], x[~single, 1:3])
    assert np.array_equal(x, before)  # a copy: the caller's features are left alone
    with pytest.raises(Exception, match="only single_return and intensity_drop"):
        drop_feature_channels(x, {"decimate": 0.5}, rng)


def test_a_forest_fitted_with_channel_dropout_copes_with_a_sensor_without_returns_or_intensity():
    """Fitted on one IGN tile, scored on another made single-return and without intensity (what the robustness
    matrix does to a file): the forest fitted without dropout loses 0.03 of its accuracy, the one fitted with the
    network's dropout (0.2 single return, 0.1 no intensity) under a third of that."""
    from fgcloud.models.pretrained import resolve_weights
    from tests.conftest import shared

    folder = "als/ign/tiles_770500_6277500/"
    train, test = shared(folder + "test_data_77050_627755_LA93_IGN69.laz"), shared(folder + "test_data_77060_627755_LA93_IGN69.laz")
    model, cmap, state = load_model(resolve_weights("fgnet-v0-multi"))
    ground = (state.get("inputs") or {}).get("ground") or {}
    fit = [file_features(str(train), "ign", cmap, model.cfg, ground)]
    x, y = file_features(str(test), "ign", cmap, model.cfg, ground)
    plain = fit_forest(fit, tuple(cmap.names), "v3", points=30_000, params={"n_estimators": 8})
    robust = fit_forest(fit, tuple(cmap.names), "v3", points=30_000, params={"n_estimators": 8},
                        channel_dropout={"single_return": 0.2, "intensity_drop": 0.1})
    assert robust.meta["channel_dropout"] == {"single_return": 0.2, "intensity_drop": 0.1}
    bare = x.copy()
    bare[:, 0], bare[:, 1], bare[:, 2] = 0.0, 1.0, 0.2  # what prepare gives such a sensor's points
    ok = y >= 0

    def right(forest, features):
        return float((forest.predict_proba(features).argmax(1) == y)[ok].mean())

    plain_loss, robust_loss = right(plain, x) - right(plain, bare), right(robust, x) - right(robust, bare)
    assert plain_loss > 0.02 and robust_loss < plain_loss / 3, (plain_loss, robust_loss)


def test_the_first_trees_are_the_forest_fitted_with_that_many(sample_features):
    """scikit-learn grows tree i from the i-th draw of the forest's seed: the first 3 trees of a 6-tree forest give,
    on real features, exactly the probabilities of the 3-tree forest (E32's premise)."""
    from sklearn.ensemble import RandomForestClassifier

    x, y = sample_features
    ok = y >= 0
    names = tuple(DEFAULT_CLASS_MAP.names)
    six = from_sklearn(RandomForestClassifier(n_estimators=6, max_depth=12, random_state=0).fit(x[ok][::4], y[ok][::4]),
                       names, "v2")
    three = from_sklearn(RandomForestClassifier(n_estimators=3, max_depth=12, random_state=0).fit(x[ok][::4], y[ok][::4]),
                         names, "v2")
    cut = six.first_trees(3)
    assert cut.problem() is None and cut.n_trees == 3 and cut.meta["trees_kept"] == 3
    assert np.array_equal(cut.predict_proba(x), three.predict_proba(x))
    assert not np.array_equal(six.predict_proba(x), three.predict_proba(x))
    with pytest.raises(ValueError):
        six.first_trees(7)
    # a checked forest may number its leaf rows in any order (a file's, not scikit-learn's): the kept ones are
    # renumbered, not cut at a count (which read past the leaf table: a reviewer finding)
    from dataclasses import replace

    order = np.arange(len(six.leaf_value))[::-1]
    leaf = six.feature < 0
    right = six.right.copy()
    right[leaf] = len(order) - 1 - right[leaf]
    shuffled = replace(six, right=right, leaf_value=six.leaf_value[order])
    assert shuffled.problem() is None and np.array_equal(shuffled.predict_proba(x), six.predict_proba(x))
    assert np.array_equal(shuffled.first_trees(3).predict_proba(x), three.predict_proba(x))
    cut = replace(six, meta={"params": {"n_estimators": 6, "max_depth": 12}}).first_trees(2)
    assert cut.meta == {"params": {"n_estimators": 2, "max_depth": 12}, "trees_kept": 2}  # what it now equals


def test_the_gate_report_is_off_where_the_gate_cannot_weigh(sample_features):
    """A gate at a share of 0 or 1 weighs nothing (as _blend): the report says off, not on with no tiles (reviewer)."""
    from dataclasses import replace

    from fgcloud.inference.predict import Predictor

    forest = small_forest(sample_features, gate=True)
    for weight, on in ((0.0, False), (1.0, False), (0.5, True)):
        pred = Predictor(None, DEFAULT_CLASS_MAP, forest=replace(forest, weight=weight))
        pred.gate_weights.append((10, max(weight, 0.5)))
        assert pred.gate_report()["gate"] is on, weight


@pytest.mark.parametrize("key", ["network_without", "forest_without"])
@pytest.mark.parametrize("value", ["intensity", ["returns"], [1], {"intensity": 1}])
def test_network_without_takes_only_a_list_of_known_channels(tiny_weights, sample_features, key, value):
    table = small_forest(sample_features).to_state()
    table[key] = value
    with pytest.raises(InputError, match=key):
        Forest.from_state(table)


def test_network_without_intensity_hides_it_from_the_network_only(tiny_weights, sample_features):
    """``Forest.network_without``: the network reads the tile as a sensor without intensity would give it, the
    forest reads the intensity (docs/model-selection.md, "The network without intensity")."""
    import dataclasses

    from fgcloud.inference.predict import Predictor, predict_tiles
    from fgcloud.io import open_cloud
    from fgcloud.tiling.tiled import TiledCloud
    from fgcloud.workdir import WorkFolder

    model, cmap, state = load_model(tiny_weights)
    plain = small_forest(sample_features)
    blind = dataclasses.replace(plain, network_without=("intensity",))
    assert Forest.from_state(blind.to_state()).network_without == ("intensity",)
    assert "network_without" not in plain.to_state()  # forests saved before it read as before

    def run(forest, zero_intensity=False):
        out = {}
        with WorkFolder() as work, TiledCloud.build([open_cloud(str(SAMPLE))], work, tile_points=500_000) as tiled:
            pred = Predictor(model, cmap, "cpu", ground={}, forest=forest)
            pred.attach(tiled)
            original = pred.prepare_tile
            if zero_intensity:  # the reference: the whole tile's intensity 0 for both
                def prepare_tile(core, halo):
                    core, halo = core.copy(), halo.copy()
                    core["intensity"], halo["intensity"] = 0, 0
                    return original(core, halo)
                pred.prepare_tile = prepare_tile
            for index, probs in predict_tiles(pred, tiled.tiles):
                out.update(zip(index.tolist(), probs, strict=True))
        return np.array([out[i] for i in sorted(out)])

    net_alone = dataclasses.replace(plain, weight=0.0)
    forest_alone = dataclasses.replace(plain, weight=1.0)
    # the network's share: that of a tile without intensity; the forest's: that of the tile as it is
    np.testing.assert_allclose(run(dataclasses.replace(blind, weight=0.0)), run(net_alone, zero_intensity=True),
                               atol=1e-6)
    np.testing.assert_allclose(run(dataclasses.replace(blind, weight=1.0)), run(forest_alone), atol=1e-6)
    assert not np.allclose(run(net_alone), run(net_alone, zero_intensity=True), atol=1e-3)  # intensity matters
    # ``Forest.forest_without`` (the ladder's last rung): the forest reads the tile without intensity, the network
    # as it is
    deaf = dataclasses.replace(plain, forest_without=("intensity",))
    assert Forest.from_state(deaf.to_state()).forest_without == ("intensity",)
    assert "forest_without" not in plain.to_state()
    np.testing.assert_allclose(run(dataclasses.replace(deaf, weight=1.0)), run(forest_alone, zero_intensity=True),
                               atol=1e-6)
    np.testing.assert_allclose(run(dataclasses.replace(deaf, weight=0.0)), run(net_alone), atol=1e-6)
    assert not np.allclose(run(forest_alone), run(forest_alone, zero_intensity=True), atol=1e-3)


def test_the_even_draw_is_the_shipped_forests_draw(sample_features):
    """``even_draw`` is the draw the shipped forest was fitted with: the same points, in the same order, from the
    same seed (so E32 is unchanged by the class draw's arrival)."""
    from fgcloud.training.forest import even_draw

    x, y = sample_features
    halves = [(x[: len(x) // 2], y[: len(y) // 2]), (x[len(x) // 2:], y[len(y) // 2:])]
    rng, old = np.random.default_rng(0), []
    for _, lab in halves:  # the loop fit_forest ran before session 21
        ok = np.flatnonzero(lab >= 0)
        old.append(rng.choice(ok, min(len(ok), 6_000 // 2), replace=False))
    new = even_draw([lab for _, lab in halves], 6_000, np.random.default_rng(0))
    assert all(np.array_equal(a, b) for a, b in zip(old, new, strict=True))


def test_the_class_draw_gives_rare_classes_their_share_and_follows_the_file_weights():
    """Class k gets round(P n_k^p / sum n^p) points, all of them when it has fewer; within a class a file's share
    follows its weight; no point twice, no unlabelled point."""
    from fgcloud.training.forest import class_draw

    rng = np.random.default_rng(3)
    la = rng.permutation(np.concatenate([np.zeros(90_000, np.int64), np.full(9_000, 1), np.full(100, 2),
                                         np.full(500, -1)]))
    lb = rng.permutation(np.concatenate([np.zeros(90_000, np.int64), np.full(1_000, 1)]))
    takes = class_draw([la, lb], 20_000, np.random.default_rng(0), 0.5, [3.0, 1.0])
    got = np.concatenate([la[takes[0]], lb[takes[1]]])
    n = np.array([180_000, 10_000, 100], np.float64)
    quota = np.round(20_000 * n ** 0.5 / (n ** 0.5).sum())
    assert np.bincount(got, minlength=3).tolist() == [quota[0], quota[1], 100]  # class 2: all it has
    assert (got >= 0).all() and all(len(np.unique(t)) == len(t) for t in takes)
    zeros_a, zeros_b = (la[takes[0]] == 0).sum(), (lb[takes[1]] == 0).sum()
    assert abs(zeros_a / (zeros_a + zeros_b) - 0.75) < 0.02  # same counts, weights 3:1
    ones_a, ones_b = (la[takes[0]] == 1).sum(), (lb[takes[1]] == 1).sum()
    assert abs(ones_a / (ones_a + ones_b) - 27 / 28) < 0.02  # 9,000 x 3 against 1,000 x 1


def test_a_class_drawn_forest_says_so_and_refuses_a_wrong_weight_list(sample_features):
    x, y = sample_features
    f = fit_forest([(x, y)], tuple(DEFAULT_CLASS_MAP.names), "v2", points=5_000, params={"n_estimators": 2},
                   draw={"power": 0.3, "weights": [1.0]})
    assert f.meta["draw"] == {"centres": "class", "power": 0.3}
    with pytest.raises(Exception, match="2 file weights for 1 files"):
        fit_forest([(x, y)], tuple(DEFAULT_CLASS_MAP.names), "v2", points=5_000, params={"n_estimators": 2},
                   draw={"power": 0.3, "weights": [1.0, 2.0]})
