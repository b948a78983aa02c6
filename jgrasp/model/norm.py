"""GroupNorm (+ SiLU) over NHWC with a hand-written gradient: ``flax.linen.GroupNorm``'s
parameters and result, in the passes XLA:CPU runs fast.

Forward: per-channel means of ``x`` and ``x²`` over ``H, W`` (channels stay minor),
then the tiny group means, then one per-channel multiply-add (and SiLU). Backward:
one pass for the per-channel sums of ``dz`` and ``dz · x``, one for
``dx = a·dz + b·x + c`` with per-channel ``a, b, c``. Autodiff of the same forward
makes XLA:CPU reduce ``[B, H·W, G, C/G]`` over non-minor axes and stack several
passes over the activation: this is the largest non-convolution cost of the
train step (``make bench-profile``).
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any


def silu(x):
    """SiLU ``x · σ(x)``, with ``σ(x) = (1 + tanh(x / 2)) / 2`` (the same function).

    XLA:CPU's ``logistic`` inside a fusion runs several times slower than its
    vectorised ``tanh``.
    """
    return x * (0.5 + 0.5 * jnp.tanh(0.5 * x))


def _sigmoid(z):
    return 0.5 + 0.5 * jnp.tanh(0.5 * z)


def _stats(xf, scale, bias, groups: int, eps: float):
    """``xf [B, P, C]`` float32 -> per-channel ``a, shift [B, 1, C]`` and per-group ``μ, 1/σ``."""
    b, p, c = xf.shape
    shape = (b, groups, c // groups)
    mean = jnp.mean(jnp.mean(xf, axis=1).reshape(shape), axis=-1, keepdims=True)  # [B, G, 1]
    msq = jnp.mean(jnp.mean(jnp.square(xf), axis=1).reshape(shape), axis=-1, keepdims=True)
    inv = jax.lax.rsqrt(jnp.maximum(msq - mean**2, 0.0) + eps)
    g_scale = inv * scale.reshape(shape[1:])  # [B, G, C/G]
    a = g_scale.reshape(b, 1, c)
    shift = (bias.reshape(shape[1:]) - mean * g_scale).reshape(b, 1, c)
    return a, shift, mean, inv


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5))
def group_norm(x, scale, bias, groups: int, eps: float = 1e-6, act: bool = False):
    """``x [B, H, W, C]`` -> GroupNorm(x)·scale + bias, then SiLU if ``act``; ``x``'s dtype.

    Statistics and arithmetic in float32; ``scale``, ``bias`` [C] float32.
    """
    return _forward(x, scale, bias, groups, eps, act)[0]


def _forward(x, scale, bias, groups, eps, act):
    b, h, w, c = x.shape
    xf = x.astype(jnp.float32).reshape(b, h * w, c)
    a, shift, mean, inv = _stats(xf, scale, bias, groups, eps)
    z = xf * a + shift
    y = silu(z) if act else z
    return y.reshape(x.shape).astype(x.dtype), (x, scale, a, shift, mean, inv)


def _backward(groups, eps, act, residuals, dy):
    del eps
    x, scale, a, shift, mean, inv = residuals
    b, h, w, c = x.shape
    p, cg = h * w, c // groups
    n = p * cg
    xf = x.astype(jnp.float32).reshape(b, p, c)
    dz = dy.astype(jnp.float32).reshape(b, p, c)
    if act:
        z = xf * a + shift
        s = _sigmoid(z)
        dz = dz * (s * (1.0 + z * (1.0 - s)))
    s_dz = jnp.sum(dz, axis=1)  # [B, C]
    s_dzx = jnp.sum(dz * xf, axis=1)
    shape = (b, groups, cg)
    mean_c = jnp.repeat(mean, cg, axis=-1).reshape(b, c)
    inv_c = jnp.repeat(inv, cg, axis=-1).reshape(b, c)
    # Σ_p dz · x̂ per channel, x̂ = (x - μ) / σ
    s_dz_xhat = inv_c * (s_dzx - mean_c * s_dz)
    d_scale = jnp.sum(s_dz_xhat, axis=0)
    d_bias = jnp.sum(s_dz, axis=0)
    # dx = (dx̂ - mean_g(dx̂) - x̂ · mean_g(dx̂ · x̂)) / σ with dx̂ = dz · scale
    m1 = jnp.sum((scale * s_dz).reshape(shape), axis=-1, keepdims=True) / n  # [B, G, 1]
    m2 = jnp.sum((scale * s_dz_xhat).reshape(shape), axis=-1, keepdims=True) / n
    coef_x = jnp.repeat(-(inv**2) * m2, cg, axis=-1).reshape(b, 1, c)
    const = jnp.repeat(inv**2 * mean * m2 - inv * m1, cg, axis=-1).reshape(b, 1, c)
    dx = dz * a + xf * coef_x + const
    return dx.reshape(x.shape).astype(x.dtype), d_scale, d_bias


group_norm.defvjp(_forward, _backward)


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

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        if x.ndim != 4 or c % self.num_groups:
            raise ValueError(
                f"GroupNorm wants [B, H, W, C] with C divisible by {self.num_groups}, got {x.shape}"
            )
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        y = group_norm(x.astype(self.dtype), scale, bias, self.num_groups, self.epsilon, self.act)
        return y
