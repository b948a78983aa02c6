"""Anchor-free grasp head: a 1x1 conv per level, raw channels in the :mod:`jgrasp.core.grid` layout.

Per location ``C + 9`` raw values::

    [0:C]      class logits (sigmoid per class; the loss uses one-hot BCE/focal)
    [C]        objectness logit
    [C+1:C+3]  tx, ty: centre offset = 2·sigmoid(t) − 0.5 cells from the cell's top-left corner
    [C+3:C+5]  log(w / stride), log(h / stride)
    [C+5:C+7]  (sin 2θ, cos 2θ), unnormalised
    [C+7:C+9]  dx, dy: offset from the grasp's centre to its object's centre, cells

Deviation from the paper's Eq. 3: the paper regresses ``(sin θ, cos θ)``; a
parallel-jaw grasp is unchanged by a half turn (θ and θ + π are the same
grasp), so the head predicts the doubled angle, which is continuous and
unique over the π-periodic grasp angle. ``θ = atan2(sin 2θ, cos 2θ) / 2``.

Bias initialisation: objectness at ``logit(obj_prior)`` (YOLO/RetinaNet prior,
so the many negatives do not dominate the first steps), class logits at
``logit(1 / C)``, offsets at 0 (cell centre), log-sizes at ``log_size_init``,
angle vector and object-centre offsets at 0.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from jgrasp.core import grid
from jgrasp.ops.kernels import Kernels

Dtype = Any


def head_bias(num_classes: int, obj_prior: float, log_size_init: float):
    """Initial bias vector ``[C + 9]`` (float32), see the module docstring."""
    bias = [math.log(1.0 / max(num_classes - 1, 1))] * num_classes  # logit(1/C)
    bias += [
        math.log(obj_prior / (1.0 - obj_prior)),
        0.0,
        0.0,
        log_size_init,
        log_size_init,
        0.0,
        0.0,
        0.0,
        0.0,
    ]
    return jnp.asarray(bias, jnp.float32)


class GraspHead(nn.Module):
    """``[B, H, W, Cin] -> [B, H·W, C + 9]`` float32 (row-major flattening, as the targets)."""

    num_classes: int
    obj_prior: float = 0.01
    log_size_init: float = math.log(4.0)
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()  # resolved jgrasp.ops.kernels (conv, GroupNorm)

    @nn.compact
    def __call__(self, x):
        bias = head_bias(self.num_classes, self.obj_prior, self.log_size_init)
        out = nn.Conv(
            grid.num_channels(self.num_classes),
            (1, 1),
            dtype=self.dtype,
            conv_general_dilated=self.kernels.conv_general_dilated(),
            kernel_init=nn.initializers.normal(0.01),
            bias_init=lambda *_: bias,
            name="pred",
        )(x)
        b, h, w, c = out.shape
        return out.reshape(b, h * w, c).astype(jnp.float32)


class AngleBinHead(nn.Module):
    """``[B, H, W, Cin] -> [B, H·W, K]`` float32 logits over ``K`` bins of the doubled angle
    ``2θ`` (``config.model.angle_bins``; bins as :func:`jgrasp.core.grid.encode_angle_bins`).

    A 1x1 conv beside :class:`GraspHead`'s, zero bias: uniform over the bins at the start.
    """

    num_bins: int
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()

    @nn.compact
    def __call__(self, x):
        out = nn.Conv(
            self.num_bins,
            (1, 1),
            dtype=self.dtype,
            conv_general_dilated=self.kernels.conv_general_dilated(),
            kernel_init=nn.initializers.normal(0.01),
            name="pred",
        )(x)
        b, h, w, k = out.shape
        return out.reshape(b, h * w, k).astype(jnp.float32)
