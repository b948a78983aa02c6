"""Which kernels the model runs on: ``config.model.conv_impl``, ``norm_impl``, ``conv_precision``.

``"xla"``: XLA's own (every backend, and what ONNX export traces). The native
kernels (:mod:`jgrasp.ops.native`, CPU only): ``conv_impl="onednn"``
(oneDNN convolutions) and ``norm_impl="native"`` (jgrasp's own fused kernels:
GroupNorm + SiLU, and Eq. 11's window aggregation). ``"auto"`` picks the native
kernel where it was measured to pay (an AVX-512 or AVX2 + FMA CPU with the library built,
:func:`jgrasp.ops.cpu.native_kernels_pay`) and falls back to XLA with one
logged line elsewhere; naming the native kernel where the library cannot load raises
:class:`~jgrasp.ops.native.library.Unavailable`. ``conv_precision="auto"`` rounds the
convolutions' operands to bfloat16 only where that was measured to pay: oneDNN convolutions on a
CPU that multiplies bfloat16 in hardware (:func:`bfloat16_operands_pay`); float32 elsewhere.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Callable

import jax

from jgrasp.ops import conv as conv_lib
from jgrasp.ops import cpu
from jgrasp.ops.conv import CONV_PRECISIONS
from jgrasp.ops.native import library

CONV_IMPLS = ("xla", "onednn", "auto")
NORM_IMPLS = ("xla", "native", "auto")

_LOG = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Kernels:
    """The resolved kernels of one model (a static, hashable module attribute).

    Attributes:
      conv: ``"xla"`` or ``"onednn"`` (:func:`jgrasp.ops.conv.conv_general_dilated`).
      norm: ``"xla"`` or ``"native"``: GroupNorm (:func:`jgrasp.ops.group_norm.group_norm`)
        and Eq. 11's aggregation (:func:`jgrasp.ops.local_attention.local_softmax_aggregate`).
      conv_precision: ``"float32"`` or ``"bfloat16"``: the convolutions' operand rounding
        (``config.model.conv_precision``, :mod:`jgrasp.ops.conv`).
    """

    conv: str = "xla"
    norm: str = "xla"
    conv_precision: str = "float32"

    def conv_general_dilated(self) -> Callable:
        """This model's convolution (kernel and operand rounding), as
        ``lax.conv_general_dilated`` (flax's ``nn.Conv(conv_general_dilated=...)``)."""
        return conv_lib.conv_general_dilated(self.conv, self.conv_precision)

    def __post_init__(self):
        if self.conv not in ("xla", "onednn") or self.norm not in ("xla", "native"):
            raise ValueError(f"unresolved kernels {self} (resolve 'auto' first)")
        if self.conv_precision not in CONV_PRECISIONS:
            raise ValueError(
                f"model.conv_precision must be one of {CONV_PRECISIONS}, got "
                f"{self.conv_precision!r}"
            )


def resolve(
    conv_impl: str = "xla", norm_impl: str = "xla", conv_precision: str = "float32"
) -> Kernels:
    """``config.model.conv_impl``, ``norm_impl``, ``conv_precision`` -> :class:`Kernels`,
    ``"auto"`` decided here."""
    conv = _resolve("model.conv_impl", conv_impl, CONV_IMPLS)
    if conv_precision == "auto":
        conv_precision = "bfloat16" if conv == "onednn" and bfloat16_operands_pay() else "float32"
    return Kernels(
        conv=conv,
        norm=_resolve("model.norm_impl", norm_impl, NORM_IMPLS),
        conv_precision=conv_precision,
    )


def bfloat16_operands_pay() -> bool:
    """Whether ``conv_precision="bfloat16"`` was measured to pay on this CPU with oneDNN's
    convolutions: bfloat16 multipliers (AVX512-BF16 or AMX-BF16) that oneDNN's bfloat16
    kernels use (measured: README § Train step, "bfloat16 convolution operands"). Where the
    rounding is emulated it only adds passes."""
    return cpu.has_bfloat16_units() and cpu.onednn_has_bfloat16()


def _resolve(setting: str, impl: str, choices: tuple[str, ...]) -> str:
    if impl not in choices:
        raise ValueError(f"{setting} must be one of {choices}, got {impl!r}")
    native = choices[1]
    if impl == native:
        library.registered()
        return impl
    if impl == "xla":
        return impl
    reason = fallback_reason()
    if reason is None:
        return native
    _log_fallback(setting, reason)
    return "xla"


def fallback_reason() -> str | None:
    """Why ``"auto"`` does not pick the native kernels here (one line), ``None`` if it does."""
    if jax.default_backend() != "cpu":
        return f"the default backend is {jax.default_backend()}, the native kernels are CPU only"
    if not cpu.native_kernels_pay():
        return f"{cpu.model_name()} has neither AVX-512 nor AVX2 with FMA"
    return library.unavailable_reason()


@functools.cache
def _log_fallback(setting: str, reason: str) -> None:
    _LOG.warning("%s='auto': runs on XLA (%s)", setting, reason)
