"""Eq. 6 channel attention and Eq. 7 spatial attention (CBAM-style), NHWC."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from jgrasp.ops.kernels import Kernels

Dtype = Any


class ChannelAttention(nn.Module):
    """Eq. 6: ``C = σ(W2 δ(W1 GAP(F)) + W2 δ(W1 GMP(F)))``; returns ``F · C``.

    ``F [B, H, W, C] -> [B, H, W, C]``; the MLP (``W1``: C -> hidden, ReLU,
    ``W2``: hidden -> C) is shared by the average- and max-pooled branches.
    """

    reduction: int = 16
    min_hidden: int = 8
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        channels = x.shape[-1]
        hidden = max(channels // self.reduction, self.min_hidden)
        w1 = nn.Dense(hidden, dtype=self.dtype, name="w1")
        w2 = nn.Dense(channels, dtype=self.dtype, name="w2")

        gap = jnp.mean(x, axis=(1, 2))
        gmp = jnp.max(x, axis=(1, 2))
        # Both pooled vectors through the shared MLP as one [2, B, C] batch: half the matmuls.
        both = w2(nn.relu(w1(jnp.stack([gap, gmp]))))
        weights = nn.sigmoid(both[0] + both[1])  # [B, C]
        return x * weights[:, None, None, :].astype(x.dtype)


class SpatialAttention(nn.Module):
    """Eq. 7: ``S = σ(f7x7([mean_c F; max_c F]))``.

    ``F [B, H, W, C] -> (F · S [B, H, W, C], logits [B, H, W] float32)``; the
    map ``S = sigmoid(logits)`` is what ``L_att`` supervises, the logits are
    returned so the loss can use a numerically stable BCE.
    """

    kernel: int = 7
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()  # resolved jgrasp.ops.kernels (conv, GroupNorm)

    @nn.compact
    def __call__(self, x):
        pooled = jnp.concatenate(
            [jnp.mean(x, axis=-1, keepdims=True), jnp.max(x, axis=-1, keepdims=True)], axis=-1
        )
        pad = self.kernel // 2
        logits = nn.Conv(
            1,
            (self.kernel, self.kernel),
            padding=((pad, pad), (pad, pad)),
            dtype=self.dtype,
            conv_general_dilated=self.kernels.conv_general_dilated(),
            name="conv",
        )(pooled)[..., 0]
        logits = logits.astype(jnp.float32)
        return x * nn.sigmoid(logits)[..., None].astype(x.dtype), logits
