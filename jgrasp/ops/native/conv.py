"""oneDNN 2-D convolution as a JAX function: ``jit``, ``grad``, ``vmap``, ``pmap``.

:func:`conv` is differentiable through ``jax.custom_vjp`` (backward-data and
backward-weights are oneDNN primitives too). Each of the three FFI ops has a
``custom_vmap`` rule that folds a mapped axis into oneDNN's own dimensions,
never a loop: a mapped input alone joins the batch, mapped weights (the
sweep's per-replica parameters) become ``R x groups`` groups of one grouped
convolution.

Layouts are XLA's: ``x [N, H, W, C]``, ``w [KH, KW, C / groups, O]``,
``y [N, OH, OW, O]``; float32 or bfloat16, accumulated in float32, the output
in the inputs' dtype. Where oneDNN has no bfloat16 convolution (AVX2 alone, e.g.
this project's AMD EPYC machines: :func:`jgrasp.ops.cpu.onednn_has_bfloat16`),
bfloat16 operands are convolved in float32 and the result rounded to bfloat16:
the same contract, without bfloat16's speed.

:func:`conv_bf16_operands` is the mixed-precision variant for float32 arrays
(``config.model.conv_precision="bfloat16"``): operands rounded to bfloat16,
results in float32, written by oneDNN itself (no rounding of the output).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jgrasp.ops import cpu
from jgrasp.ops.native import call


@dataclasses.dataclass(frozen=True)
class Geometry:
    """A convolution's static settings (XLA conventions; dilation 1 = dense)."""

    strides: tuple[int, int] = (1, 1)
    padding: tuple[tuple[int, int], tuple[int, int]] = ((0, 0), (0, 0))
    dilation: tuple[int, int] = (1, 1)
    groups: int = 1

    def attrs(self) -> dict:
        (pt, pb), (pl, pr) = self.padding
        values = dict(
            sh=self.strides[0],
            sw=self.strides[1],
            pt=pt,
            pb=pb,
            pl=pl,
            pr=pr,
            dh=self.dilation[0],
            dw=self.dilation[1],
            groups=self.groups,
        )
        return {k: np.int64(v) for k, v in values.items()}

    def out_hw(self, hw: tuple[int, int], khw: tuple[int, int]) -> tuple[int, int]:
        return tuple(
            (n + lo + hi - ((k - 1) * d + 1)) // s + 1
            for n, k, s, (lo, hi), d in zip(
                hw, khw, self.strides, self.padding, self.dilation, strict=True
            )
        )

    def regrouped(self, factor: int) -> Geometry:
        return dataclasses.replace(self, groups=self.groups * factor)


def _call(kind: str, shape: tuple[int, ...], a, b, geo: Geometry, out_dtype=None):
    dtype = a.dtype if out_dtype is None else out_dtype
    return call.ffi_call(kind, [(shape, dtype)], a, b, **geo.attrs())[0]


# The replica axis R of a vmapped operand, folded into channels (replica-major), and back.
def _fold_channels(a):
    """``[R, N, H, W, C] -> [N, H, W, R·C]``."""
    r, n, h, w, c = a.shape
    return jnp.moveaxis(a, 0, 3).reshape(n, h, w, r * c)


def _unfold_channels(a, r: int):
    """``[N, H, W, R·C] -> [R, N, H, W, C]``."""
    n, h, w, rc = a.shape
    return jnp.moveaxis(a.reshape(n, h, w, r, rc // r), 3, 0)


def _fold_out(w):
    """``[R, KH, KW, I, O] -> [KH, KW, I, R·O]``."""
    r, kh, kw, i, o = w.shape
    return jnp.moveaxis(w, 0, 3).reshape(kh, kw, i, r * o)


def _unfold_out(w, r: int):
    kh, kw, i, ro = w.shape
    return jnp.moveaxis(w.reshape(kh, kw, i, r, ro // r), 3, 0)


def _fold_batch(a):
    return a.reshape(-1, *a.shape[2:])


def forward(x, w, geo: Geometry, out_dtype=None):
    """``y [N, OH, OW, O] = conv(x [N, H, W, C], w [KH, KW, C/G, O])``, in ``out_dtype``
    (default: the operands')."""

    @jax.custom_batching.custom_vmap
    def op(x, w):
        oh, ow = geo.out_hw(x.shape[1:3], w.shape[:2])
        return _call("fwd", (x.shape[0], oh, ow, w.shape[3]), x, w, geo, out_dtype)

    @op.def_vmap
    def rule(size, in_batched, x, w):
        xb, wb = in_batched
        if xb and not wb:
            y = forward(_fold_batch(x), w, geo, out_dtype)
            return y.reshape(size, -1, *y.shape[1:]), True
        x, w = call.broadcast_unbatched(x, xb, size), call.broadcast_unbatched(w, wb, size)
        y = forward(_fold_channels(x), _fold_out(w), geo.regrouped(size), out_dtype)
        return _unfold_channels(y, size), True

    return op(x, w)


def backward_data(dy, w, geo: Geometry, in_hw: tuple[int, int], out_dtype=None):
    """``dx [N, H, W, C]`` of :func:`forward` from ``dy [N, OH, OW, O]``; ``in_hw = (H, W)``."""

    @jax.custom_batching.custom_vmap
    def op(dy, w):
        c = w.shape[2] * geo.groups
        return _call("bwd_data", (dy.shape[0], *in_hw, c), dy, w, geo, out_dtype)

    @op.def_vmap
    def rule(size, in_batched, dy, w):
        db, wb = in_batched
        if db and not wb:
            dx = backward_data(_fold_batch(dy), w, geo, in_hw, out_dtype)
            return dx.reshape(size, -1, *dx.shape[1:]), True
        dy, w = call.broadcast_unbatched(dy, db, size), call.broadcast_unbatched(w, wb, size)
        dx = backward_data(_fold_channels(dy), _fold_out(w), geo.regrouped(size), in_hw, out_dtype)
        return _unfold_channels(dx, size), True

    return op(dy, w)


def backward_weights(x, dy, geo: Geometry, kernel_hw: tuple[int, int], out_dtype=None):
    """``dw [KH, KW, C/G, O]`` of :func:`forward` from ``x`` and ``dy``; ``kernel_hw = (KH, KW)``"""

    @jax.custom_batching.custom_vmap
    def op(x, dy):
        shape = (*kernel_hw, x.shape[3] // geo.groups, dy.shape[3])
        return _call("bwd_weights", shape, x, dy, geo, out_dtype)

    @op.def_vmap
    def rule(size, in_batched, x, dy):
        x, dy = (
            call.broadcast_unbatched(x, in_batched[0], size),
            call.broadcast_unbatched(dy, in_batched[1], size),
        )
        dw = backward_weights(
            _fold_channels(x), _fold_channels(dy), geo.regrouped(size), kernel_hw, out_dtype
        )
        return _unfold_out(dw, size), True

    return op(x, dy)


def conv(x, w, geo: Geometry):
    """Differentiable oneDNN convolution; ``x`` and ``w`` share a dtype (float32 or bfloat16)."""
    if x.dtype == jnp.bfloat16 and not cpu.onednn_has_bfloat16():
        return _conv(x.astype(jnp.float32), w.astype(jnp.float32), geo).astype(jnp.bfloat16)
    return _conv(x, w, geo)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv(x, w, geo: Geometry):
    return forward(x, w, geo)


def _conv_fwd(x, w, geo):
    return forward(x, w, geo), (x, w)


def _conv_bwd(geo, residuals, dy):
    x, w = residuals
    dy = dy.astype(x.dtype)
    dx = backward_data(dy, w, geo, x.shape[1:3])
    dw = backward_weights(x, dy, geo, w.shape[:2])
    return dx, dw


_conv.defvjp(_conv_fwd, _conv_bwd)


def conv_bf16_operands(x, w, geo: Geometry):
    """Float32 ``x``, ``w`` convolved with their values, and in the backward the output
    gradient's, rounded to bfloat16; products accumulated in float32, results float32.

    oneDNN's bfloat16 kernels run where it has them; elsewhere the rounded values are
    convolved in float32: the same rounding, no speed gain. Residuals are kept in
    bfloat16 (half the memory of float32 ones).
    """
    if x.dtype != jnp.float32 or w.dtype != jnp.float32:
        raise ValueError(f"conv_bf16_operands takes float32 operands, got {x.dtype}/{w.dtype}")
    return _conv_bf16(x, w, geo)


def _bf16_kernels(*arrays):
    """The operands as the kernels take them: bfloat16 where oneDNN has its bfloat16
    convolution, else their bfloat16 values in float32."""
    if cpu.onednn_has_bfloat16():
        return arrays
    return tuple(a.astype(jnp.float32) for a in arrays)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv_bf16(x, w, geo: Geometry):
    return forward(*_bf16_kernels(x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)), geo, jnp.float32)


def _conv_bf16_fwd(x, w, geo):
    xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    return forward(*_bf16_kernels(xb, wb), geo, jnp.float32), (xb, wb)


def _conv_bf16_bwd(geo, residuals, dy):
    xb, wb = residuals
    dyb, wk = _bf16_kernels(dy.astype(jnp.bfloat16), wb)
    (xk,) = _bf16_kernels(xb)
    dx = backward_data(dyb, wk, geo, xb.shape[1:3], jnp.float32)
    dw = backward_weights(xk, dyb, geo, wb.shape[:2], jnp.float32)
    return dx, dw


_conv_bf16.defvjp(_conv_bf16_fwd, _conv_bf16_bwd)
