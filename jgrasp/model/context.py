"""Eq. 11, context compensation: softmax-weighted aggregation over a local k x k window.

``H(p) = Σ_{q ∈ R(p)} softmax_q(β κ_pq) E(q)`` with ``R(p)`` the ``k x k``
window centred on ``p`` (clipped at the image border: outside positions get no
weight), ``κ_pq = <Q E(p), K E(q)> / sqrt(d)`` the scaled dot product of 1x1
projections of width ``d`` (parameter ``query_key``: ``[1, 1, C, 2d]``, the
first ``d`` output channels are ``Q``), and ``β`` a learned temperature. The
operator itself is :func:`jgrasp.ops.local_attention.local_softmax_aggregate`
(XLA's ops or the native kernel, ``kernels.norm``).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from jgrasp.ops.kernels import Kernels
from jgrasp.ops.local_attention import local_softmax_aggregate

Dtype = Any


class ContextCompensation(nn.Module):
    """Eq. 11 on ``E [B, H, W, C]`` -> ``[B, H, W, C]`` (``E + H`` when ``residual``)."""

    window: int = 3
    key_reduction: int = 8
    min_key_dim: int = 8
    beta_init: float = 1.0
    residual: bool = True
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()  # resolved jgrasp.ops.kernels (conv; GroupNorm and Eq. 11)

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
        h = local_softmax_aggregate(query, key, x, self.window, beta, impl=self.kernels.norm)
        return x + h if self.residual else h
