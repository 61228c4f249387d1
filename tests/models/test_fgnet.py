"""FG-Net: shapes, gradients to every parameter, equivariance/invariance, determinism, ablations,
and a tiny overfit on real IGN points."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from fgcloud.errors import RegistryError
from fgcloud.models.fgnet import FGNet, FGNetConfig, create_model
from fgcloud.models.inputs import FEATURE_SETS, prepare, to_tensors
from fgcloud.models.losses import fgnet_loss
from fgcloud.nn.layers import ConvSpec, FGConv, GlobalAttention, GumbelSampler, ResidualBlock
from tests.conftest import FIXTURES, shared

TINY = FGNetConfig(dims=(8, 16, 16, 32, 32), stem=8, k=8, kernel_points=5, num_classes=3)


def block_from(path, n=None):
    from fgcloud.io import open_cloud
    from fgcloud.tiling.tiled import to_block

    cloud = open_cloud(path)
    rec = next(cloud.chunks(10**7))
    if n is not None:
        rec = rec[:n]
    return to_block(rec, (1.0, 1.0), np.floor(np.asarray(cloud.header.mins)), 0), np.asarray(rec.classification)


@pytest.fixture(scope="module")
def tile():
    block, cls = block_from(FIXTURES / "test_noepsg_043500_629205_IGN69.laz", 3000)
    labels = (np.arange(len(block)) % 3).astype(np.int64)
    return block, labels


def test_layer_shapes():
    torch.manual_seed(0)
    n, k, c = 50, 8, 6
    xyz = torch.rand(n, 3)
    feat = torch.rand(n, c)
    nbr = torch.randint(0, n, (n, k))
    conv = FGConv(c, 12, ConvSpec(k=k, kernel_points=5))
    out, kernel, rel = conv(xyz, feat, nbr, 0.3)
    assert out.shape == (n, 12) and kernel.shape == (n, 5, 3) and rel.shape == (n, k, 3)
    rlb = ResidualBlock(c, 32, ConvSpec(k=k), m=8)
    assert rlb(xyz, feat, nbr, 0.3)[0].shape == (n, 32)
    gss = GumbelSampler(c).eval()
    sx, sf, idx = gss(xyz, feat, 20, 0.05)
    assert sx.shape == (20, 3) and sf.shape == (20, c) and torch.all(idx[1:] > idx[:-1])
    assert GlobalAttention(c)(feat).shape == (n, c)


@pytest.mark.parametrize("use_pfm", [True, False])
def test_closed_form_gcm_equals_the_literal_computation(use_pfm):
    """The factorised GCM's reductions in closed form give the numbers of materialising F2, with and
    without the PFM branch (without it, the closed form once added a raw-neighbour block as well: a crash)."""
    torch.manual_seed(0)
    n, k, c = 400, 8, 6
    xyz, feat = torch.rand(n, 3), torch.randn(n, c)
    nbr = torch.randint(0, n, (n, k))
    conv = FGConv(c, 12, ConvSpec(k=k, kernel_points=5, use_pfm=use_pfm)).eval()
    with torch.no_grad():  # non-trivial deformations and biases
        for prm in conv.parameters():
            prm.add_(0.3 * torch.randn_like(prm))
    fast = conv(xyz, feat, nbr, 0.3)[0]
    conv.closed_form = False
    slow = conv(xyz, feat, nbr, 0.3)[0]
    torch.testing.assert_close(fast, slow, rtol=1e-4, atol=1e-5)


def test_forward_shapes(tile):
    block, labels = tile
    p = prepare(block, TINY.stages, TINY.k, TINY.ratio, labels)
    model = FGNet(TINY).eval()
    with torch.inference_mode():
        out = model(to_tensors(p))
    assert out["logits"].shape == (len(block), 3)
    assert [s.shape[0] for s in out["stage_logits"]] == [len(x) for x in p.xyz]
    assert out["scene_logits"].shape == (3,)
    assert p.features.shape == (len(block), len(FEATURE_SETS[TINY.feature_set]))


def test_gradients_reach_every_parameter(tile):
    block, labels = tile
    torch.manual_seed(0)
    model = FGNet(TINY).train()
    batch = to_tensors(prepare(block, TINY.stages, TINY.k, TINY.ratio, labels))
    out = model(batch, tau=1.0, generator=torch.Generator().manual_seed(0))
    loss, parts = fgnet_loss(out, batch["labels"], TINY)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing
    assert model.sampler.score[1].weight.grad.abs().sum() > 0  # the learned sampler's scores
    offsets = [m.conv.offset.weight.grad for m in model.encoder]
    assert all(g.abs().sum() > 0 for g in offsets)  # the kernel deformations
    assert set(parts) == {"l1", "l2", "ker", "total"}


def test_permutation_equivariance_and_translation_invariance(tile):
    block, labels = tile
    torch.manual_seed(1)
    model = FGNet(TINY).eval()
    p = prepare(block, TINY.stages, TINY.k, TINY.ratio, labels)
    with torch.inference_mode():
        ref = model(to_tensors(p))["logits"]
        # shuffle the points and remap every index: per-point outputs follow the points
        perm = np.random.default_rng(0).permutation(p.n_points)
        inv = np.argsort(perm)
        q = dataclasses.replace(p, xyz=[p.xyz[0][perm]] + p.xyz[1:], features=p.features[perm],
                                neighbors=[inv[p.neighbors[0][perm]]] + p.neighbors[1:],
                                pool=[inv[p.pool[0]]] + p.pool[1:], up=[p.up[0][perm]] + p.up[1:])
        shuffled = model(to_tensors(q))["logits"]
        assert torch.allclose(shuffled, ref[torch.as_tensor(perm)], atol=1e-5)
        moved = dataclasses.replace(p, xyz=[x + np.float32([1000.0, -500.0, 30.0]) for x in p.xyz])
        assert torch.allclose(model(to_tensors(moved))["logits"], ref, atol=1e-4)


def test_eval_is_deterministic(tile):
    block, labels = tile
    model = FGNet(TINY).eval()
    batch = to_tensors(prepare(block, TINY.stages, TINY.k, TINY.ratio, labels))
    with torch.inference_mode():
        a, b = model(batch)["logits"], model(batch)["logits"]
    assert torch.equal(a, b)


@pytest.mark.parametrize("flag", ["use_pfm", "use_gcm", "use_ag", "use_global", "use_gss", "use_context_loss"])
def test_each_ablation_changes_the_graph(flag):
    full = FGNet(TINY)
    ablated = FGNet(dataclasses.replace(TINY, **{flag: False}))
    names_full = {n for n, _ in full.named_parameters()}
    names_abl = {n for n, _ in ablated.named_parameters()}
    assert names_abl < names_full or sum(p.numel() for p in ablated.parameters()) < sum(p.numel() for p in full.parameters())


@pytest.mark.parametrize("stages", [4, 5, 6])
def test_stage_count_and_m(tile, stages):
    block, labels = tile
    for m in (1, 8):
        cfg = dataclasses.replace(TINY, stages=stages, bottleneck_m=m, dims=(8, 16, 16, 32, 32, 32)[:stages])
        model = FGNet(cfg).eval()
        with torch.inference_mode():
            out = model(to_tensors(prepare(block, stages, cfg.k, cfg.ratio, labels)))
        assert len(out["stage_logits"]) == stages and out["logits"].shape == (len(block), 3)


def test_registry():
    assert create_model("fgnet-v0").cfg.use_global and not create_model("fgnet-v1").cfg.use_global
    with pytest.raises(RegistryError, match="fgnet-v0"):
        create_model("pointnet")


def test_tiny_overfit_on_real_ign_points():
    """A few hundred real IGN points (ground/vegetation/building) reach > 95% training accuracy
    (measured in training mode: with BatchNorm and a 600-point tile whose bottleneck holds a handful
    of points, eval-mode running statistics are not meaningful)."""
    path = shared("als/ign/tiles_770500_6277500/test_data_77060_627755_LA93_IGN69.laz")
    block, cls = block_from(path)
    keep = np.isin(cls, [2, 5, 6])
    rng = np.random.default_rng(0)
    # one compact 12 m x 12 m patch with all three classes
    x0, y0 = np.median(block["x"][cls == 6]), np.median(block["y"][cls == 6])
    sel = np.flatnonzero(keep & (np.abs(block["x"] - x0) < 12) & (np.abs(block["y"] - y0) < 12))
    sel = np.sort(rng.choice(sel, min(600, len(sel)), replace=False))
    labels = np.searchsorted([2, 5, 6], cls[sel])
    cfg = dataclasses.replace(TINY, num_classes=3, dims=(16, 32, 32, 32), stages=4, gss_ratio=0.5)
    torch.manual_seed(0)
    model = FGNet(cfg)
    batch = to_tensors(prepare(block[sel], cfg.stages, cfg.k, cfg.ratio, labels))
    opt = torch.optim.Adam(model.parameters(), lr=0.01)
    model.train()
    for step in range(80):
        out = model(batch, tau=max(0.05, 1 - step / 60))
        loss, _ = fgnet_loss(out, batch["labels"], cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
    acc = (out["logits"].argmax(1).detach().numpy() == labels).mean()
    assert acc > 0.95, acc


def test_gumbel_sampler_is_finite_at_tiny_temperature():
    """At tau = 0.05 the softmax of selected points underflows; the straight-through weight must not be 0/0."""
    torch.manual_seed(0)
    gss = GumbelSampler(16).train()
    feat = torch.randn(5000, 16, requires_grad=True) * 20
    _, out, idx = gss(torch.rand(5000, 3), feat, 2000, tau=0.05, generator=torch.Generator().manual_seed(1))
    out.sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(gss.score[1].weight.grad).all()
    assert torch.allclose(out.detach(), feat.detach()[idx])  # the weight is exactly 1 in value


def test_merge_offsets_every_index(tile):
    from fgcloud.models.inputs import merge

    block, labels = tile
    parts = [prepare(block[s : s + 1000], 4, 8, 4, labels[s : s + 1000]) for s in (0, 1000, 2000)]
    m = merge(parts)
    n1 = [len(x) for x in parts[0].xyz]
    for lvl in range(4):
        assert len(m.xyz[lvl]) == sum(len(p.xyz[lvl]) for p in parts)
        np.testing.assert_array_equal(m.neighbors[lvl][n1[lvl]: n1[lvl] + len(parts[1].xyz[lvl])] - n1[lvl],
                                      parts[1].neighbors[lvl])
    for lvl in range(3):
        np.testing.assert_array_equal(m.up[lvl][n1[lvl]: n1[lvl] + len(parts[1].xyz[lvl])] - n1[lvl + 1], parts[1].up[lvl])
        np.testing.assert_array_equal(m.pool[lvl][n1[lvl + 1]: n1[lvl + 1] + len(parts[1].xyz[lvl + 1])] - n1[lvl],
                                      parts[1].pool[lvl])
    np.testing.assert_array_equal(m.labels[2], np.concatenate([p.labels[2] for p in parts]))


def test_blocks_of_rows_at_inference_give_the_same_bits(sample):
    """FG-Conv in blocks of rows (the inference default on large levels) == all rows at once, bit for bit,
    with the shipped weights on a real tile."""
    from fgcloud.inference.segment import SegmentRun, load_predictor
    from fgcloud.io import open_cloud
    from fgcloud.tiling.tiled import TiledCloud
    from fgcloud.workdir import WorkFolder

    predictor = load_predictor(SegmentRun(device="cpu", compile="off"))[0]
    convs = [m for m in predictor.model.modules() if isinstance(m, FGConv)]
    with WorkFolder() as folder, TiledCloud.build([open_cloud(sample)], folder, halo=10.0) as tiled:
        predictor.attach(tiled)
        prepared, n = predictor.prepare_tile(*tiled.tiles[0].load())
        runs = []
        for rows in (0, 4096, 1000):  # 1000: blocks that do not divide any level
            for conv in convs:
                conv.inference_rows = rows
            runs.append(predictor.run(prepared, n))
    assert len(prepared.xyz[0]) > 4 * 4096
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0], runs[2])
