"""FG-Net (paper Section III-B/C): residual feature pyramid of FG-Conv blocks, IDS down-sampling
in stages 1..h-1 (indices from the CPU chain), the learned Gumbel-softmax sampler in stage h,
non-local global attention on the bottleneck, nearest up-sampling with skip links, per-stage
heads fused into the final prediction, and a scene-context head.

``forward(batch)`` takes the tensors of :func:`fgcloud.models.inputs.to_tensors` and returns a
dict; nothing is stored on the modules.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import torch
from torch import nn

from fgcloud.errors import RegistryError
from fgcloud.nn import fused as fused_ops
from fgcloud.nn.layers import ConvSpec, FGConv, GlobalAttention, GumbelSampler, Mlp, ResidualBlock, _fusable


@dataclass(frozen=True)
class FGNetConfig:
    """Architecture and ablation switches; travels inside every checkpoint."""

    in_features: int = 5  # follows feature_set
    feature_set: str = "v2"  # see models.inputs; checkpoints from before it existed are v1
    num_classes: int = 5
    stages: int = 5  # h
    dims: tuple[int, ...] = (16, 32, 64, 128, 256)
    stem: int = 16
    k: int = 16
    ratio: int = 4  # IDS down-sampling per stage (stages 1..h-1)
    gss_ratio: float = 0.4  # GSS keeps this share in stage h: N / 4^4 * 0.4 ~ N / 640 (paper: N / 625)
    bottleneck_m: int = 8  # M of the residual blocks
    kernel_points: int = 7
    use_pfm: bool = True
    use_gcm: bool = True
    use_ag: bool = True
    use_global: bool = True
    use_gss: bool = True
    use_context_loss: bool = True
    gcm_mode: str = "factorized"
    deform: bool = True
    attention_norm: str = "row"
    norm: str = "batch"  # "layer" or "none" (see nn.layers.Mlp)
    stage_weights: tuple[float, ...] = ()  # alpha_h; empty = 1 / stages each
    fused_weight: float = 1.0  # beta
    kernel_loss_weight: float = 0.1
    tau_start: float = 1.0
    tau_end: float = 0.05

    def __post_init__(self) -> None:
        from fgcloud.models.inputs import FEATURE_SETS

        if self.feature_set not in FEATURE_SETS:
            raise ValueError(f"feature_set {self.feature_set!r} is unknown (known: {', '.join(FEATURE_SETS)})")
        object.__setattr__(self, "in_features", len(FEATURE_SETS[self.feature_set]))
        # a config comes from a file (a checkpoint): sizes are bounded before anything is allocated
        for name, lo, hi in (("num_classes", 1, 255), ("stages", 2, 8), ("stem", 1, 1024), ("k", 2, 64),
                             ("ratio", 2, 16), ("bottleneck_m", 1, 64), ("kernel_points", 1, 64)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
                raise ValueError(f"{name} must be an integer in {lo}..{hi} (got {value!r})")
        if not all(isinstance(d, int) and 1 <= d <= 2048 for d in self.dims):
            raise ValueError(f"dims must be integers in 1..2048 (got {self.dims!r})")
        if not 0 < float(self.gss_ratio) <= 1:
            raise ValueError(f"gss_ratio must be in (0, 1] (got {self.gss_ratio!r})")
        if len(self.dims) != self.stages:
            object.__setattr__(self, "dims", _dims_for(self.stages, self.dims))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> FGNetConfig:
        d = dict(d)
        d.setdefault("feature_set", "v1")
        for key in ("dims", "stage_weights"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


def _dims_for(stages: int, dims: tuple[int, ...]) -> tuple[int, ...]:
    """Stretch or cut the channel list to ``stages`` entries (4/5/6-stage ablations)."""
    out = list(dims[:stages])
    while len(out) < stages:
        out.append(out[-1])
    return tuple(out)


class FGNet(nn.Module):
    def __init__(self, cfg: FGNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        spec = ConvSpec(k=cfg.k, kernel_points=cfg.kernel_points, use_pfm=cfg.use_pfm, use_gcm=cfg.use_gcm,
                        use_ag=cfg.use_ag, gcm_mode=cfg.gcm_mode, deform=cfg.deform, norm=cfg.norm)
        self.stem = Mlp(cfg.in_features, cfg.stem, norm=cfg.norm)
        c = cfg.stem
        self.encoder = nn.ModuleList()
        for d in cfg.dims:
            self.encoder.append(ResidualBlock(c, d, spec, cfg.bottleneck_m))
            c = d
        self.sampler = GumbelSampler(c, cfg.norm) if cfg.use_gss else None
        self.bottleneck = Mlp(c, c, norm=cfg.norm)
        self.attention = GlobalAttention(c, norm=cfg.attention_norm) if cfg.use_global else None
        self.scene_head = nn.Linear(c, cfg.num_classes) if cfg.use_context_loss else None
        # decoder: level l gets (features from level l+1) + (skip of level l)
        self.decoder = nn.ModuleList()
        self.heads = nn.ModuleList()
        up_c = c
        for level in reversed(range(cfg.stages)):
            d = cfg.dims[level]
            self.decoder.append(Mlp(up_c + d, d, norm=cfg.norm))
            self.heads.append(nn.Linear(d, cfg.num_classes))
            up_c = d
        self.fuse = nn.Linear(cfg.stages * cfg.num_classes, cfg.num_classes)

    def forward(self, batch: dict, tau: float = 0.05, generator: torch.Generator | None = None) -> dict:
        cfg = self.cfg
        xyz, nbr, pool, up, radius = batch["xyz"], batch["neighbors"], batch["pool"], batch["up"], batch["radius"]
        feat = self.stem(batch["features"])  # (N0, stem)
        tiles = batch.get("tile_offsets")  # several tiles in one batch: see models.inputs.merge_tiles
        skips, kernels = [], []
        fusable = FGConv.fused and not self.training and _fusable(feat, 1.0)  # see nn.fused
        for s, block in enumerate(self.encoder):
            feat, kernel, rel = block(xyz[s], feat, nbr[s], radius[s] if tiles is not None else float(radius[s]))
            if kernel is not None and kernel.shape[0] == rel.shape[0]:
                kernels.append((kernel, rel))
            skips.append(feat)
            if s < cfg.stages - 1:  # IDS level s -> s+1, max over neighbours
                feat = fused_ops.pool_max(feat, pool[s]) if fusable else feat[pool[s]].max(dim=1).values
        last_xyz = xyz[cfg.stages - 1]
        if tiles is None:
            up_feat, scene, gss_idx = self._bottleneck(last_xyz, feat, tau, generator)
        else:  # GSS, attention and the scene head see one tile at a time, as when run alone
            ends = tiles[cfg.stages - 1].tolist()
            outs = [self._bottleneck(last_xyz[a:b], feat[a:b], tau, generator) for a, b in zip(ends[:-1], ends[1:], strict=True)]
            up_feat = torch.cat([o[0] for o in outs])
            scene = torch.stack([o[1] for o in outs]) if self.scene_head is not None else None
            gss_idx = torch.cat([o[2] + a for o, a in zip(outs, ends[:-1], strict=True)])
        # decoder
        dec = up_feat
        stage_logits: list[torch.Tensor] = [None] * cfg.stages  # type: ignore[list-item]
        for i, level in enumerate(reversed(range(cfg.stages))):
            folded = self.decoder[i].folded(dec) if fusable and level < cfg.stages - 1 else None
            if folded is not None:  # the coarse half of the (folded) Linear on the coarse rows, then up-sampled
                weight, shift = folded
                c = dec.shape[1]
                pre = (dec @ weight[:, :c].t()).index_select(0, up[level]) + torch.addmm(shift, skips[level], weight[:, c:].t())
                dec = torch.nn.functional.leaky_relu(pre, self.decoder[i][2].negative_slope)
            else:
                if level < cfg.stages - 1:
                    up_feat = dec[up[level]]
                dec = self.decoder[i](torch.cat([up_feat, skips[level]], dim=-1))
            stage_logits[level] = self.heads[i](dec)
        # fuse every stage's prediction, up-sampled to full resolution (nearest, through the pyramid)
        to_full = []
        for level in range(cfg.stages):
            logits = stage_logits[level]
            for lower in reversed(range(level)):
                logits = logits[up[lower]]
            to_full.append(logits)
        fused = self.fuse(torch.cat(to_full, dim=-1))
        return {"logits": fused, "stage_logits": stage_logits, "scene_logits": scene, "kernels": kernels,
                "gss_index": gss_idx}

    def _bottleneck(self, last_xyz: torch.Tensor, feat: torch.Tensor, tau: float,
                    generator: torch.Generator | None):
        """GSS -> bottleneck MLP -> global attention -> scene head, on one tile's deepest level.

        Returns (features up-sampled back to the deepest level (n, c), scene logits or None, GSS index).
        """
        if self.sampler is not None:
            m = max(1, int(round(len(feat) * self.cfg.gss_ratio)))
            b_xyz, b_feat, gss_idx = self.sampler(last_xyz, feat, m, tau, generator)
        else:
            b_xyz, b_feat, gss_idx = last_xyz, feat, torch.arange(len(feat), device=feat.device)
        m_in = self.bottleneck(b_feat)
        m_out = self.attention(m_in) if self.attention is not None else m_in
        scene = self.scene_head(m_out.max(dim=0).values) if self.scene_head is not None else None
        up_b = _nearest(last_xyz, b_xyz)  # (n_{h-1},) into the bottleneck points
        return m_out[up_b], scene, gss_idx


def _nearest(points: torch.Tensor, targets: torch.Tensor, block: int = 8192) -> torch.Tensor:
    """Index of the nearest ``targets`` row for each ``points`` row (cdist in blocks). (N,) int64."""
    out = []
    for s in range(0, len(points), block):
        out.append(torch.cdist(points[s : s + block], targets).argmin(dim=1))
    return torch.cat(out) if out else torch.empty(0, dtype=torch.long, device=points.device)


# -- registry -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ModelEntry:
    name: str
    config: FGNetConfig
    description: str = ""
    notes: dict = field(default_factory=dict)


MODELS: dict[str, ModelEntry] = {
    "fgnet-v0": ModelEntry("fgnet-v0", FGNetConfig(), "FG-Net with global attention (paper's v0)"),
    "fgnet-v1": ModelEntry("fgnet-v1", FGNetConfig(use_global=False), "FG-Net without global attention (v1)"),
    "fgnet-v0-small": ModelEntry("fgnet-v0-small", FGNetConfig(dims=(8, 16, 32, 64, 128), stem=8),
                                 "narrow v0 for CPU training and tests"),
}


def create_model(name: str, **overrides) -> FGNet:
    """Build a registered variant, with config fields overridden by keyword."""
    if name not in MODELS:
        raise RegistryError(f"unknown model {name!r}; valid: {', '.join(sorted(MODELS))}")
    cfg = replace(MODELS[name].config, **overrides) if overrides else MODELS[name].config
    return FGNet(cfg)
