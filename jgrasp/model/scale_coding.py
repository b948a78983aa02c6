"""Eq. 5, scale coding: ``F_l = φ(W3x3 * X_l + b) + Up(W1x1 * X_{l+1})``.

Each level's backbone feature is projected by a 3x3 conv to the neck width of
the level and receives the 1x1-projected feature of the next coarser level,
upsampled by nearest neighbour (``jnp.repeat``). As in the equation the lateral
comes from the coarser *backbone* feature ``X_{l+1}``, not from ``F_{l+1}``,
so the three levels are independent (no sequential top-down chain).

φ is GroupNorm + SiLU (the normalisation stands in for the bias ``b`` and
keeps the sum well scaled). With ``lateral=False`` the module reduces to the
3x3 projection: the baseline keeps it, only the lateral parameters go.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from jgrasp.model.layers import ConvNormAct, upsample_nearest
from jgrasp.ops.kernels import Kernels

Dtype = Any


class ScaleCoding(nn.Module):
    """Backbone ``(X_1, X_2, X_3)`` (strides 8/16/32) -> ``(F_1, F_2, F_3)`` of ``widths``."""

    widths: Sequence[int]
    lateral: bool = True
    groups: int = 16
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()  # resolved jgrasp.ops.kernels (conv, GroupNorm)

    @nn.compact
    def __call__(self, features):
        outputs = []
        for level, (x, width) in enumerate(zip(features, self.widths, strict=True)):
            f = ConvNormAct(
                width,
                3,
                groups=self.groups,
                dtype=self.dtype,
                kernels=self.kernels,
                name=f"proj{level}",
            )(x)
            if self.lateral and level + 1 < len(features):
                coarser = features[level + 1]
                up = nn.Conv(
                    width,
                    (1, 1),
                    use_bias=False,
                    dtype=self.dtype,
                    conv_general_dilated=self.kernels.conv_general_dilated(),
                    name=f"lateral{level}",
                )(coarser)
                f = f + upsample_nearest(up, x.shape[1] // coarser.shape[1])
            outputs.append(f)
        return tuple(outputs)
