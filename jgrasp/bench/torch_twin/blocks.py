"""The twin's blocks, one per block of :mod:`jgrasp.model`, in NCHW (``[B, C, H, W]``).

Each class mirrors the flax module of the same name and keeps its parameter
names (``conv``, ``norm``, ``cv12``, ``m0``, ``psi0_1``, ...), so that
:mod:`jgrasp.bench.torch_twin.convert` maps a flax path to a torch key by
renaming leaves only. Initialisation is torch's default: the weights come from
our parameter tree through the converter.

GroupNorm uses flax's ``epsilon = 1e-6`` (torch's default is 1e-5).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from jgrasp.model.fusion import neighbours
from jgrasp.model.layers import norm_groups
from jgrasp.model.rotation import rotation_bank

GN_EPS = 1e-6  # flax.linen.GroupNorm's default epsilon


def group_norm(channels: int, groups: int) -> nn.GroupNorm:
    """GroupNorm with ``gcd(channels, groups)`` groups, as our ``ConvNormAct`` has."""
    return nn.GroupNorm(norm_groups(channels, groups), channels, eps=GN_EPS)


class ConvNormAct(nn.Module):
    """Conv (no bias) + GroupNorm + SiLU: ``[B, Cin, H, W] -> [B, features, H/s, W/s]``."""

    def __init__(self, cin, features, kernel=1, stride=1, groups=16, act=True):
        super().__init__()
        self.conv = nn.Conv2d(cin, features, kernel, stride, kernel // 2, bias=False)
        self.norm = group_norm(features, groups)
        self.act = act

    def forward(self, x):
        x = self.norm(self.conv(x))
        return F.silu(x) if self.act else x


class Bottleneck(nn.Module):
    """1x1 then 3x3 ConvNormAct, residual when ``shortcut`` (widths equal)."""

    def __init__(self, features, shortcut=True, groups=16):
        super().__init__()
        self.cv1 = ConvNormAct(features, features, 1, groups=groups)
        self.cv2 = ConvNormAct(features, features, 3, groups=groups)
        self.shortcut = shortcut

    def forward(self, x):
        y = self.cv2(self.cv1(x))
        return x + y if self.shortcut else y


class C3(nn.Module):
    """CSP bottleneck: ``[B, Cin, H, W] -> [B, features, H, W]`` (cv1 and cv2 as one ``cv12``)."""

    def __init__(self, cin, features, depth=1, shortcut=True, groups=16):
        super().__init__()
        self.hidden = hidden = features // 2
        self.cv12 = ConvNormAct(cin, 2 * hidden, 1, groups=2 * norm_groups(hidden, groups))
        self.blocks = [f"m{i}" for i in range(depth)]
        for name in self.blocks:
            self.add_module(name, Bottleneck(hidden, shortcut, groups))
        self.cv3 = ConvNormAct(2 * hidden, features, 1, groups=groups)

    def forward(self, x):
        a, b = torch.split(self.cv12(x), self.hidden, dim=1)
        for name in self.blocks:
            a = getattr(self, name)(a)
        return self.cv3(torch.cat([a, b], dim=1))


class SPPF(nn.Module):
    """Three chained 5x5 stride-1 max-pools (``-inf`` padding, as flax's "SAME"), concatenated."""

    def __init__(self, cin, features, groups=16):
        super().__init__()
        hidden = cin // 2
        self.cv1 = ConvNormAct(cin, hidden, 1, groups=groups)
        self.cv2 = ConvNormAct(4 * hidden, features, 1, groups=groups)

    def forward(self, x):
        pools = [self.cv1(x)]
        for _ in range(3):
            pools.append(F.max_pool2d(pools[-1], 5, 1, 2))
        return self.cv2(torch.cat(pools, dim=1))


class CSPBackbone(nn.Module):
    """``[B, Cin, S, S]`` -> ``(X_1, X_2, X_3)`` at strides 8, 16, 32 (widths ``widths[2:]``)."""

    def __init__(self, cin, widths, depths, groups=16):
        super().__init__()
        self.stem_conv = nn.Conv2d(cin, widths[0], 6, 2, 2, bias=False)
        self.stem_norm = group_norm(widths[0], groups)
        self.stages = []
        for stage, (width, depth) in enumerate(zip(widths[1:], depths, strict=True)):
            self.add_module(f"down{stage}", ConvNormAct(widths[stage], width, 3, 2, groups))
            self.add_module(f"c3_{stage}", C3(width, width, depth, True, groups))
            self.stages.append((f"down{stage}", f"c3_{stage}"))
        self.sppf = SPPF(widths[-1], widths[-1], groups)

    def forward(self, x):
        x = F.silu(self.stem_norm(self.stem_conv(x)))
        outputs = []
        for stage, (down, c3) in enumerate(self.stages):
            x = getattr(self, c3)(getattr(self, down)(x))
            if stage == len(self.stages) - 1:
                x = self.sppf(x)
            if stage >= 1:
                outputs.append(x)
        return outputs


class ScaleCoding(nn.Module):
    """Eq. 5: ``F_l = φ(W3x3 * X_l) + Up(W1x1 * X_{l+1})``; ``lateral=False``: projection only."""

    def __init__(self, cins, widths, lateral=True, groups=16):
        super().__init__()
        self.levels = len(widths)
        self.lateral = lateral
        for level, (cin, width) in enumerate(zip(cins, widths, strict=True)):
            self.add_module(f"proj{level}", ConvNormAct(cin, width, 3, groups=groups))
            if lateral and level + 1 < self.levels:
                self.add_module(f"lateral{level}", nn.Conv2d(cins[level + 1], width, 1, bias=False))

    def forward(self, features):
        outputs = []
        for level, x in enumerate(features):
            f = getattr(self, f"proj{level}")(x)
            if self.lateral and level + 1 < self.levels:
                coarser = features[level + 1]
                up = getattr(self, f"lateral{level}")(coarser)
                f = f + F.interpolate(up, scale_factor=x.shape[2] // coarser.shape[2])
            outputs.append(f)
        return outputs


class ChannelAttention(nn.Module):
    """Eq. 6: ``F · σ(W2 δ(W1 GAP F) + W2 δ(W1 GMP F))``, hidden width ``max(C / r, 8)``."""

    def __init__(self, channels, reduction=16, min_hidden=8):
        super().__init__()
        hidden = max(channels // reduction, min_hidden)
        self.w1 = nn.Linear(channels, hidden)
        self.w2 = nn.Linear(hidden, channels)

    def forward(self, x):
        both = torch.stack([x.mean(dim=(2, 3)), x.amax(dim=(2, 3))])  # [2, B, C]
        both = self.w2(F.relu(self.w1(both)))
        return x * torch.sigmoid(both[0] + both[1])[:, :, None, None].to(x.dtype)


class SpatialAttention(nn.Module):
    """Eq. 7: ``x -> (x · σ(logits), logits [B, H, W] float32)``, logits a kxk conv of mean/max."""

    def __init__(self, kernel=7):
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel, padding=kernel // 2)

    def forward(self, x):
        pooled = torch.cat([x.mean(dim=1, keepdim=True), x.amax(dim=1, keepdim=True)], dim=1)
        logits = self.conv(pooled)[:, 0].float()
        return x * torch.sigmoid(logits)[:, None].to(x.dtype), logits


class WeightedFusion(nn.Module):
    """Eq. 8: ``F̃_l = Σ_{k ∈ N(l)} softmax(α_l)_k ψ_lk(F_k)`` over ``widths`` levels."""

    def __init__(self, widths, downsample="avg_pool", groups=16):
        super().__init__()
        if downsample not in ("avg_pool", "strided_conv"):
            raise ValueError(f"model.fusion_downsample: unknown {downsample!r}")
        self.downsample = downsample
        self.levels = len(widths)
        for level, width in enumerate(widths):
            ks = neighbours(level, self.levels)
            self.register_parameter(f"alpha{level}", nn.Parameter(torch.zeros(len(ks))))
            for k in ks:
                if k == level:
                    continue
                if k < level and downsample == "strided_conv":
                    psi = ConvNormAct(widths[k], width, 3, 2 ** (level - k), groups)
                else:
                    psi = ConvNormAct(widths[k], width, 1, groups=groups)
                self.add_module(f"psi{level}_{k}", psi)

    def forward(self, features):
        outputs = []
        for level, target in enumerate(features):
            ks = neighbours(level, self.levels)
            weights = torch.softmax(getattr(self, f"alpha{level}"), dim=0)
            fused = 0.0
            for i, k in enumerate(ks):
                src = features[k]
                if k == level:
                    aligned = src
                else:
                    aligned = getattr(self, f"psi{level}_{k}")(src)
                    if k > level:
                        aligned = F.interpolate(
                            aligned, scale_factor=target.shape[2] // src.shape[2]
                        )
                    elif self.downsample == "avg_pool":
                        aligned = F.avg_pool2d(aligned, src.shape[2] // target.shape[2])
                fused = fused + weights[i].to(aligned.dtype) * aligned
            outputs.append(fused)
        return outputs


def finite_difference(x, dim: int):
    """``np.gradient`` along ``dim`` (central inside, one-sided at the ends, 0 for one sample)."""
    n = x.shape[dim]
    if n == 1:
        return torch.zeros_like(x)
    first = x.narrow(dim, 1, 1) - x.narrow(dim, 0, 1)
    last = x.narrow(dim, n - 1, 1) - x.narrow(dim, n - 2, 1)
    if n == 2:
        return torch.cat([first, last], dim=dim)
    inner = (x.narrow(dim, 2, n - 2) - x.narrow(dim, 0, n - 2)) * 0.5
    return torch.cat([first, inner, last], dim=dim)


class GradientEnhance(nn.Module):
    """Eq. 10: ``E = F + γ1 ∇x F + γ2 ∇y F`` (x along W, y along H), per-channel γ."""

    def __init__(self, channels, gamma_init=0.1):
        super().__init__()
        self.gamma_x = nn.Parameter(torch.full((channels,), float(gamma_init)))
        self.gamma_y = nn.Parameter(torch.full((channels,), float(gamma_init)))

    def forward(self, x):
        gx, gy = finite_difference(x, 3), finite_difference(x, 2)
        gamma_x = self.gamma_x.to(x.dtype)[:, None, None]
        return x + gamma_x * gx + self.gamma_y.to(x.dtype)[:, None, None] * gy


class ContextCompensation(nn.Module):
    """Eq. 11: kxk-window softmax of ``β <Q E(p), K E(q)> / sqrt(d)``; ``E + H`` if residual.

    Outside-image positions get no weight (``-inf`` logits); logits and softmax in float32.
    """

    def __init__(self, channels, window=3, key_reduction=8, beta_init=1.0, residual=True):
        super().__init__()
        if window % 2 != 1:
            raise ValueError(f"context window must be odd, got {window}")
        self.d = max(channels // key_reduction, 8)  # flax's min_key_dim
        self.query_key = nn.Conv2d(channels, 2 * self.d, 1, bias=False)
        self.beta = nn.Parameter(torch.tensor(float(beta_init)))
        self.window, self.residual = window, residual

    def forward(self, x):
        r, (h, w) = self.window // 2, x.shape[2:]
        query, key = torch.split(self.query_key(x), self.d, dim=1)
        offsets = [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]

        def shifted(t):
            padded = F.pad(t, (r, r, r, r))
            return [padded[:, :, r + dy : r + dy + h, r + dx : r + dx + w] for dy, dx in offsets]

        q = query.float()
        logits = torch.stack([(q * k.float()).sum(dim=1) for k in shifted(key)], dim=1)
        valid = torch.stack(shifted(torch.ones_like(x[:1, :1])), dim=1)[0, :, 0] > 0  # [k², H, W]
        logits = logits * (self.beta / self.d**0.5)
        logits = logits.masked_fill(~valid, float("-inf"))
        weights = torch.softmax(logits, dim=1).to(x.dtype)  # [B, k², H, W]
        out = sum(weights[:, i : i + 1] * v for i, v in enumerate(shifted(x)))
        return x + out if self.residual else out


class RotationAggregation(nn.Module):
    """Eq. 12: ``H + SiLU(GN(Σ_k ω_k conv(H, R_k W)))``; ``weight`` is W in OIHW.

    ``weights="global"``: ``ω = softmax(omega_logits)``, folded (one conv with
    ``Σ ω_k R_k W``) or explicit; ``"spatial"``: ``ω(p)`` from the 1x1 conv ``omega``.
    """

    def __init__(self, channels, orientations=8, kernel=3, weights="global", fold=True, groups=16):
        super().__init__()
        if weights not in ("global", "spatial"):
            raise ValueError(f"model.rotation_weights: unknown {weights!r}")
        self.weights, self.fold, self.k = weights, fold, kernel
        self.weight = nn.Parameter(torch.empty(channels, channels, kernel, kernel))
        nn.init.kaiming_uniform_(self.weight)
        if weights == "global":
            self.omega_logits = nn.Parameter(torch.zeros(orientations))
        else:
            self.omega = nn.Conv2d(channels, orientations, 1)
        bank = torch.tensor(rotation_bank(kernel, orientations), dtype=torch.float32)
        self.register_buffer("bank", bank, persistent=False)  # [K, k², k²]
        self.norm = group_norm(channels, groups)

    def forward(self, x):
        o, i, k = self.weight.shape[0], self.weight.shape[1], self.k
        flat = self.weight.reshape(o, i, k * k)
        pad = k // 2
        if self.weights == "global" and self.fold:
            omega = torch.softmax(self.omega_logits, dim=0)
            mixed = torch.einsum("k,kpq->pq", omega, self.bank)
            kernel = torch.einsum("pq,oiq->oip", mixed, flat).reshape(o, i, k, k)
            r = F.conv2d(x, kernel.to(x.dtype), padding=pad)
        else:
            if self.weights == "global":
                omega = torch.softmax(self.omega_logits, dim=0)[None, :, None, None]
            else:
                omega = torch.softmax(self.omega(x).float(), dim=1)  # [B, K, H, W]
            # The K rotated kernels as one convolution with K·o outputs, as ours does.
            rotated = torch.einsum("kpq,oiq->koip", self.bank, flat).reshape(-1, i, k, k)
            conv = F.conv2d(x, rotated.to(x.dtype), padding=pad)
            b, _, h, w = conv.shape
            conv = conv.reshape(b, -1, o, h, w)  # [B, K, o, H, W]
            r = (omega.to(x.dtype).unsqueeze(2) * conv).sum(dim=1)
        return x + F.silu(self.norm(r))


class GraspHead(nn.Module):
    """1x1 conv: ``[B, Cin, H, W] -> [B, H·W, C + 9]`` float32, row-major like the targets."""

    def __init__(self, cin, channels):
        super().__init__()
        self.pred = nn.Conv2d(cin, channels, 1)

    def forward(self, x):
        out = self.pred(x)
        return out.permute(0, 2, 3, 1).reshape(out.shape[0], -1, out.shape[1]).float()
