"""Eq. 10, gradient-enhanced features: ``E = F + γ1 ∇x F + γ2 ∇y F``."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any


def finite_difference(x, axis: int):
    """``np.gradient`` along ``axis`` by slicing: central differences inside, one-sided at the ends.

    Unit spacing (one cell). A single sample has no variation: its gradient is 0
    (the stride-32 map of a 32-pixel input). Slices and a concatenate are cheaper
    on XLA:CPU than a depthwise conv.
    """
    n = x.shape[axis]
    if n == 1:
        return jnp.zeros_like(x)

    def take(start, stop):
        return jax.lax.slice_in_dim(x, start, stop, axis=axis)

    first = take(1, 2) - take(0, 1)
    last = take(n - 1, n) - take(n - 2, n - 1)
    if n == 2:
        return jnp.concatenate([first, last], axis=axis)
    inner = (take(2, n) - take(0, n - 2)) * 0.5
    return jnp.concatenate([first, inner, last], axis=axis)


def spatial_gradients(x):
    """``[B, H, W, C] -> (∇x, ∇y)``, each ``[B, H, W, C]``; x runs along W, y along H (down)."""
    return finite_difference(x, axis=2), finite_difference(x, axis=1)


class GradientEnhance(nn.Module):
    """Eq. 10 with learned per-channel ``γ1, γ2`` (initialised to ``gamma_init``).

    Shape-preserving.
    """

    gamma_init: float = 0.1

    @nn.compact
    def __call__(self, x):
        channels = x.shape[-1]
        init = nn.initializers.constant(self.gamma_init)
        gamma_x = self.param("gamma_x", init, (channels,), jnp.float32)
        gamma_y = self.param("gamma_y", init, (channels,), jnp.float32)
        gx, gy = spatial_gradients(x)
        return x + gamma_x.astype(x.dtype) * gx + gamma_y.astype(x.dtype) * gy
