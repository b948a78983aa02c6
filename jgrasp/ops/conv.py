"""The model's one 2-D convolution entry point: XLA's kernel or oneDNN's.

Every convolution of the network goes through :func:`conv_general_dilated`
(the ``flax.linen.Conv`` hook, same signature as ``lax.conv_general_dilated``)
or :func:`conv2d`. ``impl`` is the model's ``conv_impl`` after
:func:`resolve`: ``"xla"`` (``lax.conv_general_dilated``: every backend, and
what ONNX export traces) or ``"onednn"`` (:mod:`jgrasp.ops.onednn.ops`:
NHWC/HWIO, float32 or bfloat16, any stride, explicit padding, dilation and
groups, no input dilation).
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Sequence

import jax
from jax import lax

from jgrasp.ops import cpu
from jgrasp.ops.onednn import library, ops

IMPLS = ("xla", "onednn", "auto")

_LOG = logging.getLogger(__name__)
_NHWC = ("NHWC", "HWIO", "NHWC")


def resolve(impl: str) -> str:
    """``"auto"`` -> ``"onednn"`` where it pays (AVX-512 CPU, library built), else ``"xla"``.

    ``"auto"`` logs one line when it falls back; ``"onednn"`` raises
    :class:`~jgrasp.ops.onednn.library.Unavailable` if the library cannot be used.
    """
    if impl not in IMPLS:
        raise ValueError(f"model.conv_impl must be one of {IMPLS}, got {impl!r}")
    if impl == "onednn":
        library.registered()
        return impl
    if impl == "xla":
        return impl
    reason = _auto_fallback_reason()
    if reason is None:
        return "onednn"
    _log_fallback(reason)
    return "xla"


def _auto_fallback_reason() -> str | None:
    if jax.default_backend() != "cpu":
        return f"the default backend is {jax.default_backend()}, oneDNN runs on the CPU only"
    if not cpu.has_avx512():
        # oneDNN beat XLA where measured (AVX-512 with and without AMX); not measured on AVX2.
        return f"{cpu.model_name()} has no AVX-512"
    return library.unavailable_reason()


@functools.cache
def _log_fallback(reason: str) -> None:
    _LOG.warning("conv_impl='auto': convolutions run on XLA (%s)", reason)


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
    geo = ops.Geometry(
        strides=tuple(int(s) for s in window_strides),
        padding=tuple((int(lo), int(hi)) for lo, hi in padding),
        dilation=tuple(int(d) for d in dilation),
        groups=int(feature_group_count),
    )
    return ops.conv(*ops.same_varying(lhs, rhs), geo)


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
