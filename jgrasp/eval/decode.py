"""Raw head outputs -> scored grasp candidates (jitted).

The raw layout and its decoding are :mod:`jgrasp.core.grid`'s (``split_head``,
``decode_*``). A candidate is::

    cx = (gx + 2σ(tx) − 0.5)·s      w = s·exp(log w/s)      θ = atan2(sin2θ, cos2θ) / 2
    score = σ(obj)·σ(cls_c)          object centre = (cx, cy) + s·(dx, dy)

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
import numpy as np

from jgrasp.core import grid

# Log sizes are clipped before exp so an untrained head cannot overflow it (e^10 cells is far
# beyond any image).
_LOG_SIZE_CLIP = 10.0


@functools.partial(
    jax.jit, static_argnames=("image_size", "num_classes", "top_k", "per_class", "strides")
)
def decode(
    raw: jax.Array,
    *,
    image_size: int,
    num_classes: int,
    top_k: int,
    per_class: bool = False,
    strides: tuple[int, ...] = grid.STRIDES,
) -> dict[str, jax.Array]:
    """Decodes a batch of raw head outputs into its ``top_k`` best candidates.

    Args:
      raw: ``[B, P, C + 9]`` float32 logits in the :mod:`jgrasp.core.grid` layout.
      image_size: input side ``S`` in pixels (fixes ``P`` and the grid).
      num_classes: ``C``.
      top_k: candidates kept per image (static); clipped to the number available.
      per_class: see the module docstring.

    Returns:
      ``grasps [B, K, 5]`` (cx, cy, w, h, θ) in input pixels / radians, θ in
      [-π/2, π/2]; ``cls [B, K] int32``; ``score [B, K]`` in [0, 1], sorted
      descending; ``object_centre [B, K, 2]`` the centre (input px) of the object each
      candidate predicts it grasps.
    """
    table = grid.location_table(image_size, strides)
    p = len(table["gx"])
    channels = grid.num_channels(num_classes)
    if raw.shape[1:] != (p, channels):
        raise ValueError(
            f"raw outputs have shape {raw.shape}, expected [B, {p}, {channels}] "
            f"for image size {image_size} and {num_classes} classes"
        )
    head = grid.split_head(raw.astype(jnp.float32))
    c = num_classes
    stride = jnp.asarray(table["stride"])[:, None]  # [P, 1]
    cell = jnp.asarray(np.stack([table["gx"], table["gy"]], -1))  # [P, 2]
    centres = grid.decode_centres(grid.decode_offsets(head["offset"]), cell, stride)
    grasps = jnp.concatenate(
        [
            centres,
            grid.decode_sizes(head["log_size"], stride, clip=_LOG_SIZE_CLIP),
            grid.decode_angles(head["angle"])[..., None],
        ],
        axis=-1,
    )  # [B, P, 5]
    object_centre = grid.decode_object_centres(centres, head["object"], stride)  # [B, P, 2]

    class_scores = grid.class_scores(head["cls"], head["obj"])  # [B, P, C]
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
    object_centre = jnp.take_along_axis(object_centre, location[..., None], axis=1)
    return {
        "grasps": grasps,
        "cls": cls.astype(jnp.int32),
        "score": score,
        "object_centre": object_centre,
    }


def unmirror(candidates: dict[str, jax.Array], image_size: int) -> dict[str, jax.Array]:
    """:func:`decode`'s candidates of a left-right mirrored input, in the input's own pixels.

    Pixel centres lie at ``+0.5`` (:mod:`jgrasp.core.geometry`), so mirroring ``images[:, :, ::-1]``
    maps ``x`` to ``S − x``; a grasp's angle, measured from ``+x`` towards ``+y``, becomes ``−θ``
    (still in [-π/2, π/2]).
    """
    g = candidates["grasps"]
    grasps = jnp.stack([image_size - g[..., 0], g[..., 1], g[..., 2], g[..., 3], -g[..., 4]], -1)
    oc = candidates["object_centre"]
    return {
        **candidates,
        "grasps": grasps,
        "object_centre": jnp.stack([image_size - oc[..., 0], oc[..., 1]], -1),
    }


def merge(a: dict[str, jax.Array], b: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Two candidate sets of the same images as one ``[B, K_a + K_b]`` set, sorted by score."""
    order = jnp.argsort(-jnp.concatenate([a["score"], b["score"]], axis=1), axis=1)

    def joined(key):
        both = jnp.concatenate([a[key], b[key]], axis=1)
        index = order.reshape(order.shape + (1,) * (both.ndim - 2))
        return jnp.take_along_axis(both, index, axis=1)

    return {key: joined(key) for key in a}


def decode_views(
    raw: jax.Array,
    mirrored: jax.Array | None = None,
    *,
    image_size: int,
    num_classes: int,
    top_k: int,
    per_class: bool = False,
) -> dict[str, jax.Array]:
    """:func:`decode` of ``raw``, joined (``mirrored`` given: the raw head ``[B, P, C + 9]`` of the
    same images mirrored left-right, ``eval.flip_tta``) by the mirror images' top-k, mapped back
    (:func:`unmirror`, :func:`merge`): ``2 · top_k`` candidates per image then."""
    kw = dict(image_size=image_size, num_classes=num_classes, top_k=top_k, per_class=per_class)
    out = decode(raw, **kw)
    if mirrored is None:
        return out
    return merge(out, unmirror(decode(mirrored, **kw), image_size))
