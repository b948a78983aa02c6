"""Small building blocks shared by the backbone, neck and head (NHWC)."""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from jgrasp.model.norm import GroupNorm
from jgrasp.ops.kernels import Kernels

Dtype = Any


def make_divisible(x: float, divisor: int = 8) -> int:
    """Rounds a scaled width up to a multiple of ``divisor`` (YOLOv5's channel rounding)."""
    return max(divisor, int(math.ceil(x / divisor) * divisor))


def scaled_depth(n: int, depth_multiple: float) -> int:
    """Number of repeats of a block after compound scaling (at least one)."""
    return max(round(n * depth_multiple), 1) if n > 1 else n


def norm_groups(channels: int, groups: int) -> int:
    """GroupNorm groups for ``channels``: ``gcd(channels, groups)``, which divides both."""
    return math.gcd(channels, groups)


class ConvNormAct(nn.Module):
    """Conv (no bias) + GroupNorm + SiLU: the YOLOv5 ``Conv`` with GroupNorm for BatchNorm.

    ``[B, H, W, Cin] -> [B, H/stride, W/stride, features]``. Padding keeps
    ``H / stride`` exact for even sizes (``k // 2`` each side).
    """

    features: int
    kernel: int = 1
    stride: int = 1
    groups: int = 16
    act: bool = True
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()  # resolved jgrasp.ops.kernels (conv, GroupNorm)

    @nn.compact
    def __call__(self, x):
        pad = self.kernel // 2
        x = nn.Conv(
            self.features,
            (self.kernel, self.kernel),
            strides=(self.stride, self.stride),
            padding=((pad, pad), (pad, pad)),
            use_bias=False,
            dtype=self.dtype,
            conv_general_dilated=self.kernels.conv_general_dilated(),
            name="conv",
        )(x)
        return GroupNorm(
            norm_groups(self.features, self.groups),
            act=self.act,
            dtype=self.dtype,
            impl=self.kernels.norm,
            name="norm",
        )(x)


def upsample_nearest(x, factor: int):
    """Nearest-neighbour upsampling ``[B, H, W, C] -> [B, fH, fW, C]`` by ``jnp.repeat``.

    Exact, and lowers to a broadcast rather than the gather of ``jax.image.resize``.
    """
    if factor == 1:
        return x
    return jnp.repeat(jnp.repeat(x, factor, axis=1), factor, axis=2)


def avg_pool_down(x, factor: int):
    """Mean over disjoint ``factor x factor`` blocks: ``[B, H, W, C] -> [B, H/f, W/f, C]``."""
    if factor == 1:
        return x
    b, h, w, c = x.shape
    return x.reshape(b, h // factor, factor, w // factor, factor, c).mean(axis=(2, 4))
