"""``nn.fused``: the compiled FG-Conv gives the torch layer's numbers, and is used only where it may be."""

from __future__ import annotations

import laspy
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.inference.predict import compile_first_levels
from fgcloud.models.fgnet import create_model
from fgcloud.models.inputs import prepare, to_tensors
from fgcloud.models.pretrained import resolve_weights
from fgcloud.models.weights import load_model
from fgcloud.nn import fused
from fgcloud.nn.layers import ConvSpec, FGConv
from fgcloud.tiling.tiled import BLOCK_DTYPE
from tests.conftest import SAMPLE, shared

runner = CliRunner()


def sample_block(n: int | None = None) -> np.ndarray:
    las = laspy.read(SAMPLE)
    n = len(las.x) if n is None else n
    block = np.zeros(n, dtype=BLOCK_DTYPE)
    for name in ("x", "y", "z", "intensity", "return_number", "number_of_returns"):
        block[name] = np.asarray(getattr(las, name))[:n]
    block["index"] = np.arange(n)
    return block


def sample_hag(block: np.ndarray) -> np.ndarray:
    """The points' height above the sample's SMRF DTM (what the DTM feature sets read), in metres."""
    from fgcloud.ground.dtm import GroundConfig, dtm_of_points

    x, y, z = (np.asarray(block[c], np.float64) for c in ("x", "y", "z"))
    return z - dtm_of_points(x, y, z, GroundConfig()).at(x, y)[0]


def torch_layer(conv: FGConv, *args):
    conv.fused = False
    try:
        return conv(*args)
    finally:
        del conv.fused  # back to the class default


@pytest.fixture(scope="module")
def shipped_levels():
    """The shipped model's FG-Conv inputs at every level of the real sample (60,653 points)."""
    model, _, _ = load_model(resolve_weights(None))
    model.eval()
    cfg = model.cfg
    block = sample_block()
    batch = to_tensors(prepare(block, cfg.stages, cfg.k, cfg.ratio, feature_set=cfg.feature_set, scale=300.0,
                               hag=sample_hag(block)))
    levels = []
    with torch.inference_mode():
        feat = model.stem(batch["features"])
        for s, block in enumerate(model.encoder):
            args = (batch["xyz"][s], block.down(feat), batch["neighbors"][s], float(batch["radius"][s]))
            levels.append((block.conv, args))
            feat = block(*args[:1], feat, *args[2:])[0]
            if s < cfg.stages - 1:
                feat = feat[batch["pool"][s]].max(dim=1).values
    return model, batch, levels


def test_every_level_of_the_shipped_model_matches_the_torch_layer(shipped_levels):
    _, _, levels = shipped_levels
    assert [len(a[2]) for _, a in levels][0] == 60_653
    for s, (conv, args) in enumerate(levels):
        assert fused.supported(conv)
        with torch.inference_mode():
            want, kernel, rel = torch_layer(conv, *args)
            got, no_kernel, no_rel = conv(*args)
        assert kernel is not None and no_kernel is None and no_rel is None  # the fused path ran
        scale = float(want.abs().max())
        assert scale > 1.0
        assert float((got - want).abs().max()) <= 1e-5 * scale, f"level {s}"


def test_other_sizes_and_trained_offsets_match_too():
    """Not the shipped shapes: 8 neighbours, 12 channels in, 5 kernel points, random (non-zero) deformations."""
    torch.manual_seed(0)
    conv = FGConv(12, 24, ConvSpec(k=8, kernel_points=5)).eval()
    with torch.no_grad():
        for param in conv.parameters():
            param.normal_(0, 0.3)
    n = 3000
    xyz = torch.rand(n, 3) * 10
    feat = torch.randn(n, 12)
    nbr = torch.cdist(xyz, xyz).topk(8, largest=False).indices
    with torch.inference_mode():
        want = torch_layer(conv, xyz, feat, nbr, 0.7)[0]
        got = conv(xyz, feat, nbr, 0.7)[0]
    assert float((got - want).abs().max()) <= 1e-5 * float(want.abs().max())


def test_a_wrong_formula_is_caught(shipped_levels, monkeypatch):
    """The comparison above can fail: one channel of f^b one per cent off is caught."""
    _, _, levels = shipped_levels
    conv, args = levels[0]
    with torch.inference_mode():
        want = torch_layer(conv, *args)[0]
        real_pre = fused.fgconv_pre_mlp

        def off(conv, xyz, feat, nbr, radius):
            out = real_pre(conv, xyz, feat, nbr, radius)
            out[:, 0] *= 1.01
            return out

        monkeypatch.setattr(fused, "fgconv_pre_mlp", off)
        got = conv(*args)[0]
    assert float((got - want).abs().max()) > 1e-5 * float(want.abs().max())


def test_the_torch_layer_runs_where_the_kernel_may_not(shipped_levels):
    _, _, levels = shipped_levels
    conv, args = levels[1]
    xyz, feat, nbr, radius = (a.clone() if isinstance(a, torch.Tensor) else a for a in args)  # not inference tensors
    with torch.inference_mode():
        assert conv(xyz, feat, nbr, radius)[1] is None
        assert conv(xyz, feat, nbr, torch.full((len(nbr),), radius))[1] is not None  # one radius per point
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert conv(xyz, feat, nbr, radius)[1] is not None
    with torch.no_grad():  # no gradient either: the fused kernel
        assert conv(xyz, feat, nbr, radius)[1] is None
    assert conv(xyz, feat, nbr, radius)[1] is not None  # gradients wanted
    conv.train()
    try:
        with torch.no_grad():
            assert conv(xyz, feat, nbr, radius)[1] is not None
    finally:
        conv.eval()
    gcm_full = FGConv(4, 16, ConvSpec(k=16, gcm_mode="full")).eval()
    assert not fused.supported(gcm_full)
    model = create_model("fgnet-v0-small").eval()
    compile_first_levels(model, levels=1)
    assert model.encoder[0].conv.fused is False and model.encoder[1].conv.fused is True


def test_whole_network_labels_agree(shipped_levels):
    model, batch, _ = shipped_levels
    with torch.inference_mode():
        got = model(batch)["logits"]
        FGConv.fused = False
        try:
            want = model(batch)["logits"]
        finally:
            FGConv.fused = True
    agree = float((got.argmax(1) == want.argmax(1)).float().mean())
    assert agree >= 0.9999, agree
    assert float((got - want).abs().max()) < 1e-3


@pytest.mark.parametrize("rel", ("als/ign/Semis_2022_0906_6665_LA93_IGN69_ok.laz", "als/nl/ahn_2386_9702.laz",
                                 "als/dk/1km_6076_548.laz"))
def test_segment_labels_agree_with_the_torch_layer_on_real_files(rel, tmp_path, monkeypatch):
    src = shared(rel)
    outs = {}
    for name, on in (("fused", True), ("layer", False)):
        monkeypatch.setattr(FGConv, "fused", on)
        out = tmp_path / f"{name}.laz"
        result = runner.invoke(app, ["segment", str(src), "-o", str(out), "--write", "extra-dim", "--probabilities",
                                     "--compile", "off", "-q"])
        assert result.exit_code == 0, result.output
        outs[name] = laspy.read(out)
    a, b = outs["fused"], outs["layer"]
    assert len(a.points) == len(b.points) > 10_000
    agree = (np.asarray(a["pred_class"]) == np.asarray(b["pred_class"])).mean()
    assert agree >= 0.999, f"{rel}: {agree:.5f} of points agree"
    assert np.abs(np.asarray(a["confidence"]) - np.asarray(b["confidence"])).max() < 1e-3


def test_pooling_is_the_torch_gather_max(shipped_levels):
    _, batch, levels = shipped_levels
    feat = levels[1][1][1]  # the level-1 features a block gets
    pool = batch["pool"][1]
    with torch.inference_mode():
        want = feat[pool].max(dim=1).values
        got = fused.pool_max(feat, pool)
        assert torch.equal(got, want)
        nan = feat.clone()
        nan[pool[3, 5], 2] = float("nan")
        assert torch.isnan(fused.pool_max(nan, pool)[3, 2]) and torch.isnan(nan[pool].max(dim=1).values[3, 2])


def test_compile_auto_is_off_where_the_kernel_runs():
    from fgcloud.inference.segment import SegmentRun, wants_compile

    auto = SegmentRun(compile="auto")
    shipped = load_model(resolve_weights(None))[0]
    assert not wants_compile(auto, "cpu", 10**8, "torch", shipped)
    assert wants_compile(SegmentRun(compile="on"), "cpu", 10, "torch", shipped)
    full = create_model("fgnet-v0-small", gcm_mode="full")  # an ablation the kernel does not compute
    assert wants_compile(auto, "cpu", 10**8, "torch", full)
    assert not wants_compile(auto, "cpu", 10**5, "torch", full)


def test_folded_batchnorm_is_the_same_affine_map():
    from fgcloud.nn.layers import Mlp

    torch.manual_seed(1)
    mlp = Mlp(12, 20)
    mlp.train()
    for _ in range(5):  # running statistics that are not the initial ones
        mlp(torch.randn(256, 12) * 3 + 1)
    mlp.eval()
    x = torch.randn(1000, 12)
    with torch.inference_mode():
        assert mlp.folded(x) is not None
        got = mlp(x)
        FGConv.fused = False
        try:
            assert mlp.folded(x) is None
            want = mlp(x)
        finally:
            FGConv.fused = True
    assert float((got - want).abs().max()) <= 1e-5 * float(want.abs().max())
    assert mlp.folded(x) is None  # gradients wanted
    mlp.train()
    with torch.no_grad():
        assert mlp.folded(x) is None  # training: batch statistics


def test_overflowing_activations_are_an_error_not_labels(tmp_path, monkeypatch):
    """A dense 15 m roof (~670 pt/m2) in 2 km of sparse ground: the tile's median radius is centimetres and the
    ground points' neighbours are ~100 m away. Until session 12 the activations overflowed float32 on it (the
    sparse ground points made the coarse levels); the fused kernel must not crash on it (it raised
    ZeroDivisionError). The sampling chain now keeps those isolated points out of the coarse levels, and the file
    segments. Whatever makes the output overflow, no label may come from NaN: a non-finite network output is a
    one-line error with nothing written (forced here, since no shipped model overflows on this file any more)."""
    from fgcloud.inference.predict import Predictor

    rng = np.random.default_rng(2)
    n = 150_000
    roof = np.c_[600000 + rng.random((n, 2)) * 15, np.full(n, 112.0)]
    roof[:, 1] += 6000000 - 600000 + 500
    ground = np.c_[600000 + rng.random(3000) * 2000, 6000000 + rng.random(3000) * 2000, 100 + rng.random(3000)]
    xyz = np.r_[roof, ground]
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales, header.offsets = np.full(3, 0.001), xyz.min(axis=0)
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.intensity = rng.integers(0, 1000, len(xyz))
    src, out = tmp_path / "roof.las", tmp_path / "out.las"
    las.write(src)
    result = runner.invoke(app, ["segment", str(src), "-o", str(out), "-q"])
    assert result.exit_code == 0 and out.exists(), result.output
    assert "not finite" not in result.output
    out.unlink()
    real = Predictor._logits

    def overflowing(self, batch):
        logits = real(self, batch)
        logits[::7] = float("nan")
        return logits

    monkeypatch.setattr(Predictor, "_logits", overflowing)
    result = runner.invoke(app, ["segment", str(src), "-o", str(out), "-q"])
    assert result.exit_code == 2, result.output
    assert "network's output is not finite" in result.output and str(src) in result.output
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["roof.las"]


def test_the_kernel_gives_non_finite_rows_instead_of_raising():
    conv = FGConv(4, 16, ConvSpec(k=16)).eval()
    xyz = torch.rand(3000, 3)
    feat = torch.randn(3000, 4)
    feat[5] = 3e38  # squares overflow to inf
    nbr = torch.cdist(xyz, xyz).topk(16, largest=False).indices
    with torch.inference_mode():
        out = fused.fgconv_pre_mlp(conv, xyz, feat, nbr, 0.1)
    assert not bool(torch.isfinite(out).all()) and bool(torch.isfinite(out[nbr[:, 0] != 5]).any())
