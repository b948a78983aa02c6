"""The model's one 2-D convolution entry point: XLA's kernel or oneDNN's.

Every convolution of the network goes through :func:`conv_general_dilated`
(the ``flax.linen.Conv`` hook, same signature as ``lax.conv_general_dilated``)
or :func:`conv2d`. ``impl`` is the model's ``conv_impl`` after
:func:`jgrasp.ops.kernels.resolve`: ``"xla"`` (``lax.conv_general_dilated``: every backend, and
what ONNX export traces) or ``"onednn"`` (:mod:`jgrasp.ops.native.conv`:
NHWC/HWIO, float32 or bfloat16, any stride, explicit padding, dilation and
groups, no input dilation).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from jax import lax

from jgrasp.ops.native import call
from jgrasp.ops.native import conv as native_conv

_NHWC = ("NHWC", "HWIO", "NHWC")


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
    return native_conv.conv(*call.same_varying(lhs, rhs), geo)


def conv_general_dilated(impl: str) -> Callable:
    """The convolution of ``impl`` ("xla" or "onednn"), as ``lax.conv_general_dilated``."""
    if impl == "xla":
        return lax.conv_general_dilated
    if impl == "onednn":
        return _onednn_conv_general_dilated
    raise ValueError(f"conv impl must be 'xla' or 'onednn' (resolve 'auto' first), got {impl!r}")


def conv2d(x, w, strides: Sequence[int], padding: Sequence[tuple[int, int]], impl: str):
    """``[B, H, W, Cin] * [KH, KW, Cin, Cout] -> [B, OH, OW, Cout]`` (explicit padding)."""
    return conv_general_dilated(impl)(x, w, tuple(strides), tuple(padding), dimension_numbers=_NHWC)
