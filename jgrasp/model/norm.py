"""``GroupNorm`` (+ SiLU) as a flax module: ``flax.linen.GroupNorm``'s parameters and result,
on the kernels of :func:`jgrasp.ops.group_norm.group_norm`."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from jgrasp.ops import group_norm as group_norm_lib

Dtype = Any


class GroupNorm(nn.Module):
    """``flax.linen.GroupNorm`` (parameters ``scale``, ``bias`` [C], ε = 1e-6), SiLU after it
    when ``act``: ``[B, H, W, C] -> [B, H, W, C]`` in ``dtype``.

    ``(x - μ_g) / sqrt(σ²_g + ε) · scale + bias`` with ``μ_g``, ``σ²_g = E[x²] − μ_g²`` over
    the ``H, W`` and ``C / num_groups`` channels of each group, in float32.
    """

    num_groups: int
    epsilon: float = 1e-6
    act: bool = False
    dtype: Dtype = jnp.float32
    impl: str = "xla"  # resolved jgrasp.ops.group_norm impl: "xla" | "native"

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        if x.ndim != 4 or c % self.num_groups:
            raise ValueError(
                f"GroupNorm wants [B, H, W, C] with C divisible by {self.num_groups}, got {x.shape}"
            )
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        return group_norm_lib.group_norm(
            x.astype(self.dtype), scale, bias, self.num_groups, self.epsilon, self.act, self.impl
        )
