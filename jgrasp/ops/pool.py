"""Max-pooling at stride 1 with SAME padding, as running maxima of static slices.

:func:`max_pool_same` equals ``flax.linen.max_pool(x, (k, k), (1, 1), "SAME")`` in value. Its
gradient is what matters: autodiff of XLA's ``reduce_window`` max becomes a
``select-and-scatter``, which XLA:CPU runs as a variadic ``reduce_window`` that tracks the
argmax's four indices, a concatenation of them and a serial ``scatter``. Separable maxima (k
along W, then k along H: ``2(k − 1)`` elementwise maxima of shifted slices) differentiate into
selects XLA fuses with their neighbours. Where a window holds equal values the gradient is
split between them (unevenly: each ``jnp.maximum`` halves it at a tie) instead of going to the
first: another valid subgradient. Where the equal values are copies of one input element (the
plateaus a previous pool leaves, as in SPPF's chain) it reaches the same input, so the input's
gradient is flax's; where the input itself holds equal values at several positions, the two
differ.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _running_max(x, axis: int, window: int):
    """Max over ``window`` neighbours along ``axis`` (SAME placement), ``-inf`` past the border."""
    before = (window - 1) // 2
    pad = [(0, 0)] * x.ndim
    pad[axis] = (before, window - 1 - before)
    padded = jnp.pad(x, pad, constant_values=-jnp.inf)
    n = x.shape[axis]
    out = jax.lax.slice_in_dim(padded, 0, n, axis=axis)
    for i in range(1, window):
        out = jnp.maximum(out, jax.lax.slice_in_dim(padded, i, i + n, axis=axis))
    return out


def max_pool_same(x, window: int):
    """``x [B, H, W, C]`` -> ``[B, H, W, C]``: the max over the ``window x window``
    neighbourhood of each position (stride 1, SAME padding: XLA's split of ``window − 1``,
    the smaller half before)."""
    if x.ndim != 4:
        raise ValueError(f"max_pool_same wants [B, H, W, C], got shape {x.shape}")
    return _running_max(_running_max(x, 1, window), 2, window)
