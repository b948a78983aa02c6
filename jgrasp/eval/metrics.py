"""Detection and grasp metrics on the host (numpy, shapely IoU, scipy assignment).

Everything here works on a list of per-image **results**, plain dicts::

    pred_grasps   [D, 5] float   (cx, cy, w, h, θ) original pixels, radians, after NMS
    pred_class    [D] int
    pred_score    [D] float      in [0, 1]
    gt_grasps     [G, 5] float   same units
    gt_class      [G] int
    gt_object     [G] int        object of each labelled rectangle (optional, see below)
    gt_visibility [G] float      v_i (Eq. 2) of each grasp's object
    scenario      int            vocabulary.SCENARIOS id, -1 unknown
    image_area    float          original image area, px² (for the size bins)
    gt_object_area [G] float     optional: amodal-mask area (px²) of each grasp's object
    slices        dict           optional: slice name -> bool, this image belongs to it
                                 (jgrasp.eval.slices: strong_reflection, pose_deflection)

Definitions (all counts pooled over images):

* **Targets** (``match``, ``config.eval.match``). A labelled object usually has
  several alternative grasp rectangles (the synthetic data label ~5 per
  object), any one of which is a correct answer: the grasp-detection
  convention (Cornell, Jacquard) treats them as a *set*. With
  ``match="object"`` (default) a ground-truth **target** is one object, i.e.
  the set of rectangles sharing ``(gt_object, gt_class)``, and a detection's
  IoU with a target is its best rotated IoU over the target's rectangles.
  ``match="grasp"`` makes every rectangle its own target (the older rule,
  which caps the recall of a one-grasp-per-object detector at ~1/5).
  Results without ``gt_object`` fall back to one target per rectangle.
  Of the public loaders, Cornell and Jacquard set ``grasp_object`` to 0 (one
  object per image); YOLO-OBB files carry no object ids, so every rectangle is
  its own object there and object mode equals grasp mode (*limitation*: its
  detection recall is pessimistic; the rectangle metric is set-based already).
* **Matching** (mAP, PR curves, Table 2). Detections of one image are taken by
  descending score; each takes the *unmatched* target of the same class with
  the highest IoU (above), if that IoU ≥ the threshold (COCO's greedy rule;
  the VOC rule, which looks only at the single best target, would turn a good
  second detection into a false positive when the best is taken). Matched =
  TP, else FP; a target is matched at most once, so a second detection on
  another rectangle of an already-found object is a FP.
* **AP**: area under the precision-recall curve with VOC all-point
  interpolation (VOC2010+, not the 11-point variant): precision is replaced by
  its running maximum from the right and summed over every recall step; the
  recall denominator is the number of targets of the class (objects with at
  least one labelled rectangle, in object mode). A class without targets is
  left out of the mean (NaN in the per-class list); mAP@0.5:0.95 is the mean
  of mAP over IoU 0.50, 0.55, ..., 0.95.
* **Rectangle metric** (Cornell/Jacquard): a predicted grasp is correct if some
  ground-truth rectangle of the image has ``|Δθ| ≤ 30°`` (modulo π) *and*
  rotated IoU ``> 0.25``; classes and ``match`` are ignored (it is set-based by
  definition). Top-1: the best-scored prediction is correct; top-k: any of the
  k best is. Over images with ground truth; an image without predictions
  counts as wrong.
* **Table 2** (detection level, at an operating score threshold τ chosen on the
  validation split to maximise F1): detections with score ≥ τ are the
  positives. ``Accuracy = TP / (TP + FP)`` (detection precision: there are no
  true negatives in detection; the paper's own numbers satisfy
  ``F1 = 2·A·R / (A + R)``, which identifies its "Accuracy" as precision),
  ``Recall = TP / (TP + FN)`` with FN = unmatched targets,
  ``F1 = 2·A·R / (A + R)``. **AUC**: area under the ROC curve of the detection
  score over *all* detections kept after NMS (no τ; only the candidate
  filter ``config.eval.score_threshold`` applies), a detection being
  positive if it matches a target at IoU 0.5 (rule above), negative
  otherwise; TPR/FPR are evaluated at every distinct score (ties form one
  step) and integrated with the trapezoid rule. It equals the probability that
  a random matched detection outscores a random unmatched one (ties ½).
  Targets never detected are not in the ROC (they are in the recall).
* **Localisation errors** (Tables 3 and 4): detections with score ≥ τ are
  assigned one-to-one to targets maximising the total IoU
  (``scipy.optimize.linear_sum_assignment``, class-agnostic: this measures
  geometry, classes are measured by mAP); pairs with IoU ≥ ``error_match_iou``
  count. Each pair is measured against the target's rectangle of best IoU
  with the detection: IoU, centre error (px, Euclidean), angle error
  (degrees, modulo π, in [0, 90]), |Δw|, |Δh| (px) and the detection's score,
  whose mean is the "grasp success prior score". Grouped by scenario, by the
  slices the results carry (``slices``: Table 3's extra rows) and by size bin
  (``config.eval.size_bins`` on an area fraction): the object's amodal-mask area /
  image area where the results carry ``gt_object_area`` (the paper's object size),
  else the rectangle's area / image area; ``size_basis`` says which.
* **Confusion matrix** (detections with score ≥ τ): per image, detections and
  targets are assigned one-to-one, class-agnostic, maximising the total IoU
  (as the localisation errors) and a pair counts when its IoU ≥ ``map_iou``.
  ``matrix[i][j]`` counts targets of true class ``i`` matched by a detection of
  predicted class ``j``; row ``C`` (background) counts unmatched detections by
  predicted class (false positives), column ``C`` unmatched targets by true class
  (misses); ``matrix[C][C]`` is 0.
* **Error breakdown** (detections with score ≥ τ, in the spirit of TIDE): the mAP
  matching above at IoU ``map_iou``, then each detection is one of ``tp``
  (matched), ``duplicate`` (IoU ≥ ``map_iou`` with a target of its class that a
  higher-scored detection took: a second grasp on a found object), ``wrong_class``
  (IoU ≥ ``map_iou`` only with targets of other classes), ``poor_localisation``
  (best IoU with any target in [``near_iou``, ``map_iou``)) or ``background``
  (best IoU < ``near_iou``); each unmatched target is ``missed_near`` (some
  detection has IoU ≥ ``near_iou`` with it: found, but not well enough) or
  ``missed`` (none has).
* **Objects found per visibility** (:func:`found_by_visibility`): the targets binned by their
  object's visibility ``v_i`` (Eq. 2: visible / amodal pixels; ``config.eval.visibility_bins``),
  and of each bin the share a detection with score ≥ τ takes in the mAP matching at ``map_iou``:
  Table 2's recall, split by how occluded the objects are (its bins sum to it). Each bin also
  carries the localisation errors of the Table 3 pairs whose object lies in it (class-agnostic,
  IoU ≥ ``error_match_iou``: they can outnumber the found objects). Samples without masks
  (public formats) have ``v_i = 1``: all their objects fall in the last bin.
* **Objects found per label count** (:func:`found_by_label_count`): the same, the targets binned
  by their count of labelled rectangles (``config.eval.label_count_bins``): a part labelled at one
  position is found only by a detection there, one labelled along its length almost anywhere.
* **What each kind costs** (:func:`fixed_error_maps`, TIDE's oracle ΔAP): mAP at
  ``map_iou`` over all detections (no τ) with one kind of error fixed and nothing
  else, the kinds as above.
* **What each error costs the IoU** (:func:`exact_component_ious`): the localisation pairs'
  mean IoU with one part of each detection made its target rectangle's and nothing else: the
  centre along the closing direction (``w``) or along the jaws (``h``), the width, the jaw
  height, the angle. Which error the matched IoU is short of, in IoU.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment

from jgrasp.core import geometry
from jgrasp.eval.nms import rotated_iou_sparse

SIZE_NAMES = ("small", "medium", "large")


# --------------------------------------------------------------------------- targets and matching

MATCH_MODES = ("object", "grasp")


class ImageTargets(NamedTuple):
    """One image's ground-truth targets (module docstring), their IoU with its ``D`` detections."""

    rect_iou: np.ndarray  # [D, G] rotated IoU of every detection with every labelled rectangle
    target: np.ndarray  # [G] int, the target each rectangle belongs to, in [0, T)
    cls: np.ndarray  # [T] int, class of each target
    iou: np.ndarray  # [D, T] best rectangle IoU of each detection with each target
    best_rect: np.ndarray  # [D, T] int, the rectangle (index into G) attaining ``iou``


def ground_truth_targets(result: dict, match: str = "object") -> tuple[np.ndarray, np.ndarray]:
    """``(target [G] int, target_class [T] int)``: each labelled rectangle's target, target classes.

    ``"object"``: one target per distinct ``(gt_object, gt_class)`` (per rectangle
    when the result has no ``gt_object``); ``"grasp"``: one per rectangle.
    """
    if match not in MATCH_MODES:
        raise ValueError(f"config.eval.match must be one of {MATCH_MODES}, got {match!r}")
    gt_class = np.asarray(result["gt_class"], np.int64).reshape(-1)
    if match == "grasp" or "gt_object" not in result:
        return np.arange(len(gt_class)), gt_class
    gt_object = np.asarray(result["gt_object"], np.int64).reshape(-1)
    if gt_object.shape != gt_class.shape:
        raise ValueError(
            f"gt_object has {len(gt_object)} entries for {len(gt_class)} ground-truth grasps"
        )
    keys, target = np.unique(np.stack([gt_object, gt_class], axis=1), axis=0, return_inverse=True)
    return target.reshape(-1).astype(np.int64), keys[:, 1]


def image_targets(results: list[dict], match: str = "object") -> list[ImageTargets]:
    """:class:`ImageTargets` of every image (rotated IoUs computed once, shared by all metrics)."""
    out = []
    for r in results:
        rect_iou = rotated_iou_sparse(r["pred_grasps"], r["gt_grasps"])
        target, cls = ground_truth_targets(r, match)
        d, t = rect_iou.shape[0], len(cls)
        iou, best_rect = np.zeros((d, t)), np.zeros((d, t), np.int64)
        for k in range(t):
            members = np.flatnonzero(target == k)
            best = np.argmax(rect_iou[:, members], axis=1)
            best_rect[:, k] = members[best]
            iou[:, k] = rect_iou[np.arange(d), members[best]]
        out.append(ImageTargets(rect_iou, target, cls, iou, best_rect))
    return out


def match_image(
    iou: np.ndarray,
    pred_score: np.ndarray,
    pred_class: np.ndarray,
    target_class: np.ndarray,
    iou_threshold: float,
) -> np.ndarray:
    """Greedy same-class matching of one image (module docstring).

    Returns the matched target of each detection, ``[D]`` int, −1 for a false positive.

    Args:
      iou: ``[D, T]`` IoU of each detection with each target (:attr:`ImageTargets.iou`).
    """
    d, g = iou.shape
    matched = np.full(d, -1, np.int64)
    if d == 0 or g == 0:
        return matched
    eligible = (np.asarray(pred_class)[:, None] == np.asarray(target_class)[None, :]) & (
        iou >= iou_threshold
    )
    free = np.ones(g, bool)
    order = np.argsort(-np.asarray(pred_score), kind="stable")
    # Detections with no eligible target at all are false positives whatever the order: skip them.
    for i in order[eligible[order].any(axis=1)]:
        cand = np.where(eligible[i] & free, iou[i], -1.0)
        j = int(np.argmax(cand))
        if cand[j] >= 0:
            matched[i] = j
            free[j] = False
    return matched


def match_results(
    results: list[dict],
    iou_threshold: float,
    targets: list[ImageTargets] | None = None,
    match: str = "object",
) -> list[np.ndarray]:
    """:func:`match_image` over all images.

    ``targets`` defaults to :func:`image_targets` with ``match``.
    """
    targets = image_targets(results, match) if targets is None else targets
    return [
        match_image(t.iou, r["pred_score"], r["pred_class"], t.cls, iou_threshold)
        for r, t in zip(results, targets, strict=True)
    ]


def num_targets(targets: list[ImageTargets]) -> int:
    """Ground-truth targets over all images (the recall denominator)."""
    return int(sum(len(t.cls) for t in targets))


# --------------------------------------------------------------------------- AP


def average_precision(
    tp: np.ndarray, scores: np.ndarray, num_gt: int
) -> tuple[float, np.ndarray, np.ndarray]:
    """VOC all-point AP of ``N`` detections against ``num_gt`` ground truths.

    ``tp [N] bool`` marks the true positives, ``scores [N]`` ranks the detections.
    Returns ``(ap, precision [N], recall [N])``, the curve by descending score;
    ``ap`` is NaN when ``num_gt == 0``.
    """
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    tp = np.asarray(tp, bool)[order]
    ctp = np.cumsum(tp)
    cfp = np.cumsum(~tp)
    recall = ctp / max(num_gt, 1)
    precision = ctp / np.maximum(ctp + cfp, 1)
    if num_gt == 0:
        return float("nan"), precision, recall
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    step = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1])), precision, recall


def per_class_detections(
    results: list[dict], matches: list[np.ndarray], num_classes: int, targets: list[ImageTargets]
):
    """Pools detections per class -> per class ``(tp [N] bool, scores [N], num_targets)``."""
    pred_cls = np.concatenate(
        [np.asarray(r["pred_class"], np.int64).reshape(-1) for r in results]
        + [np.zeros(0, np.int64)]
    )
    scores = np.concatenate(
        [np.asarray(r["pred_score"], np.float64).reshape(-1) for r in results] + [np.zeros(0)]
    )
    tp = np.concatenate([m >= 0 for m in matches] + [np.zeros(0, bool)])
    target_cls = np.concatenate([t.cls for t in targets] + [np.zeros(0, np.int64)])
    return [
        (tp[pred_cls == c], scores[pred_cls == c], int((target_cls == c).sum()))
        for c in range(num_classes)
    ]


def map_from_matches(
    results: list[dict], matches: list[np.ndarray], num_classes: int, targets: list[ImageTargets]
) -> dict:
    """``{"ap": [C], "map": float}``: AP per class and their mean over classes with targets.

    A class without targets has AP NaN; ``map`` is NaN when no class has targets.
    """
    ap = [
        average_precision(tp, s, n)[0]
        for tp, s, n in per_class_detections(results, matches, num_classes, targets)
    ]
    valid = [a for a in ap if not np.isnan(a)]
    return {"ap": ap, "map": float(np.mean(valid)) if valid else float("nan")}


def mean_average_precision(
    results: list[dict],
    num_classes: int,
    iou_threshold: float = 0.5,
    targets: list[ImageTargets] | None = None,
    match: str = "object",
) -> dict:
    """mAP at one IoU threshold: :func:`map_from_matches` of :func:`match_results`."""
    targets = image_targets(results, match) if targets is None else targets
    return map_from_matches(
        results, match_results(results, iou_threshold, targets), num_classes, targets
    )


def iou_thresholds(iou_range) -> np.ndarray:
    """``(start, stop, step)`` -> thresholds, stop inclusive (0.5, 0.95, 0.05 -> 10 values)."""
    start, stop, step = iou_range
    return np.round(np.arange(start, stop + step / 2, step), 6)


def map_over_range(
    results: list[dict],
    num_classes: int,
    iou_range=(0.5, 0.95, 0.05),
    targets: list[ImageTargets] | None = None,
    match: str = "object",
) -> float:
    """mAP@0.5:0.95: mean of :func:`mean_average_precision`'s ``map`` over the thresholds."""
    targets = image_targets(results, match) if targets is None else targets
    maps = [
        mean_average_precision(results, num_classes, t, targets)["map"]
        for t in iou_thresholds(iou_range)
    ]
    return float(np.mean(maps))


def pr_curves(
    results: list[dict],
    num_classes: int,
    iou_threshold: float = 0.5,
    targets: list[ImageTargets] | None = None,
    match: str = "object",
) -> list[dict]:
    """Per class ``{"precision": [N], "recall": [N], "ap": float, "num_gt": int}``.

    ``num_gt`` counts targets (module docstring), not labelled rectangles.
    """
    targets = image_targets(results, match) if targets is None else targets
    matches = match_results(results, iou_threshold, targets)
    out = []
    for tp, s, n in per_class_detections(results, matches, num_classes, targets):
        ap, precision, recall = average_precision(tp, s, n)
        out.append({"precision": precision, "recall": recall, "ap": ap, "num_gt": n})
    return out


# --------------------------------------------------------------------------- rectangle metric


def rectangle_correct(
    pred: np.ndarray,
    gt: np.ndarray,
    angle_deg: float = 30.0,
    min_iou: float = 0.25,
    iou: np.ndarray | None = None,
) -> np.ndarray:
    """``[D] bool``: prediction i has a GT with ``|Δθ| ≤ angle_deg`` (mod π), IoU ``> min_iou``."""
    pred = np.asarray(pred, np.float64).reshape(-1, 5)
    gt = np.asarray(gt, np.float64).reshape(-1, 5)
    if len(pred) == 0 or len(gt) == 0:
        return np.zeros(len(pred), bool)
    iou = rotated_iou_sparse(pred, gt) if iou is None else iou
    dtheta = geometry.angle_difference(pred[:, None, 4], gt[None, :, 4])
    # A hair of tolerance so exactly 30° (after float round trips) counts, as the rule says ≤.
    close = dtheta <= np.deg2rad(angle_deg) + 1e-9
    return (close & (iou > min_iou)).any(axis=1)


def rectangle_metric(
    results: list[dict],
    angle_deg: float = 30.0,
    min_iou: float = 0.25,
    top_k: int = 5,
    targets: list[ImageTargets] | None = None,
) -> dict:
    """Top-1 / top-k rectangle-metric accuracy over images with ground truth (module docstring)."""
    rect_ious = (
        [rotated_iou_sparse(r["pred_grasps"], r["gt_grasps"]) for r in results]
        if targets is None
        else [t.rect_iou for t in targets]
    )
    top1, topk = [], []
    for r, iou in zip(results, rect_ious, strict=True):
        if len(r["gt_grasps"]) == 0:
            continue
        order = np.argsort(-np.asarray(r["pred_score"]), kind="stable")
        ok = rectangle_correct(
            np.asarray(r["pred_grasps"]).reshape(-1, 5)[order],
            r["gt_grasps"],
            angle_deg,
            min_iou,
            iou[order],
        )
        top1.append(bool(ok[:1].any()))
        topk.append(bool(ok[:top_k].any()))
    n = len(top1)
    return {
        "top1": float(np.mean(top1)) if n else float("nan"),
        "topk": float(np.mean(topk)) if n else float("nan"),
        "k": int(top_k),
        "num_images": n,
    }


# --------------------------------------------------------------------------- Table 2


def score_labels(
    results: list[dict], matches: list[np.ndarray], targets: list[ImageTargets]
) -> tuple[np.ndarray, np.ndarray, int]:
    """All detections pooled: ``(scores [N], matched [N] bool, number of targets)``."""
    scores = np.concatenate(
        [np.asarray(r["pred_score"], np.float64).reshape(-1) for r in results] + [np.zeros(0)]
    )
    labels = np.concatenate([m >= 0 for m in matches] + [np.zeros(0, bool)])
    return scores, labels, num_targets(targets)


def f1_optimal_threshold(
    results: list[dict],
    iou_threshold: float = 0.5,
    targets: list[ImageTargets] | None = None,
    match: str = "object",
) -> float:
    """Score threshold τ maximising F1 (Table 2's operating point); 0.5 without detections.

    Matching takes detections by score, so the matches of the detections above
    any τ are the same as in one matching of all detections: one pass suffices.
    """
    targets = image_targets(results, match) if targets is None else targets
    scores, labels, num_gt = score_labels(
        results, match_results(results, iou_threshold, targets), targets
    )
    if len(scores) == 0 or num_gt == 0:
        return 0.5
    order = np.argsort(-scores, kind="stable")
    s, lab = scores[order], labels[order]
    ctp = np.cumsum(lab)
    f1 = 2 * ctp / (np.arange(1, len(s) + 1) + num_gt)  # 2TP / (TP + FP + TP + FN)
    # Only the last detection of a run of equal scores is a reachable threshold.
    last = np.r_[s[1:] != s[:-1], True]
    f1 = np.where(last, f1, -1.0)
    return float(s[int(np.argmax(f1))])


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Trapezoid area under the ROC of ``scores`` for binary ``labels``; tied scores are one step.

    NaN when one of the two classes is absent.
    """
    scores = np.asarray(scores, np.float64)
    labels = np.asarray(labels, bool)
    pos, neg = int(labels.sum()), int((~labels).sum())
    if pos == 0 or neg == 0:
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    s, lab = scores[order], labels[order]
    last = np.r_[s[1:] != s[:-1], True]
    tpr = np.r_[0.0, np.cumsum(lab)[last] / pos]
    fpr = np.r_[0.0, np.cumsum(~lab)[last] / neg]
    return float(np.trapezoid(tpr, fpr))


def detection_scores(
    results: list[dict],
    score_threshold: float,
    iou_threshold: float = 0.5,
    targets: list[ImageTargets] | None = None,
    match: str = "object",
) -> dict:
    """Table 2 row: ``accuracy`` (precision), ``recall``, ``f1`` at ``score_threshold``, ``auc``.

    Also the counts they are computed from.
    """
    targets = image_targets(results, match) if targets is None else targets
    scores, labels, num_gt = score_labels(
        results, match_results(results, iou_threshold, targets), targets
    )
    kept = scores >= score_threshold
    tp = int((labels & kept).sum())
    fp = int((~labels & kept).sum())
    fn = num_gt - tp
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / num_gt if num_gt else float("nan")
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {
        "accuracy": precision,
        "recall": recall,
        "f1": f1,
        "auc": roc_auc(scores, labels),
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "score_threshold": float(score_threshold),
    }


# --------------------------------------------------------------------------- localisation errors


def size_bin(area_fraction, edges=(0.0025, 0.0225)) -> np.ndarray:
    """Area fraction(s) -> size-bin index 0 small, 1 medium, 2 large (``edges``: bin boundaries)."""
    return np.digitize(np.asarray(area_fraction, np.float64), np.asarray(edges, np.float64))


def visibility_names(edges=(0.5, 0.8)) -> tuple[str, ...]:
    """Names of the visibility bins that ``edges`` bound: ``("v < 0.5", "0.5 ≤ v < 0.8",
    "v ≥ 0.8")`` for the default; bin ``i`` holds ``edges[i - 1] ≤ v < edges[i]`` (``np.digitize``).

    Raises:
      ValueError: edges not strictly increasing within [0, 1], or two that print the same.
    """
    edges = [float(e) for e in edges]
    text = [f"{e:g}" for e in edges]
    if any(not 0.0 <= e <= 1.0 for e in edges) or any(
        a >= b for a, b in zip(edges[:-1], edges[1:], strict=True)
    ):
        raise ValueError(f"visibility bin edges must increase strictly within [0, 1], got {edges}")
    if len(set(text)) != len(text):
        raise ValueError(f"visibility bin edges {edges} print the same ({text})")
    if not edges:
        return ("all",)
    inner = [f"{lo} ≤ v < {hi}" for lo, hi in zip(text[:-1], text[1:], strict=True)]
    return (f"v < {text[0]}", *inner, f"v ≥ {text[-1]}")


def target_visibility(result: dict, target: np.ndarray, num_targets: int) -> np.ndarray:
    """``[T]`` visibility ``v_i`` of each target: the largest of its rectangles' (one object's
    rectangles share it; a target without rectangles gets 0)."""
    vis = np.asarray(result["gt_visibility"], np.float64).reshape(-1)
    out = np.zeros(num_targets)
    np.maximum.at(out, np.asarray(target, np.int64), vis)
    return out


def scenario_name(scenario: int, scenarios: tuple[str, ...]) -> str:
    """``scenarios[scenario]``, or ``"unknown"`` for an id outside them (public formats: −1)."""
    return scenarios[scenario] if 0 <= scenario < len(scenarios) else "unknown"


def found_by_visibility(
    results: list[dict],
    score_threshold: float,
    iou_threshold: float = 0.5,
    edges=(0.5, 0.8),
    scenarios: tuple[str, ...] = (),
    targets: list[ImageTargets] | None = None,
    matches: list[np.ndarray] | None = None,
    match: str = "object",
) -> dict[str, dict]:
    """Targets per visibility bin and how many a detection with score ≥ τ finds (module docstring).

    A target is found when a detection with score ≥ ``score_threshold`` takes it in the mAP
    matching at ``iou_threshold`` (``matches``, :func:`match_results`; computed when not given):
    Table 2's true positives, so the bins' ``found`` sum to its ``tp`` and their ``objects`` to the
    targets. Returns ``{bin name: {"objects", "found", "recall", "per_scenario": {scenario:
    {"objects", "found", "recall"}}}}``, bins named by :func:`visibility_names`, scenarios those
    of the images (:func:`scenario_name`), in id order; ``recall`` is NaN for an empty bin.
    """
    return _found_per_bin(
        results,
        score_threshold,
        iou_threshold,
        lambda r, t: target_visibility(r, t.target, len(t.cls)),
        edges,
        visibility_names(edges),
        scenarios,
        targets,
        matches,
        match,
    )


def label_count_names(edges=(2, 4, 8, 16)) -> tuple[str, ...]:
    """Names of the bins of labelled grasps per target that integer ``edges`` bound: ``("1",
    "2-3", "4-7", "8-15", "≥ 16")`` for the default; bin ``i`` holds ``edges[i - 1] ≤ n <
    edges[i]`` (``np.digitize``), the first from 1.

    Raises:
      ValueError: edges not integers increasing strictly from 2.
    """
    edges = tuple(edges)
    lows = (1, *edges)[:-1]
    if any(int(e) != e for e in edges) or any(a >= b for a, b in zip(lows, edges, strict=True)):
        raise ValueError(f"label-count bin edges must be integers increasing from 2, got {edges}")
    bounds = [1, *(int(e) for e in edges)]
    names = [
        str(lo) if hi == lo + 1 else f"{lo}-{hi - 1}"
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)
    ]
    return (*names, f"≥ {bounds[-1]}")


def found_by_label_count(
    results: list[dict],
    score_threshold: float,
    iou_threshold: float = 0.5,
    edges=(2, 4, 8, 16),
    scenarios: tuple[str, ...] = (),
    targets: list[ImageTargets] | None = None,
    matches: list[np.ndarray] | None = None,
    match: str = "object",
) -> dict[str, dict]:
    """:func:`found_by_visibility` with the targets binned by how many labelled rectangles they
    have (:func:`label_count_names`) instead of by visibility.

    In object matching a detection finds a part when it fits one of the part's labels, so a part
    labelled at one position must be hit there, one labelled along its whole length almost
    anywhere on it. In grasp matching, and for results without ``gt_object`` (public formats),
    every target is one rectangle: all fall in the first bin. Counts are of the rectangles the
    pipeline kept (at most ``data.max_grasps`` per image).
    """
    return _found_per_bin(
        results,
        score_threshold,
        iou_threshold,
        lambda r, t: np.bincount(t.target, minlength=len(t.cls)).astype(np.float64),
        edges,
        label_count_names(edges),
        scenarios,
        targets,
        matches,
        match,
    )


def _found_per_bin(
    results, score_threshold, iou_threshold, value_fn, edges, bins, scenarios, targets, matches,
    match,
) -> dict[str, dict]:  # fmt: skip
    """The counts of :func:`found_by_visibility`, each target binned by ``value_fn(result,
    image_targets) -> [T]`` against ``edges`` (``np.digitize``) into ``bins``."""
    targets = image_targets(results, match) if targets is None else targets
    matches = match_results(results, iou_threshold, targets) if matches is None else matches
    ids = sorted({int(r["scenario"]) for r in results}, key=lambda k: (k < 0, k))
    columns = {
        name: c for c, name in enumerate(dict.fromkeys(scenario_name(k, scenarios) for k in ids))
    }
    objects = np.zeros((len(bins), len(columns) + 1), np.int64)  # last column: every image
    found = np.zeros_like(objects)
    for r, t, matched in zip(results, targets, matches, strict=True):
        kept = np.asarray(r["pred_score"], np.float64).reshape(-1) >= score_threshold
        hit = np.zeros(len(t.cls), np.int64)
        hit[matched[kept & (matched >= 0)]] = 1
        b = np.digitize(value_fn(r, t), np.asarray(edges, np.float64))
        for col in (-1, columns[scenario_name(int(r["scenario"]), scenarios)]):
            np.add.at(objects[:, col], b, 1)
            np.add.at(found[:, col], b, hit)

    def entry(n, k):
        return {"objects": int(n), "found": int(k), "recall": float(k / n) if n else float("nan")}

    return {
        name: {
            **entry(objects[i, -1], found[i, -1]),
            "per_scenario": {s: entry(objects[i, c], found[i, c]) for s, c in columns.items()},
        }
        for i, name in enumerate(bins)
    }


def assign_pairs(iou: np.ndarray, min_iou: float) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one assignment maximising total IoU.

    Returns ``(pred_idx, gt_idx)`` of the assigned pairs with IoU ≥ ``min_iou``.
    """
    if iou.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pi, gi = linear_sum_assignment(iou, maximize=True)
    ok = iou[pi, gi] >= min_iou
    return pi[ok].astype(np.int64), gi[ok].astype(np.int64)


def localization_pairs(
    results: list[dict],
    score_threshold: float,
    min_iou: float = 0.25,
    size_edges=(0.0025, 0.0225),
    targets: list[ImageTargets] | None = None,
    match: str = "object",
) -> dict[str, np.ndarray]:
    """Assigned (detection, target) pairs of every image as columns ``[K]`` (``[K, 5]`` for the
    two rectangles) (module docstring).

    Keys: ``iou``, ``centre_error_px``, ``centre_error_w_px`` and ``centre_error_h_px`` (the
    centre error's size along the ground-truth rectangle's ``w`` side, the closing direction,
    and along its ``h`` side, the jaws: on a grasp across a bar, the latter is the error along
    the bar), ``angle_error_deg``, ``width_error_px``, ``height_error_px``, ``score``,
    ``scenario``, ``size_bin``, ``visibility``, ``gt_class`` (the target's class, whatever the
    detection's), ``image`` (index into ``results``), ``pred_grasp`` and ``gt_grasp`` (``[K, 5]``
    the two rectangles); the ground-truth side of a pair is the target's best-IoU rectangle.
    """
    targets = image_targets(results, match) if targets is None else targets
    cols: dict[str, list] = {
        k: []
        for k in (
            "iou",
            "centre_error_px",
            "centre_error_w_px",
            "centre_error_h_px",
            "angle_error_deg",
            "width_error_px",
            "height_error_px",
            "score",
            "scenario",
            "size_bin",
            "visibility",
            "gt_class",
            "image",
            "pred_grasp",
            "gt_grasp",
        )
    }
    for image, (r, t) in enumerate(zip(results, targets, strict=True)):
        keep = np.asarray(r["pred_score"]).reshape(-1) >= score_threshold
        pred_idx = np.flatnonzero(keep)
        pi, ti = assign_pairs(t.iou[pred_idx], min_iou)
        pi = pred_idx[pi]
        gi = t.best_rect[pi, ti]
        p = np.asarray(r["pred_grasps"], np.float64).reshape(-1, 5)[pi]
        g = np.asarray(r["gt_grasps"], np.float64).reshape(-1, 5)[gi]
        cols["iou"].append(t.rect_iou[pi, gi])
        offset = p[:, :2] - g[:, :2]
        u, v = geometry.grasp_axes(g[:, 4])
        cols["centre_error_px"].append(np.linalg.norm(offset, axis=1))
        cols["centre_error_w_px"].append(np.abs((offset * u).sum(axis=1)))
        cols["centre_error_h_px"].append(np.abs((offset * v).sum(axis=1)))
        cols["angle_error_deg"].append(
            geometry.rad2deg(geometry.angle_difference(p[:, 4], g[:, 4]))
        )
        cols["width_error_px"].append(np.abs(p[:, 2] - g[:, 2]))
        cols["height_error_px"].append(np.abs(p[:, 3] - g[:, 3]))
        cols["score"].append(np.asarray(r["pred_score"], np.float64).reshape(-1)[pi])
        cols["scenario"].append(np.full(len(pi), int(r["scenario"]), np.int64))
        area = (
            np.asarray(r["gt_object_area"], np.float64).reshape(-1)[gi]
            if "gt_object_area" in r
            else g[:, 2] * g[:, 3]
        )
        cols["size_bin"].append(size_bin(area / float(r["image_area"]), size_edges))
        cols["visibility"].append(np.asarray(r["gt_visibility"], np.float64).reshape(-1)[gi])
        cols["gt_class"].append(np.asarray(t.cls, np.int64)[ti])
        cols["image"].append(np.full(len(pi), image, np.int64))
        cols["pred_grasp"].append(p)
        cols["gt_grasp"].append(g)
    empty = {"pred_grasp": np.zeros((0, 5)), "gt_grasp": np.zeros((0, 5))}
    return {k: np.concatenate(v) if v else empty.get(k, np.zeros(0)) for k, v in cols.items()}


EXACT_COMPONENTS = ("centre_w", "centre_h", "width", "height", "angle")


def exact_component_ious(pairs: dict[str, np.ndarray]) -> dict[str, float]:
    """``{"matched": mean IoU, <component>: mean IoU with it exact}`` over the localisation pairs
    (:func:`localization_pairs`), for each of :data:`EXACT_COMPONENTS`; NaNs without pairs.

    ``centre_w`` / ``centre_h``: the detection's centre moved by its offset from the target's
    centre along the target's closing direction / jaws; ``width``, ``height``, ``angle``: the
    target's value taken. Each alone: the gains do not add up (IoU is not additive).
    """
    p, g = pairs["pred_grasp"], pairs["gt_grasp"]
    if len(p) == 0:
        return {k: float("nan") for k in ("matched", *EXACT_COMPONENTS)}
    u, v = geometry.grasp_axes(g[:, 4])
    offset = p[:, :2] - g[:, :2]
    variants = {k: p.copy() for k in EXACT_COMPONENTS}
    variants["centre_w"][:, :2] -= (offset * u).sum(axis=1, keepdims=True) * u
    variants["centre_h"][:, :2] -= (offset * v).sum(axis=1, keepdims=True) * v
    for k, col in (("width", 2), ("height", 3), ("angle", 4)):
        variants[k][:, col] = g[:, col]
    out = {"matched": float(pairs["iou"].mean())}
    out.update({k: float(geometry.rotated_iou_pairs(x, g).mean()) for k, x in variants.items()})
    return out


def confusion_matrix(
    results: list[dict],
    num_classes: int,
    score_threshold: float,
    iou_threshold: float = 0.5,
    targets: list[ImageTargets] | None = None,
    match: str = "object",
) -> np.ndarray:
    """``[C + 1, C + 1] int`` confusion matrix (module docstring).

    Rows are the true class, columns the predicted one; the last row and column are background.
    """
    targets = image_targets(results, match) if targets is None else targets
    c = int(num_classes)
    out = np.zeros((c + 1, c + 1), np.int64)
    for r, t in zip(results, targets, strict=True):
        pred_idx = np.flatnonzero(np.asarray(r["pred_score"]).reshape(-1) >= score_threshold)
        pred_cls = np.asarray(r["pred_class"], np.int64).reshape(-1)
        pi, ti = assign_pairs(t.iou[pred_idx], iou_threshold)
        np.add.at(out, (t.cls[ti], pred_cls[pred_idx[pi]]), 1)
        unmatched_pred = np.setdiff1d(np.arange(len(pred_idx)), pi)
        np.add.at(out, (np.full(len(unmatched_pred), c), pred_cls[pred_idx[unmatched_pred]]), 1)
        missed = np.setdiff1d(np.arange(len(t.cls)), ti)
        np.add.at(out, (t.cls[missed], np.full(len(missed), c)), 1)
    return out


ERROR_KINDS = ("tp", "duplicate", "wrong_class", "poor_localisation", "background")
MISS_KINDS = ("missed_near", "missed")


def detection_kinds(
    iou: np.ndarray,
    pred_class: np.ndarray,
    target_class: np.ndarray,
    matched: np.ndarray,
    iou_threshold: float,
    near_iou: float,
) -> np.ndarray:
    """Kind of each detection of one image, ``[D]`` int index into :data:`ERROR_KINDS`.

    ``iou [D, T]`` (:attr:`ImageTargets.iou`), ``matched [D]`` from :func:`match_image` at
    ``iou_threshold``; the rules are the module docstring's error breakdown.
    """
    same_class = np.asarray(pred_class)[:, None] == np.asarray(target_class)[None, :]
    best = iou.max(axis=1) if iou.shape[1] else np.zeros(len(matched))
    good = iou >= iou_threshold
    return np.select(
        [matched >= 0, (good & same_class).any(axis=1), good.any(axis=1), best >= near_iou],
        [0, 1, 2, 3],
        default=4,
    )


def image_error_counts(
    results: list[dict],
    score_threshold: float,
    iou_threshold: float = 0.5,
    near_iou: float = 0.1,
    targets: list[ImageTargets] | None = None,
    match: str = "object",
) -> np.ndarray:
    """``[I, len(ERROR_KINDS) + len(MISS_KINDS)]`` int: each image's :func:`error_breakdown`
    counts, in that order (summed over any subset of images, that subset's breakdown)."""
    targets = image_targets(results, match) if targets is None else targets
    out = np.zeros((len(results), len(ERROR_KINDS) + len(MISS_KINDS)), np.int64)
    for i, (r, t) in enumerate(zip(results, targets, strict=True)):
        keep = np.flatnonzero(np.asarray(r["pred_score"]).reshape(-1) >= score_threshold)
        iou = t.iou[keep]
        pred_cls = np.asarray(r["pred_class"], np.int64).reshape(-1)[keep]
        matched = match_image(
            iou, np.asarray(r["pred_score"]).reshape(-1)[keep], pred_cls, t.cls, iou_threshold
        )
        kind = detection_kinds(iou, pred_cls, t.cls, matched, iou_threshold, near_iou)
        out[i, : len(ERROR_KINDS)] = np.bincount(kind, minlength=len(ERROR_KINDS))
        unmatched = np.setdiff1d(np.arange(len(t.cls)), matched[matched >= 0])
        near = (iou[:, unmatched] >= near_iou).any(axis=0) if len(keep) else np.zeros(0, bool)
        out[i, len(ERROR_KINDS) :] = (int(near.sum()), int(len(unmatched) - near.sum()))
    return out


def error_breakdown(
    results: list[dict],
    score_threshold: float,
    iou_threshold: float = 0.5,
    near_iou: float = 0.1,
    targets: list[ImageTargets] | None = None,
    match: str = "object",
    counts: np.ndarray | None = None,
) -> dict[str, int]:
    """Counts of every detection and unmatched target by kind (module docstring).

    Returns ``{kind: count}`` for :data:`ERROR_KINDS` (detections with score ≥ τ, which sum
    to their number) and :data:`MISS_KINDS` (unmatched targets, which sum to the targets
    minus ``tp``). ``counts``: :func:`image_error_counts` of ``results``, computed when not given.
    """
    if counts is None:
        counts = image_error_counts(
            results, score_threshold, iou_threshold, near_iou, targets, match
        )
    return {k: int(v) for k, v in zip(ERROR_KINDS + MISS_KINDS, counts.sum(axis=0), strict=True)}


FIXES = ("duplicate", "wrong_class", "poor_localisation", "background", "missed")


def fixed_error_maps(
    results: list[dict],
    num_classes: int,
    iou_threshold: float = 0.5,
    near_iou: float = 0.1,
    targets: list[ImageTargets] | None = None,
    matches: list[np.ndarray] | None = None,
    match: str = "object",
) -> dict[str, float]:
    """mAP at ``iou_threshold`` with one kind of error fixed by an oracle (TIDE's ΔAP, rotated).

    Over *all* detections (no τ), each fix applied alone to the plain result (module docstring,
    "Error breakdown", for the kinds):

    * ``duplicate``, ``background``: those detections removed;
    * ``wrong_class``: each takes the class of its best target of IoU ≥ ``iou_threshold`` and
      becomes its match if that target is still free (by descending score), else is removed;
    * ``poor_localisation``: each becomes the match of its best same-class target if that is
      still free, else is removed (one with only other-class targets nearby stays as it is);
    * ``missed``: targets no detection overlaps by IoU ≥ ``near_iou`` leave the recall
      denominators.

    Returns ``{"base": mAP, fix: mAP, ...}`` over :data:`FIXES`; subtract ``base`` for ΔAP. The
    gains do not add up: each detection is one kind, but AP is not additive over the ranking.
    ``matches`` (the plain matching at ``iou_threshold``) is recomputed when not given.
    """
    targets = image_targets(results, match) if targets is None else targets
    if matches is None:
        matches = match_results(results, iou_threshold, targets)
    plain = [
        (
            np.asarray(r["pred_class"], np.int64).reshape(-1),
            np.asarray(r["pred_score"], np.float64).reshape(-1),
        )
        for r in results
    ]
    kinds = [
        detection_kinds(t.iou, cls, t.cls, m, iou_threshold, near_iou)
        for (cls, _), t, m in zip(plain, targets, matches, strict=True)
    ]

    def score(images, denominators=None):
        """mAP of per-image ``(class [D], score [D], tp [D] bool)``; ``denominators``: the targets
        counted in recall (default all)."""
        sub = [{"pred_class": c, "pred_score": s} for c, s, _ in images]
        return map_from_matches(
            sub,
            [np.where(tp, 0, -1) for _, _, tp in images],
            num_classes,
            targets if denominators is None else denominators,
        )["map"]

    out = {"base": score([(c, s, m >= 0) for (c, s), m in zip(plain, matches, strict=True)])}
    for fix in ("duplicate", "background"):
        drop = ERROR_KINDS.index(fix)
        out[fix] = score(
            [
                (c[k != drop], s[k != drop], m[k != drop] >= 0)
                for (c, s), m, k in zip(plain, matches, kinds, strict=True)
            ]
        )
    for fix in ("wrong_class", "poor_localisation"):
        kind = ERROR_KINDS.index(fix)
        images = []
        for (c, s), m, k, t in zip(plain, matches, kinds, targets, strict=True):
            c, tp, keep = c.copy(), m >= 0, np.ones(len(c), bool)
            taken = np.zeros(len(t.cls), bool)
            taken[m[m >= 0]] = True
            for i in np.argsort(-s, kind="stable"):
                if k[i] != kind:
                    continue
                if fix == "wrong_class":
                    cand = np.where(t.iou[i] >= iou_threshold, t.iou[i], -1.0)
                else:
                    cand = np.where((t.cls == c[i]) & (t.iou[i] >= near_iou), t.iou[i], -1.0)
                if not cand.size or cand.max() < 0:
                    continue  # poor localisation against other classes only: left as it is
                j = int(np.argmax(cand))
                if taken[j]:
                    keep[i] = False
                else:
                    taken[j], tp[i], c[i] = True, True, t.cls[j]
            images.append((c[keep], s[keep], tp[keep]))
        out[fix] = score(images)
    found = []
    for t, m in zip(targets, matches, strict=True):
        near = (t.iou >= near_iou).any(axis=0) if t.iou.shape[0] else np.zeros(len(t.cls), bool)
        seen = near.copy()
        seen[m[m >= 0]] = True
        found.append(ImageTargets(None, None, t.cls[seen], None, None))
    out["missed"] = score([(c, s, m >= 0) for (c, s), m in zip(plain, matches, strict=True)], found)
    return out


def summarize_pairs(pairs: dict[str, np.ndarray], select: np.ndarray | None = None) -> dict:
    """Means of the error columns over the selected pairs (``count`` = 0 gives NaNs)."""
    select = np.ones(len(pairs["iou"]), bool) if select is None else select

    def mean(key):
        v = pairs[key][select]
        return float(v.mean()) if len(v) else float("nan")

    return {
        "count": int(select.sum()),
        "iou": mean("iou"),
        "centre_error_px": mean("centre_error_px"),
        "centre_error_w_px": mean("centre_error_w_px"),
        "centre_error_h_px": mean("centre_error_h_px"),
        "angle_error_deg": mean("angle_error_deg"),
        "width_error_px": mean("width_error_px"),
        "height_error_px": mean("height_error_px"),
        "prior_score": mean("score"),
    }


# --------------------------------------------------------------------------- one split's metrics


def evaluate_results(
    results: list[dict],
    *,
    num_classes: int,
    scenarios: tuple[str, ...],
    eval_cfg,
    score_threshold: float,
) -> dict:
    """All metrics of one split at operating threshold ``score_threshold``.

    Targets follow ``eval_cfg.match`` (module docstring). JSON-ready except the PR arrays; returns
    keys ``num_images``, ``match``, ``num_gt`` (labelled rectangles), ``num_targets`` (the recall
    denominator), ``table2`` (:func:`detection_scores`), ``map50``/``map50_95``/``ap50`` (all
    images), ``per_scenario`` (name -> ``{map50, ap50, map50_95, num_images, errors}`` with
    ``errors`` its :func:`error_breakdown`, and its pairs' localisation errors), ``per_slice``
    (the same for each slice the results carry; ``{}`` without), ``per_size`` (name -> errors),
    ``per_class`` (a list indexed by class id of ``{ap50, num_targets, **errors}``: the errors
    of the pairs whose target has that class, so a class's low AP reads as missed, misplaced or
    mis-turned),
    ``size_basis`` (``"object"`` or ``"rectangle"``), ``overall_errors``, ``confusion``
    (:func:`confusion_matrix` as nested lists), ``errors`` (:func:`error_breakdown`),
    ``per_visibility`` (:func:`found_by_visibility` with each bin's pair errors),
    ``fixed_map50`` (:func:`fixed_error_maps` at ``map_iou``), ``exact_iou``
    (:func:`exact_component_ious`), ``rectangle`` and ``pr_curves``.
    """
    match = eval_cfg.match
    targets = image_targets(results, match)
    # One matching per IoU threshold, shared by the overall and the per-scenario numbers.
    thresholds = [float(t) for t in iou_thresholds(tuple(eval_cfg.map_iou_range))]
    matches = {
        t: match_results(results, t, targets)
        for t in dict.fromkeys([eval_cfg.map_iou, *thresholds])
    }

    def maps(idx):
        sub, sub_targets = [results[i] for i in idx], [targets[i] for i in idx]
        at50 = map_from_matches(
            sub, [matches[eval_cfg.map_iou][i] for i in idx], num_classes, sub_targets
        )
        coco = np.mean(
            [
                map_from_matches(sub, [matches[t][i] for i in idx], num_classes, sub_targets)["map"]
                for t in thresholds
            ]
        )
        return at50, float(coco)

    overall, overall_coco = maps(range(len(results)))
    pairs = localization_pairs(
        results, score_threshold, eval_cfg.error_match_iou, tuple(eval_cfg.size_bins), targets
    )
    # Per image once: the split's breakdown and each scenario's are sums of these rows.
    error_counts = image_error_counts(
        results, score_threshold, eval_cfg.map_iou, eval_cfg.near_iou, targets
    )
    out = {
        "num_images": len(results),
        "match": match,
        "num_gt": int(sum(len(r["gt_grasps"]) for r in results)),
        "num_targets": num_targets(targets),
        "table2": detection_scores(results, score_threshold, eval_cfg.map_iou, targets),
        "map50": overall["map"],
        "ap50": overall["ap"],
        "map50_95": overall_coco,
        "rectangle": rectangle_metric(
            results, eval_cfg.rect_angle_deg, eval_cfg.rect_iou, eval_cfg.rect_top_k, targets
        ),
        "overall_errors": summarize_pairs(pairs),
        "exact_iou": exact_component_ious(pairs),
        "per_scenario": {},
        "per_size": {
            name: summarize_pairs(pairs, pairs["size_bin"] == i)
            for i, name in enumerate(SIZE_NAMES)
        },
        "per_class": [
            {
                "ap50": overall["ap"][c],
                "num_targets": int(sum((t.cls == c).sum() for t in targets)),
                **summarize_pairs(pairs, pairs["gt_class"] == c),
            }
            for c in range(num_classes)
        ],
        "size_basis": "object"
        if results and all("gt_object_area" in r for r in results)
        else "rectangle",
        "confusion": confusion_matrix(
            results, num_classes, score_threshold, eval_cfg.map_iou, targets
        ).tolist(),
        "errors": error_breakdown(results, score_threshold, counts=error_counts),
        "fixed_map50": fixed_error_maps(
            results,
            num_classes,
            eval_cfg.map_iou,
            eval_cfg.near_iou,
            targets,
            matches[eval_cfg.map_iou],
        ),
        "per_slice": {},
        "per_visibility": {},
        "pr_curves": pr_curves(results, num_classes, eval_cfg.pr_iou, targets),
    }
    visibility_edges = tuple(eval_cfg.visibility_bins)
    found = found_by_visibility(
        results,
        score_threshold,
        eval_cfg.map_iou,
        visibility_edges,
        scenarios,
        targets,
        matches[eval_cfg.map_iou],
    )
    # A pair's visibility is its rectangle's, which is its object's (one v per object).
    pair_bin = np.digitize(pairs["visibility"], np.asarray(visibility_edges, np.float64))
    for i, (name, counts) in enumerate(found.items()):
        out["per_visibility"][name] = {**counts, **summarize_pairs(pairs, pair_bin == i)}
    out["per_label_count"] = found_by_label_count(
        results,
        score_threshold,
        eval_cfg.map_iou,
        tuple(eval_cfg.get("label_count_bins", (2, 4, 8, 16))),
        scenarios,
        targets,
        matches[eval_cfg.map_iou],
    )
    for sid in sorted({int(r["scenario"]) for r in results}):
        name = scenario_name(sid, scenarios)
        idx = [i for i, r in enumerate(results) if int(r["scenario"]) == sid]
        at50, coco = maps(idx)
        out["per_scenario"][name] = {
            "num_images": len(idx),
            "map50": at50["map"],
            "ap50": at50["ap"],
            "map50_95": coco,
            "errors": error_breakdown(
                [results[i] for i in idx], score_threshold, counts=error_counts[idx]
            ),
            **summarize_pairs(pairs, pairs["scenario"] == sid),
        }
    pair_image = pairs["image"].astype(np.int64)
    for name in sorted({k for r in results for k in r.get("slices", {})}):
        member = np.array([bool(r.get("slices", {}).get(name, False)) for r in results])
        idx = np.flatnonzero(member)
        at50, coco = maps(idx) if len(idx) else ({"map": float("nan"), "ap": []}, float("nan"))
        out["per_slice"][name] = {
            "num_images": len(idx),
            "map50": at50["map"],
            "ap50": at50["ap"],
            "map50_95": coco,
            **summarize_pairs(pairs, member[pair_image]),
        }
    return out
