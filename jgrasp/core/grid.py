"""The anchor-free prediction grid shared by the target encoder, the head and the decoder.

The network predicts at three levels with strides ``STRIDES = (8, 16, 32)``.
For a square input of ``size`` pixels level ``l`` has a ``size/s_l × size/s_l``
grid; all per-location arrays (targets, raw head outputs) are flattened
level by level, row-major inside a level, into ``P = Σ_l (size/s_l)²``
locations. Cell ``(gx, gy)`` of level ``l`` covers pixels
``[gx·s, (gx+1)·s) × [gy·s, (gy+1)·s)``.

Raw head channels per location (``num_channels(C)`` of them)::

    [0:C]      class logits
    [C]        objectness logit
    [C+1:C+3]  centre offset logits tx, ty: offset = 2·sigmoid(t) − 0.5, in cells
               from the cell's top-left corner, so in (−0.5, 1.5)
    [C+3:C+5]  log size: log(w / s), log(h / s)
    [C+5:C+7]  doubled-angle vector (sin 2θ, cos 2θ), unnormalised

A grasp is then ``cx = (gx + offset_x)·s``, ``w = s·exp(log_w)``,
``θ = atan2(sin 2θ, cos 2θ) / 2``.
"""

from __future__ import annotations

import numpy as np

STRIDES: tuple[int, ...] = (8, 16, 32)


def num_channels(num_classes: int) -> int:
    return num_classes + 7


def level_shapes(size: int, strides=STRIDES) -> list[tuple[int, int]]:
    for s in strides:
        if size % s:
            raise ValueError(f"image size {size} is not a multiple of stride {s}")
    return [(size // s, size // s) for s in strides]


def num_locations(size: int, strides=STRIDES) -> int:
    return sum(h * w for h, w in level_shapes(size, strides))


def location_table(size: int, strides=STRIDES) -> dict[str, np.ndarray]:
    """Per flattened location: ``gx, gy`` (cell indices, float32), ``stride`` (float32), ``level`` (int32)."""
    gx, gy, st, lv = [], [], [], []
    for level, (s, (h, w)) in enumerate(zip(strides, level_shapes(size, strides), strict=True)):
        yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        gx.append(xx.ravel())
        gy.append(yy.ravel())
        st.append(np.full(h * w, s))
        lv.append(np.full(h * w, level))
    cat = np.concatenate
    return {
        "gx": cat(gx).astype(np.float32),
        "gy": cat(gy).astype(np.float32),
        "stride": cat(st).astype(np.float32),
        "level": cat(lv).astype(np.int32),
    }


def level_slices(size: int, strides=STRIDES) -> list[slice]:
    """Slices of the flattened axis belonging to each level."""
    out, start = [], 0
    for h, w in level_shapes(size, strides):
        out.append(slice(start, start + h * w))
        start += h * w
    return out
