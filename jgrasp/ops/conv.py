"""The model's one 2-D convolution entry point: XLA's kernel or oneDNN's.

Every convolution of the network goes through :func:`conv_general_dilated`
(the ``flax.linen.Conv`` hook, same signature as ``lax.conv_general_dilated``)
or :func:`conv2d`. ``impl`` is the model's ``conv_impl`` after
:func:`jgrasp.ops.kernels.resolve`: ``"xla"`` (``lax.conv_general_dilated``: every backend, and
what ONNX export traces) or ``"onednn"`` (:mod:`jgrasp.ops.native.conv`:
NHWC/HWIO, float32 or bfloat16, any stride, explicit padding, dilation and
groups, no input dilation).

``precision`` is the model's ``conv_precision``: ``"float32"``, or ``"bfloat16"``
for float32 operands rounded to bfloat16 (in the backward the output gradient
too), products accumulated in float32 and float32 results: what a CPU with
bfloat16 units (AVX512-BF16, AMX) runs faster. oneDNN runs it on those units
where it has them; elsewhere, and with ``"xla"``, the rounded values are
convolved in float32 (the same rounding, no speed gain). Operands that are
bfloat16 already (``compute_dtype="bfloat16"``) are convolved as they are.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from jax import lax

from jgrasp.ops.native import call
from jgrasp.ops.native import conv as native_conv

_NHWC = ("NHWC", "HWIO", "NHWC")
CONV_PRECISIONS = ("float32", "bfloat16")


def _is_nhwc(dimension_numbers, lhs_ndim: int) -> bool:
    if dimension_numbers is None:
        return False
    want = lax.conv_dimension_numbers((1,) * 4, (1,) * 4, _NHWC)
    got = lax.conv_dimension_numbers((1,) * lhs_ndim, (1,) * lhs_ndim, dimension_numbers)
    return got == want


def _onednn_conv_general_dilated(
    lhs,
    rhs,
    window_strides: Sequence[int],
    padding: str | Sequence[tuple[int, int]],
    lhs_dilation: Sequence[int] | None = None,
    rhs_dilation: Sequence[int] | None = None,
    dimension_numbers=None,
    feature_group_count: int = 1,
    batch_group_count: int = 1,
    precision=None,
    preferred_element_type=None,
    *,
    operands: str = "float32",
):
    del precision  # oneDNN accumulates in float32 whatever the input dtype
    problems = []
    if lhs.ndim != 4 or not _is_nhwc(dimension_numbers, lhs.ndim):
        problems.append(f"layout {dimension_numbers} on rank {lhs.ndim} (needs 2-D NHWC/HWIO)")
    if lhs_dilation is not None and tuple(lhs_dilation) != (1, 1):
        problems.append(f"input dilation {tuple(lhs_dilation)}")
    if batch_group_count != 1:
        problems.append(f"batch_group_count={batch_group_count}")
    if lhs.dtype != rhs.dtype or lhs.dtype.name not in ("float32", "bfloat16"):
        problems.append(f"dtypes {lhs.dtype}/{rhs.dtype} (needs equal float32 or bfloat16)")
    if preferred_element_type is not None and preferred_element_type != lhs.dtype:
        problems.append(f"preferred_element_type={preferred_element_type}")
    if problems:
        raise ValueError(
            "conv_impl='onednn' does not support " + "; ".join(problems) + ": use conv_impl='xla'"
        )
    dilation = tuple(rhs_dilation) if rhs_dilation is not None else (1, 1)
    if isinstance(padding, str):
        window = [(k - 1) * d + 1 for k, d in zip(rhs.shape[:2], dilation, strict=True)]
        padding = lax.padtype_to_pads(lhs.shape[1:3], window, window_strides, padding)
    geo = native_conv.Geometry(
        strides=tuple(int(s) for s in window_strides),
        padding=tuple((int(lo), int(hi)) for lo, hi in padding),
        dilation=tuple(int(d) for d in dilation),
        groups=int(feature_group_count),
    )
    lhs, rhs = call.same_varying(lhs, rhs)
    if operands == "bfloat16" and lhs.dtype == jnp.float32:
        return native_conv.conv_bf16_operands(lhs, rhs, geo)
    return native_conv.conv(lhs, rhs, geo)


def _xla_conv_general_dilated(lhs, rhs, *args, operands: str = "float32", **kwargs):
    if operands == "bfloat16" and lhs.dtype == jnp.float32 and rhs.dtype == jnp.float32:

        def conv(lhs, rhs):
            return lax.conv_general_dilated(lhs, rhs, *args, **kwargs)

        return _xla_bf16_operands(conv, lhs, rhs)
    return lax.conv_general_dilated(lhs, rhs, *args, **kwargs)


def _round_bf16(a):
    return a.astype(jnp.bfloat16).astype(a.dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _xla_bf16_operands(conv, lhs, rhs):
    # The native op's rounding (operands and, below, the output gradient) on XLA's kernel.
    return conv(_round_bf16(lhs), _round_bf16(rhs))


def _xla_bf16_fwd(conv, lhs, rhs):
    lhs, rhs = _round_bf16(lhs), _round_bf16(rhs)
    return conv(lhs, rhs), (lhs, rhs)


def _xla_bf16_bwd(conv, residuals, dy):
    _, vjp = jax.vjp(conv, *residuals)
    return vjp(_round_bf16(dy))


_xla_bf16_operands.defvjp(_xla_bf16_fwd, _xla_bf16_bwd)


def conv_general_dilated(impl: str, precision: str = "float32") -> Callable:
    """The convolution of ``impl`` ("xla" or "onednn") at ``precision`` ("float32" or
    "bfloat16", see the module docstring), as ``lax.conv_general_dilated``."""
    if precision not in CONV_PRECISIONS:
        raise ValueError(f"conv precision must be one of {CONV_PRECISIONS}, got {precision!r}")
    if impl == "xla":
        if precision == "float32":
            return lax.conv_general_dilated
        return functools.partial(_xla_conv_general_dilated, operands=precision)
    if impl == "onednn":
        return functools.partial(_onednn_conv_general_dilated, operands=precision)
    raise ValueError(f"conv impl must be 'xla' or 'onednn' (resolve 'auto' first), got {impl!r}")


def conv2d(
    x,
    w,
    strides: Sequence[int],
    padding: Sequence[tuple[int, int]],
    impl: str,
    precision: str = "float32",
):
    """``[B, H, W, Cin] * [KH, KW, Cin, Cout] -> [B, OH, OW, Cout]`` (explicit padding)."""
    conv = conv_general_dilated(impl, precision)
    return conv(x, w, tuple(strides), tuple(padding), dimension_numbers=_NHWC)
