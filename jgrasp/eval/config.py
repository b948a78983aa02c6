"""Defaults of ``config.eval``: decoding, NMS, metric thresholds, report and simulated trials."""

from __future__ import annotations

import ml_collections


def default() -> ml_collections.ConfigDict:
    """The ``eval`` section of an experiment config.

    Size bins (Table 4): an object's size is the area of its ground-truth grasp
    rectangle as a fraction of the image area (original pixels, letterbox
    undone). The thresholds are COCO's 32² px and 96² px rescaled to a
    640 × 640 image: ``small < (32/640)² = 0.25 %`` ≤ ``medium < (96/640)² =
    2.25 %`` ≤ ``large``.

    Matching (``match``): ``"object"`` (default) scores each labelled object
    once, its alternative grasp rectangles being a set of acceptable answers
    (a detection is right if it fits any of them; a second detection on the
    same object is a false positive); ``"grasp"`` scores every labelled
    rectangle as a separate ground truth (the recall of a detector giving one
    grasp per object is then at most 1 / rectangles per object). Used by mAP,
    Table 2 and the localisation errors; see :mod:`jgrasp.eval.metrics`.
    """
    c = ml_collections.ConfigDict()
    c.split = "test"  # split the tables are computed on
    c.threshold_split = "val"  # split the operating score threshold is chosen on (max F1)
    c.table2_splits = ("train", "val", "test")  # rows of Table 2
    c.max_images = 0  # per split; 0 = the whole split
    c.train_max_images = 512  # cap for the train row of Table 2 (0 = all)

    # Decoding (jgrasp.eval.decode) and NMS (jgrasp.eval.nms).
    c.score_threshold = 0.05  # candidates below this score are dropped before NMS
    c.top_k = 300  # candidates per image kept by the jitted decoder (static)
    c.per_class_scores = False  # True: one candidate per (location, class); False: max class
    # Rotated IoU above which a lower-scored candidate is suppressed. Far lower than the usual 0.45
    # because an object's alternative grasps (evenly spaced along a part) overlap only a little,
    # and in object matching the second one is a false positive (chosen on the val split,
    # README § Results, "Where the labels lie").
    c.nms_iou = 0.05
    c.nms_class_agnostic = False  # True: suppress across classes
    c.max_detections = 100  # per image, after NMS
    # Box voting after NMS (jgrasp.eval.nms.vote_boxes): each kept rectangle becomes the
    # score-weighted mean of the candidates it overlaps by rotated IoU >= this; 0 = off.
    # Off here (the paper's decoding); 0.5 in the quickstart and cpu_long (README § Results
    # "Labels on the surface, every 4 mm, and test-time averaging").
    c.vote_iou = 0.0
    # Test-time mirroring (jgrasp.eval.run.make_predict_fn): the candidates of each image and of
    # its left-right mirror image, mapped back, go to NMS together; twice the network's time.
    c.flip_tta = False
    # One grasp per object (jgrasp.eval.nms.group_objects): after NMS a detection is dropped when
    # the object centre it predicts lies within group_radius × the opening width of a higher-scored
    # kept detection's predicted object centre, same class; 0 = off. Needs a model trained with
    # config.loss.object_centre_weight > 0 (its object-centre channels are noise otherwise).
    c.group_radius = 0.0

    # Metrics (jgrasp.eval.metrics).
    c.match = "object"  # ground-truth targets: "object" (rectangle sets) | "grasp" (see above)
    c.map_iou = 0.5  # mAP@0.5 (rotated IoU, same class)
    c.map_iou_range = (0.5, 0.95, 0.05)  # mAP@0.5:0.95 thresholds: start, stop (inclusive), step
    c.rect_angle_deg = 30.0  # rectangle metric: |Δθ| (mod π) ≤ this ...
    c.rect_iou = 0.25  # ... and IoU > this
    c.rect_top_k = 5  # rectangle metric top-k
    c.error_match_iou = 0.25  # localisation errors: assigned pairs with IoU ≥ this count
    # Error breakdown: below map_iou but IoU ≥ this with a target is "poor localisation", not
    # "background" (jgrasp.eval.metrics.error_breakdown)
    c.near_iou = 0.1
    c.size_bins = (0.0025, 0.0225)  # area-fraction edges small | medium | large (see docstring)
    # Edges of the visibility bins (v_i of Eq. 2) the report counts found objects in: heavily
    # occluded | partly | (nearly) whole.
    c.visibility_bins = (0.5, 0.8)
    # Edges of the bins of labelled grasps per object the report counts found objects in: 1 |
    # 2-3 | 4-7 | 8-15 | >= 16 (the piles' parts, blocked by their neighbours, have the fewest).
    c.label_count_bins = (2, 4, 8, 16)
    # Table 3 slices of synthetic scenes (jgrasp.eval.slices), from each sample's scene_spec:
    c.reflection_metal_fraction = (
        0.5  # strong_reflection: metal share of the objects' visible pixels ≥ this
    )
    c.deflection_tilt_deg = 8.0  # pose_deflection: camera tilt from vertical ≥ this, degrees

    # Report (jgrasp.eval.report).
    c.num_overlays = 8  # hard samples (lowest mean GT visibility) drawn in the montage
    c.pr_iou = 0.5  # IoU of the PR curves

    # Simulated grasp trials (jgrasp.eval.sim_success); ~0.3-0.5 s per trial.
    c.sim_num_scenes = 20  # test scenes with a scene_spec to execute on; 0 = skip
    c.sim_top_k = 3  # top-k: a scene succeeds if any of its k best grasps succeeds
    return c
