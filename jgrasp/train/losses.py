"""Eq. 9 joint loss with the Eq. 13 regression terms, for one shard (pure jnp).

``L = λ1 L_cls + λ2 L_obj + λ3 L_box + λ4 L_ang + λ5 L_att (+ λ6 L_objc)`` with, over the
shard's locations (batch × P, targets from :mod:`data_pipeline.targets`)::

    w_p     = targets["weight"]: visibility v_i (floored; with data.targets.object_balance times
              the object's balance factor) where a grasp is assigned, 0 elsewhere
    N       = max(#{p : w_p > 0}, 1)                             (positives in the shard)
    L_box   = Σ_p w_p (η1 ‖ĉ_p − c_p‖² + η2 ‖ŝ_p − s_p‖₁) / N
              ĉ = 2σ(t) − 0.5 decoded offsets (cells), ŝ = (log w/s, log h/s)
    L_ang   = Σ_p w_p η3 |1 − cos(2θ̂_p − 2θ_p)| / N
              cos(2θ̂ − 2θ) = <v̂/‖v̂‖, (sin 2θ, cos 2θ)>, v̂ the predicted vector:
              the doubled angle makes θ and θ + π the same grasp (see jgrasp.model.head)
    L_cls   = Σ_p w_p mean_c BCE(logit_pc, onehot_pc) / N         (or focal)
    L_obj   = mean over images of Σ_l b_l · mean_{p in level l} u_p BCE(obj_logit_p, obj_p)
              u_p = w_p where obj_p = 1 and 1 elsewhere, b_l = obj_level_balance (YOLOv5);
              obj_p is 0 at a grasp that is not among its object's k best
              (data.targets.grasps_per_object), which still counts in the terms above
    L_att   = mean_p BCE(S_p, a_p)   (or mean_p (S_p − a_p)²)
              S the spatial-attention maps (aux["attention"]), a = targets["att"],
              the visibility-weighted visible-object mask area-averaged to each cell,
              so the visibility weighting lives in the soft target; skipped (0) when
              the switch is off or the model has no spatial attention.
    L_objc  = Σ_p w_p ‖d̂_p − d_p‖₁ / N   (not in the paper; λ6 = object_centre_weight, 0 = off)
              d the offset (cells) from the grasp's centre to its object's centre: what lets
              the evaluator keep one grasp per object (jgrasp.eval.nms.group_objects)

Options (``config.loss``; the defaults are the paper's Eq. 9 / Eq. 13 as above):

* ``box_iou = "probiou" | "kld"`` adds an IoU-aware rotated term to L_box,
  ``η4 Σ_p w_p ℓ_p / N`` with ``ℓ = 1 − ProbIoU`` or MMRotate's KLD loss between the
  decoded predicted rectangle ``(ĉ, s·exp ŝ, v̂)`` and its target, both in the cells of
  the location's level (:mod:`jgrasp.train.box_gaussian`); η4 = ``iou_term_weight``. Setting
  η1 = η2 = 0 leaves it alone in L_box. L_ang stays: a square's Gaussian has no angle.
* ``obj_target = "probiou"``: obj_p at positives is the detached ProbIoU of the
  predicted rectangle with its target instead of 1 (YOLOv5's IoU-valued objectness).
* ``alternative_targets = True``: where a positive cell has an alternative grasp of its
  object in another direction (``targets["box_alt"]``, ``"angle_alt"``, ``"objc_alt"``,
  written with ``data.targets.alternatives = True``; :mod:`data_pipeline.targets`, rule 4),
  its box, angle and object-centre targets are the alternative's wherever the predicted
  rectangle overlaps that one more (larger ProbIoU, chosen without gradient): either grasp
  is right there, and regressing towards a fixed one of two directions the image does not
  tell apart teaches the mean of the two, which is neither. Every term then uses the chosen
  target (the ProbIoU objectness target too).
* ``assigner = "tal"``: positives are re-chosen inside the loss by task-aligned
  assignment (:mod:`jgrasp.train.assign`, top ``tal_topk`` per gt by
  ``score^tal_alpha · ProbIoU^tal_beta``) from the padded ground truth the targets carry
  with ``data.targets.max_gt > 0``; w_p is the assigned grasp's floored visibility and
  every TAL positive is an objectness positive (``grasps_per_object`` does not apply).

All terms are finite for images without positives (N floors at 1 and the
angle vector is normalised with an epsilon).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jgrasp.core import grid
from jgrasp.core.errors import ConfigError
from jgrasp.train import assign, box_gaussian

_EPS = 1e-7
# Log sizes are clipped before exp in the Gaussian terms: a raw log size of ±8 is a rectangle
# 3000x larger or smaller than its cell, far outside any label, and exp must not overflow.
_LOG_SIZE_CLIP = 8.0


def image_size_for_locations(num_locations: int, strides=grid.STRIDES) -> int:
    """The square input side whose grid has ``num_locations`` locations (raises if none does)."""
    density = sum(1.0 / s**2 for s in strides)
    size = int(round(math.sqrt(num_locations / density)))
    size = int(round(size / strides[-1])) * strides[-1]
    if size <= 0 or grid.num_locations(size, strides) != num_locations:
        raise ValueError(f"{num_locations} locations match no square input with strides {strides}")
    return size


def sigmoid_bce(logits, targets):
    """Elementwise binary cross-entropy with logits (stable)."""
    return jnp.maximum(logits, 0) - logits * targets + jnp.log1p(jnp.exp(-jnp.abs(logits)))


def sigmoid_focal(logits, targets, gamma: float, alpha: float):
    """Elementwise focal loss (Lin et al. 2017) of sigmoid logits; ``alpha < 0``: no α-balancing."""
    p = jax.nn.sigmoid(logits)
    p_t = targets * p + (1 - targets) * (1 - p)
    loss = sigmoid_bce(logits, targets) * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = loss * (targets * alpha + (1 - targets) * (1 - alpha))
    return loss


def _binary_loss(kind: str, logits, targets, loss_cfg):
    if kind == "bce":
        return sigmoid_bce(logits, targets)
    if kind == "focal":
        return sigmoid_focal(logits, targets, loss_cfg.focal_gamma, loss_cfg.focal_alpha)
    raise ValueError(f"unknown binary loss {kind!r} (expected 'bce' or 'focal')")


def _tal_targets(raw, targets, loss_cfg, size_px: int):
    """Targets with ``obj, cls, box, angle, weight`` replaced by task-aligned assignment."""
    if "gt_box" not in targets:
        raise ConfigError(
            'loss.assigner="tal" needs the padded ground truth in the targets: '
            "set data.targets.max_gt > 0 (e.g. 128)"
        )
    table = grid.location_table(size_px)
    cell_xy = jnp.asarray(np.stack([table["gx"], table["gy"]], -1))  # [P, 2]
    stride = jnp.asarray(table["stride"])  # [P]
    head = grid.split_head(jax.lax.stop_gradient(raw))
    scores = grid.class_scores(head["cls"], head["obj"])
    pred_box = jnp.concatenate(
        [
            grid.decode_centres(grid.decode_offsets(head["offset"]), cell_xy, stride[:, None]),
            grid.decode_sizes(head["log_size"], stride[:, None], clip=_LOG_SIZE_CLIP),
            grid.decode_angles(head["angle"])[..., None],
        ],
        -1,
    )  # [B, P, 5] px

    gt_box = targets["gt_box"].astype(jnp.float32)
    gt_cls = targets["gt_cls"].astype(jnp.int32)
    gt_weight = targets["gt_weight"].astype(jnp.float32)
    gt_objc = targets.get("gt_objc")
    gt_objc = gt_box[..., :2] if gt_objc is None else gt_objc.astype(jnp.float32)

    def one(scores, pred_box, gt_box, gt_cls, gt_weight, gt_objc):
        positive, index, _ = assign.task_aligned(
            scores,
            pred_box,
            cell_xy,
            stride,
            gt_box,
            gt_cls,
            gt_weight > 0,
            topk=int(loss_cfg.tal_topk),
            alpha=float(loss_cfg.tal_alpha),
            beta=float(loss_cfg.tal_beta),
        )
        g = gt_box[index]  # [P, 5]
        pos = positive.astype(jnp.float32)
        box = jnp.concatenate(
            [
                grid.encode_centres(g[:, :2], cell_xy, stride[:, None]),
                grid.encode_sizes(jnp.maximum(g[:, 2:4], 1e-6), stride[:, None]),
            ],
            -1,
        )
        angle = grid.encode_angles(g[:, 4])
        objc = grid.encode_object_centres(gt_objc[index], g[:, :2], stride[:, None])
        return {
            "obj": pos,
            "cls": jnp.where(positive, gt_cls[index], 0),
            "box": jnp.where(positive[:, None], box, 0.0),
            "angle": jnp.where(positive[:, None], angle, jnp.array([0.0, 1.0])),
            "objc": jnp.where(positive[:, None], objc, 0.0),
            "weight": pos * gt_weight[index],
        }

    assigned = jax.vmap(one)(scores, pred_box, gt_box, gt_cls, gt_weight, gt_objc)
    return {**targets, **assigned}


def _closer_alternative(targets, offsets, pred_size, unit):
    """``targets`` with ``box``, ``angle`` and ``objc`` replaced by the ``*_alt`` ones where the
    predicted rectangle (``offsets [B,P,2]``, ``pred_size [B,P,2]`` cells, ``unit [B,P,2]``)
    has the larger ProbIoU with the alternative; the choice carries no gradient."""
    missing = [k for k in ("box_alt", "angle_alt", "objc_alt") if k not in targets]
    if missing:
        raise ConfigError(
            f"loss.alternative_targets needs the targets' {', '.join(missing)}: "
            "set data.targets.alternatives = True"
        )

    def overlap(box, angle):
        box = box.astype(jnp.float32)
        size = grid.decode_sizes(box[..., 2:], clip=_LOG_SIZE_CLIP)
        return box_gaussian.probiou(offsets, pred_size, unit, box[..., :2], size, angle)

    take = jax.lax.stop_gradient(
        overlap(targets["box_alt"], targets["angle_alt"].astype(jnp.float32))
        > overlap(targets["box"], targets["angle"].astype(jnp.float32))
    )[..., None]
    chosen = {
        k: jnp.where(take, targets[f"{k}_alt"].astype(jnp.float32), targets[k].astype(jnp.float32))
        for k in ("box", "angle", "objc")
    }
    return {**targets, **chosen}


def total_loss(raw, aux, targets, loss_cfg):
    """Eq. 9 for one shard.

    Args:
      raw: ``[B, P, C + 9]`` head output (grid.py layout).
      aux: the model's aux dict; ``aux["attention"]`` ``[B, P]`` in [0, 1] or
        ``None``; ``aux["attention_logits"]`` used for a stable BCE when present.
      targets: ``{obj [B,P], cls [B,P] int, box [B,P,4], angle [B,P,2], weight [B,P], att [B,P]}``,
        ``objc [B,P,2]`` when ``object_centre_weight > 0``, plus ``gt_box [B,G,5], gt_cls [B,G],
        gt_weight [B,G]`` (and ``gt_objc [B,G,2]``) for ``assigner="tal"``.
      loss_cfg: ``config.loss`` (see jgrasp.model.config.loss_default).

    Returns:
      ``(loss, terms)``: scalar float32 and a dict of scalars ``cls, obj, box,
      center, size, angle, att, object, angle_bins`` (unweighted by λ; center and size already
      carry η1, η2 and angle η3; ``object`` is 0 when λ6 is a plain 0, ``angle_bins`` when the
      model has no angle bins, ``aux["angle_logits"]``), ``iou`` (η4 · the
      ``box_iou`` term, 0 when off; part of ``box``), ``num_pos`` and ``loss``.
    """
    raw = raw.astype(jnp.float32)
    b, p, _ = raw.shape
    size_px = image_size_for_locations(p)
    assigner = loss_cfg.get("assigner", "rule")
    if assigner == "tal":
        targets = _tal_targets(raw, targets, loss_cfg, size_px)
    elif assigner != "rule":
        raise ConfigError(f"loss.assigner must be 'rule' or 'tal', got {assigner!r}")
    obj_t = targets["obj"].astype(jnp.float32)
    # The regression/class mask is weight > 0: with data.targets.grasps_per_object a cell may carry
    # a grasp's geometry while its objectness target is 0 (data_pipeline.targets, rule 3).
    pos_w = targets["weight"].astype(jnp.float32)  # [B, P]
    num_pos = jnp.sum((pos_w > 0).astype(jnp.float32))
    norm = jnp.maximum(num_pos, 1.0)

    head = grid.split_head(raw)
    num_classes = head["cls"].shape[-1]
    cls_logits, obj_logits = head["cls"], head["obj"]
    offsets = grid.decode_offsets(head["offset"])  # [B, P, 2] cells
    log_size, vec = head["log_size"], head["angle"]
    unit = vec * jax.lax.rsqrt(jnp.sum(jnp.square(vec), axis=-1, keepdims=True) + _EPS)
    pred_size = grid.decode_sizes(log_size, clip=_LOG_SIZE_CLIP)  # cells
    if loss_cfg.get("alternative_targets", False):
        if assigner == "tal":
            raise ConfigError(
                'loss.alternative_targets applies to the rule assigner, not loss.assigner="tal"'
            )
        targets = _closer_alternative(targets, offsets, pred_size, unit)

    # Eq. 13 regression terms on positives.
    box_t = targets["box"].astype(jnp.float32)
    center = loss_cfg.center_weight * jnp.sum(jnp.square(offsets - box_t[..., :2]), axis=-1)
    size = loss_cfg.size_weight * jnp.sum(jnp.abs(log_size - box_t[..., 2:]), axis=-1)
    cos_diff = jnp.sum(unit * targets["angle"].astype(jnp.float32), axis=-1)
    angle = loss_cfg.angle_term_weight * jnp.abs(1.0 - cos_diff)
    center_l = jnp.sum(pos_w * center) / norm
    size_l = jnp.sum(pos_w * size) / norm
    angle_l = jnp.sum(pos_w * angle) / norm

    # Angle bins (config.model.angle_bins): cross-entropy against a circular smooth label.
    bins_l = jnp.zeros((), jnp.float32)
    angle_logits = aux.get("angle_logits") if aux else None
    if angle_logits is not None:
        q = grid.encode_angle_bins(
            targets["angle"].astype(jnp.float32),
            angle_logits.shape[-1],
            loss_cfg.get("angle_bin_sigma", 1.0),
        )
        bins_el = -jnp.sum(q * jax.nn.log_softmax(angle_logits.astype(jnp.float32)), axis=-1)
        bins_l = jnp.sum(pos_w * bins_el) / norm

    # IoU-aware rotated terms on the decoded rectangles, in cells of the location's level.
    box_iou = loss_cfg.get("box_iou", "none")
    obj_target = loss_cfg.get("obj_target", "binary")
    if box_iou not in ("none", "probiou", "kld"):
        raise ConfigError(f"loss.box_iou must be 'none', 'probiou' or 'kld', got {box_iou!r}")
    if obj_target not in ("binary", "probiou"):
        raise ConfigError(f"loss.obj_target must be 'binary' or 'probiou', got {obj_target!r}")
    true_size = grid.decode_sizes(box_t[..., 2:], clip=_LOG_SIZE_CLIP)
    true_angle = targets["angle"].astype(jnp.float32)
    rects = (offsets, pred_size, unit, box_t[..., :2], true_size, true_angle)
    iou_l = jnp.zeros((), jnp.float32)
    if box_iou == "probiou":
        iou_el = 1.0 - box_gaussian.probiou(*rects)
        iou_l = loss_cfg.get("iou_term_weight", 1.0) * jnp.sum(pos_w * iou_el) / norm
    elif box_iou == "kld":
        iou_el = box_gaussian.kld_loss(*rects)
        iou_l = loss_cfg.get("iou_term_weight", 1.0) * jnp.sum(pos_w * iou_el) / norm

    # Classes: sigmoid per class, one-hot (optionally smoothed) targets, on positives.
    eps = loss_cfg.label_smoothing
    onehot = jax.nn.one_hot(targets["cls"], num_classes, dtype=jnp.float32)
    onehot = onehot * (1.0 - eps) + 0.5 * eps
    cls_el = _binary_loss(loss_cfg.cls_loss, cls_logits, onehot, loss_cfg).mean(axis=-1)
    cls_l = jnp.sum(pos_w * cls_el) / norm

    # Objectness over every location, per-level balance, positives weighted by visibility.
    levels = grid.location_table(size_px)["level"]
    level_counts = np.bincount(levels, minlength=len(grid.STRIDES)).astype(np.float32)
    balance = np.asarray(loss_cfg.obj_level_balance, np.float32)
    if balance.shape != (len(grid.STRIDES),):
        raise ValueError(
            f"loss.obj_level_balance needs {len(grid.STRIDES)} values, got {balance.tolist()}"
        )
    per_location = jnp.asarray(balance[levels] / level_counts[levels])  # [P]
    obj_w = jnp.where(obj_t > 0, pos_w, 1.0)
    if obj_target == "probiou":
        quality = jax.lax.stop_gradient(box_gaussian.probiou(*rects))
        obj_t = jnp.where(obj_t > 0, jnp.clip(quality, 0.0, 1.0), 0.0)
    obj_el = _binary_loss(loss_cfg.obj_loss, obj_logits, obj_t, loss_cfg)
    obj_l = jnp.sum(obj_w * obj_el * per_location) / b

    # Object centres (one grasp per object at evaluation), on positives. λ6 may be traced (a
    # vmapped sweep's replicas differ in it): then the term is computed whenever the targets have
    # it; a plain λ6 of 0 skips it.
    objc_l = jnp.zeros((), jnp.float32)
    objc_weight = loss_cfg.get("object_centre_weight", 0.0)
    objc_off = isinstance(objc_weight, (int, float)) and objc_weight == 0
    if "objc" in targets and not objc_off:
        objc_el = jnp.sum(jnp.abs(head["object"] - targets["objc"].astype(jnp.float32)), axis=-1)
        objc_l = jnp.sum(pos_w * objc_el) / norm
    elif "objc" not in targets and not objc_off:
        raise ConfigError(
            "loss.object_centre_weight > 0 needs the targets' object-centre offsets "
            "(targets['objc'], written by data_pipeline.targets.encode_targets)"
        )

    # Attention consistency.
    att_l = jnp.zeros((), jnp.float32)
    attention = aux.get("attention") if aux else None
    if loss_cfg.attention_loss and attention is not None:
        att_t = targets["att"].astype(jnp.float32)
        if loss_cfg.att_loss == "bce":
            logits = aux.get("attention_logits")
            if logits is None:
                s = jnp.clip(attention.astype(jnp.float32), _EPS, 1.0 - _EPS)
                logits = jnp.log(s) - jnp.log1p(-s)
            att_l = jnp.mean(sigmoid_bce(logits.astype(jnp.float32), att_t))
        elif loss_cfg.att_loss == "l2":
            att_l = jnp.mean(jnp.square(attention.astype(jnp.float32) - att_t))
        else:
            raise ValueError(f"loss.att_loss must be 'bce' or 'l2', got {loss_cfg.att_loss!r}")

    box_l = center_l + size_l + iou_l
    loss = (
        loss_cfg.cls_weight * cls_l
        + loss_cfg.obj_weight * obj_l
        + loss_cfg.box_weight * box_l
        + loss_cfg.angle_weight * angle_l
        + loss_cfg.att_weight * att_l
        + objc_weight * objc_l
        + loss_cfg.get("angle_bin_weight", 1.0) * bins_l
    )
    terms = {
        "loss": loss,
        "cls": cls_l,
        "obj": obj_l,
        "box": box_l,
        "center": center_l,
        "size": size_l,
        "iou": iou_l,
        "angle": angle_l,
        "att": att_l,
        "object": objc_l,
        "angle_bins": bins_l,
        "num_pos": num_pos,
    }
    return loss, terms
