"""Eq. 8, bidirectional softmax-weighted fusion over neighbouring levels.

``F̃_l = Σ_{k ∈ N(l)} softmax_k(α_l)_k ψ_{lk}(F_k)`` with ``N(l) = {l−1, l, l+1}``
(the level itself and both neighbours that exist), so every level receives
both finer texture (bottom-up) and coarser semantics (top-down) in one pass.

``ψ_{lk}``: identity for ``k = l``; otherwise a 1x1 ConvNormAct to level
``l``'s width and a resize: nearest upsampling (``jnp.repeat``) from a coarser
level, and either 2x2 average pooling after the 1x1 conv or a strided 3x3
ConvNormAct (``downsample="strided_conv"``) from a finer level.
``α_l`` starts at zero (equal weights).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from jgrasp.model.layers import ConvNormAct, avg_pool_down, upsample_nearest
from jgrasp.ops.kernels import Kernels

Dtype = Any


def neighbours(level: int, num_levels: int) -> list[int]:
    """``N(l)``: the level and its existing neighbours, ascending."""
    return [k for k in (level - 1, level, level + 1) if 0 <= k < num_levels]


class WeightedFusion(nn.Module):
    """``(F_1, F_2, F_3)`` -> ``(F̃_1, F̃_2, F̃_3)``, shapes unchanged.

    The levels' strides must double from one level to the next.
    """

    downsample: str = "avg_pool"
    groups: int = 16
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()  # resolved jgrasp.ops.kernels (conv, GroupNorm)

    def fusion_weights(self, level: int, count: int):
        """Softmax of the learned ``α_l`` [count] (float32)."""
        alpha = self.param(f"alpha{level}", nn.initializers.zeros, (count,), jnp.float32)
        return jax.nn.softmax(alpha)

    @nn.compact
    def __call__(self, features):
        if self.downsample not in ("avg_pool", "strided_conv"):
            raise ValueError(
                "model.fusion_downsample must be 'avg_pool' or 'strided_conv', "
                f"got {self.downsample!r}"
            )
        outputs = []
        for level, target in enumerate(features):
            width = target.shape[-1]
            ks = neighbours(level, len(features))
            weights = self.fusion_weights(level, len(ks))
            self.sow(
                "intermediates", f"weights{level}", weights
            )  # inspectable with mutable=["intermediates"]
            fused = 0.0
            for i, k in enumerate(ks):
                weight = weights[i]
                src = features[k]
                kw = dict(groups=self.groups, dtype=self.dtype, kernels=self.kernels)
                if k == level:
                    aligned = src
                elif k > level:  # coarser: align channels, then upsample
                    aligned = ConvNormAct(width, 1, name=f"psi{level}_{k}", **kw)(src)
                    aligned = upsample_nearest(aligned, target.shape[1] // src.shape[1])
                elif self.downsample == "strided_conv":  # finer: strided conv
                    aligned = ConvNormAct(
                        width,
                        3,
                        stride=src.shape[1] // target.shape[1],
                        name=f"psi{level}_{k}",
                        **kw,
                    )(src)
                else:  # finer: align channels, then average-pool
                    aligned = ConvNormAct(width, 1, name=f"psi{level}_{k}", **kw)(src)
                    aligned = avg_pool_down(aligned, src.shape[1] // target.shape[1])
                fused = fused + weight.astype(aligned.dtype) * aligned
            outputs.append(fused)
        return tuple(outputs)
