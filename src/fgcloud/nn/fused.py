"""FG-Conv at inference on the CPU as one compiled loop over the centre points (numba).

The torch FG-Conv (``nn.layers.FGConv._rows``) is a chain of gathers, batched products and
softmaxes over (N, K, .) tensors; with the few channels of FG-Net's first levels (4 in, K = 16,
7 kernel points) most of its time is memory traffic and small-matrix overhead, not arithmetic.
Here every centre point's neighbourhood is computed in one pass held in a few hundred floats of
scratch: the neighbour vectors P_k, the PFM weights z (Eq. 3-4), the kernel correlations (Eq. 6),
the factorised GCM features F2_k (Eq. 7), the attention scores and softmax (Eq. 8) and the two
reductions f^h (mean over k) and f^a (attention-weighted sum); the output is f^b = f^h + f^a * f^h,
the input of the layer's closing MLP, which stays in torch (one matrix product over all rows).

It computes what the torch layer computes, in float32, with two differences of rounding only: the
neighbour-to-kernel distances are taken directly (torch expands |a - b|^2), and F2_k is formed
literally ((C_k A + a) * (P_k B)) instead of through the closed-form moments. Labels agree with the
torch forward (tests/nn/test_fused.py). Used for the default layer configuration (PFM, factorised
GCM with deformation, attentive gating) under ``torch.inference_mode`` on CPU tensors; training,
other configurations, ``torch.compile`` and exports keep the torch layer.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fgcloud._threads import split


def supported(conv) -> bool:
    """Whether ``conv`` (an ``FGConv``) is of the configuration this kernel computes."""
    spec = conv.spec
    return (spec.use_pfm and spec.use_gcm and spec.use_ag and spec.gcm_mode == "factorized"
            and spec.deform and conv.offset is not None and conv.closed_form)


def fgconv_pre_mlp(conv, xyz, feat, nbr, radius: float):
    """f^b (N, f_int) of ``conv`` for the centre points of ``nbr`` (N, K): what its MLP takes. torch float32."""
    import torch

    spec = conv.spec
    feat = feat.detach().float().contiguous()
    c = feat.shape[1]
    w_ker = conv.w_ker.weight.float()  # (c_mid, p)
    # per-point parts gathered in the loop: the feature part of P_k B, and the deformed kernel of each centre
    feat_b = (feat @ w_ker[:, 3:].t()).contiguous()  # (N, c_mid)
    kernel = (conv.kernel[None] + conv.offset(feat).view(len(feat), -1, 3)).contiguous()  # (N, Ns, 3)
    out = np.empty((len(nbr), 2 * (3 + c) + w_ker.shape[0]), np.float32)
    args = (xyz.float().contiguous().numpy(), feat.numpy(), nbr.contiguous().numpy(), np.float32(1.0 / radius),
            conv.w1.weight.float().contiguous().numpy(), conv.w1.bias.float().contiguous().numpy(),
            kernel.numpy(), conv.kernel_gain.weight.float().t().contiguous().numpy(),
            conv.kernel_gain.bias.float().contiguous().numpy(), w_ker[:, :3].t().contiguous().numpy(),
            feat_b.numpy(), conv.w2.weight[0].float().contiguous().numpy(),
            np.float32(1.0 / (spec.m_const * spec.sigma**2)), out)
    split(_kernel, len(nbr), *args)
    return torch.from_numpy(out)


def pool_max(feat, idx):
    """``feat[idx].max(dim=1).values`` without the (M, K, C) gather: the IDS pooling at inference. torch (M, C)."""
    import torch

    out = np.empty((len(idx), feat.shape[1]), np.float32)
    split(_pool_max, len(idx), feat.detach().float().contiguous().numpy(), idx.contiguous().numpy(), out)
    return torch.from_numpy(out)


@njit(nogil=True, cache=True)
def _pool_max(lo, hi, feat, idx, out):  # pragma: no cover - compiled
    k = idx.shape[1]
    c = feat.shape[1]
    for i in range(lo, hi):
        first = idx[i, 0]
        for q in range(c):
            out[i, q] = feat[first, q]
        for j in range(1, k):
            row = idx[i, j]
            for q in range(c):
                v = feat[row, q]
                if v > out[i, q] or v != v:  # NaN propagates, as torch's max
                    out[i, q] = v


@njit(nogil=True, fastmath=True, error_model="numpy", cache=True)
def _kernel(lo, hi, xyz, feat, nbr, inv_r, w1, b1, kern, gain_a, gain_b, bx, feat_b, w2, inv_s2, out):  # pragma: no cover
    k = nbr.shape[1]
    c = feat.shape[1]
    p = 3 + c
    ns = kern.shape[1]
    cm = gain_a.shape[1]
    inv_ns = np.float32(1.0 / ns)
    inv_k = np.float32(1.0 / k)
    eps = np.float32(1e-6)
    w1t = np.ascontiguousarray(w1.T)
    # scratch for the rows lo..hi of this thread
    pk = np.empty((p, k), np.float32)
    fb = np.empty((cm, k), np.float32)
    f2 = np.empty((cm, k), np.float32)
    corr = np.empty((ns, k), np.float32)
    acc = np.empty(k, np.float32)
    dot = np.empty(k, np.float32)
    sq = np.empty(k, np.float32)
    g = np.empty(k, np.float32)
    z = np.empty(k, np.float32)
    sc = np.empty(k, np.float32)
    nb = np.empty(k, np.int64)
    for i in range(lo, hi):
        for j in range(k):
            nb[j] = nbr[i, j]
        for q in range(3):
            xi = xyz[i, q]
            for j in range(k):
                pk[q, j] = (xyz[nb[j], q] - xi) * inv_r
        for q in range(c):
            for j in range(k):
                pk[3 + q, j] = feat[nb[j], q]
        for q in range(cm):
            for j in range(k):
                fb[q, j] = feat_b[nb[j], q]
        # Eq. 3: cosine of P_k and the centre's [0, f_i]
        sq_i = np.float32(0.0)
        for q in range(c):
            sq_i += feat[i, q] * feat[i, q]
        norm_i = max(math.sqrt(sq_i), eps)
        for j in range(k):
            dot[j] = np.float32(0.0)
            sq[j] = pk[0, j] * pk[0, j] + pk[1, j] * pk[1, j] + pk[2, j] * pk[2, j]
        for q in range(c):
            fi = feat[i, q]
            for j in range(k):
                v = pk[3 + q, j]
                dot[j] += v * fi
                sq[j] += v * v
        for j in range(k):
            g[j] = dot[j] / (max(math.sqrt(sq[j]), eps) * norm_i)
        # Eq. 6: correlation of each neighbour with each (deformed) kernel point
        for s in range(ns):
            kx = kern[i, s, 0]
            ky = kern[i, s, 1]
            kz = kern[i, s, 2]
            for j in range(k):
                dx = pk[0, j] - kx
                dy = pk[1, j] - ky
                dz = pk[2, j] - kz
                corr[s, j] = -(dx * dx + dy * dy + dz * dz) * inv_s2
        for s in range(ns):
            for j in range(k):
                corr[s, j] = math.exp(corr[s, j]) * inv_ns
        # Eq. 7, factorised: F2_k = (C_k A + a) * (P_k B)
        for q in range(cm):
            for j in range(k):
                acc[j] = gain_b[q]
            for s in range(ns):
                a = gain_a[s, q]
                for j in range(k):
                    acc[j] += a * corr[s, j]
            b0 = bx[0, q]
            b1_ = bx[1, q]
            b2 = bx[2, q]
            for j in range(k):
                f2[q, j] = acc[j] * (fb[q, j] + pk[0, j] * b0 + pk[1, j] * b1_ + pk[2, j] * b2)
        # Eq. 4: z = softmax(W1 g + b1) over the neighbours
        for j in range(k):
            z[j] = b1[j]
        for t in range(k):
            gt = g[t]
            for j in range(k):
                z[j] += w1t[t, j] * gt
        _softmax(z, k)
        # Eq. 8: one score per neighbour over F^i_k = [z_k P_k, P_k, F2_k], softmax over k
        for j in range(k):
            sc[j] = np.float32(0.0)
        for q in range(p):
            wa = w2[q]
            wb = w2[p + q]
            for j in range(k):
                sc[j] += pk[q, j] * (wa * z[j] + wb)
        for q in range(cm):
            w = w2[2 * p + q]
            for j in range(k):
                sc[j] += f2[q, j] * w
        _softmax(sc, k)
        # f^h = mean_k F^i_k, f^a = sum_k alpha_k F^i_k, f^b = f^h + f^a * f^h
        for q in range(p):
            h1 = np.float32(0.0)
            h2 = np.float32(0.0)
            a1 = np.float32(0.0)
            a2 = np.float32(0.0)
            for j in range(k):
                v = pk[q, j]
                h1 += z[j] * v
                h2 += v
                a1 += sc[j] * z[j] * v
                a2 += sc[j] * v
            h1 *= inv_k
            h2 *= inv_k
            out[i, q] = h1 + a1 * h1
            out[i, p + q] = h2 + a2 * h2
        for q in range(cm):
            h = np.float32(0.0)
            a = np.float32(0.0)
            for j in range(k):
                v = f2[q, j]
                h += v
                a += sc[j] * v
            h *= inv_k
            out[i, 2 * p + q] = h + a * h


@njit(inline="always", fastmath=True, error_model="numpy")
def _softmax(x, k):  # pragma: no cover - compiled
    top = x[0]
    for j in range(1, k):
        top = max(top, x[j])
    total = np.float32(0.0)
    for j in range(k):
        x[j] = math.exp(x[j] - top)
        total += x[j]
    for j in range(k):
        x[j] /= total
