"""CSP backbone (YOLOv5 v6 layout, GroupNorm instead of BatchNorm) with outputs at strides 8/16/32.

Layer list for base widths ``(64, 128, 256, 512, 1024)`` and depths
``(3, 6, 9, 3)``, both scaled by the variant's multipliers::

    stem   Conv 6x6 s2            -> stride 2
    Conv 3x3 s2, C3 x 3           -> stride 4
    Conv 3x3 s2, C3 x 6           -> stride 8   (output X_1)
    Conv 3x3 s2, C3 x 9           -> stride 16  (output X_2)
    Conv 3x3 s2, C3 x 3, SPPF     -> stride 32  (output X_3)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from jgrasp.model.layers import ConvNormAct, norm_groups
from jgrasp.model.norm import GroupNorm
from jgrasp.ops.kernels import Kernels
from jgrasp.ops.pool import max_pool_same

Dtype = Any


class Bottleneck(nn.Module):
    """1x1 then 3x3 ConvNormAct, with a residual when ``shortcut`` (widths equal)."""

    features: int
    shortcut: bool = True
    groups: int = 16
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()  # resolved jgrasp.ops.kernels (conv, GroupNorm)

    @nn.compact
    def __call__(self, x):
        kw = dict(groups=self.groups, dtype=self.dtype, kernels=self.kernels)
        y = ConvNormAct(self.features, 1, name="cv1", **kw)(x)
        y = ConvNormAct(self.features, 3, name="cv2", **kw)(y)
        return x + y if self.shortcut and x.shape[-1] == self.features else y


class C3(nn.Module):
    """CSP bottleneck with three convolutions: ``[B, H, W, Cin] -> [B, H, W, features]``."""

    features: int
    depth: int = 1
    shortcut: bool = True
    groups: int = 16
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()  # resolved jgrasp.ops.kernels (conv, GroupNorm)

    @nn.compact
    def __call__(self, x):
        hidden = self.features // 2
        # YOLOv5's cv1 and cv2 (two 1x1 ConvNormAct of x) as one conv to 2·hidden channels: the
        # doubled group count keeps every group inside one half, so it is the same function with
        # one conv and one norm less to compile and run.
        ab = ConvNormAct(
            2 * hidden,
            1,
            groups=2 * norm_groups(hidden, self.groups),
            dtype=self.dtype,
            kernels=self.kernels,
            name="cv12",
        )(x)
        a, b = ab[..., :hidden], ab[..., hidden:]
        for i in range(self.depth):
            a = Bottleneck(
                hidden,
                self.shortcut,
                self.groups,
                self.dtype,
                self.kernels,
                name=f"m{i}",
            )(a)
        return ConvNormAct(
            self.features,
            1,
            groups=self.groups,
            dtype=self.dtype,
            kernels=self.kernels,
            name="cv3",
        )(jnp.concatenate([a, b], axis=-1))


class SPPF(nn.Module):
    """Spatial pyramid pooling, fast: three chained 5x5 max-pools, concatenated.

    The pools are :func:`jgrasp.ops.pool.max_pool_same` (XLA:CPU runs the gradient of
    ``nn.max_pool`` through a serial scatter).
    """

    features: int
    groups: int = 16
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()  # resolved jgrasp.ops.kernels (conv, GroupNorm)

    @nn.compact
    def __call__(self, x):
        hidden = x.shape[-1] // 2
        x = ConvNormAct(
            hidden, 1, groups=self.groups, dtype=self.dtype, kernels=self.kernels, name="cv1"
        )(x)
        pools = [x]
        for _ in range(3):
            pools.append(max_pool_same(pools[-1], 5))
        return ConvNormAct(
            self.features,
            1,
            groups=self.groups,
            dtype=self.dtype,
            kernels=self.kernels,
            name="cv2",
        )(jnp.concatenate(pools, axis=-1))


class CSPBackbone(nn.Module):
    """CSP backbone: ``[B, S, S, C_in]`` -> ``(X_1, X_2, X_3)`` at strides 8, 16 and 32.

    ``X_1 [B, S/8, S/8, w2]``, ``X_2 [B, S/16, S/16, w3]``, ``X_3 [B, S/32, S/32, w4]``.
    ``widths``: five already-scaled widths (stem, strides 4, 8, 16, 32);
    ``depths``: four already-scaled C3 repeats (strides 4, 8, 16, 32).
    """

    widths: Sequence[int]
    depths: Sequence[int]
    groups: int = 16
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()  # resolved jgrasp.ops.kernels (conv, GroupNorm)

    @nn.compact
    def __call__(self, x):
        kw = dict(groups=self.groups, dtype=self.dtype, kernels=self.kernels)
        # 6x6 stride-2 stem, padding 2: S -> S/2 exactly.
        x = nn.Conv(
            self.widths[0],
            (6, 6),
            strides=(2, 2),
            padding=((2, 2), (2, 2)),
            use_bias=False,
            dtype=self.dtype,
            conv_general_dilated=self.kernels.conv_general_dilated(),
            name="stem_conv",
        )(x)
        x = GroupNorm(
            norm_groups(self.widths[0], self.groups),
            act=True,
            dtype=self.dtype,
            impl=self.kernels.norm,
            name="stem_norm",
        )(x)
        outputs = []
        for stage, (width, depth) in enumerate(zip(self.widths[1:], self.depths, strict=True)):
            x = ConvNormAct(width, 3, stride=2, name=f"down{stage}", **kw)(x)
            x = C3(width, depth, shortcut=True, name=f"c3_{stage}", **kw)(x)
            if stage == len(self.depths) - 1:
                x = SPPF(width, name="sppf", **kw)(x)
            if stage >= 1:
                outputs.append(x)
        return tuple(outputs)
