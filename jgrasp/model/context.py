"""Eq. 11, context compensation: softmax-weighted aggregation over a local k x k window.

``H(p) = Σ_{q ∈ R(p)} softmax_q(β κ_pq) E(q)`` with ``R(p)`` the ``k x k``
window centred on ``p`` (clipped at the image border: outside positions get no
weight), ``κ_pq = <Q E(p), K E(q)> / sqrt(d)`` the scaled dot product of 1x1
projections of width ``d`` (parameter ``query_key``: ``[1, 1, C, 2d]``, the
first ``d`` output channels are ``Q``), and ``β`` a learned temperature.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jgrasp.ops.kernels import Kernels

Dtype = Any


def _window_offsets(window: int) -> list[tuple[int, int]]:
    r = window // 2
    return [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]


def _shifted_views(x, offsets, r: int):
    """``x [B, H, W, C]`` zero-padded once by ``r`` and read at ``(y + dy, x + dx)`` per offset.

    Static slices of one padded array: cheaper to compile and run than one pad per shift.
    """
    h, w = x.shape[1], x.shape[2]
    padded = jnp.pad(x, ((0, 0), (r, r), (r, r), (0, 0)))
    return [padded[:, r + dy : r + dy + h, r + dx : r + dx + w] for dy, dx in offsets]


def _window_validity(h: int, w: int, offsets) -> np.ndarray:
    """``[H, W, k²]`` bool: whether ``(y + dy, x + dx)`` lies inside the image (static)."""
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    return np.stack(
        [(yy + dy >= 0) & (yy + dy < h) & (xx + dx >= 0) & (xx + dx < w) for dy, dx in offsets],
        axis=-1,
    )


def local_softmax_aggregate(query, key, value, window: int, beta):
    """The pure Eq. 11 operator.

    Args:
      query, key: ``[B, H, W, d]``; ``κ_pq = <query_p, key_q> / sqrt(d)``.
      value: ``[B, H, W, C]`` (the features ``E`` being aggregated).
      window: odd ``k``.
      beta: scalar temperature.

    Returns ``[B, H, W, C]`` in ``value``'s dtype; logits and softmax in float32.
    """
    if window % 2 != 1:
        raise ValueError(f"context window must be odd, got {window}")
    r = window // 2
    h, w = value.shape[1], value.shape[2]
    offsets = _window_offsets(window)
    scale = 1.0 / np.sqrt(query.shape[-1])
    q = query.astype(jnp.float32)
    logits = jnp.stack(
        [jnp.sum(q * k.astype(jnp.float32), axis=-1) for k in _shifted_views(key, offsets, r)],
        axis=-1,
    )  # [B, H, W, k²]
    logits = jnp.where(_window_validity(h, w, offsets), logits * (scale * beta), -jnp.inf)
    weights = jax.nn.softmax(logits, axis=-1).astype(value.dtype)
    out = jnp.zeros_like(value)
    for i, v in enumerate(_shifted_views(value, offsets, r)):
        out = out + weights[..., i : i + 1] * v
    return out


class ContextCompensation(nn.Module):
    """Eq. 11 on ``E [B, H, W, C]`` -> ``[B, H, W, C]`` (``E + H`` when ``residual``)."""

    window: int = 3
    key_reduction: int = 8
    min_key_dim: int = 8
    beta_init: float = 1.0
    residual: bool = True
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()  # resolved jgrasp.ops.kernels (conv, GroupNorm)

    @nn.compact
    def __call__(self, x):
        d = max(x.shape[-1] // self.key_reduction, self.min_key_dim)
        # Q and K as one 1x1 conv to 2d channels (query first): one conv less to compile and run.
        qk = nn.Conv(
            2 * d,
            (1, 1),
            use_bias=False,
            dtype=self.dtype,
            conv_general_dilated=self.kernels.conv_general_dilated(),
            name="query_key",
        )(x)
        query, key = qk[..., :d], qk[..., d:]
        beta = self.param("beta", nn.initializers.constant(self.beta_init), (), jnp.float32)
        h = local_softmax_aggregate(query, key, x, self.window, beta)
        return x + h if self.residual else h
