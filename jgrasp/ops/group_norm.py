"""The model's one GroupNorm (+ SiLU) entry point over NHWC: XLA's passes or the native kernel.

:func:`group_norm` is ``flax.linen.GroupNorm`` (ε, the variance as
``E[x²] − μ²`` over ``H, W`` and the group's channels, float32 statistics)
followed by SiLU when ``act``, with ``impl`` the model's ``norm_impl`` after
:func:`jgrasp.ops.kernels.resolve`:

- ``"xla"`` (:func:`xla_group_norm`, every backend and what ONNX export
  traces): per-channel means of ``x`` and ``x²`` over ``H, W`` (channels stay
  minor), then the tiny group means, then one per-channel multiply-add (and
  SiLU); the backward, hand-written, one pass for the per-channel sums of
  ``dz`` and ``dz · x`` and one for ``dx = a·dz + b·x + c``. Autodiff of the
  same forward makes XLA:CPU reduce ``[B, H·W, G, C/G]`` over non-minor axes
  and stack several passes over the activation.
- ``"native"`` (:mod:`jgrasp.ops.native.group_norm`): the same arithmetic in
  one fused kernel per direction, each sample's two passes back to back so
  the second reads it from cache; float32 (other dtypes are converted).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jgrasp.ops.native import call
from jgrasp.ops.native import group_norm as native_group_norm


def group_norm(x, scale, bias, groups: int, eps: float, act: bool, impl: str):
    """``x [B, H, W, C]`` -> GroupNorm(x)·scale + bias, then SiLU if ``act``; ``x``'s dtype.

    ``scale``, ``bias`` [C] float32; ``groups`` divides ``C``; ``impl`` "xla" or "native".
    """
    # Inside shard_map, replicated scale and bias are cast to x's varying axes out here: both
    # custom_vjps' gradients vary as x does, and JAX turns this cast's transpose into the psum.
    if impl == "xla":
        x, scale, bias = call.same_varying(x, scale, bias)
        return xla_group_norm(x, scale, bias, groups, eps, act)
    if impl == "native":
        xf, scale, bias = call.same_varying(x.astype(jnp.float32), scale, bias)
        return native_group_norm.group_norm(xf, scale, bias, groups, eps, act).astype(x.dtype)
    raise ValueError(f"norm impl must be 'xla' or 'native' (resolve 'auto' first), got {impl!r}")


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
def xla_group_norm(x, scale, bias, groups: int, eps: float = 1e-6, act: bool = False):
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


xla_group_norm.defvjp(_forward, _backward)
