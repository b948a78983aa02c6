"""Eq. 12, rotation-kernel aggregation: ``R = Σ_k ω_k RotConv_k(H)``.

``RotConv_k`` convolves with ``R_k W``: one learned ``k x k`` kernel ``W``
rotated by ``φ_k = 2πk/K`` (``k = 0 … K−1``), resampled on the kernel grid by
bilinear interpolation (exact at multiples of 90°; taps rotated outside the
grid are dropped). The rotation turns from ``+x`` towards ``+y`` (clockwise
on screen, y down), the grasp-angle convention of :mod:`jgrasp.core.geometry`.

Two forms:

* ``ω`` constant over space (learned softmax of ``K`` logits): by linearity
  ``Σ ω_k conv(H, R_k W) = conv(H, Σ ω_k R_k W)``, one conv instead of ``K``
  (``fold=True``);
* the explicit ``K``-conv form, also needed when ``ω_k(p)`` varies per
  location (``weights="spatial"``: a 1x1 conv + softmax predicts it).
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jgrasp.model.layers import norm_groups
from jgrasp.model.norm import GroupNorm
from jgrasp.ops.conv import conv2d
from jgrasp.ops.kernels import Kernels

Dtype = Any


def rotation_resampling(size: int, angle: float) -> np.ndarray:
    """``M [size², size²]`` with ``vec(R W) = M vec(W)`` for a rotation by ``angle`` (rad).

    Tap ``(i, j)`` (row, column) of the rotated kernel sits at ``p = (j − c, i − c)``
    (x, y) from the centre ``c``; it takes the source kernel's bilinear
    interpolation at ``Rot(−angle) p`` (zero outside the grid).
    """
    c = (size - 1) / 2
    m = np.zeros((size * size, size * size))
    cos, sin = np.cos(angle), np.sin(angle)
    for i in range(size):
        for j in range(size):
            x, y = j - c, i - c
            sx, sy = cos * x + sin * y + c, -sin * x + cos * y + c  # source column, row
            sx, sy = np.round(sx, 9), np.round(sy, 9)  # exact grid hits at multiples of 90°
            x0, y0 = int(np.floor(sx)), int(np.floor(sy))
            fx, fy = sx - x0, sy - y0
            for yy, xx, wgt in (
                (y0, x0, (1 - fx) * (1 - fy)),
                (y0, x0 + 1, fx * (1 - fy)),
                (y0 + 1, x0, (1 - fx) * fy),
                (y0 + 1, x0 + 1, fx * fy),
            ):
                if wgt > 0 and 0 <= yy < size and 0 <= xx < size:
                    m[i * size + j, yy * size + xx] += wgt
    return m


@functools.cache
def rotation_bank(size: int, orientations: int) -> np.ndarray:
    """``[K, size², size²]`` resampling matrices for ``φ_k = 2πk/K`` (cached, read-only)."""
    bank = np.stack(
        [rotation_resampling(size, 2 * np.pi * k / orientations) for k in range(orientations)]
    )
    bank.setflags(write=False)
    return bank


def rotate_kernels(kernel, orientations: int):
    """``W [k, k, Cin, Cout] -> [K, k, k, Cin, Cout]``: the ``K`` rotated copies ``R_k W``."""
    k = kernel.shape[0]
    bank = jnp.asarray(rotation_bank(k, orientations), kernel.dtype)
    flat = kernel.reshape(k * k, *kernel.shape[2:])
    return jnp.einsum("kpq,qio->kpio", bank, flat).reshape(orientations, *kernel.shape)


def _conv(x, kernel, kernels: Kernels | None):
    """``x`` convolved with ``kernel``, "same" padding, on ``kernels`` (``None``: XLA, float32)."""
    kernels = kernels or Kernels()
    pad = kernel.shape[0] // 2
    return conv2d(
        x,
        kernel.astype(x.dtype),
        (1, 1),
        ((pad, pad), (pad, pad)),
        kernels.conv,
        kernels.conv_precision,
    )


def rotation_conv_folded(x, kernel, omega, kernels: Kernels | None = None):
    """``conv(x, Σ_k ω_k R_k W)``: ``x [B, H, W, Cin]``, ``omega [K]`` -> ``[B, H, W, Cout]``.

    The resampling matrices are mixed first (``Σ_k ω_k M_k``, ``[k², k²]``), so
    the ``K`` rotated kernels are never materialised.
    """
    k = kernel.shape[0]
    bank = jnp.asarray(rotation_bank(k, omega.shape[0]), kernel.dtype)
    mixed = jnp.einsum("k,kpq->pq", omega.astype(kernel.dtype), bank)
    flat = kernel.reshape(k * k, *kernel.shape[2:])
    mixed_kernel = jnp.einsum("pq,qio->pio", mixed, flat).reshape(kernel.shape)
    return _conv(x, mixed_kernel, kernels)


def rotation_conv_explicit(x, kernel, omega, kernels: Kernels | None = None):
    """``Σ_k ω_k conv(x, R_k W)``: ``x [B, H, W, Cin]``, ``omega [K]`` or per location
    ``[B, H, W, K]`` -> ``[B, H, W, Cout]``.

    The ``K`` rotated kernels are stacked along the output channels and run as one convolution
    ``[B, H, W, K·Cout]`` before the weighted sum: one wide convolution keeps the kernels nearer
    their peak than ``K`` narrow ones (``n``'s layers are 16-64 channels wide) and reads ``x``
    once.
    """
    orientations = omega.shape[-1]
    rotated = rotate_kernels(kernel, orientations)  # [K, k, k, Cin, Cout]
    k, _, cin, cout = kernel.shape
    stacked = jnp.moveaxis(rotated, 0, 3).reshape(k, k, cin, orientations * cout)
    y = _conv(x, stacked, kernels)
    y = y.reshape(*y.shape[:-1], orientations, cout)
    w = omega.astype(x.dtype)[..., None]  # [K, 1] or [B, H, W, K, 1]
    return jnp.sum(w * y, axis=-2)


class RotationAggregation(nn.Module):
    """Eq. 12 on ``H [B, H, W, C]`` -> ``H + SiLU(GN(R))`` (residual, same shape).

    ``weights="global"``: ``ω = softmax(logits)``, logits learned, zero-initialised;
    ``fold`` picks the one-conv form. ``weights="spatial"``: ``ω(p)`` from a
    1x1 conv, always the ``K``-conv form.
    """

    orientations: int = 8
    kernel_size: int = 3
    weights: str = "global"
    fold: bool = True
    groups: int = 16
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()  # resolved jgrasp.ops.kernels (conv, GroupNorm)

    @nn.compact
    def __call__(self, x):
        channels = x.shape[-1]
        kernel = self.param(
            "kernel",
            nn.initializers.lecun_normal(),
            (self.kernel_size, self.kernel_size, channels, channels),
            jnp.float32,
        )
        if self.weights == "global":
            logits = self.param(
                "omega_logits", nn.initializers.zeros, (self.orientations,), jnp.float32
            )
            omega = jax.nn.softmax(logits)
            conv = rotation_conv_folded if self.fold else rotation_conv_explicit
            r = conv(x, kernel, omega, self.kernels)
        elif self.weights == "spatial":
            logits = nn.Conv(
                self.orientations,
                (1, 1),
                dtype=self.dtype,
                conv_general_dilated=self.kernels.conv_general_dilated(),
                name="omega",
            )(x)
            omega = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
            r = rotation_conv_explicit(x, kernel, omega, self.kernels)
        else:
            raise ValueError(
                f"model.rotation_weights must be 'global' or 'spatial', got {self.weights!r}"
            )
        r = GroupNorm(
            norm_groups(channels, self.groups),
            act=True,
            dtype=self.dtype,
            impl=self.kernels.norm,
            name="norm",
        )(r)
        return x + r
