"""Ground truth -> head targets on the anchor-free grid of :mod:`jgrasp.core.grid`.

Assignment rule (documented once, mirrored by the loss):

1. **Level.** A grasp of size ``m = max(w, h)`` (pixels, after letterbox)
   goes to the first level whose ``size_ratio · stride ≥ m`` (default ratio 8:
   ≤ 64 px on stride 8, ≤ 128 px on stride 16, the rest on stride 32).
2. **Cells.** On that level it claims the cell containing its centre and the
   two neighbouring cells nearest to the centre (one in x, one in y), as in
   YOLOv5; the centre offset of each claimed cell is in (−0.5, 1.5) cells,
   which the head's ``2·sigmoid(t) − 0.5`` parametrisation covers.
3. **Grasps per object.** With ``grasps_per_object = k > 0`` only each
   object's ``k`` best grasps (quality, then area, then index; among those
   whose centre is inside the image) are objectness positives; the cells of
   its other grasps have objectness target 0 but still carry the box, angle and
   class targets (``weight > 0``). Object-matched evaluation
   (:mod:`jgrasp.eval.metrics`) counts an object once and a second detection on
   it as a false positive, so a head whose objectness is trained on all ~5
   alternative rectangles of each object spends most of its confident
   detections on false positives; ``k = 1`` teaches one confident detection
   per object, at its best (middle, level, clear) grasp, while the geometry
   still learns from every labelled grasp. ``k = 0`` (default) makes every
   grasp an objectness positive; ``k = 1`` showed no clear gain on the
   quickstart (README § Results), so the default stays 0.
4. **Conflicts.** A cell claimed by several grasps keeps the one with the
   highest quality, then the smallest area, then the lowest index. The first
   later claimant of the same object whose closing direction differs from the
   kept one's by more than :data:`ALTERNATIVE_MIN_ANGLE_DEG` is the cell's
   *alternative* (``*_alt`` keys, written with ``alternatives=True``; where
   there is none they repeat the kept grasp): on a near-square part, or where
   a bracket's legs meet, two grasps in different directions are both right at
   the cell and the image hardly says which one the priority picked.
   ``config.loss.alternative_targets`` lets the loss regress towards whichever
   of the two the prediction is closer to (:mod:`jgrasp.train.losses`).
5. **Weights.** A positive's regression/objectness weight is the visibility
   ``v_i`` (Eq. 2) of its object, floored at ``min_weight`` so heavily occluded
   parts still learn. With ``object_balance = α > 0`` the floored weight is then
   multiplied by ``(n̄ / n_o)^α``, ``n_o`` the cells the object kept and ``n̄``
   their mean over the image's objects that kept one: an object's share of the
   image's positives no longer grows with its count of labelled grasps (a part
   labelled once claims 3 cells, one labelled every 4 mm along its length 8-12 at
   the median), and with α = 1 every object of an image weighs ``n̄`` times its
   floored visibility in total (the factors then average 1 over the kept cells).
   Rule-based positives only: ``loss.assigner = "tal"`` picks its own.

Targets, all flattened over the ``P`` locations:

=============  =============  ===============================================
key            shape, dtype   meaning
=============  =============  ===============================================
``obj``        [P] float32    objectness target: 1 where a grasp is assigned (one of its
                              object's k best, rule 3), else 0
``cls``        [P] int32      class id of the assigned grasp, 0 where none
``box``        [P, 4] f32     offset_x, offset_y (cells), log(w/s), log(h/s)
                              (:func:`jgrasp.core.grid.encode_centres`, ``encode_sizes``)
``angle``      [P, 2] f32     (sin 2θ, cos 2θ) of the assigned grasp (``grid.encode_angles``)
``objc``       [P, 2] f32     offset (cells) from the assigned grasp's centre to its object's
                              centre, the mean centre of that object's grasps
                              (``grid.encode_object_centres``); 0 where none
``box_alt``,   as ``box``,    with ``alternatives=True``: the same for the cell's
``angle_alt``, ``angle``,     alternative grasp (rule 4); equal to ``box``, ``angle``,
``objc_alt``   ``objc``       ``objc`` where the cell has none
``weight``     [P] float32    positive weight (visibility) where a grasp is assigned, else 0:
                              the mask of the box, angle and class terms
``att``        [P] float32    attention target: the visibility-weighted visible
                              object mask (with ``att_seam_px > 0``, Eq. 4's seams
                              between adjacent objects lowered, :func:`attention_target`),
                              area-averaged to each cell
=============  =============  ===============================================

With ``max_gt = G > 0`` the dict also carries the image's ground truth for assigners that
work inside the loss (``config.loss.assigner = "tal"``, :mod:`jgrasp.train.assign`), padded to a
static ``G`` (grasps whose centre is inside the image, in claim-priority order, the first
``G`` kept):

=============  =============  ===============================================
``gt_box``     [G, 5] f32     (cx, cy, w, h, θ) in input pixels, radians
``gt_cls``     [G] int32      class id
``gt_weight``  [G] float32    visibility floored at ``min_weight`` (rule 5); 0 = padding
``gt_objc``    [G, 2] f32     its object's centre (the mean of its grasps' centres), input pixels
=============  =============  ===============================================
"""

from __future__ import annotations

import cv2
import numpy as np

from jgrasp.core import geometry, grid

# Rule 4: a later claimant of a cell is its alternative when its closing direction differs from
# the kept grasp's by more than this (degrees): another grasp family, not a neighbouring position.
ALTERNATIVE_MIN_ANGLE_DEG = 30.0


def encode_targets(
    grasps: np.ndarray,
    grasp_class: np.ndarray,
    grasp_quality: np.ndarray,
    grasp_weight: np.ndarray,
    attention_map: np.ndarray,
    size: int,
    strides=grid.STRIDES,
    size_ratio: float = 8.0,
    min_weight: float = 0.25,
    grasp_object: np.ndarray | None = None,
    grasps_per_object: int = 0,
    max_gt: int = 0,
    alternatives: bool = False,
    object_balance: float = 0.0,
) -> dict[str, np.ndarray]:
    """Encodes one image's grasps.

    Args:
      grasps: ``[N, 5]`` (cx, cy, w, h, θ) in pixels of the ``size × size`` input, radians.
      grasp_class: ``[N]`` int class ids.
      grasp_quality: ``[N]`` in [0, 1], used to break conflicts.
      grasp_weight: ``[N]`` visibility of each grasp's object (Eq. 2).
      attention_map: ``[size, size]`` float32 in [0, 1] (visible objects × visibility).
      size: input side in pixels.
      grasp_object: ``[N]`` int object of each grasp; needed when ``grasps_per_object > 0``;
        ``None``: each grasp is its own object (object centre = grasp centre).
      grasps_per_object: objectness positives per object (rule 3); 0 = every grasp.
      max_gt: padded ground-truth slots ``G`` added as ``gt_*`` keys; 0 = none (the default).
      alternatives: add each cell's alternative grasp as the ``*_alt`` keys (rule 4).
      object_balance: exponent α of rule 5's per-object factor ``(n̄ / n_o)^α``; 0 = off. The
        ``gt_weight`` slots (``max_gt``) are not balanced; with ``grasp_object=None`` each grasp
        is balanced as its own object.

    Returns the dict documented in the module docstring.
    """
    p = grid.num_locations(size, strides)
    obj = np.zeros(p, np.float32)
    cls = np.zeros(p, np.int32)
    box = np.zeros((p, 4), np.float32)
    angle = np.zeros((p, 2), np.float32)
    angle[:, 1] = 1.0
    weight = np.zeros(p, np.float32)
    objc = np.zeros((p, 2), np.float32)
    shapes = grid.level_shapes(size, strides)

    g = np.asarray(grasps, np.float64).reshape(-1, 5)
    inside = (g[:, 0] >= 0) & (g[:, 0] < size) & (g[:, 1] >= 0) & (g[:, 1] < size)
    # Claim priority: best quality first, then small area; later writers lose.
    key = np.lexsort((np.arange(len(g)), g[:, 2] * g[:, 3], -np.asarray(grasp_quality, np.float64)))
    key = key[inside[key]]
    object_centre = _object_centres(g[:, :2], grasp_object)
    # Each grasp its own object when none are given (object centre = grasp centre).
    owner = np.arange(len(g)) if grasp_object is None else np.asarray(grasp_object).reshape(-1)
    objectness = np.ones(len(g), np.float32)
    if grasps_per_object > 0:
        if grasp_object is None:
            raise ValueError("grasps_per_object > 0 needs grasp_object (the object of each grasp)")
        objectness[key] = (_rank_within(owner[key]) < grasps_per_object).astype(np.float32)

    # Every claim (grasp, cell) in priority order: rules 1-2 for all grasps at once.
    claims = _claims(g[key], size, strides, size_ratio)
    grasp_of, cell_of = key[claims["grasp"]], claims["cell"]
    # Rule 4: the first claimant of a cell keeps it.
    kept_cell, first = np.unique(cell_of, return_index=True)
    kept = grasp_of[first]
    stride_of = np.asarray(strides, np.float64)[claims["level"]]

    def targets_of(rows):
        """(box [n, 4], angle [n, 2], objc [n, 2]) of the claims ``rows``, float64."""
        i, s = grasp_of[rows], stride_of[rows]
        box_k = np.stack(
            [
                grid.encode_centres(g[i, 0], claims["x"][rows], s),
                grid.encode_centres(g[i, 1], claims["y"][rows], s),
                grid.encode_sizes(g[i, 2], s),
                grid.encode_sizes(g[i, 3], s),
            ],
            axis=-1,
        )
        objc_k = grid.encode_object_centres(object_centre[i], g[i, :2], s[:, None])
        return box_k, grid.encode_angles(g[i, 4]), objc_k

    obj[kept_cell] = objectness[kept]
    cls[kept_cell] = np.asarray(grasp_class, np.int64)[kept]
    box[kept_cell], angle[kept_cell], objc[kept_cell] = targets_of(first)
    weight[kept_cell] = np.maximum(np.asarray(grasp_weight, np.float64)[kept], min_weight)
    if object_balance < 0:
        raise ValueError(f"object_balance must be >= 0, got {object_balance}")
    if object_balance > 0 and len(kept):
        _, cell_owner = np.unique(owner[kept], return_inverse=True)
        cells = np.bincount(cell_owner).astype(np.float64)
        weight[kept_cell] *= ((cells.mean() / cells) ** float(object_balance))[cell_owner]
    if alternatives:
        box_alt, angle_alt, objc_alt = box.copy(), angle.copy(), objc.copy()
        # A later claimant of the same object, turned by more than the minimum: the first such
        # claimant of each cell is its alternative.
        winner = np.full(p, -1, np.int64)
        winner[kept_cell] = kept
        rival = winner[cell_of]
        later = np.ones(len(cell_of), bool)
        later[first] = False
        later &= owner[grasp_of] == owner[rival]
        later &= geometry.angle_difference(g[grasp_of, 4], g[rival, 4]) > np.deg2rad(
            ALTERNATIVE_MIN_ANGLE_DEG
        )
        rows = np.flatnonzero(later)
        alt_cell, alt_first = np.unique(cell_of[rows], return_index=True)
        rows = rows[alt_first]
        box_alt[alt_cell], angle_alt[alt_cell], objc_alt[alt_cell] = targets_of(rows)

    att = np.concatenate(
        [
            cv2.resize(
                attention_map.astype(np.float32), (gw, gh), interpolation=cv2.INTER_AREA
            ).ravel()
            for gh, gw in shapes
        ]
    )
    out = {
        "obj": obj,
        "cls": cls,
        "box": box,
        "angle": angle,
        "objc": objc,
        "weight": weight,
        "att": att.astype(np.float32),
    }
    if alternatives:
        out.update(box_alt=box_alt, angle_alt=angle_alt, objc_alt=objc_alt)
    if max_gt > 0:
        keep = key[:max_gt]
        out["gt_box"] = np.zeros((max_gt, 5), np.float32)
        out["gt_cls"] = np.zeros(max_gt, np.int32)
        out["gt_weight"] = np.zeros(max_gt, np.float32)
        out["gt_objc"] = np.zeros((max_gt, 2), np.float32)
        out["gt_objc"][: len(keep)] = object_centre[keep]
        out["gt_box"][: len(keep)] = g[keep]
        out["gt_cls"][: len(keep)] = np.asarray(grasp_class, np.int64)[keep]
        out["gt_weight"][: len(keep)] = np.maximum(
            np.asarray(grasp_weight, np.float32)[keep], min_weight
        )
    return out


def _rank_within(groups: np.ndarray) -> np.ndarray:
    """``[N]`` int: how many earlier entries of ``groups [N]`` have the same value."""
    order = np.argsort(groups, kind="stable")
    sorted_groups = groups[order]
    starts = np.flatnonzero(np.r_[True, sorted_groups[1:] != sorted_groups[:-1]])
    run = np.repeat(starts, np.diff(np.r_[starts, len(groups)]))
    rank = np.empty(len(groups), np.int64)
    rank[order] = np.arange(len(groups)) - run
    return rank


def _claims(g: np.ndarray, size: int, strides, size_ratio: float) -> dict[str, np.ndarray]:
    """Rules 1-2 for grasps ``g [N, 5]`` (pixels, centres inside the image), in their order.

    Returns ``[K]`` arrays, the claims on the grid in order (grasp by grasp, then its centre
    cell, the nearer neighbour in x, the nearer in y), the ones off the grid dropped: ``grasp``
    (row of ``g``), ``level``, ``x``, ``y`` (cell) and ``cell`` (flattened location).
    """
    shapes = grid.level_shapes(size, strides)
    offsets = np.cumsum([0] + [h * w for h, w in shapes])
    # Python's max(w, h): w unless h is larger (the scalar rule this replaces).
    m = np.where(g[:, 3] > g[:, 2], g[:, 3], g[:, 2])
    fits = size_ratio * np.asarray(strides, np.float64)[None, :] >= m[:, None]
    level = np.where(fits.any(axis=1), fits.argmax(axis=1), len(strides) - 1)
    s = np.asarray(strides, np.float64)[level]
    fx, fy = g[:, 0] / s, g[:, 1] / s
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)  # centres >= 0: truncation is floor
    nx = np.where(fx - ix < 0.5, ix - 1, ix + 1)
    ny = np.where(fy - iy < 0.5, iy - 1, iy + 1)
    x = np.stack([ix, nx, ix], axis=1).ravel()
    y = np.stack([iy, iy, ny], axis=1).ravel()
    grasp = np.repeat(np.arange(len(g)), 3)
    level = level[grasp]
    side = np.asarray([w for _, w in shapes])[level]
    rows = np.asarray([h for h, _ in shapes])[level]
    on = (x >= 0) & (x < side) & (y >= 0) & (y < rows)
    cell = offsets[level] + y * side + x
    return {"grasp": grasp[on], "level": level[on], "x": x[on], "y": y[on], "cell": cell[on]}


def _object_centres(centres: np.ndarray, grasp_object: np.ndarray | None) -> np.ndarray:
    """``[N, 2]``: for each grasp the mean centre of its object's grasps (``centres [N, 2]``)."""
    if grasp_object is None or len(centres) == 0:
        return centres.copy()
    owner = np.asarray(grasp_object, np.int64).reshape(-1)
    _, group = np.unique(owner, return_inverse=True)
    count = np.bincount(group)[:, None]
    sums = np.stack([np.bincount(group, weights=centres[:, d]) for d in range(2)], -1)
    return (sums / count)[group]


def attention_target(
    instance_mask: np.ndarray,
    object_visibility: np.ndarray,
    adjacency: np.ndarray | None = None,
    seam_px: int = 0,
) -> np.ndarray:
    """The spatial-attention target ``a``, ``[H, W] float32`` in [0, 1].

    A visible object's pixels hold its visibility ``v_i`` (Eq. 2); background 0.

    With the adjacency matrix ``A`` of Eq. 4 (``[M, M]``, object ``i`` = mask label ``i + 1``)
    and ``seam_px > 0``, the pixels of object ``i`` within ``seam_px`` pixels of another object
    ``j`` hold ``v_i · (1 − max_j A_ij)`` instead. The seam between two adjacent, similarly
    oriented parts (``A`` near 1) becomes background for the attention map of Eq. 7, so the
    map learns to separate them: Eq. 4's structural prior for dense regions. Distant or
    differently oriented neighbours (``A`` near 0) leave the target as it was.
    """
    lut = np.concatenate([[0.0], np.asarray(object_visibility, np.float32)])
    idx = np.clip(instance_mask, 0, len(lut) - 1)
    att = lut[idx].astype(np.float32)
    if adjacency is None or seam_px <= 0:
        return att
    m = len(lut) - 1
    a = np.asarray(adjacency, np.float32)
    if a.shape != (m, m):
        raise ValueError(f"adjacency has shape {a.shape}, expected ({m}, {m}) for {m} objects")
    off_diagonal = np.where(np.eye(m, dtype=bool), 0.0, a)
    strength = np.concatenate([np.zeros((1, m), np.float32), off_diagonal])  # row 0: background
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * seam_px + 1, 2 * seam_px + 1))
    closeness = np.zeros(idx.shape, np.float32)
    h, w = idx.shape
    present = np.flatnonzero(np.bincount(idx.ravel(), minlength=m + 1))
    for label in present[present > 0]:
        j = int(label) - 1
        # A seam lowered by under 1 % is not worth its dilation.
        if strength[present, j].max() < 0.01:
            continue
        # Dilating only the neighbourhood of object j's box keeps this O(object area).
        x, y, bw, bh = cv2.boundingRect((idx == label).astype(np.uint8))
        x0, y0 = max(x - seam_px, 0), max(y - seam_px, 0)
        x1, y1 = min(x + bw + seam_px, w), min(y + bh + seam_px, h)
        window = idx[y0:y1, x0:x1]
        near = cv2.dilate((window == label).astype(np.uint8), kernel).astype(bool)
        pull = np.where(near, strength[window, j], 0.0)
        np.maximum(closeness[y0:y1, x0:x1], pull, out=closeness[y0:y1, x0:x1])
    return att * (1.0 - closeness)
