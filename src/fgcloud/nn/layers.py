"""FG-Net's layers (paper Section III-B): FG-Conv (PFM + GCM + AG), the residual block, the
Gumbel-softmax sampler and the non-local global attention.

Layers hold parameters only: no device, no state between calls. Auxiliary outputs (the kernel
deformations the kernel losses need) are returned from ``forward``. Neighbour indices come from
outside (the CPU sampling chain); the layers are gathers, matmuls and softmaxes.

Shapes: N points at the layer's level, K neighbours, C channels.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from fgcloud.nn import fused

#: FG-Conv rows computed at once at inference (``FGConv.forward``). 2^14 rows of a first level (K = 16) hold
#: about 40 MB of temporaries (1.3 GB for a whole 5x10^5-point tile). Each temporary then stays under glibc's
#: 32 MB mmap threshold and is reused from the heap instead of being mapped and page-faulted afresh: the eager
#: forward of a 3.3x10^5-point tile took 1.50-1.80 s with 2^14 rows vs 2.07-2.43 s with 2^16 (peak RSS 944-997 vs
#: 1,271-1,310 MB; 2^12, 2^13 and 2^15 were in between; median of 3, two alternating rounds). torch.compiled
#: levels use ``inference.predict.COMPILED_ROWS`` instead (fused kernels: larger blocks are better there)
INFERENCE_ROWS = 1 << 14


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (N, C), idx (M, K) int64 -> (M, K, C).

    ``index_select`` on the flat index: half the time of ``x[idx]`` with a 2-D index on the CPU
    (5x10^5 x 16 rows of 4 floats: 96 ms vs 187 ms), same values.
    """
    return x.index_select(0, idx.reshape(-1)).view(*idx.shape, x.shape[-1])


class PointBatchNorm(nn.BatchNorm1d):
    """BatchNorm over points that tolerates a single point in training (then uses running stats)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training and x.shape[0] < 2:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        return super().forward(x)


class Mlp(nn.Sequential):
    """Shared 1x1 convolution on points: Linear + norm + LeakyReLU (or plain Linear).

    ``norm="batch"`` (default): BatchNorm over the points of the tile. ``"layer"`` (LayerNorm per
    point) is available but made the network blind to feature magnitudes: after Linear + LayerNorm
    a point's height above ground only survives as a direction, and a 16k-point crop never learned
    building vs vegetation (90% accuracy plateau vs 98.8% with BatchNorm in 60 steps). ``"none"``
    diverged (NaN) at the same learning rate.
    """

    def __init__(self, c_in: int, c_out: int, act: bool = True, norm: str = "batch") -> None:
        layers: list[nn.Module] = [nn.Linear(c_in, c_out, bias=not act)]
        if act:
            if norm == "layer":
                layers.append(nn.LayerNorm(c_out))
            elif norm == "batch":
                layers.append(PointBatchNorm(c_out))
            elif norm != "none":
                raise ValueError(f"norm must be layer, batch or none (got {norm!r})")
            layers.append(nn.LeakyReLU(0.2))
        super().__init__(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        flat = x.reshape(-1, shape[-1])
        folded = self.folded(flat)
        if folded is None:
            return super().forward(flat).reshape(*shape[:-1], -1)
        weight, shift = folded
        return F.leaky_relu(torch.addmm(shift, flat, weight.t()), self[2].negative_slope).reshape(*shape[:-1], -1)

    def folded(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Linear + BatchNorm as one affine map (weight (out, in), shift (out,)) where the fused CPU inference
        path runs (``_fusable``; BatchNorm then applies its running statistics, a per-channel affine map), else None."""
        if self.training or len(self) != 3 or not FGConv.fused or not _fusable(x, 1.0):
            return None
        lin, bn = self[0], self[1]
        if not isinstance(bn, nn.BatchNorm1d) or bn.running_var is None or bn.weight is None:
            return None
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        return lin.weight * scale[:, None], bn.bias - bn.running_mean * scale


def kernel_points(n: int) -> torch.Tensor:
    """``n`` kernel point positions in the unit ball: the centre, then a Fibonacci sphere of
    radius 0.66 (a fixed, deterministic stand-in for KPConv's optimised dispositions). (n, 3)."""
    if n == 1:
        return torch.zeros(1, 3)
    i = torch.arange(n - 1, dtype=torch.float64) + 0.5
    phi = torch.acos(1 - 2 * i / (n - 1))
    theta = math.pi * (1 + 5**0.5) * i
    sphere = torch.stack([torch.cos(theta) * torch.sin(phi), torch.sin(theta) * torch.sin(phi), torch.cos(phi)], 1)
    return torch.cat([torch.zeros(1, 3, dtype=torch.float64), 0.66 * sphere]).float()


@dataclass(frozen=True)
class ConvSpec:
    """What an FG-Conv needs to know of its level, and the ablation switches."""

    k: int
    kernel_points: int = 7
    use_pfm: bool = True
    use_gcm: bool = True
    use_ag: bool = True
    gcm_mode: str = "factorized"  # or "full" (KPConv's per-kernel-point weights)
    deform: bool = True
    sigma: float = 0.5  # kernel influence, in units of the level radius
    m_const: float = 2.0  # the paper's m in exp(-d^2 / (m sigma^2))
    norm: str = "batch"


class FGConv(nn.Module):
    """FG-Conv on each point's K neighbours.

    forward(xyz (N,3) metres, feat (N,C), nbr (N,K), radius) ->
        (out (N, c_out), deformed kernel points (N, Ns, 3) in radius units or None,
         relative neighbour positions (N, K, 3) in radius units)
    """

    #: at inference on the CPU, the compiled loop of ``nn.fused`` instead of the torch chain (the same numbers up
    #: to float rounding; the deformed kernels and relative positions are then not returned). False on an
    #: instance (or here, for every layer) keeps the torch layer
    fused: bool = True

    def __init__(self, c_in: int, c_out: int, spec: ConvSpec) -> None:
        super().__init__()
        self.spec = spec
        p = 3 + c_in  # neighbour vector: relative xyz + features
        self.c_mid = 2 * p  # paper: f_mid = 6 + 2 f_in
        f_int = 0
        if spec.use_pfm:
            self.w1 = nn.Linear(spec.k, spec.k)  # Eq. 4: z = softmax(W1 r), W1 in R^{K x K}
            f_int += self.c_mid
        if spec.use_gcm:
            ns = spec.kernel_points
            self.register_buffer("kernel", kernel_points(ns), persistent=False)
            if spec.gcm_mode == "full":
                self.w_ker = nn.Parameter(torch.randn(ns * p, self.c_mid) / math.sqrt(ns * p))
            else:
                self.w_ker = nn.Linear(p, self.c_mid, bias=False)
                self.kernel_gain = nn.Linear(ns, self.c_mid)
            self.offset = nn.Linear(c_in, ns * 3) if spec.deform else None
            if self.offset is not None:
                nn.init.zeros_(self.offset.weight)
                nn.init.zeros_(self.offset.bias)
            f_int += self.c_mid
        if f_int == 0:  # both branches ablated: aggregate the raw neighbour vectors
            f_int = p
        self.f_int = f_int
        if spec.use_ag:
            self.w2 = nn.Linear(f_int, 1, bias=False)  # Eq. 8: one attentive score per neighbour
        self.mlp = Mlp(f_int, c_out, norm=spec.norm)
        self.closed_form = True  # factorised GCM reductions without materialising F2 (same numbers)
        self.inference_rows = INFERENCE_ROWS  # rows per block at inference (0: all at once)

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor, nbr: torch.Tensor, radius: float | torch.Tensor):
        # at inference every output row depends only on its own neighbourhood (BatchNorm uses its running
        # statistics), so large levels run in blocks of rows: the (N, K, .) temporaries of a 5x10^5-point
        # tile no longer exist all at once (same numbers: tests/models/test_fgnet.py)
        if self.fused and not self.training and _fusable(xyz, radius) and fused.supported(self):
            return self.mlp(fused.fgconv_pre_mlp(self, xyz, feat, nbr, float(radius))), None, None
        rows = self.inference_rows
        if self.training or not rows or len(nbr) <= rows:
            return self._rows(xyz, feat, nbr, radius, slice(None))
        outs = [self._rows(xyz, feat, nbr[a : a + rows], radius, slice(a, a + rows)) for a in range(0, len(nbr), rows)]
        kernels = [k for _, k, _ in outs]
        return (torch.cat([o for o, _, _ in outs]), torch.cat(kernels) if kernels[0] is not None else None,
                torch.cat([r for _, _, r in outs]))

    def _rows(self, xyz: torch.Tensor, feat_all: torch.Tensor, nbr: torch.Tensor, radius: float | torch.Tensor,
              rows: slice):
        """The FG-Conv of the centre points ``rows`` (their neighbour lists ``nbr``) over all the level's points."""
        spec = self.spec
        if isinstance(radius, torch.Tensor) and radius.ndim:  # one radius per point: several tiles in one batch
            radius = radius[rows, None, None]
        feat = feat_all[rows]
        c = feat_all.shape[-1]
        sq_all = (feat_all * feat_all).sum(-1, keepdim=True)  # (N, 1)
        # one gather of [xyz, f, |f|^2] instead of three
        nb = gather(torch.cat([xyz, feat_all, sq_all], dim=-1), nbr)  # (N, K, 3 + C + 1)
        rel = (nb[..., :3] - xyz[rows, None, :]) / radius  # (N, K, 3), translation invariant
        pk = torch.cat([rel, nb[..., 3 : 3 + c]], dim=-1)  # P_k, (N, K, p = 3+C)
        # F^i = [z * P_k, P_k, F2_k] (PFM then GCM) is never materialised: every use of it below
        # (the mean over K, the attention scores, the attention-weighted sum) is linear in its
        # blocks, so each block is reduced on its own. Same numbers, a third of the memory traffic.
        blocks: list[tuple[torch.Tensor, torch.Tensor | None]] = []  # (block (N,K,c), row weight (N,K) or None)
        kernel = None
        if spec.use_pfm:
            # Eq. 3: cosine between P_k and the centre's own vector p_i = [0, f_i], (N, K). p_i's xyz
            # part is 0, so P_k . p_i = f_k . f_i and |P_k|^2 = |rel_k|^2 + |f_k|^2 (per-point norms
            # gathered): the same value as F.cosine_similarity(pk, p_i, eps=1e-6), without (N, K, p) temporaries
            eps = 1e-6
            sq = sq_all[rows, 0]
            dot = torch.bmm(pk[..., 3:], feat.unsqueeze(-1)).squeeze(-1)  # (N, K)
            norm_k = ((rel * rel).sum(-1) + nb[..., -1]).sqrt().clamp_min(eps)
            g = dot / (norm_k * sq.sqrt().clamp_min(eps)[:, None])
            z = torch.softmax(self.w1(g), dim=-1)  # Eq. 4, (N, K)
            blocks += [(pk, z), (pk, None)]  # F1 = [P', P] with P' = z * P_k
        f2_sum = None  # factorised GCM: its reductions in closed form (see _f2_weighted_sum)
        if spec.use_gcm:
            base = self.kernel[None]  # (1, Ns, 3)
            kernel = base + self.offset(feat).view(-1, base.shape[1], 3) if self.offset is not None else base
            k_exp = kernel.expand(rel.shape[0], -1, -1)
            # squared distances neighbour <-> kernel point, (N, K, Ns), via |a|^2 + |b|^2 - 2ab
            d2 = ((rel * rel).sum(-1, keepdim=True) + (k_exp * k_exp).sum(-1)[:, None, :]
                  - 2 * torch.bmm(rel, k_exp.transpose(1, 2))).clamp_min(0)
            corr = torch.exp(-d2 / (spec.m_const * spec.sigma**2)) / base.shape[1]  # Eq. 6, (N, K, Ns)
            if spec.gcm_mode == "full":
                f2 = (corr[..., :, None] * pk[..., None, :]).flatten(-2) @ self.w_ker  # Eq. 7, W per kernel point
                blocks.append((f2, None))
            elif not self.closed_form:  # the literal computation, kept as the reference in tests
                blocks.append((self.kernel_gain(corr) * self.w_ker(pk), None))
            else:
                # factorised Eq. 7: F2_k = (C_k A + a) * (P_k B), (N, K, c_mid). It is bilinear in
                # (C_k, P_k), so every reduction over k below has a closed form on the (N, Ns, p)
                # moments sum_k beta_k C_k P_k^T: F2 itself, the largest tensor of the layer, is never built.
                f2_sum = functools.partial(self._f2_weighted_sum, corr, pk)
        if not blocks and f2_sum is None:  # both branches ablated
            blocks = [(pk, None)]
        # f^h = mean_k F^i_k (the paper sums; the mean keeps scales independent of K)
        parts = [_wsum(b, w, None) / b.shape[1] for b, w in blocks]
        if f2_sum is not None:
            parts.append(f2_sum(None))
        fh = torch.cat(parts, dim=-1)  # (N, f_int)
        if spec.use_ag:
            weights = self.w2.weight[0]  # (f_int,)
            scores, start = 0, 0
            for b, w in blocks:
                part = _dot(b, weights[start : start + b.shape[-1]])  # (N, K)
                scores = scores + (part * w if w is not None else part)
                start += b.shape[-1]
            if f2_sum is not None:
                scores = scores + self._f2_scores(corr, pk, weights[start:])
            alpha = torch.softmax(scores, dim=1)  # (N, K): softmax over the neighbours
            parts = [_wsum(b, w, alpha) for b, w in blocks]
            if f2_sum is not None:
                parts.append(f2_sum(alpha))
            fa = torch.cat(parts, dim=-1)  # f^a = sum_k alpha_k F^i_k
            fb = fh + fa * fh  # f^c = f^a * f^h ; f^b = f^h + f^c
        else:
            fb = fh
        return self.mlp(fb), kernel, rel

    def _f2_weighted_sum(self, corr: torch.Tensor, pk: torch.Tensor, beta: torch.Tensor | None) -> torch.Tensor:
        """sum_k beta_k F2_k for the factorised GCM (beta = 1/K when None), without F2. (N, c_mid).

        F2_k[c] = (sum_j C_kj A_jc + a_c)(sum_i P_ki B_ic), so
        sum_k beta_k F2_k[c] = sum_ji T_ji A_jc B_ic + a_c (sum_k beta_k P_k) B[:, c],
        T = sum_k beta_k C_k^T P_k, (N, Ns, p).
        """
        n, k, ns = corr.shape
        cw = corr * (1.0 / k) if beta is None else corr * beta[..., None]
        t = torch.bmm(cw.transpose(1, 2), pk)  # (N, Ns, p)
        a_mat = self.kernel_gain.weight.t()  # (Ns, c_mid)
        b_mat = self.w_ker.weight.t()  # (p, c_mid)
        m = (a_mat[:, None, :] * b_mat[None, :, :]).reshape(ns * pk.shape[-1], -1)  # (Ns*p, c_mid)
        p_sum = pk.sum(dim=1) * (1.0 / k) if beta is None else torch.bmm(beta.unsqueeze(1), pk).squeeze(1)
        return t.flatten(1) @ m + self.kernel_gain.bias * (p_sum @ b_mat)

    def _f2_scores(self, corr: torch.Tensor, pk: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """F2_k . w for every neighbour, without F2: C_k (A diag(w) B^T) P_k^T + P_k B (a * w). (N, K)."""
        a_mat = self.kernel_gain.weight.t()  # (Ns, c_mid)
        b_mat = self.w_ker.weight.t()  # (p, c_mid)
        q = (a_mat * w) @ b_mat.t()  # (Ns, p)
        u = b_mat @ (self.kernel_gain.bias * w)  # (p,)
        return ((corr @ q) * pk).sum(-1) + _dot(pk, u)


def _fusable(xyz: torch.Tensor, radius) -> bool:
    """Whether a forward can take ``nn.fused``: no gradient, float32 CPU tensors, one radius, no tracing,
    compiling or autocast (those keep the torch layer)."""
    return (not torch.is_grad_enabled() and xyz.device.type == "cpu" and xyz.dtype == torch.float32
            and not (isinstance(radius, torch.Tensor) and radius.ndim) and not torch.jit.is_tracing()
            and not torch.compiler.is_compiling() and not torch.is_autocast_enabled("cpu"))


def _dot(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """x (..., c) . w (c,) -> (...): as a (rows, c) x (c, 1) product. A 1-D right operand becomes a
    batched matrix-vector product in ONNX Runtime, 30x slower on a 5x10^5 x 16-row tile (2.9 s vs 0.1 s)."""
    return (x @ w.unsqueeze(-1)).squeeze(-1)


def _wsum(block: torch.Tensor, w: torch.Tensor | None, alpha: torch.Tensor | None) -> torch.Tensor:
    """sum_k (w_k * alpha_k) block_k over the neighbour axis. block (N,K,c), w/alpha (N,K) -> (N,c)."""
    if w is None and alpha is None:
        return block.sum(dim=1)
    coef = w if alpha is None else (alpha if w is None else w * alpha)
    return torch.bmm(coef.unsqueeze(1), block).squeeze(1)


class ResidualBlock(nn.Module):
    """RLB: 1x1 down to D_out/M, FG-Conv, 1x1 up to D_out, plus a (projected) skip link."""

    def __init__(self, c_in: int, c_out: int, spec: ConvSpec, m: int = 8) -> None:
        super().__init__()
        mid = max(c_out // m, 4)
        self.down = Mlp(c_in, mid, norm=spec.norm)
        self.conv = FGConv(mid, mid, spec)
        self.up = Mlp(mid, c_out, act=False)
        self.skip = Mlp(c_in, c_out, act=False) if c_in != c_out else nn.Identity()
        self.act = nn.LeakyReLU(0.2)

    def forward(self, xyz, feat, nbr, radius):
        h, kernel, rel = self.conv(xyz, self.down(feat), nbr, radius)
        return self.act(self.up(h) + self.skip(feat)), kernel, rel


class GumbelSampler(nn.Module):
    """GSS (Section III-C1): an MLP scores every point; keep ``m`` of them.

    Training: Gumbel noise on the log-scores, temperature ``tau``; the m largest perturbed scores
    are selected (hard) and their features scaled by y / stop_grad(y), y = softmax((log s + g)/tau),
    so the forward value is unchanged and the scores receive gradients (straight-through).
    Inference: the m largest scores, no noise (deterministic).
    """

    def __init__(self, c_in: int, norm: str = "batch") -> None:
        super().__init__()
        self.score = nn.Sequential(Mlp(c_in, max(c_in // 4, 8), norm=norm), nn.Linear(max(c_in // 4, 8), 1))

    def forward(self, xyz, feat, m: int, tau: float, generator: torch.Generator | None = None):
        log_s = torch.log_softmax(self.score(feat).squeeze(-1), dim=0)  # Eq. 20, (N,)
        if self.training:
            u = torch.rand(log_s.shape, generator=generator, device=log_s.device).clamp(1e-9, 1 - 1e-9)
            z = (log_s - torch.log(-torch.log(u))) / tau  # Eq. 21
            idx = torch.sort(torch.topk(z, m).indices).values
            # straight-through weight y / stop_grad(y) computed in log space: at small tau the
            # softmax of a selected point can underflow to 0 in float32, and 0/0 is NaN
            log_y = torch.log_softmax(z, dim=0)[idx]
            out = feat[idx] * torch.exp(log_y - log_y.detach())[:, None]  # value unchanged, gradient to the scores
        else:
            idx = torch.sort(torch.topk(log_s, m).indices).values  # Eq. 22 without noise
            out = feat[idx]
        return xyz[idx], out, idx


class GlobalAttention(nn.Module):
    """Non-local self-attention on the bottleneck (Section III-B5): M_out = S M_in + M_in.

    ``norm="row"`` (default) normalises each row of M1 M2^T with a softmax (standard non-local
    block); ``norm="global"`` normalises over the whole matrix as Eq. 15 literally does (its
    output shrinks as 1/N, so it is kept as an option only).
    """

    def __init__(self, c: int, c_mid: int = 32, norm: str = "row") -> None:
        super().__init__()
        self.theta = nn.Linear(c, c_mid, bias=False)
        self.phi = nn.Linear(c, c_mid, bias=False)
        self.norm = norm

    def forward(self, m_in: torch.Tensor) -> torch.Tensor:
        scores = self.theta(m_in) @ self.phi(m_in).T / math.sqrt(self.theta.out_features)  # (N, N)
        if self.norm == "global":
            s = torch.softmax(scores.flatten(), dim=0).view_as(scores)
        else:
            s = torch.softmax(scores, dim=-1)
        return s @ m_in + m_in
