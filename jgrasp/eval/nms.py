"""Greedy rotated non-maximum suppression on the host, and a sparse rotated IoU (shapely).

Exact polygon intersection costs ~0.1 ms a pair, so neither function computes
all N² of them: an STR-tree over the rectangles' bounding boxes yields the
pairs that can overlap at all (everything else has IoU 0), and NMS computes
IoUs lazily, only between a kept candidate and its not yet suppressed
neighbours, skipping pairs whose area ratio already bounds the IoU below the
threshold (``IoU ≤ min(A, B) / max(A, B)``).
"""

from __future__ import annotations

import numpy as np
import shapely

from jgrasp.core import geometry


def rotated_iou_sparse(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise rotated IoU of ``a [N, 5]`` and ``b [M, 5]`` -> ``[N, M]`` float64.

    Equal to :func:`jgrasp.core.geometry.rotated_iou_matrix`; only pairs whose
    bounding boxes overlap are intersected.
    """
    a = np.asarray(a, np.float64).reshape(-1, 5)
    b = np.asarray(b, np.float64).reshape(-1, 5)
    iou = np.zeros((len(a), len(b)))
    if len(a) == 0 or len(b) == 0:
        return iou
    pa, pb = geometry.grasp_polygons(a), geometry.grasp_polygons(b)
    i, j = shapely.STRtree(pb).query(pa)  # bounding-box overlaps: (index into a, index into b)
    inter = shapely.area(shapely.intersection(pa[i], pb[j]))
    union = a[i, 2] * a[i, 3] + b[j, 2] * b[j, 3] - inter
    iou[i, j] = inter / np.maximum(union, 1e-12)
    return iou


def rotated_nms(
    grasps: np.ndarray,
    scores: np.ndarray,
    iou_threshold: float,
    classes: np.ndarray | None = None,
    max_detections: int | None = None,
) -> np.ndarray:
    """Greedy NMS: keep the best candidate, drop those with IoU > ``iou_threshold`` to it, repeat.

    Args:
      grasps: ``[N, 5]`` (cx, cy, w, h, θ) pixels, radians.
      scores: ``[N]``.
      iou_threshold: rotated IoU above which the lower-scored candidate is suppressed.
      classes: ``[N]`` int; when given, only candidates of the same class suppress
        each other (per-class NMS); ``None`` = class-agnostic.
      max_detections: keep at most this many.

    Returns the kept indices ``[K] int64``, by descending score.
    """
    g = np.asarray(grasps, np.float64).reshape(-1, 5)
    scores = np.asarray(scores, np.float64).reshape(-1)
    n = len(scores)
    if n == 0:
        return np.zeros(0, np.int64)
    classes = np.zeros(n, np.int64) if classes is None else np.asarray(classes).reshape(-1)
    polys = geometry.grasp_polygons(g)
    area = g[:, 2] * g[:, 3]
    qi, qj = shapely.STRtree(polys).query(
        polys
    )  # candidate neighbour pairs (bounding boxes overlap)
    by_i = np.argsort(qi, kind="stable")
    qi, qj = qi[by_i], qj[by_i]
    starts = np.searchsorted(qi, np.arange(n + 1))

    suppressed = np.zeros(n, bool)
    keep = []
    for i in np.argsort(-scores, kind="stable"):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed[i] = True  # kept ones leave the pool too
        if max_detections is not None and len(keep) >= max_detections:
            break
        j = qj[starts[i] : starts[i + 1]]
        j = j[
            ~suppressed[j]
            & (classes[j] == classes[i])
            & (np.minimum(area[j], area[i]) > iou_threshold * np.maximum(area[j], area[i]))
        ]
        if len(j) == 0:
            continue
        inter = shapely.area(shapely.intersection(polys[i], polys[j]))
        iou = inter / np.maximum(area[i] + area[j] - inter, 1e-12)
        suppressed[j[iou > iou_threshold]] = True
    return np.asarray(keep, np.int64)


def vote_boxes(
    kept: np.ndarray,
    grasps: np.ndarray,
    scores: np.ndarray,
    vote_iou: float,
    classes: np.ndarray | None = None,
) -> np.ndarray:
    """Box voting after NMS: each kept rectangle becomes the score-weighted mean of the candidates
    of its class that overlap it by rotated IoU ≥ ``vote_iou`` (itself included).

    ``kept [K]`` indices into ``grasps [N, 5]`` (cx, cy, w, h, θ; pixels, radians), ``scores [N]``,
    ``classes [N]`` (``None``: class-agnostic). Returns the ``[K, 5]`` voted rectangles; a kept one
    with no other voter is returned unchanged. Centres and sizes are averaged directly, angles as
    doubled-angle unit vectors (θ and θ + π are the same grasp); a voter whose angle is more than
    45° from the kept one's describes the same rectangle as ``(h, w, θ ± 90°)`` and is turned into
    that form first, so sizes are averaged along the same axes.
    """
    g = np.asarray(grasps, np.float64).reshape(-1, 5)
    kept = np.asarray(kept, np.int64).reshape(-1)
    scores = np.asarray(scores, np.float64).reshape(-1)
    out = g[kept].copy()
    if len(kept) == 0 or vote_iou <= 0:
        return out
    classes = np.zeros(len(g), np.int64) if classes is None else np.asarray(classes).reshape(-1)
    iou = rotated_iou_sparse(g[kept], g)
    for k, i in enumerate(kept):
        voters = np.flatnonzero((iou[k] >= vote_iou) & (classes == classes[i]))
        if len(voters) < 2:
            continue
        v = g[voters].copy()
        turned = geometry.angle_difference(v[:, 4], g[i, 4]) > np.pi / 4
        v[turned, 2], v[turned, 3] = v[turned, 3], v[turned, 2].copy()
        v[turned, 4] += np.pi / 2
        w = scores[voters]
        if w.sum() <= 0:
            continue  # zero-score candidates (score_threshold 0) carry no vote
        out[k, :4] = (v[:, :4] * w[:, None]).sum(axis=0) / w.sum()
        out[k, 4] = geometry.wrap_angle(
            0.5 * np.arctan2((w * np.sin(2 * v[:, 4])).sum(), (w * np.cos(2 * v[:, 4])).sum())
        )
    return out


def group_objects(
    kept: np.ndarray,
    grasps: np.ndarray,
    object_centres: np.ndarray,
    radius: float,
    classes: np.ndarray | None = None,
) -> np.ndarray:
    """One grasp per object: greedy over ``kept`` (indices, best first), a detection is dropped
    when the object centre it predicts lies within ``radius · w`` of the predicted object centre
    of a higher-ranked detection kept here, ``w`` that detection's opening width.

    Rotated NMS cannot do this: two grasps at either end of one shaft do not overlap. Grasps on
    two touching parallel parts predict object centres about one part width apart, a little
    under one opening width (the opening adds the jaws' clearance), so ``radius`` below ~0.5
    keeps them apart.

    Args:
      kept: ``[K]`` indices into ``grasps``, by descending score (what :func:`rotated_nms` returns).
      grasps: ``[N, 5]`` (cx, cy, w, h, θ), pixels, radians.
      object_centres: ``[N, 2]`` predicted object centres, pixels.
      radius: in opening widths; ``<= 0`` keeps everything.
      classes: ``[N]`` int; when given only detections of one class group (``None``: any).

    Returns the indices of ``kept`` that remain ``[K'] int64``, in their order.
    """
    kept = np.asarray(kept, np.int64).reshape(-1)
    if radius <= 0 or len(kept) < 2:
        return kept
    g = np.asarray(grasps, np.float64).reshape(-1, 5)
    centres = np.asarray(object_centres, np.float64).reshape(-1, 2)
    classes = np.zeros(len(g), np.int64) if classes is None else np.asarray(classes).reshape(-1)
    c, cls, reach = centres[kept], classes[kept], radius * g[kept, 2]
    dist = np.linalg.norm(c[:, None, :] - c[None, :, :], axis=-1)  # [K, K]
    # [i, j]: i (ranked above j) claims j's object.
    claims = (dist < reach[:, None]) & (cls[:, None] == cls[None, :])
    alive = np.ones(len(kept), bool)
    for i in range(len(kept)):
        if alive[i]:
            alive[i + 1 :] &= ~claims[i, i + 1 :]
    return kept[alive]
