"""Task-aligned assignment (TOOD / YOLOv8-11 "TAL") on the anchor-free grid.

Static shapes, pure jnp. For one image with ``P`` locations and ``G`` padded
ground-truth rectangles:

1. **Candidates.** Location ``p`` (cell ``(gx, gy)`` of stride ``s``) is a candidate for
   gt ``g`` when the cell centre ``((gx + ½)s, (gy + ½)s)`` lies inside the rotated
   rectangle and the gt centre is reachable from the cell, i.e. its offset
   ``c/s − (gx, gy)`` is in (−0.5, 1.5) on both axes (the head's ``2σ(t) − 0.5``
   range; TAL's distance-to-sides boxes have no such limit, this head does). The cell
   that contains the gt centre is a candidate on every level, so a thin or small
   rectangle that covers no cell centre still gets one.
2. **Metric.** ``t = s^α · u^β`` with ``s`` the predicted score of the gt's class
   (objectness × class probability, as the decoder ranks) and ``u`` the ProbIoU of
   the predicted rectangle at ``p`` with the gt (:mod:`jgrasp.train.box_gaussian`).
3. **Top-k.** Each valid gt takes its ``k`` candidates of largest ``t`` (fewer when it
   has fewer candidates).
4. **Conflicts.** A location taken by several gts keeps the one of largest ``t``
   (then the lowest gt index).

Inputs are treated as constants (the caller stops their gradients).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jgrasp.train import box_gaussian


def candidates(cell_xy, stride, gt_box):
    """``[P, G] bool``: rule 1.

    Args:
      cell_xy: ``[P, 2]`` cell indices (gx, gy), float.
      stride: ``[P]`` pixels per cell.
      gt_box: ``[G, 5]`` (cx, cy, w, h, θ) in pixels, radians.
    """
    s = stride[:, None]
    centre = (cell_xy + 0.5) * stride[:, None]  # [P, 2] px
    rel_x = centre[:, None, 0] - gt_box[None, :, 0]
    rel_y = centre[:, None, 1] - gt_box[None, :, 1]
    cos, sin = jnp.cos(gt_box[:, 4]), jnp.sin(gt_box[:, 4])
    along = rel_x * cos + rel_y * sin  # along the closing direction (w)
    across = -rel_x * sin + rel_y * cos
    inside = (jnp.abs(along) <= 0.5 * gt_box[:, 2]) & (jnp.abs(across) <= 0.5 * gt_box[:, 3])
    off_x = gt_box[None, :, 0] / s - cell_xy[:, None, 0]
    off_y = gt_box[None, :, 1] / s - cell_xy[:, None, 1]
    reachable = (off_x > -0.5) & (off_x < 1.5) & (off_y > -0.5) & (off_y < 1.5)
    own_cell = (off_x >= 0) & (off_x < 1) & (off_y >= 0) & (off_y < 1)
    return (inside & reachable) | own_cell


def task_aligned(
    scores,
    pred_box,
    cell_xy,
    stride,
    gt_box,
    gt_cls,
    gt_valid,
    *,
    topk: int,
    alpha: float,
    beta: float,
):
    """Assigns one image's locations to its ground truth (rules 1-4).

    Args:
      scores: ``[P, C]`` predicted class scores in [0, 1].
      pred_box: ``[P, 5]`` predicted (cx, cy, w, h, θ) in pixels; only ``(sin 2θ, cos 2θ)``
        of the angle matters, passed as ``pred_box[:, 4]`` = θ.
      cell_xy, stride: the grid (``jgrasp.core.grid.location_table``), ``[P, 2]`` and ``[P]``.
      gt_box: ``[G, 5]`` in pixels; ``gt_cls`` ``[G]`` int; ``gt_valid`` ``[G]`` bool
        (padding False).
      topk, alpha, beta: rule 3's ``k`` and rule 2's exponents.

    Returns:
      ``(positive [P] bool, gt_index [P] int32, metric [P] float32)``: ``gt_index`` is 0
      and ``metric`` 0 where not positive.
    """
    p = scores.shape[0]
    pred_doubled = jnp.stack([jnp.sin(2 * pred_box[:, 4]), jnp.cos(2 * pred_box[:, 4])], -1)
    gt_doubled = jnp.stack([jnp.sin(2 * gt_box[:, 4]), jnp.cos(2 * gt_box[:, 4])], -1)
    iou = box_gaussian.probiou(
        pred_box[:, None, :2],
        pred_box[:, None, 2:4],
        pred_doubled[:, None],
        gt_box[None, :, :2],
        gt_box[None, :, 2:4],
        gt_doubled[None],
    )  # [P, G]
    score = jnp.take_along_axis(scores, jnp.broadcast_to(gt_cls[None, :], (p, gt_cls.shape[0])), 1)
    metric = jnp.power(jnp.maximum(score, 0.0), alpha) * jnp.power(jnp.maximum(iou, 0.0), beta)
    cand = candidates(cell_xy, stride, gt_box) & gt_valid[None, :]
    ranked = jnp.where(cand, metric, -1.0).T  # [G, P]
    k = min(int(topk), p)
    _, top_idx = jax.lax.top_k(ranked, k)  # [G, k]
    in_top = (
        jnp.zeros((gt_box.shape[0], p), bool)
        .at[jnp.arange(gt_box.shape[0])[:, None], top_idx]
        .set(True)
    )
    taken = in_top.T & cand  # [P, G]
    contest = jnp.where(taken, metric, -1.0)
    gt_index = jnp.argmax(contest, axis=1).astype(jnp.int32)
    positive = jnp.any(taken, axis=1)
    best = jnp.take_along_axis(metric, gt_index[:, None], 1)[:, 0]
    return positive, jnp.where(positive, gt_index, 0), jnp.where(positive, best, 0.0)
