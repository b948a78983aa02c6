"""GroupNorm (+ SiLU) on the native library's fused kernels: ``jit``, ``grad``, ``vmap``,
``pmap``, ``shard_map``.

:func:`group_norm` is differentiable through ``jax.custom_vjp``; forward and
backward are one FFI call each (``group_norm.cc``: two passes over each
sample, the second mostly from cache). Both ops have a ``custom_vmap`` rule
that folds the mapped axis into the batch, never a loop: per-replica
``scale`` and ``bias`` (a vmapped sweep's parameters) become the kernel's
``[R, C]`` rows, sample ``n`` using row ``n // (N / R)``.

float32 only; statistics as :func:`jgrasp.ops.group_norm.xla_group_norm`'s
(``E[x²] − μ²`` per group over ``H, W`` and the group's channels), summed in
double across blocks of rows.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jgrasp.ops.native import call

_F32 = jnp.float32


def forward(x, scale, bias, groups: int, eps: float, act: bool):
    """``x [N, P, C]``, ``scale``/``bias`` ``[R, C]`` -> ``y [N, P, C]``, ``mean``, ``rstd``
    ``[N, G]`` (``rstd = 1 / sqrt(σ² + eps)``), all float32."""

    @jax.custom_batching.custom_vmap
    def op(x, scale, bias):
        n, p, c = x.shape
        results = [((n, p, c), _F32), ((n, groups), _F32), ((n, groups), _F32)]
        attrs = dict(groups=np.int64(groups), eps=np.float32(eps), act=np.int64(act))
        return tuple(call.ffi_call("group_norm_fwd", results, x, scale, bias, **attrs))

    @op.def_vmap
    def rule(size, in_batched, x, scale, bias):
        x, scale, bias = (
            call.broadcast_unbatched(a, b, size)
            for a, b in zip((x, scale, bias), in_batched, strict=True)
        )
        c = x.shape[-1]
        y, mean, rstd = forward(
            x.reshape(-1, *x.shape[2:]),
            scale.reshape(-1, c),
            bias.reshape(-1, c),
            groups,
            eps,
            act,
        )
        unfold = lambda a: a.reshape(size, -1, *a.shape[1:])  # noqa: E731
        return (unfold(y), unfold(mean), unfold(rstd)), (True, True, True)

    return op(x, scale, bias)


def backward(x, dy, scale, bias, mean, rstd, groups: int, act: bool):
    """``dx [N, P, C]``, ``dscale``, ``dbias`` ``[R, C]`` of :func:`forward` from ``dy``."""

    @jax.custom_batching.custom_vmap
    def op(x, dy, scale, bias, mean, rstd):
        results = [(x.shape, _F32), (scale.shape, _F32), (bias.shape, _F32)]
        attrs = dict(groups=np.int64(groups), act=np.int64(act))
        operands = (x, dy, scale, bias, mean, rstd)
        return tuple(call.ffi_call("group_norm_bwd", results, *operands, **attrs))

    @op.def_vmap
    def rule(size, in_batched, *operands):
        x, dy, scale, bias, mean, rstd = (
            call.broadcast_unbatched(a, b, size) for a, b in zip(operands, in_batched, strict=True)
        )
        fold = lambda a: a.reshape(-1, *a.shape[2:])  # noqa: E731
        dx, dscale, dbias = backward(
            fold(x), fold(dy), fold(scale), fold(bias), fold(mean), fold(rstd), groups, act
        )
        unfold = lambda a: a.reshape(size, -1, *a.shape[1:])  # noqa: E731
        return (unfold(dx), unfold(dscale), unfold(dbias)), (True, True, True)

    return op(x, dy, scale, bias, mean, rstd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5))
def group_norm(x, scale, bias, groups: int, eps: float, act: bool):
    """``x [B, H, W, C]`` float32 -> GroupNorm(x)·scale + bias (then SiLU if ``act``), float32;
    ``scale``, ``bias`` [C] float32."""
    return _forward(x, scale, bias, groups, eps, act)[0]


def _forward(x, scale, bias, groups, eps, act):
    b, h, w, c = x.shape
    y, mean, rstd = forward(x.reshape(b, h * w, c), scale[None], bias[None], groups, eps, act)
    return y.reshape(x.shape), (x, scale, bias, mean, rstd)


def _backward(groups, eps, act, residuals, dy):
    del eps
    x, scale, bias, mean, rstd = residuals
    b, h, w, c = x.shape
    dx, dscale, dbias = backward(
        x.reshape(b, h * w, c),
        dy.astype(_F32).reshape(b, h * w, c),
        scale[None],
        bias[None],
        mean,
        rstd,
        groups,
        act,
    )
    return dx.reshape(x.shape), dscale[0], dbias[0]


group_norm.defvjp(_forward, _backward)
