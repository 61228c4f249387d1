"""FG-Net as one graph of tensor operations: what ``fgcloud export`` writes (ONNX, TorchScript).

``TileNetwork`` is ``FGNet.forward`` at inference for one prepared tile, rewritten so that
nothing depends on the point count through Python: the exported graph runs on a tile of any size.
It differs from the eager forward in three places, none of which changes a result beyond float
rounding (tests/models/test_export.py):

- the FG-Convs of the first two levels run in blocks of ``INFERENCE_ROWS`` rows as a scan over
  padded blocks (ONNX), or on all rows at once (TorchScript: tracing cannot take the scan); eager
  loops over the blocks in Python. The rows are independent at inference;
- GSS keeps its ``m = round(n * gss_ratio)`` best-scored points as a mask (rank < m, the rank from
  a full ``topk``) instead of a ``topk(m)`` gather, and the bottleneck MLP, the global attention
  (over the kept points' columns only) and the nearest-point up-sampling (to kept points only)
  run on the mask: the same numbers for every kept point, at the cost of computing rows for the
  points left out (the deepest level holds n / 256 points);
- the nearest kept point is found from squared distances |a|^2 + |b|^2 - 2ab on the whole
  (n, n) level at once (eager: ``torch.cdist`` in blocks).

Inputs, for a model of S stages (``input_names``): ``features`` (N0, F) float32, ``radius`` (S,)
float32, then ``xyz_s`` (N_s, 3) float32, ``neighbors_s`` (N_s, K) int64 for s < S, ``pool_s``
(N_{s+1}, K) int64 and ``up_s`` (N_s,) int64 for s < S - 1. Output: ``logits`` (N0, C) float32.
"""

from __future__ import annotations

import json
import math

import numpy as np
import torch
from torch import nn

from fgcloud.models.fgnet import FGNet

#: metadata key of the JSON description stored in an exported file (ONNX metadata_props, TorchScript extra file)
META_KEY = "fgcloud"
EXPORT_FORMAT = "fgcloud-fgnet-export-1"
#: ONNX opset of the exports (onnxruntime >= 1.17 runs it)
OPSET = 18
#: levels whose FG-Conv the ONNX export runs in row blocks (level 0 has every point, level 1 a quarter;
#: deeper levels are small, and padding them to a whole block would cost more than it saves)
BLOCKED_LEVELS = 2


def input_names(stages: int) -> list[str]:
    """The exported graph's input names, in order."""
    names = ["features", "radius"]
    names += [f"xyz_{s}" for s in range(stages)]
    names += [f"neighbors_{s}" for s in range(stages)]
    names += [f"pool_{s}" for s in range(stages - 1)]
    names += [f"up_{s}" for s in range(stages - 1)]
    return names


def flat_inputs(prepared, stages: int) -> dict[str, np.ndarray]:
    """A ``Prepared`` tile as the exported graph's inputs (numpy, the dtypes it was exported with)."""
    out = {"features": np.ascontiguousarray(prepared.features, dtype=np.float32),
           "radius": np.asarray(prepared.radius[:stages], dtype=np.float32)}
    for s in range(stages):
        out[f"xyz_{s}"] = np.ascontiguousarray(prepared.xyz[s], dtype=np.float32)
    for s in range(stages):
        out[f"neighbors_{s}"] = np.ascontiguousarray(prepared.neighbors[s], dtype=np.int64)
    for s in range(stages - 1):
        out[f"pool_{s}"] = np.ascontiguousarray(prepared.pool[s], dtype=np.int64)
    for s in range(stages - 1):
        out[f"up_{s}"] = np.ascontiguousarray(prepared.up[s], dtype=np.int64)
    return out


class TileNetwork(nn.Module):
    """``FGNet`` at inference on one tile, in shape-independent tensor operations (module docstring).

    forward(features, radius, *levels) -> logits (N0, C); ``levels`` as ``input_names`` lists them.
    ``row_blocks``: the FG-Convs of the first ``BLOCKED_LEVELS`` levels run in blocks of ``INFERENCE_ROWS``
    rows through ``torch.scan`` (an ONNX Scan): as the eager forward, their temporaries exist for one
    block at a time (onnxruntime, 3.3x10^5-point tile: 1.6 GB peak RSS instead of 4.2 GB). TorchScript
    tracing cannot take the scan, so that export runs all rows at once.
    """

    def __init__(self, model: FGNet, row_blocks: bool = False) -> None:
        super().__init__()
        self.model = model.eval()
        self.row_blocks = row_blocks

    def forward(self, features: torch.Tensor, radius: torch.Tensor, *levels: torch.Tensor) -> torch.Tensor:
        net, cfg = self.model, self.model.cfg
        h = cfg.stages
        xyz, nbr = levels[:h], levels[h : 2 * h]
        pool, up = levels[2 * h : 3 * h - 1], levels[3 * h - 1 :]
        feat = net.stem(features)  # (N0, stem)
        skips = []
        for s, block in enumerate(net.encoder):
            if self.row_blocks and s < BLOCKED_LEVELS:
                conv_out = _blocked_rows(block.conv, xyz[s], block.down(feat), nbr[s], radius[s])
            else:
                conv_out, _, _ = block.conv._rows(xyz[s], block.down(feat), nbr[s], radius[s], slice(None))
            feat = block.act(block.up(conv_out) + block.skip(feat))  # ResidualBlock.forward
            skips.append(feat)
            if s < h - 1:
                feat = feat[pool[s]].max(dim=1).values  # IDS level s -> s+1, max over neighbours
        dec = self._bottleneck(xyz[h - 1], feat)  # (N_{h-1}, c)
        up_feat = dec
        stage_logits: list[torch.Tensor] = []
        for i, level in enumerate(reversed(range(h))):
            if level < h - 1:
                up_feat = dec[up[level]]
            dec = net.decoder[i](torch.cat([up_feat, skips[level]], dim=-1))
            stage_logits.insert(0, net.heads[i](dec))
        to_full = []
        for level in range(h):
            logits = stage_logits[level]
            for lower in reversed(range(level)):
                logits = logits[up[lower]]
            to_full.append(logits)
        return net.fuse(torch.cat(to_full, dim=-1))  # (N0, C)

    def _bottleneck(self, xyz: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        """GSS (as a mask) -> bottleneck MLP -> global attention -> back to every deepest-level point."""
        net, cfg = self.model, self.model.cfg
        count = torch.ones_like(feat[:, 0]).sum()  # n as a tensor: no Python int from a shape
        if net.sampler is not None:
            log_s = torch.log_softmax(net.sampler.score(feat).squeeze(-1), dim=0)  # Eq. 20, (n,)
            order = torch.topk(log_s, log_s.shape[0]).indices  # (n,) descending (ONNX TopK: ties by index)
            positions = torch.arange(log_s.shape[0], device=log_s.device)
            rank = torch.zeros_like(order).scatter(0, order, positions)  # (n,) each point's place in the order
            m = torch.clamp(torch.round(count.double() * float(cfg.gss_ratio)), min=1.0)
            kept = rank.double() < m  # (n,) bool: Eq. 22 without noise
        else:
            kept = torch.ones_like(feat[:, 0], dtype=torch.bool)
        m_in = net.bottleneck(feat)  # per point (BatchNorm at inference uses running statistics)
        m_out = m_in
        if net.attention is not None:
            att = net.attention
            scores = att.theta(m_in) @ att.phi(m_in).T / math.sqrt(att.theta.out_features)  # (n, n)
            if att.norm == "global":
                both = kept[:, None] & kept[None, :]
                s = torch.softmax(scores.masked_fill(~both, float("-inf")).flatten(), dim=0).view_as(scores)
            else:
                s = torch.softmax(scores.masked_fill(~kept[None, :], float("-inf")), dim=-1)
            m_out = s @ m_in + m_in
        sq = (xyz * xyz).sum(-1)  # (n,)
        d2 = sq[:, None] + sq[None, :] - 2 * (xyz @ xyz.T)  # (n, n) squared distances
        nearest = d2.masked_fill(~kept[None, :], float("inf")).argmin(dim=1)  # (n,) a kept point
        return m_out[nearest]


def _blocked_rows(conv, xyz: torch.Tensor, feat: torch.Tensor, nbr: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """``conv._rows`` over all rows, ``INFERENCE_ROWS`` at a time in a scan. (N, c_out).

    The rows are padded to whole blocks by repeating the last row (its outputs are dropped): a scan
    takes equal slices.
    """
    from torch._higher_order_ops.scan import scan

    from fgcloud.nn.layers import INFERENCE_ROWS

    n, k = nbr.shape
    blocks = (n + INFERENCE_ROWS - 1) // INFERENCE_ROWS
    rows = torch.arange(blocks * INFERENCE_ROWS, device=nbr.device).clamp(max=n - 1)  # (blocks * B,)

    def body(carry, x):
        block_nbr, block_rows = x
        out, _, _ = conv._rows(xyz, feat, block_nbr, radius, block_rows)
        return carry.clone(), out  # (B, c_out); a scan may not return its carry as it came

    _, out = scan(body, torch.zeros(1, device=nbr.device),
                  (nbr[rows].view(blocks, INFERENCE_ROWS, k), rows.view(blocks, INFERENCE_ROWS)))
    return out.reshape(blocks * INFERENCE_ROWS, -1)[:n]


def metadata(model: FGNet, state: dict, weights_name: str, weights_sha256: str = "") -> dict:
    """What an exported file carries: enough to label a file without the checkpoint, and the SHA-256 of
    the checkpoint it came from (``inference.backends`` uses an export beside a checkpoint only when it matches)."""
    from fgcloud import __version__
    from fgcloud.models.forest import table_to_json

    return {"format": EXPORT_FORMAT, "fgcloud_version": __version__, "weights": weights_name,
            "weights_sha256": weights_sha256,
            "config": json.loads(json.dumps(model.cfg.to_dict())), "class_map": state["class_map"],
            "feature_set": model.cfg.feature_set, "inputs": state.get("inputs") or {},
            "input_names": input_names(model.cfg.stages), "output_names": ["logits"],
            # the checkpoint's forest (models.forest) rides along: the export labels as the checkpoint does
            **({"forest": table_to_json(state["forest"])} if state.get("forest") is not None else {})}


def example_inputs(model: FGNet, points: int = 4096, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """A synthetic prepared tile to trace the graph with (its sizes are not baked in: every point count is dynamic)."""
    from fgcloud.models.inputs import prepare
    from fgcloud.tiling.tiled import BLOCK_DTYPE

    rng = np.random.default_rng(seed)
    block = np.zeros(points, dtype=BLOCK_DTYPE)
    block["x"], block["y"] = rng.uniform(0, 60, points), rng.uniform(0, 60, points)
    block["z"] = rng.uniform(0, 10, points)
    block["intensity"] = rng.integers(0, 1000, points)
    block["return_number"] = block["number_of_returns"] = 1
    block["index"] = np.arange(points)
    cfg = model.cfg
    hag = block["z"] if cfg.feature_set in ("v3",) else None
    prepared = prepare(block, cfg.stages, cfg.k, cfg.ratio, feature_set=cfg.feature_set, scale=1000.0, hag=hag)
    return tuple(torch.as_tensor(v) for v in flat_inputs(prepared, cfg.stages).values())


def dynamic_shapes(stages: int) -> tuple:
    """torch.export's dynamic dimensions of ``TileNetwork``'s inputs: every level's point count."""
    dim = torch.export.Dim
    n = [dim(f"points_{s}", min=2) for s in range(stages)]
    levels = ([{0: n[s]} for s in range(stages)] + [{0: n[s]} for s in range(stages)]
              + [{0: n[s + 1]} for s in range(stages - 1)] + [{0: n[s]} for s in range(stages - 1)])
    return ({0: n[0]}, None, tuple(levels))


def export_onnx_bytes(model: FGNet, meta: dict) -> bytes:
    """``TileNetwork(model)`` as a serialised ONNX model, ``meta`` in its metadata_props (about 20 s here)."""
    import logging
    import warnings

    net = TileNetwork(model, row_blocks=True)
    args = example_inputs(model)
    quiet = [logging.getLogger(name) for name in ("torch.onnx", "torch.export", "torch._dynamo", "torch.fx")]
    levels = [log.level for log in quiet]
    try:
        for log in quiet:
            log.setLevel(logging.ERROR)
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(net, args, dynamo=True, input_names=input_names(model.cfg.stages),
                                        output_names=["logits"], dynamic_shapes=dynamic_shapes(model.cfg.stages),
                                        opset_version=OPSET, verbose=False)
    finally:
        for log, level in zip(quiet, levels, strict=True):
            log.setLevel(level)
    proto = program.model_proto
    proto.metadata_props.add(key=META_KEY, value=json.dumps(meta))
    proto.producer_name = "fgcloud"
    return proto.SerializeToString()


def export_torchscript_bytes(model: FGNet, meta: dict) -> bytes:
    """``TileNetwork(model)`` traced to TorchScript (``meta`` as its extra file ``fgcloud.json``)."""
    import io
    import warnings

    net = TileNetwork(model)
    with torch.no_grad(), warnings.catch_warnings():
        # the tracer's notes on Python values (none of them is a size) and torch.jit's deprecation notice
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(net, example_inputs(model), check_trace=False)
        buf = io.BytesIO()
        torch.jit.save(traced, buf, _extra_files={f"{META_KEY}.json": json.dumps(meta)})
    return buf.getvalue()
