"""The exported graph (``models.export.TileNetwork``) against the eager forward, and the ONNX and
TorchScript files run in fresh processes without fgcloud (onnxruntime alone, torch.jit.load alone)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import laspy
import numpy as np
import pytest
import torch

from fgcloud.models.export import TileNetwork, example_inputs, flat_inputs, input_names, metadata
from fgcloud.models.fgnet import FGNet, FGNetConfig
from fgcloud.models.inputs import prepare, to_tensors
from fgcloud.models.pretrained import resolve_weights
from fgcloud.models.weights import load_model
from fgcloud.tiling.tiled import BLOCK_DTYPE
from tests.conftest import SAMPLE, shared

pytest.importorskip("onnxruntime", reason="onnxruntime is the [onnx] extra")


def real_block(path: Path, n: int | None = None) -> np.ndarray:
    """The first ``n`` points of a real file as a tile block (what the tiler hands ``prepare``)."""
    las = laspy.read(path)
    n = len(las.x) if n is None else min(n, len(las.x))
    block = np.zeros(n, dtype=BLOCK_DTYPE)
    for name in ("x", "y", "z", "intensity", "return_number", "number_of_returns"):
        block[name] = np.asarray(getattr(las, name))[:n]
    block["index"] = np.arange(n)
    return block


def prepared_tile(model: FGNet, block: np.ndarray):
    cfg = model.cfg
    hag = block["z"] - block["z"].min() if cfg.feature_set == "v3" else None
    return prepare(block, cfg.stages, cfg.k, cfg.ratio, feature_set=cfg.feature_set, scale=300.0, hag=hag)


def eager_logits(model: FGNet, prepared) -> np.ndarray:
    with torch.inference_mode():
        return model(to_tensors(prepared))["logits"].numpy()


@pytest.fixture(scope="module")
def shipped():
    model, _, state = load_model(resolve_weights(None))
    return model, state


@pytest.fixture(scope="module")
def tiles(shipped):
    """Two real tiles of different sizes: the sample's first 10^4 points, and all 60,653."""
    model, _ = shipped
    block = real_block(SAMPLE)
    return [prepared_tile(model, block[:10_000]), prepared_tile(model, block)]


@pytest.fixture(scope="module")
def exported(shipped_exports):
    return shipped_exports


@pytest.mark.parametrize("row_blocks", [False, True])
def test_tile_network_equals_eager_forward_on_a_real_tile(shipped, tiles, row_blocks, monkeypatch):
    """All rows at once (TorchScript) and row blocks in a scan (ONNX), with blocks small enough that the
    60,653-point tile spans several and ends in a padded one."""
    import fgcloud.nn.layers

    monkeypatch.setattr(fgcloud.nn.layers, "INFERENCE_ROWS", 4096)
    model, _ = shipped
    net = TileNetwork(model, row_blocks=row_blocks)
    for prepared in tiles:
        want = eager_logits(model, prepared)
        with torch.inference_mode():
            got = net(*[torch.as_tensor(v) for v in flat_inputs(prepared, model.cfg.stages).values()]).numpy()
        assert got.shape == want.shape == (prepared.n_points, model.cfg.num_classes)
        assert np.abs(got - want).max() < 1e-4
        assert (got.argmax(1) == want.argmax(1)).all()


@pytest.mark.parametrize("change", [dict(use_gss=False), dict(use_global=False), dict(attention_norm="global"),
                                    dict(use_pfm=False), dict(gcm_mode="full", deform=False), dict(feature_set="v3"),
                                    dict(stages=4)])
def test_tile_network_equals_eager_forward_for_every_variant(change):
    """Each switch that changes the graph: random weights, BatchNorm statistics set away from 0/1."""
    torch.manual_seed(1)
    cfg = replace(FGNetConfig(dims=(8, 16, 16, 32, 32), stem=8, k=8, kernel_points=5), **change)
    model = FGNet(cfg)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    model.eval()
    prepared = prepared_tile(model, real_block(SAMPLE, 20_000))
    want = eager_logits(model, prepared)
    with torch.inference_mode():
        got = TileNetwork(model)(*[torch.as_tensor(v) for v in flat_inputs(prepared, cfg.stages).values()]).numpy()
    assert np.abs(got - want).max() < 1e-4 * max(1.0, np.abs(want).max())
    assert (got.argmax(1) == want.argmax(1)).mean() > 0.999


def test_metadata_holds_what_a_runtime_needs(shipped, exported):
    import onnx

    from fgcloud import __version__

    model, state = shipped
    proto = onnx.load(str(exported["onnx"]))
    meta = json.loads({p.key: p.value for p in proto.metadata_props}["fgcloud"])
    from fgcloud.inference.backends import sha256

    assert meta == json.loads(json.dumps(metadata(model, state, Path(resolve_weights(None)).name, sha256(resolve_weights(None)))))
    assert meta["fgcloud_version"] == __version__
    assert meta["class_map"]["names"] == ["ground", "vegetation", "building", "water", "bridge"]
    assert meta["feature_set"] == model.cfg.feature_set and meta["config"]["stages"] == model.cfg.stages
    assert [i.name for i in proto.graph.input] == input_names(model.cfg.stages)
    assert [o.name for o in proto.graph.output] == ["logits"]
    files = {"fgcloud.json": ""}
    torch.jit.load(str(exported["torchscript"]), _extra_files=files)
    assert json.loads(files["fgcloud.json"]) == meta


RUNNER = r"""
import json, sys
import numpy as np
fmt, model, tiles, out = sys.argv[1:]
if fmt == "onnx":
    import onnxruntime as ort
    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    meta = json.loads(session.get_modelmeta().custom_metadata_map["fgcloud"])
    run = lambda inputs: session.run(["logits"], inputs)[0]
else:
    import torch
    files = {"fgcloud.json": ""}
    net = torch.jit.load(model, _extra_files=files)
    meta = json.loads(files["fgcloud.json"])
    run = lambda inputs: net(*[torch.as_tensor(inputs[k]) for k in meta["input_names"]]).detach().numpy()
data = np.load(tiles)
count = int(data["count"])
results = {f"logits_{i}": run({k: data[f"{i}/{k}"] for k in meta["input_names"]}) for i in range(count)}
assert not any(m == "fgcloud" or m.startswith("fgcloud.") for m in sys.modules), "fgcloud was imported"
np.savez(out, classes=np.array(meta["class_map"]["names"]), **results)
"""


def run_alone(fmt: str, model: Path, prepared: list, stages: int, tmp_path: Path) -> dict:
    """Run an export in a fresh interpreter that never imports fgcloud (-I: no cwd or user site on sys.path)."""
    arrays = {"count": np.array(len(prepared))}
    for i, p in enumerate(prepared):
        arrays.update({f"{i}/{k}": v for k, v in flat_inputs(p, stages).items()})
    np.savez(tmp_path / "tiles.npz", **arrays)
    script = tmp_path / "runner.py"
    script.write_text(RUNNER)
    subprocess.run([sys.executable, "-I", str(script), fmt, str(model), str(tmp_path / "tiles.npz"),
                    str(tmp_path / "out.npz")], check=True, cwd=tmp_path, timeout=600)
    return dict(np.load(tmp_path / "out.npz"))


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_export_runs_in_a_fresh_process_without_fgcloud_on_two_tile_sizes(fmt, shipped, tiles, exported, tmp_path):
    """One export, tiles of 10^4 and 60,653 real points: the graph has no point count baked in."""
    model, _ = shipped
    out = run_alone(fmt, exported[fmt], tiles, model.cfg.stages, tmp_path)
    assert list(out["classes"]) == ["ground", "vegetation", "building", "water", "bridge"]
    for i, prepared in enumerate(tiles):
        want = eager_logits(model, prepared)
        got = out[f"logits_{i}"]
        assert got.shape == want.shape
        assert np.abs(got - want).max() < 1e-3
        assert (got.argmax(1) == want.argmax(1)).mean() >= 0.999


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_export_runs_a_default_size_tile(fmt, shipped, exported, tmp_path):
    """5x10^5 real points (BCTS), the default tile size, through the same export (traced on 4,096 points)."""
    model, _ = shipped
    prepared = prepared_tile(model, real_block(shared("bench/bcts/bcts_3.laz"), 500_000))
    assert prepared.n_points == 500_000
    out = run_alone(fmt, exported[fmt], [prepared], model.cfg.stages, tmp_path)
    want = eager_logits(model, prepared)
    # float32 rounding grows with the logits' size: the shipped model's reach 2.5e3 on this tile (max difference
    # 0.06 there, 2.4e-5 of it); a wrong operator differs by the logits' own size and flips the argmax
    assert np.abs(out["logits_0"] - want).max() < 1e-3 + 1e-4 * np.abs(want).max()
    assert (out["logits_0"].argmax(1) == want.argmax(1)).mean() >= 0.999


def test_example_inputs_match_the_input_names(shipped):
    model, _ = shipped
    args = example_inputs(model, points=2048)
    names = input_names(model.cfg.stages)
    assert len(args) == len(names)
    assert args[0].shape == (2048, model.cfg.in_features) and args[1].shape == (model.cfg.stages,)
