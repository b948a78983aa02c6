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
    [C+7:C+9]  object-centre offset (dx, dy): from the grasp's centre to the centre of the
               object it grasps, in cells of the level (stride units)

A grasp is then ``cx = (gx + offset_x)·s``, ``w = s·exp(log_w)``,
``θ = atan2(sin 2θ, cos 2θ) / 2``, and its object's centre ``cx + s·dx``. The object centre lets
the evaluator and the robot keep one grasp per object (:func:`jgrasp.eval.nms.group_objects`):
two grasps on one long part barely overlap, so NMS alone keeps both. The loss, the decoder and
the target encoder read and write these channels only through :func:`split_head` and the
``decode_*`` / ``encode_*`` pairs below.

Optional angle bins (``config.model.angle_bins = K > 0``): the head also gives ``K`` logits over
the doubled angle ``2θ``, bin ``k`` centred on ``φ_k = 2πk/K`` (a bin is ``180°/K`` of ``θ``), in
the model's ``aux["angle_logits"]``, not in the raw layout. The loss trains them towards a
circular Gaussian around the target (:func:`encode_angle_bins`); at inference
:func:`fold_angle_bins` writes their mode (:func:`decode_angle_bins`) into the raw angle channels,
so whatever decodes the raw layout (evaluation, the exported model, the robot's predictor) reads
one angle of one mode. Where a part has two valid closing directions the regressed vector learns
their mean: an angle between them, or, for directions 90° apart (opposite on the ``2θ`` circle), a
vector near zero whose direction small changes flip.
"""

from __future__ import annotations

import sys

import numpy as np

STRIDES: tuple[int, ...] = (8, 16, 32)


# After the C classes: objectness, 2 offsets, 2 log sizes, 2 angle components, 2 object-centre
# offsets.
_HEAD_CHANNELS = 9


def num_channels(num_classes: int) -> int:
    return num_classes + _HEAD_CHANNELS


def level_shapes(size: int, strides=STRIDES) -> list[tuple[int, int]]:
    for s in strides:
        if size % s:
            raise ValueError(f"image size {size} is not a multiple of stride {s}")
    return [(size // s, size // s) for s in strides]


def num_locations(size: int, strides=STRIDES) -> int:
    return sum(h * w for h, w in level_shapes(size, strides))


def location_table(size: int, strides=STRIDES) -> dict[str, np.ndarray]:
    """Per flattened location, ``[P]`` arrays by name: its cell, stride and level.

    ``gx, gy`` (cell indices, float32), ``stride`` (float32), ``level`` (int32).
    """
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


# ---------------------------------------------------------------------------------------------
# Raw head channels <-> grasp geometry: the one reading of the layout in the module docstring.
# ---------------------------------------------------------------------------------------------
#
# Every function is elementwise and broadcasts: a per-location stride is passed shaped like the
# value it scales (``stride[:, None]`` against ``[..., P, 2]``), a scalar stride works as is.
# numpy inputs get numpy's ops, jax inputs (tracers included) jax's (jax.nn.sigmoid, jnp.exp, ...),
# so the loss and the decoder jit as usual and the numpy target encoder never loads jax.


def _jax_of(x):
    """The jax module if ``x`` is a jax array or tracer, else ``None``.

    jax is looked up, not imported: the data side uses this module with numpy alone, and a jax
    array can only exist once jax is loaded.
    """
    jax = sys.modules.get("jax")
    return jax if jax is not None and isinstance(x, jax.Array) else None


def _xp(x):
    jax = _jax_of(x)
    return np if jax is None else jax.numpy


def _sigmoid(x):
    jax = _jax_of(x)
    return 1.0 / (1.0 + np.exp(-x)) if jax is None else jax.nn.sigmoid(x)


def head_slices(num_classes: int) -> dict[str, slice]:
    """Channel slices of one location's raw head output (see the module docstring)."""
    c = num_classes
    return {
        "cls": slice(0, c),
        "obj": slice(c, c + 1),
        "offset": slice(c + 1, c + 3),
        "log_size": slice(c + 3, c + 5),
        "angle": slice(c + 5, c + 7),
        "object": slice(c + 7, c + 9),
    }


def split_head(raw) -> dict:
    """``raw [..., C + 9]`` -> its named channels, ``C`` read from the last axis.

    Returns views (numpy) or slices (jax): ``cls [..., C]`` class logits, ``obj [...]``
    objectness logit, ``offset [..., 2]`` centre-offset logits (:func:`decode_offsets`),
    ``log_size [..., 2]`` ``log(w/s), log(h/s)``, ``angle [..., 2]`` ``(sin 2θ, cos 2θ)``
    unnormalised, ``object [..., 2]`` object-centre offsets in cells
    (:func:`decode_object_centres`).
    """
    num_classes = raw.shape[-1] - _HEAD_CHANNELS
    if num_classes < 1:
        raise ValueError(
            f"raw head output has {raw.shape[-1]} channels, expected C + "
            f"{_HEAD_CHANNELS} with C >= 1 classes"
        )
    parts = {name: raw[..., s] for name, s in head_slices(num_classes).items()}
    parts["obj"] = parts["obj"][..., 0]
    return parts


def class_scores(cls_logits, obj_logit):
    """Per-class scores ``σ(obj)·σ(cls_c)`` ``[..., C]`` in [0, 1].

    ``cls_logits [..., C]``, ``obj_logit [...]`` (as :func:`split_head` gives them).
    """
    return _sigmoid(obj_logit[..., None]) * _sigmoid(cls_logits)


def decode_offsets(t):
    """Offset logits -> centre offsets in cells from the cell's top-left corner, ``2σ(t) − 0.5``."""
    return 2.0 * _sigmoid(t) - 0.5


def encode_offsets(offset):
    """Inverse of :func:`decode_offsets`: ``logit((offset + 0.5) / 2)``, offsets in (−0.5, 1.5)."""
    u = (offset + 0.5) / 2
    xp = _xp(u)
    return xp.log(u) - xp.log1p(-u)


def decode_centres(offset, cell, stride):
    """Offsets (cells) from the cells ``cell`` (gx, gy) -> centres (px): ``(cell + offset)·s``."""
    return (cell + offset) * stride


def encode_centres(centre, cell, stride):
    """Inverse of :func:`decode_centres`: centre (px) -> offset in cells from ``cell``'s corner."""
    return centre / stride - cell


def decode_sizes(log_size, stride=None, *, clip: float | None = None):
    """``log(w/s)`` -> ``w``: ``s·exp(log_size)`` pixels, or cells (``exp``) without ``stride``.

    ``clip`` bounds ``|log_size|`` before ``exp`` so an untrained head cannot overflow it.
    """
    xp = _xp(log_size)
    if clip is not None:
        log_size = xp.clip(log_size, -clip, clip)
    size = xp.exp(log_size)
    return size if stride is None else stride * size


def encode_sizes(size, stride):
    """Inverse of :func:`decode_sizes`: pixels -> ``log(size / s)``."""
    ratio = size / stride
    return _xp(ratio).log(ratio)


def decode_angles(vec):
    """``(sin 2θ, cos 2θ) [..., 2]``, any positive scale -> ``θ [...]`` in [−π/2, π/2] radians."""
    xp = _xp(vec)
    return 0.5 * xp.arctan2(vec[..., 0], vec[..., 1])


def encode_angles(theta):
    """Inverse of :func:`decode_angles`: ``θ [...]`` radians -> ``(sin 2θ, cos 2θ) [..., 2]``."""
    xp = _xp(theta)
    return xp.stack([xp.sin(2 * theta), xp.cos(2 * theta)], axis=-1)


# Bins on either side of the most likely one that the decoded angle averages over (±2 of 36 bins:
# ±10° of θ), so that the angle is finer than a bin but comes from one mode.
ANGLE_BIN_WINDOW = 2


def _angle_bin_centres(num_bins: int) -> tuple[np.ndarray, np.ndarray]:
    """``(sin φ_k, cos φ_k)`` ``[K]`` each, float32: the bin centres ``φ_k = 2πk/K`` of ``2θ``."""
    phi = 2.0 * np.pi * np.arange(num_bins) / num_bins
    return np.sin(phi).astype(np.float32), np.cos(phi).astype(np.float32)


def encode_angle_bins(vec, num_bins: int, sigma_bins: float):
    """Target angle vectors ``(sin 2θ, cos 2θ) [..., 2]`` -> soft bin labels ``[..., K]``, sum 1.

    A circular smooth label: ``q_k ∝ exp(−d_k² / 2σ²)`` with ``d_k`` the wrapped distance from
    ``2θ`` to the bin centre ``φ_k`` and ``σ = sigma_bins`` bin widths; π-periodic in ``θ`` as the
    grasp is. The vector may have any positive scale.
    """
    xp = _xp(vec)
    sin_k, cos_k = _angle_bin_centres(num_bins)
    phi = xp.arctan2(vec[..., 0], vec[..., 1])[..., None]
    d = xp.arctan2(
        xp.sin(phi) * cos_k - xp.cos(phi) * sin_k, xp.cos(phi) * cos_k + xp.sin(phi) * sin_k
    )
    sigma = sigma_bins * 2.0 * np.pi / num_bins
    logq = -0.5 * xp.square(d / sigma)
    q = xp.exp(logq - logq.max(axis=-1, keepdims=True))
    return q / q.sum(axis=-1, keepdims=True)


def decode_angle_bins(logits, window: int = ANGLE_BIN_WINDOW):
    """Angle-bin logits ``[..., K]`` -> ``(sin 2θ, cos 2θ) [..., 2]`` of their most likely mode.

    The probability-weighted mean of the bin centres within ``window`` bins of the most likely
    bin: finer than a bin, and never between two modes further apart than the window. Positive
    scale (the window's probability mass), as :func:`decode_angles` takes it. Made of argmax,
    products and sums only, so it exports to ONNX as it is.
    """
    xp = _xp(logits)
    num_bins = logits.shape[-1]
    sin_k, cos_k = _angle_bin_centres(num_bins)
    z = logits - logits.max(axis=-1, keepdims=True)
    p = xp.exp(z)
    p = p / p.sum(axis=-1, keepdims=True)
    best = (xp.arange(num_bins) == logits.argmax(axis=-1)[..., None]).astype(p.dtype)
    sin_b, cos_b = (best * sin_k).sum(axis=-1), (best * cos_k).sum(axis=-1)
    # cos(φ_k − φ_best) above the cosine of (window + ½) bins: within the window, either side.
    near = cos_k * cos_b[..., None] + sin_k * sin_b[..., None]
    inside = (near > np.cos((window + 0.5) * 2.0 * np.pi / num_bins)).astype(p.dtype)
    w = p * inside
    return xp.stack([(w * sin_k).sum(axis=-1), (w * cos_k).sum(axis=-1)], axis=-1)


def fold_angle_bins(raw, angle_logits, window: int = ANGLE_BIN_WINDOW):
    """``raw [..., C + 9]`` with its angle channels replaced by :func:`decode_angle_bins` of
    ``angle_logits [..., K]``: the raw layout every decoder reads, the angle from the bins."""
    xp = _xp(raw)
    a = head_slices(raw.shape[-1] - _HEAD_CHANNELS)["angle"]
    vec = decode_angle_bins(angle_logits, window).astype(raw.dtype)
    return xp.concatenate([raw[..., : a.start], vec, raw[..., a.stop :]], axis=-1)


def decode_object_centres(centre, offset, stride):
    """Grasp centres (px) and object-centre offsets (cells) -> object centres (px): ``c + s·d``."""
    return centre + stride * offset


def encode_object_centres(object_centre, centre, stride):
    """Inverse of :func:`decode_object_centres`: ``(object_centre − centre) / s``, in cells."""
    return (object_centre - centre) / stride
