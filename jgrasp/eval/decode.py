"""Raw head outputs -> scored grasp candidates (jitted).

The raw layout is :mod:`jgrasp.core.grid`'s: per flattened location ``[C class
logits | obj | tx ty | log w/s, log h/s | sin2θ cos2θ]``. A candidate is::

    cx = (gx + 2σ(tx) − 0.5)·s      w = s·exp(log w/s)      θ = atan2(sin2θ, cos2θ) / 2
    score = σ(obj)·σ(cls_c)

with ``c`` the best class (``per_class=False``) or every class in turn
(``per_class=True``: a location may then give one candidate per class, as in
multi-label YOLO decoding). The ``top_k`` best candidates are kept, so the
output has a static shape and the whole decoder jits. Candidates are in input
pixels; :func:`data_pipeline.augment.unletterbox_grasps` maps them to the original image.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jgrasp.core import grid


@functools.partial(jax.jit, static_argnames=("image_size", "num_classes", "top_k", "per_class", "strides"))
def decode(raw: jax.Array, *, image_size: int, num_classes: int, top_k: int,
           per_class: bool = False, strides: tuple[int, ...] = grid.STRIDES) -> dict[str, jax.Array]:
    """Decodes a batch of raw head outputs into its ``top_k`` best candidates.

    Args:
      raw: ``[B, P, C + 7]`` float32 logits in the :mod:`jgrasp.core.grid` layout.
      image_size: input side ``S`` in pixels (fixes ``P`` and the grid).
      num_classes: ``C``.
      top_k: candidates kept per image (static); clipped to the number available.
      per_class: see the module docstring.

    Returns:
      ``grasps [B, K, 5]`` (cx, cy, w, h, θ) in input pixels / radians, θ in
      [-π/2, π/2]; ``cls [B, K] int32``; ``score [B, K]`` in [0, 1], sorted
      descending.
    """
    table = grid.location_table(image_size, strides)
    p = len(table["gx"])
    if raw.shape[1:] != (p, grid.num_channels(num_classes)):
        raise ValueError(f"raw outputs have shape {raw.shape}, expected [B, {p}, {grid.num_channels(num_classes)}] "
                         f"for image size {image_size} and {num_classes} classes")
    raw = raw.astype(jnp.float32)
    c = num_classes
    stride = jnp.asarray(table["stride"])
    offset = 2.0 * jax.nn.sigmoid(raw[..., c + 1:c + 3]) - 0.5            # [B, P, 2] cells
    cx = (jnp.asarray(table["gx"]) + offset[..., 0]) * stride
    cy = (jnp.asarray(table["gy"]) + offset[..., 1]) * stride
    # Clip the log-size so an untrained head cannot overflow exp.
    size = stride[:, None] * jnp.exp(jnp.clip(raw[..., c + 3:c + 5], -10.0, 10.0))
    theta = 0.5 * jnp.arctan2(raw[..., c + 5], raw[..., c + 6])
    grasps = jnp.stack([cx, cy, size[..., 0], size[..., 1], theta], axis=-1)  # [B, P, 5]

    class_scores = jax.nn.sigmoid(raw[..., c:c + 1]) * jax.nn.sigmoid(raw[..., :c])  # [B, P, C]
    if per_class:
        flat = class_scores.reshape(raw.shape[0], p * c)
        k = min(top_k, p * c)
        score, idx = jax.lax.top_k(flat, k)
        location, cls = idx // c, idx % c
    else:
        k = min(top_k, p)
        score, location = jax.lax.top_k(class_scores.max(axis=-1), k)
        cls = jnp.take_along_axis(class_scores.argmax(axis=-1), location, axis=1)
    grasps = jnp.take_along_axis(grasps, location[..., None], axis=1)
    return {"grasps": grasps, "cls": cls.astype(jnp.int32), "score": score}
