"""Metrics on hand-built cases whose answers are worked out by hand in the comments."""

import numpy as np
import pytest
import shapely

from jgrasp.core import geometry
from jgrasp.eval import config as eval_config
from jgrasp.eval import metrics


def result(
    pred,
    gt,
    scores=None,
    pred_class=None,
    gt_class=None,
    scenario=0,
    image_area=100.0 * 100.0,
    gt_object=None,
):
    """One image's result.

    Without ``gt_object`` every rectangle is its own object (the pre-object cases)."""
    pred = np.asarray(pred, np.float64).reshape(-1, 5)
    gt = np.asarray(gt, np.float64).reshape(-1, 5)
    return {
        "gt_object": np.asarray(
            gt_object if gt_object is not None else np.arange(len(gt)), np.int64
        ),
        "pred_grasps": pred,
        "pred_score": np.asarray(
            scores if scores is not None else np.linspace(0.9, 0.5, len(pred)), np.float64
        ),
        "pred_class": np.asarray(
            pred_class if pred_class is not None else np.zeros(len(pred)), np.int64
        ),
        "gt_grasps": gt,
        "gt_class": np.asarray(gt_class if gt_class is not None else np.zeros(len(gt)), np.int64),
        "gt_visibility": np.ones(len(gt)),
        "scenario": scenario,
        "image_area": image_area,
    }


SQUARE = [50.0, 50.0, 10.0, 10.0, 0.0]


# ------------------------------------------------------------------ rotated IoU against shapely


def test_rotated_iou_half_offset_unit_squares_is_one_third():
    # Overlap 0.5, union 1.5.
    iou = geometry.rotated_iou_matrix([[0.5, 0.5, 1, 1, 0]], [[1.0, 0.5, 1, 1, 0]])
    assert iou[0, 0] == pytest.approx(1 / 3, abs=1e-12)


def test_rotated_iou_matches_shapely_on_random_rectangles():
    rng = np.random.default_rng(0)
    n = 40
    g = np.column_stack(
        [rng.uniform(0, 50, (n, 2)), rng.uniform(2, 30, (n, 2)), rng.uniform(-np.pi, np.pi, n)]
    )
    got = geometry.rotated_iou_matrix(g[:20], g[20:])
    # Reference: shapely's rotated rectangle built from a box + affinity rotation, not our corners.
    from shapely import affinity

    def poly(x):
        b = shapely.box(x[0] - x[2] / 2, x[1] - x[3] / 2, x[0] + x[2] / 2, x[1] + x[3] / 2)
        return affinity.rotate(b, x[4], origin=(x[0], x[1]), use_radians=True)

    want = np.array(
        [
            [poly(a).intersection(poly(b)).area / poly(a).union(poly(b)).area for b in g[20:]]
            for a in g[:20]
        ]
    )
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert (want > 0).sum() > 10  # the case exercises real overlaps


# ------------------------------------------------------------------ AP


def test_perfect_prediction_scores_ap_one():
    gt = [SQUARE, [20, 20, 8, 4, 0.3]]
    r = result(gt, gt, scores=[0.9, 0.8])
    out = metrics.mean_average_precision([r], num_classes=1)
    assert out["map"] == pytest.approx(1.0)
    assert metrics.map_over_range([r], num_classes=1) == pytest.approx(1.0)


@pytest.mark.parametrize("shift, expected_ap", [(3.0, 1.0), (4.0, 0.0)])
def test_shifted_square_crosses_iou_half(shift, expected_ap):
    # Two 10x10 squares shifted by d along x: IoU = (10 - d) / (10 + d);
    # 7/13 = 0.538 for d=3, 6/14 = 0.429 for d=4.
    pred = [SQUARE[0] + shift, *SQUARE[1:]]
    iou = geometry.rotated_iou_matrix([pred], [SQUARE])[0, 0]
    assert iou == pytest.approx((10 - shift) / (10 + shift))
    assert metrics.mean_average_precision([result([pred], [SQUARE])], 1)["map"] == pytest.approx(
        expected_ap
    )


def test_one_tp_one_fp_hand_computed_ap():
    gt = [SQUARE, [20, 20, 10, 10, 0]]
    far = [80, 80, 10, 10, 0]
    # FP outscores the TP: precision at recall 0.5 is 1/2 -> AP = 0.5 * 0.5 = 0.25.
    r = result([far, SQUARE], gt, scores=[0.9, 0.8])
    assert metrics.mean_average_precision([r], 1)["map"] == pytest.approx(0.25)
    # TP first: precision 1 up to recall 0.5 -> AP = 0.5.
    r = result([far, SQUARE], gt, scores=[0.8, 0.9])
    assert metrics.mean_average_precision([r], 1)["map"] == pytest.approx(0.5)


def test_wrong_class_is_a_false_positive_and_classes_without_gt_are_left_out():
    r = result([SQUARE], [SQUARE], pred_class=[1], gt_class=[0])
    out = metrics.mean_average_precision([r], num_classes=3)
    assert out["ap"][0] == 0.0 and np.isnan(out["ap"][1]) and np.isnan(out["ap"][2])
    assert out["map"] == 0.0


def test_pi_rotated_grasp_counts_as_correct():
    rotated = [*SQUARE[:4], np.pi]  # same rectangle, half a turn: wraps to θ = 0 in geometry
    gt = [50, 50, 20, 6, 0.2]
    pred = [50, 50, 20, 6, 0.2 + np.pi]
    assert metrics.mean_average_precision([result([pred], [gt])], 1)["map"] == pytest.approx(1.0)
    assert metrics.rectangle_correct(np.array([rotated]), np.array([SQUARE]))[0]
    assert metrics.rectangle_metric([result([pred], [gt])])["top1"] == 1.0


def test_empty_prediction_scores_zero():
    r = result(np.zeros((0, 5)), [SQUARE])
    assert metrics.mean_average_precision([r], 1)["map"] == 0.0
    assert metrics.rectangle_metric([r])["top1"] == 0.0
    t2 = metrics.detection_scores([r], 0.5)
    assert (t2["tp"], t2["fp"], t2["fn"], t2["recall"]) == (0, 0, 1, 0.0)


# ------------------------------------------------------------------ rectangle metric


@pytest.mark.parametrize(
    "angle_deg, correct", [(29.5, True), (30.0, True), (30.5, False), (-29.5, True), (150.5, True)]
)
def test_rectangle_metric_30_degree_boundary(angle_deg, correct):
    # A long thin grasp so the IoU stays > 0.25 near 30° and only the angle decides
    # (IoU of a 40x40 square with itself rotated is always > 0.25).
    gt = [50, 50, 40, 40, 0.0]
    pred = [50, 50, 40, 40, np.deg2rad(angle_deg)]
    assert metrics.rectangle_correct(np.array([pred]), np.array([gt]))[0] == correct


def test_rectangle_metric_iou_boundary():
    # Shifted 10x10 squares: IoU (10-d)/(10+d) = 0.25 at d = 6.
    # d=5.9 -> 0.2516 correct, d=6.1 -> 0.2484 not.
    for d, correct in ((5.9, True), (6.1, False)):
        pred = [SQUARE[0] + d, *SQUARE[1:]]
        assert metrics.rectangle_correct(np.array([pred]), np.array([SQUARE]))[0] == correct


def test_rectangle_top1_and_topk():
    far = [80, 80, 10, 10, 0]
    r = result([far, far, SQUARE], [SQUARE], scores=[0.9, 0.8, 0.7])
    out = metrics.rectangle_metric([r], top_k=3)
    assert out["top1"] == 0.0 and out["topk"] == 1.0
    assert metrics.rectangle_metric([r], top_k=2)["topk"] == 0.0


# ------------------------------------------------------------------ Table 2 and errors


def test_roc_auc_hand_computed_with_ties():
    # pos {0.9, 0.5}, neg {0.5, 0.1}: pairs (0.9>0.5) (0.9>0.1) (0.5=0.5 -> 1/2) (0.5>0.1) -> 3.5/4.
    auc = metrics.roc_auc(np.array([0.9, 0.5, 0.5, 0.1]), np.array([True, True, False, False]))
    assert auc == pytest.approx(0.875)
    assert metrics.roc_auc(np.array([0.1, 0.9]), np.array([True, False])) == pytest.approx(0.0)


def test_detection_scores_and_f1_threshold():
    far = [80, 80, 10, 10, 0]
    gt = [SQUARE, [20, 20, 10, 10, 0]]
    # TP 0.9, FP 0.6, TP 0.4: F1 at τ=0.9: 2·1/(1+2)=0.667; τ=0.6: 2/(2+2)=0.5;
    # τ=0.4: 4/(3+2)=0.8 -> τ=0.4.
    r = result([SQUARE, far, [20, 20, 10, 10, 0]], gt, scores=[0.9, 0.6, 0.4])
    assert metrics.f1_optimal_threshold([r]) == pytest.approx(0.4)
    t2 = metrics.detection_scores([r], 0.5)
    assert (t2["tp"], t2["fp"], t2["fn"]) == (1, 1, 1)
    assert (
        t2["accuracy"] == pytest.approx(0.5)
        and t2["recall"] == pytest.approx(0.5)
        and t2["f1"] == pytest.approx(0.5)
    )
    assert t2["auc"] == pytest.approx(
        0.5
    )  # pos {0.9, 0.4} vs neg {0.6}: one of two pairs ranked right


def test_centre_error_split_along_a_rotated_rectangle():
    """GT at 90°: its w side runs along y, its jaws (h) along x; a detection 3 px off in x and
    1 px in y is 1 px off along the closing direction and 3 px along the jaws."""
    gt = [[50, 50, 30, 10, np.pi / 2]]
    r = result([[53, 51, 30, 10, np.pi / 2]], gt, scores=[0.9])
    pairs = metrics.localization_pairs([r], score_threshold=0.0, min_iou=0.1)
    np.testing.assert_allclose(pairs["centre_error_w_px"], [1.0], atol=1e-9)
    np.testing.assert_allclose(pairs["centre_error_h_px"], [3.0], atol=1e-9)
    np.testing.assert_allclose(pairs["centre_error_px"], [np.sqrt(10.0)])


def test_localization_errors_by_hand():
    # GT small (10x10 = 1 % of 100x100 -> medium with the default edges) and large (40x40 = 16 %).
    gt = [SQUARE, [20, 20, 40, 40, 0.0]]
    pred = [[53, 54, 12, 10, np.deg2rad(10)], [20, 20, 40, 40, np.deg2rad(-5)]]
    r = result(pred, gt, scores=[0.8, 0.6])
    pairs = metrics.localization_pairs([r], score_threshold=0.0)
    order = np.argsort(pairs["size_bin"])
    np.testing.assert_allclose(pairs["centre_error_px"][order], [5.0, 0.0])
    # The (3, 4) px offset split along the ground truth's sides (θ = 0: w along x, h along y).
    np.testing.assert_allclose(pairs["centre_error_w_px"][order], [3.0, 0.0])
    np.testing.assert_allclose(pairs["centre_error_h_px"][order], [4.0, 0.0])
    np.testing.assert_allclose(pairs["angle_error_deg"][order], [10.0, 5.0])
    np.testing.assert_allclose(pairs["width_error_px"][order], [2.0, 0.0])
    np.testing.assert_array_equal(pairs["size_bin"][order], [1, 2])
    s = metrics.summarize_pairs(pairs)
    assert s["prior_score"] == pytest.approx(0.7) and s["count"] == 2
    assert s["centre_error_h_px"] == pytest.approx(2.0)
    # Above the threshold only the first detection is assessed.
    assert (
        metrics.summarize_pairs(metrics.localization_pairs([r], score_threshold=0.7))["count"] == 1
    )


def test_exact_component_ious_by_hand():
    """A 30 x 10 rectangle at θ = 0 (w along x, h along y) found 1 px off along the jaws and 2 px
    wider: IoU = 9·30 / (300 + 320 − 9·30) = 270/350; with the centre along the jaws exact
    300/320, with the width exact 270/330; along the closing direction, the height and the angle
    are already exact, so those leave it as it is. A second pair turned by 90° checks that the
    centre is split along the target's own sides."""
    gt = [[50.0, 50.0, 30.0, 10.0, 0.0], [20.0, 80.0, 30.0, 10.0, np.pi / 2]]
    # The turned one: its jaws (h) run along x, so 1 px off in x is 1 px off along the jaws.
    pred = [[50.0, 51.0, 32.0, 10.0, 0.0], [21.0, 80.0, 30.0, 10.0, np.pi / 2]]
    pairs = metrics.localization_pairs([result(pred, gt, scores=[0.9, 0.8])], score_threshold=0.5)
    order = np.argsort(pairs["gt_grasp"][:, 0])[::-1]  # the x = 50 pair first
    np.testing.assert_allclose(pairs["gt_grasp"][order], np.array(gt))
    np.testing.assert_allclose(pairs["iou"][order], [270 / 350, 9 / 11])
    exact = metrics.exact_component_ious(pairs)
    assert set(exact) == {"matched", *metrics.EXACT_COMPONENTS}
    assert exact["matched"] == pytest.approx((270 / 350 + 9 / 11) / 2)
    assert exact["centre_h"] == pytest.approx((300 / 320 + 1.0) / 2)
    assert exact["width"] == pytest.approx((270 / 330 + 9 / 11) / 2)
    for k in ("centre_w", "height", "angle"):
        assert exact[k] == pytest.approx(exact["matched"]), k
    # The reference: the same IoUs from the pairwise matrix.
    np.testing.assert_allclose(
        geometry.rotated_iou_pairs(pred, gt), np.diag(geometry.rotated_iou_matrix(pred, gt))
    )
    empty = metrics.localization_pairs([result(np.zeros((0, 5)), gt)], score_threshold=0.5)
    assert empty["pred_grasp"].shape == (0, 5)
    assert all(np.isnan(v) for v in metrics.exact_component_ious(empty).values())
    with pytest.raises(ValueError, match="as many grasps"):
        geometry.rotated_iou_pairs(pred, gt[:1])


def test_exact_component_ious_fix_the_closing_direction_height_and_angle_by_hand():
    """The other three parts, one pair each. (50, 50): 2 px off along the closing direction and
    2 px taller: IoU 28·10 / (300 + 360 − 280) = 280/380, 300/360 with the centre exact, 280/320
    with the height exact. (80, 20): only turned, so the angle made exact gives IoU 1."""
    gt = [[50.0, 50.0, 30.0, 10.0, 0.0], [80.0, 20.0, 30.0, 10.0, 0.0]]
    pred = [[52.0, 50.0, 30.0, 12.0, 0.0], [80.0, 20.0, 30.0, 10.0, np.deg2rad(8)]]
    pairs = metrics.localization_pairs([result(pred, gt, scores=[0.9, 0.8])], score_threshold=0.5)
    turned = float(geometry.rotated_iou_matrix(pred[1:], gt[1:])[0, 0])
    assert 0.5 < turned < 1.0
    exact = metrics.exact_component_ious(pairs)
    assert exact["matched"] == pytest.approx((280 / 380 + turned) / 2)
    assert exact["centre_w"] == pytest.approx((300 / 360 + turned) / 2)
    assert exact["height"] == pytest.approx((280 / 320 + turned) / 2)
    assert exact["angle"] == pytest.approx((280 / 380 + 1.0) / 2)
    for k in ("centre_h", "width"):
        assert exact[k] == pytest.approx(exact["matched"]), k


def test_evaluate_results_groups_by_scenario():
    cfg = eval_config.default()
    a = result([SQUARE], [SQUARE], scenario=0)
    b = result(np.zeros((0, 5)), [SQUARE], scenario=2)
    out = metrics.evaluate_results(
        [a, b], num_classes=1, scenarios=("s0", "s1", "s2"), eval_cfg=cfg, score_threshold=0.5
    )
    assert out["per_scenario"]["s0"]["map50"] == 1.0 and out["per_scenario"]["s2"]["map50"] == 0.0
    assert out["map50"] == pytest.approx(0.5)  # one of two GT found at precision 1
    assert out["per_scenario"]["s0"]["iou"] == pytest.approx(1.0)


def test_per_class_errors_follow_the_ground_truth_class_by_hand():
    """Class 0: a square found 3 px off in x (IoU 7/13). Class 1: a square found in place but
    called class 0, so its AP is 0 while its pair (IoU 1, no error) is counted under class 1.
    Class 2 has no object: AP NaN, no pairs."""
    far = [20.0, 20.0, 10.0, 10.0, 0.0]
    r = result(
        [[53.0, 50.0, 10.0, 10.0, 0.0], far],
        [SQUARE, far],
        scores=[0.9, 0.8],
        pred_class=[0, 0],
        gt_class=[0, 1],
    )
    out = metrics.evaluate_results(
        [r],
        num_classes=3,
        scenarios=("s0",),
        eval_cfg=eval_config.default(),
        score_threshold=0.5,
    )
    c0, c1, c2 = out["per_class"]
    assert c0["ap50"] == pytest.approx(1.0) and c1["ap50"] == 0.0 and np.isnan(c2["ap50"])
    assert (c0["num_targets"], c1["num_targets"], c2["num_targets"]) == (1, 1, 0)
    assert (c0["count"], c1["count"], c2["count"]) == (1, 1, 0)
    assert c0["iou"] == pytest.approx(7 / 13) and c0["centre_error_w_px"] == pytest.approx(3.0)
    assert c0["centre_error_h_px"] == pytest.approx(0.0, abs=1e-9)
    assert c1["iou"] == pytest.approx(1.0) and c1["centre_error_px"] == pytest.approx(0.0)
    assert np.isnan(c2["iou"])


# ------------------------------------------------------------------ object-level matching

# One object labelled with 3 alternative grasps: GRIP_A, the same jaw across it (GRIP_B,
# IoU 36/204 = 0.18 with A) and A shifted 10 px along the closing axis (GRIP_C, IoU 60/180 = 0.33
# with A).
GRIP_A = [50.0, 50.0, 20.0, 6.0, 0.0]
GRIP_B = [50.0, 50.0, 20.0, 6.0, np.pi / 2 - 0.01]
GRIP_C = [60.0, 50.0, 20.0, 6.0, 0.0]
ONE_OBJECT = dict(gt=[GRIP_A, GRIP_B, GRIP_C], gt_object=[0, 0, 0])
FAR = [85.0, 85.0, 10.0, 10.0, 0.0]


def test_alternative_rectangles_are_one_target_in_object_mode_and_three_in_grasp_mode():
    iou = geometry.rotated_iou_matrix([GRIP_A], [GRIP_A, GRIP_B, GRIP_C])[0]
    assert iou[0] == pytest.approx(1.0) and iou[1] < 0.5 and iou[2] == pytest.approx(1 / 3)
    r = result([GRIP_A], **ONE_OBJECT, scores=[0.9])
    # Object mode: the one object is found at precision 1 -> AP 1, recall 1.
    assert metrics.mean_average_precision([r], 1)["map"] == pytest.approx(1.0)
    assert metrics.map_over_range([r], 1) == pytest.approx(1.0)
    t2 = metrics.detection_scores([r], 0.5)
    assert (t2["tp"], t2["fp"], t2["fn"], t2["recall"]) == (1, 0, 0, 1.0)
    # Grasp mode: 3 ground truths, 1 found at precision 1 -> recall 1/3, AP = 1/3 · 1.
    t2 = metrics.detection_scores([r], 0.5, match="grasp")
    assert (t2["tp"], t2["fp"], t2["fn"]) == (1, 0, 2) and t2["recall"] == pytest.approx(1 / 3)
    assert metrics.mean_average_precision([r], 1, match="grasp")["map"] == pytest.approx(1 / 3)


def test_two_detections_on_two_alternatives_of_one_object_are_one_tp_one_fp():
    r = result([GRIP_A, GRIP_B], **ONE_OBJECT, scores=[0.9, 0.8])
    (matched,) = metrics.match_results([r], 0.5)
    assert matched.tolist() == [
        0,
        -1,
    ]  # the object is taken by the first; the second has nothing left
    t2 = metrics.detection_scores([r], 0.5)
    assert (t2["tp"], t2["fp"], t2["fn"]) == (1, 1, 0)
    assert t2["accuracy"] == pytest.approx(0.5) and t2["recall"] == pytest.approx(1.0)
    # The FP comes after the TP reached recall 1: AP stays 1 (all-point interpolation).
    assert metrics.mean_average_precision([r], 1)["map"] == pytest.approx(1.0)
    # Scores swapped: B, an acceptable answer as well, is now the TP and A the FP; AP still 1.
    r = result([GRIP_A, GRIP_B], **ONE_OBJECT, scores=[0.8, 0.9])
    assert metrics.match_results([r], 0.5)[0].tolist() == [-1, 0]
    assert metrics.mean_average_precision([r], 1)["map"] == pytest.approx(1.0)
    # A FP ranked above the TP: precision 1/2 at recall 1 -> AP 0.5.
    r = result([FAR, GRIP_A], **ONE_OBJECT, scores=[0.9, 0.8])
    assert metrics.mean_average_precision([r], 1)["map"] == pytest.approx(0.5)
    # Grasp mode: both are TPs (2 of 3 ground truths), nothing is a FP.
    t2 = metrics.detection_scores(
        [result([GRIP_A, GRIP_B], **ONE_OBJECT, scores=[0.9, 0.8])], 0.5, match="grasp"
    )
    assert (t2["tp"], t2["fp"], t2["fn"]) == (2, 0, 1)


def test_detection_matching_no_rectangle_is_a_false_positive():
    r = result([FAR], **ONE_OBJECT, scores=[0.9])
    t2 = metrics.detection_scores([r], 0.5)
    assert (t2["tp"], t2["fp"], t2["fn"]) == (0, 1, 1)
    assert metrics.mean_average_precision([r], 1)["map"] == 0.0


def test_detection_takes_the_best_free_object_of_its_class():
    # Object 0 (class 0): GRIP_A, GRIP_C. Object 1 (class 0): a rectangle 4 px right of A
    # (IoU 16/24 = 0.67 with A). Object 2 (class 1): exactly A. The first detection sits on A: best
    # object 0 (IoU 1; object 2 is of another class). The second, on the object-1 rectangle, has
    # IoU 0.67 with object 0's A but object 0 is taken, so it matches object 1.
    near = [54.0, 50.0, 20.0, 6.0, 0.0]
    gt = [GRIP_A, GRIP_C, near, GRIP_A]
    r = result([GRIP_A, near], gt, scores=[0.9, 0.8], gt_object=[0, 0, 1, 2], gt_class=[0, 0, 0, 1])
    (matched,) = metrics.match_results([r], 0.5)
    targets = metrics.ground_truth_targets(r)
    assert targets[0].tolist() == [0, 0, 1, 2] and targets[1].tolist() == [0, 0, 1]
    assert matched.tolist() == [0, 1]
    out = metrics.mean_average_precision([r], num_classes=2)
    assert out["ap"] == [
        pytest.approx(1.0),
        pytest.approx(0.0),
    ]  # class 1's object is never detected


def test_ground_truth_targets_group_by_object_and_class_and_reject_unknown_modes():
    r = result([], [GRIP_A, GRIP_B, GRIP_C], gt_object=[3, 1, 3], gt_class=[2, 4, 2])
    target, cls = metrics.ground_truth_targets(r)
    assert target.tolist() == [1, 0, 1] and cls.tolist() == [4, 2]
    target, cls = metrics.ground_truth_targets(r, "grasp")
    assert target.tolist() == [0, 1, 2] and cls.tolist() == [2, 4, 2]
    with pytest.raises(ValueError, match="config.eval.match"):
        metrics.ground_truth_targets(r, "rectangle")


def test_localization_errors_use_the_best_rectangle_of_the_matched_object():
    # A detection 1 px right of GRIP_C: IoU 9/31 = 0.29 with A, 19/21 = 0.90 with C -> measured
    # against C. A second one, 2 px right of A (IoU 18/22 = 0.82 with A), loses the one-to-one
    # assignment of the single object to the first (0.90 > 0.82), so there is one pair only.
    pred = [[61.0, 50.0, 20.0, 6.0, 0.0], [52.0, 50.0, 20.0, 6.0, 0.0]]
    r = result(pred, **ONE_OBJECT, scores=[0.9, 0.8])
    pairs = metrics.localization_pairs([r], score_threshold=0.0)
    np.testing.assert_allclose(pairs["centre_error_px"], [1.0])
    np.testing.assert_allclose(pairs["iou"], [19 / 21])
    assert metrics.summarize_pairs(pairs)["prior_score"] == pytest.approx(0.9)
    # Grasp mode: both detections are paired with a rectangle of their own (C and A).
    assert (
        metrics.summarize_pairs(metrics.localization_pairs([r], 0.0, match="grasp"))["count"] == 2
    )


def test_evaluate_results_follows_config_match():
    cfg = eval_config.default()
    assert cfg.match == "object"
    r = result([GRIP_A], **ONE_OBJECT, scores=[0.9])
    out = metrics.evaluate_results(
        [r], num_classes=1, scenarios=("s0",), eval_cfg=cfg, score_threshold=0.5
    )
    assert (out["num_gt"], out["num_targets"], out["match"]) == (3, 1, "object")
    assert out["map50"] == pytest.approx(1.0) and out["table2"]["recall"] == pytest.approx(1.0)
    assert (
        out["per_scenario"]["s0"]["map50"] == pytest.approx(1.0)
        and out["pr_curves"][0]["num_gt"] == 1
    )
    cfg.match = "grasp"
    out = metrics.evaluate_results(
        [r], num_classes=1, scenarios=("s0",), eval_cfg=cfg, score_threshold=0.5
    )
    assert (out["num_gt"], out["num_targets"]) == (3, 3)
    assert out["map50"] == pytest.approx(1 / 3) and out["table2"]["recall"] == pytest.approx(1 / 3)
    assert out["rectangle"]["top1"] == 1.0  # set-based in both modes


# ------------------------------------------------------------------ confusion matrix, slices, sizes


def test_confusion_matrix_by_hand():
    # Image 1: a class-0 square found as class 1 (confusion), a class-1 square found as class 1, a
    # class-2 square missed, and a far detection of class 0 (background row). Image 2: a detection
    # below τ is ignored, its class-2 target is missed.
    gt = [SQUARE, [20.0, 20.0, 10.0, 10.0, 0.0], [80.0, 20.0, 10.0, 10.0, 0.0]]
    pred = [
        [51.0, 50.0, 10.0, 10.0, 0.0],
        [20.0, 20.0, 10.0, 10.0, 0.1],
        [20.0, 80.0, 10.0, 10.0, 0.0],
    ]
    a = result(pred, gt, scores=[0.9, 0.8, 0.7], pred_class=[1, 1, 0], gt_class=[0, 1, 2])
    b = result([SQUARE], [SQUARE], scores=[0.3], pred_class=[2], gt_class=[2])
    m = metrics.confusion_matrix([a, b], num_classes=3, score_threshold=0.5, iou_threshold=0.5)
    expected = np.zeros((4, 4), np.int64)
    expected[0, 1] = 1  # true 0 predicted 1
    expected[1, 1] = 1
    expected[2, 3] = 2  # class-2 targets missed, one per image
    expected[3, 0] = 1  # the far class-0 detection is a false positive
    np.testing.assert_array_equal(m, expected)
    # A shifted square below the IoU threshold is a miss plus a background detection, not a match.
    c = result([[56.0, 50.0, 10.0, 10.0, 0.0]], [SQUARE], scores=[0.9])  # IoU 4/16 = 0.25
    np.testing.assert_array_equal(metrics.confusion_matrix([c], 1, 0.5), [[0, 1], [1, 0]])


def breakdown_images(shifted=(84.0, 20.0)):
    """One image with a detection of every kind, and one whose only object nothing detects.

    Object 0 (class 0) has two grasps, at (50, 50) and (20, 20); object 1 (class 1) at (80, 80);
    object 2 (class 0) at (80, 20); object 3 (class 0) at (20, 80). Detections, best first:
    object 0's first grasp (tp), its second grasp (duplicate: object 0 is taken), object 1 as
    class 0 (wrong class), a square at ``shifted`` (by default object 2 shifted by 4 px, IoU
    60/140 = 0.43: poor localisation), a detection far from everything (background) and one at
    score 0.3 on object 3.
    """
    gt = [SQUARE, [20.0, 20.0, 10.0, 10.0, 0.0], [80.0, 80.0, 10.0, 10.0, 0.0]]
    gt += [[80.0, 20.0, 10.0, 10.0, 0.0], [20.0, 80.0, 10.0, 10.0, 0.0]]
    pred = [SQUARE, [20.0, 20.0, 10.0, 10.0, 0.0], [80.0, 80.0, 10.0, 10.0, 0.0]]
    pred += [[*shifted, 10.0, 10.0, 0.0], [50.0, 90.0, 10.0, 10.0, 0.0]]
    pred += [[20.0, 80.0, 10.0, 10.0, 0.0]]
    a = result(
        pred,
        gt,
        scores=[0.9, 0.85, 0.8, 0.75, 0.7, 0.3],
        pred_class=[0, 0, 0, 0, 0, 0],
        gt_class=[0, 0, 1, 0, 0],
        gt_object=[0, 0, 1, 2, 3],
    )
    b = result(np.zeros((0, 5)), [SQUARE], scores=[])  # no detections: its object is missed
    return [a, b]


def test_error_breakdown_by_hand():
    # At τ = 0.5 the detection on object 3 (score 0.3) is ignored.
    images = breakdown_images()
    out = metrics.error_breakdown(images, score_threshold=0.5)
    assert out == {
        "tp": 1,
        "duplicate": 1,
        "wrong_class": 1,
        "poor_localisation": 1,
        "background": 1,
        "missed_near": 2,  # objects 1 and 2 have a detection on them, not a match
        "missed": 2,  # object 3 (its only detection is below τ) and image b's object
    }
    # A stricter near_iou turns the shifted detection into background and object 2 into a miss.
    strict = metrics.error_breakdown(images, score_threshold=0.5, near_iou=0.5)
    assert strict["poor_localisation"] == 0 and strict["background"] == 2
    assert strict["missed_near"] == 1 and strict["missed"] == 3


def test_fixed_error_maps_by_hand():
    # breakdown_images over all detections (no τ). Class 0 has 4 targets (objects 0, 2, 3 and
    # b's), class 1 one (object 1). By score, class 0 is TP (object 0), duplicate, wrong class,
    # poor localisation, background, TP (object 3); class 1 has no detection, AP 0. VOC
    # all-point AP of class 0: 0.25·1 + 0.25·(2/6) = 1/3.
    out = metrics.fixed_error_maps(breakdown_images(), num_classes=2)
    assert set(out) == {"base", *metrics.FIXES}
    expected = {
        "base": (1 / 3 + 0) / 2,
        # one FP fewer before the second TP: 0.25 + 0.25·(2/5)
        "duplicate": (0.35 + 0) / 2,
        "background": (0.35 + 0) / 2,
        # the class-0 detection on object 1 becomes its class-1 match: class 1 AP 1
        "wrong_class": (0.35 + 1) / 2,
        # the shifted detection matches object 2: 0.25 + 0.25·(2/4) + 0.25·(3/6)
        "poor_localisation": (0.5 + 0) / 2,
        # b's object, which nothing overlaps, leaves class 0's targets: 1/3 + 1/3·(2/6)
        "missed": (4 / 9 + 0) / 2,
    }
    assert out == pytest.approx(expected)
    # A detection whose target is taken is removed, not a second match: the shifted
    # detection moved onto object 0 (taken by the first) only leaves the ranking.
    taken = metrics.fixed_error_maps(breakdown_images(shifted=(54.0, 50.0)), 2)
    assert taken["poor_localisation"] == pytest.approx(0.35 / 2)


def test_fixed_wrong_class_on_a_found_object_is_removed():
    # Object A (class 1) is found by a class-1 detection; a lower-scored class-0 detection on A
    # is a wrong class whose object is taken, so the fix removes it; object B (class 0) is found.
    b_box = [80.0, 20.0, 10.0, 10.0, 0.0]
    r = result(
        [SQUARE, SQUARE, b_box],
        [SQUARE, b_box],
        scores=[0.9, 0.8, 0.7],
        pred_class=[1, 0, 0],
        gt_class=[1, 0],
        gt_object=[0, 1],
    )
    out = metrics.fixed_error_maps([r], num_classes=2)
    assert out["base"] == pytest.approx((0.5 + 1.0) / 2)  # class 0: FP then TP
    assert out["wrong_class"] == pytest.approx(1.0)


def test_slices_and_object_area_size_bins():
    cfg = eval_config.default()
    a = result([SQUARE], [SQUARE], scenario=0)
    a["slices"] = {"strong_reflection": True, "pose_deflection": False}
    b = result(np.zeros((0, 5)), [SQUARE], scenario=0)
    b["slices"] = {"strong_reflection": True, "pose_deflection": True}
    out = metrics.evaluate_results(
        [a, b], num_classes=1, scenarios=("s0",), eval_cfg=cfg, score_threshold=0.5
    )
    refl, tilt = out["per_slice"]["strong_reflection"], out["per_slice"]["pose_deflection"]
    assert refl["num_images"] == 2 and refl["map50"] == pytest.approx(0.5) and refl["count"] == 1
    assert tilt["num_images"] == 1 and tilt["map50"] == 0.0 and tilt["count"] == 0
    assert out["confusion"] == [[1, 1], [0, 0]]
    assert out["errors"] == {
        **dict.fromkeys(metrics.ERROR_KINDS + metrics.MISS_KINDS, 0),
        "tp": 1,
        "missed": 1,
    }
    assert (
        out["size_basis"] == "rectangle" and out["per_size"]["medium"]["count"] == 1
    )  # 1 % of the image
    # With the object's amodal area (30 % of the image) the same pair is "large".
    a["gt_object_area"], b["gt_object_area"] = np.array([3000.0]), np.array([3000.0])
    out = metrics.evaluate_results(
        [a, b], num_classes=1, scenarios=("s0",), eval_cfg=cfg, score_threshold=0.5
    )
    assert out["size_basis"] == "object"
    assert out["per_size"]["large"]["count"] == 1 and out["per_size"]["medium"]["count"] == 0
    # Without slices the key is empty.
    plain = metrics.evaluate_results(
        [result([SQUARE], [SQUARE])],
        num_classes=1,
        scenarios=("s0",),
        eval_cfg=cfg,
        score_threshold=0.5,
    )
    assert plain["per_slice"] == {}


def test_visibility_bins_are_named_by_their_edges():
    assert metrics.visibility_names((0.5, 0.8)) == ("v < 0.5", "0.5 ≤ v < 0.8", "v ≥ 0.8")
    assert metrics.visibility_names((0.25,)) == ("v < 0.25", "v ≥ 0.25")
    assert metrics.visibility_names(()) == ("all",)
    for edges in [(0.8, 0.5), (0.5, 0.5), (0.5, 1.5), (0.1234567, 0.1234568)]:
        with pytest.raises(ValueError, match="visibility bin edges"):
            metrics.visibility_names(edges)


def test_found_by_visibility_by_hand():
    # breakdown_images at τ = 0.5: image a's objects 0 (found), 1 (a class-0 detection on a
    # class-1 object: not found), 2 (poorly placed: not found), 3 (its detection is below τ);
    # image b's object (no detection). Visibilities: object 0 at 0.9, its second rectangle's
    # 0.9 too; 1 at 0.3, 2 at 0.6, 3 at 0.95; b's object at 0.4; image b in scenario 1.
    a, b = breakdown_images()
    a["gt_visibility"] = np.array([0.9, 0.9, 0.3, 0.6, 0.95])
    b["gt_visibility"], b["scenario"] = np.array([0.4]), 1
    out = metrics.found_by_visibility([a, b], 0.5, scenarios=("s0", "s1"))
    assert list(out) == ["v < 0.5", "0.5 ≤ v < 0.8", "v ≥ 0.8"]
    low, mid, high = out.values()
    assert (low["objects"], low["found"]) == (2, 0)  # object 1 and b's
    assert (mid["objects"], mid["found"]) == (1, 0)  # object 2
    assert (high["objects"], high["found"], high["recall"]) == (2, 1, 0.5)  # objects 0 and 3
    assert low["per_scenario"]["s0"] == {"objects": 1, "found": 0, "recall": 0.0}
    assert low["per_scenario"]["s1"] == {"objects": 1, "found": 0, "recall": 0.0}
    assert (
        np.isnan(high["per_scenario"]["s1"]["recall"])
        and high["per_scenario"]["s1"]["objects"] == 0
    )
    # At τ = 0.2 object 3's detection counts: the high bin's recall is 1.
    assert metrics.found_by_visibility([a, b], 0.2)["v ≥ 0.8"]["found"] == 2


def test_label_count_bins_are_named_by_their_edges():
    assert metrics.label_count_names((2, 4, 8, 16)) == ("1", "2-3", "4-7", "8-15", "≥ 16")
    assert metrics.label_count_names((3,)) == ("1-2", "≥ 3")
    assert metrics.label_count_names(()) == ("≥ 1",)
    for edges in [(1, 4), (4, 2), (2, 2), (2.5,)]:
        with pytest.raises(ValueError, match="label-count bin edges"):
            metrics.label_count_names(edges)


def test_found_by_label_count_by_hand():
    # breakdown_images at τ = 0.5: object 0 has two labelled rectangles and is found; objects
    # 1-3 and image b's have one each and none is found (see test_found_by_visibility_by_hand).
    a, b = breakdown_images()
    b["scenario"] = 1
    out = metrics.found_by_label_count([a, b], 0.5, edges=(2, 3), scenarios=("s0", "s1"))
    assert list(out) == ["1", "2", "≥ 3"]
    one, two, more = out.values()
    assert (one["objects"], one["found"], one["recall"]) == (4, 0, 0.0)
    assert (two["objects"], two["found"], two["recall"]) == (1, 1, 1.0)
    assert more["objects"] == 0 and np.isnan(more["recall"])
    assert one["per_scenario"]["s1"] == {"objects": 1, "found": 0, "recall": 0.0}
    # At τ = 0.2 object 3's detection counts; in grasp matching every target is one rectangle.
    assert metrics.found_by_label_count([a, b], 0.2, edges=(2, 3))["1"]["found"] == 1
    grasp = metrics.found_by_label_count([a, b], 0.5, edges=(2, 3), match="grasp")
    assert [v["objects"] for v in grasp.values()] == [6, 0, 0]
    # evaluate_results carries it with the config's bins, summing to Table 2's recall.
    cfg = eval_config.default()
    res = metrics.evaluate_results(
        [a, b], num_classes=2, scenarios=("s0", "s1"), eval_cfg=cfg, score_threshold=0.5
    )
    bins = res["per_label_count"]
    assert list(bins) == ["1", "2-3", "4-7", "8-15", "≥ 16"]
    assert sum(v["objects"] for v in bins.values()) == res["num_targets"] == 5
    assert sum(v["found"] for v in bins.values()) / 5 == pytest.approx(res["table2"]["recall"])


def test_found_by_visibility_sums_to_table2s_recall():
    cfg = eval_config.default()
    a, b = breakdown_images()
    a["gt_visibility"] = np.array([0.9, 0.9, 0.3, 0.6, 0.95])
    b["gt_visibility"] = np.array([0.4])
    out = metrics.evaluate_results(
        [a, b], num_classes=2, scenarios=("s0",), eval_cfg=cfg, score_threshold=0.5
    )
    bins = out["per_visibility"]
    found = sum(v["found"] for v in bins.values())
    objects = sum(v["objects"] for v in bins.values())
    assert objects == out["num_targets"] == 5
    assert found / objects == pytest.approx(out["table2"]["recall"])
    # The matched IoU per bin is the localisation pairs' whose target lies in it: object 0's
    # exact detection (IoU 1) in the high bin, the shifted one on object 2 (60/140) in the middle.
    assert bins["v ≥ 0.8"]["iou"] == pytest.approx(1.0)
    assert bins["0.5 ≤ v < 0.8"]["iou"] == pytest.approx(60 / 140)


def test_found_by_visibility_edges_thresholds_and_scenario_columns():
    # One image per case, each a single exact detection (score 0.9) of a single object.
    def one(vis, scenario):
        r = result([SQUARE], [SQUARE], scores=[0.9], scenario=scenario)
        r["gt_visibility"] = np.array([vis])
        return r

    # v exactly at an edge lies in the bin above it (np.digitize), as the names say.
    images = [one(0.5, 0), one(0.8, 2), one(0.2, -1)]
    out = metrics.found_by_visibility(images, 0.9, scenarios=("s0", "s1", "s2"))
    assert [v["objects"] for v in out.values()] == [1, 1, 1]
    # A detection scored exactly τ counts (score ≥ τ, as Table 2); just above τ none does.
    assert [v["found"] for v in out.values()] == [1, 1, 1]
    above = metrics.found_by_visibility(images, np.nextafter(0.9, 1.0))
    assert [v["found"] for v in above.values()] == [0, 0, 0]
    # Columns: the scenarios of the images in id order, an unknown one (public formats) last.
    assert list(out["v < 0.5"]["per_scenario"]) == ["s0", "s2", "unknown"]
    assert out["v < 0.5"]["per_scenario"]["unknown"] == {"objects": 1, "found": 1, "recall": 1.0}
    assert out["0.5 ≤ v < 0.8"]["per_scenario"]["s0"]["objects"] == 1
    # An image without objects adds nothing.
    empty = result([SQUARE], np.zeros((0, 5)), scores=[0.9])
    assert metrics.found_by_visibility([*images, empty], 0.9) == metrics.found_by_visibility(
        images, 0.9
    )
