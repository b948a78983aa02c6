"""decode ∘ encode round trip, letterbox undo and rotated NMS."""

import numpy as np
import pytest

from data_pipeline import targets
from jgrasp.core import geometry, grid
from jgrasp.eval import decode, nms

SIZE = 64
C = 5


def raw_from_targets(t, num_classes=C, confident=12.0):
    """Logits that a perfect head would output for encoded targets ``t`` ([P] / [P, k] arrays)."""
    p = len(t["obj"])
    raw = np.zeros((p, grid.num_channels(num_classes)), np.float32)
    raw[:, :num_classes] = -confident
    raw[np.arange(p), t["cls"]] = np.where(t["obj"] > 0, confident, -confident)
    raw[:, num_classes] = np.where(t["obj"] > 0, confident, -confident)
    u = (t["box"][:, :2] + 0.5) / 2  # offset = 2σ(t) − 0.5  ->  t = logit((offset + 0.5) / 2)
    raw[:, num_classes + 1 : num_classes + 3] = np.log(u) - np.log1p(-u)
    raw[:, num_classes + 3 : num_classes + 5] = t["box"][:, 2:]
    raw[:, num_classes + 5 : num_classes + 7] = (
        3.0 * t["angle"]
    )  # any positive scale: only the direction counts
    raw[:, num_classes + 7 : num_classes + 9] = t.get("objc", 0.0)
    return raw


@pytest.mark.parametrize(
    "grasp, cls",
    [
        ((21.3, 40.7, 18.0, 7.0, 0.6), 3),  # stride 8
        ((30.0, 28.0, 90.0, 20.0, -1.2), 1),  # stride 16 (max side 90 > 64)
        ((9.5, 50.2, 12.0, 30.0, -np.pi / 2), 0),  # θ at the wrap point
    ],
)
def test_decode_inverts_encode(grasp, cls):
    # The grasp and a second one of the same object 12 px to the right (12 px further in x may
    # leave the image: its centre still counts in the object's).
    g = np.array([grasp, np.add(grasp, (12.0, 0, 0, 0, 0))], np.float32)
    t = targets.encode_targets(
        g[:1], np.array([cls]), np.ones(1), np.ones(1), np.zeros((SIZE, SIZE), np.float32), SIZE
    )
    t["objc"] = targets.encode_targets(
        g,
        np.array([cls, cls]),
        np.array([1.0, 0.0]),  # the first grasp wins every cell both claim
        np.ones(2),
        np.zeros((SIZE, SIZE), np.float32),
        SIZE,
        grasp_object=np.array([0, 0]),
    )["objc"] * (t["obj"][:, None] > 0)
    positives = int(t["obj"].sum())
    assert positives >= 1
    raw = raw_from_targets(t)[None]
    out = decode.decode(raw, image_size=SIZE, num_classes=C, top_k=positives)
    got = np.asarray(out["grasps"][0])
    # Every claimed cell decodes to the same grasp, with the right class and a near-1 score.
    for row in got:
        np.testing.assert_allclose(row[:4], g[0, :4], rtol=1e-4, atol=1e-3)
        assert geometry.angle_difference(row[4], g[0, 4]) < 1e-4
    assert (np.asarray(out["cls"][0]) == cls).all()
    assert (np.asarray(out["score"][0]) > 0.99).all()
    # ... and names its object's centre, the mean of the two grasps' centres.
    np.testing.assert_allclose(
        np.asarray(out["object_centre"][0]), [[grasp[0] + 6.0, grasp[1]]] * positives, atol=1e-3
    )


def test_decode_per_class_and_sorting():
    p = grid.num_locations(SIZE)
    rng = np.random.default_rng(0)
    raw = rng.normal(size=(2, p, grid.num_channels(C))).astype(np.float32)
    out = decode.decode(raw, image_size=SIZE, num_classes=C, top_k=10, per_class=True)
    s = np.asarray(out["score"])
    assert s.shape == (2, 10) and (np.diff(s, axis=1) <= 0).all()
    sig = lambda x: 1 / (1 + np.exp(-x))
    best = (sig(raw[..., C : C + 1]) * sig(raw[..., :C])).reshape(2, -1).max(axis=1)
    np.testing.assert_allclose(s[:, 0], best, rtol=1e-5)
    with pytest.raises(ValueError, match="expected"):
        decode.decode(raw[:, :-1], image_size=SIZE, num_classes=C, top_k=10)


def random_grasps(rng, n, extent=60):
    return np.column_stack(
        [rng.uniform(0, extent, (n, 2)), rng.uniform(3, 20, (n, 2)), rng.uniform(-1.5, 1.5, n)]
    )


def test_sparse_iou_equals_dense():
    rng = np.random.default_rng(1)
    a, b = random_grasps(rng, 30), random_grasps(rng, 20)
    dense = geometry.rotated_iou_matrix(a, b)
    assert (dense > 0).sum() > 20 and (dense == 0).sum() > 20  # both kinds of pairs present
    np.testing.assert_allclose(nms.rotated_iou_sparse(a, b), dense, atol=1e-12)
    assert nms.rotated_iou_sparse(a, np.zeros((0, 5))).shape == (30, 0)


def reference_nms(g, scores, thr, classes):
    """Textbook greedy NMS over the dense IoU matrix."""
    iou = geometry.rotated_iou_matrix(g, g) * (classes[:, None] == classes[None, :])
    keep, alive = [], np.ones(len(g), bool)
    for i in np.argsort(-scores, kind="stable"):
        if alive[i]:
            keep.append(i)
            alive &= ~(iou[i] > thr)
    return np.array(keep)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lazy_nms_equals_dense_reference(seed):
    rng = np.random.default_rng(seed)
    g = random_grasps(rng, 80, extent=50)
    scores, classes = rng.uniform(size=80), rng.integers(0, 2, 80)
    for thr in (0.1, 0.45):
        np.testing.assert_array_equal(
            nms.rotated_nms(g, scores, thr, classes=classes), reference_nms(g, scores, thr, classes)
        )


def test_nms_removes_duplicate_keeps_distinct():
    a = [30, 30, 20, 8, 0.2]
    dup = [31, 30, 20, 8, 0.25]  # IoU with a ≈ 0.8
    crossing = [
        30,
        30,
        20,
        8,
        1.4,
    ]  # same centre, nearly perpendicular: a distinct grasp (IoU ≈ 0.25)
    far = [70, 70, 20, 8, 0.2]
    g = np.array([dup, a, crossing, far])
    keep = nms.rotated_nms(g, np.array([0.8, 0.9, 0.7, 0.6]), iou_threshold=0.45)
    np.testing.assert_array_equal(keep, [1, 2, 3])
    # Per class: a duplicate of another class survives; max_detections caps.
    keep = nms.rotated_nms(g, np.array([0.8, 0.9, 0.7, 0.6]), 0.45, classes=np.array([1, 0, 0, 0]))
    np.testing.assert_array_equal(keep, [1, 0, 2, 3])
    assert len(nms.rotated_nms(g, np.ones(4), 0.45, max_detections=2)) == 2
    assert len(nms.rotated_nms(np.zeros((0, 5)), np.zeros(0), 0.45)) == 0


def test_box_voting_by_hand():
    kept = [30.0, 30.0, 20.0, 8.0, 0.0]
    shifted = [32.0, 30.0, 24.0, 8.0, 0.1]  # IoU with kept ≈ 0.7: a voter
    # The same rectangle as `shifted` written the other way round: (h, w, θ + 90°).
    turned = [32.0, 30.0, 8.0, 24.0, 0.1 + np.pi / 2]
    far = [70.0, 70.0, 20.0, 8.0, 0.0]  # overlaps nothing: no voter
    other_class = [30.0, 30.0, 20.0, 8.0, 0.3]
    g = np.array([kept, shifted, turned, far, other_class])
    scores = np.array([0.9, 0.6, 0.3, 0.8, 0.95])
    classes = np.array([0, 0, 0, 0, 1])
    out = nms.vote_boxes([0, 3], g, scores, 0.5, classes)
    # Kept, shifted and turned (as shifted) with weights 0.9, 0.6, 0.3.
    w = np.array([0.9, 0.6, 0.3])
    np.testing.assert_allclose(
        out[0, :4], (w[:, None] * np.array([kept, shifted, shifted])[:, :4]).sum(0) / w.sum()
    )
    expected_angle = 0.5 * np.arctan2(
        (w * np.sin([0.0, 0.2, 0.2])).sum(), (w * np.cos([0.0, 0.2, 0.2])).sum()
    )
    np.testing.assert_allclose(out[0, 4], expected_angle)
    np.testing.assert_array_equal(out[1], far)  # nothing to vote with
    # Class-agnostic: the other class's rectangle votes too and pulls the angle up.
    assert nms.vote_boxes([0], g, scores, 0.5)[0, 4] > out[0, 4]
    np.testing.assert_array_equal(nms.vote_boxes([0, 3], g, scores, 0.0, classes), g[[0, 3]])
    # Angles near ±90° average across the wrap: θ = 89° and −89° vote for 90°, not 0°.
    a = np.array(
        [[0.0, 0.0, 20.0, 8.0, np.deg2rad(89.0)], [0.0, 0.0, 20.0, 8.0, np.deg2rad(-89.0)]]
    )
    voted = nms.vote_boxes([0], a, np.ones(2), 0.5)
    assert geometry.angle_difference(voted[0, 4], np.pi / 2) < 1e-9


def test_postprocess_votes_only_when_asked():
    import ml_collections

    from jgrasp.eval import config as eval_config
    from jgrasp.eval import run

    g = np.array([[30.0, 30.0, 20.0, 8.0, 0.0], [32.0, 30.0, 24.0, 8.0, 0.1]], np.float32)
    cls, score = np.zeros(2, np.int64), np.array([0.9, 0.6], np.float32)
    cfg = eval_config.default()
    without = ml_collections.ConfigDict({k: v for k, v in cfg.items() if k != "vote_iou"})
    plain = run.postprocess(g, cls, score, without)  # a config from before the field
    np.testing.assert_array_equal(plain["grasps"], g[:1])  # NMS keeps the first; no vote
    np.testing.assert_array_equal(run.postprocess(g, cls, score, cfg)["grasps"], g[:1])  # 0: off
    cfg.vote_iou = 0.5
    voted = run.postprocess(g, cls, score, cfg)
    np.testing.assert_allclose(voted["grasps"], nms.vote_boxes([0], g, score, 0.5, cls))
    assert voted["grasps"][0, 0] > 30.0 and voted["score"][0] == np.float32(0.9)


def test_group_objects_keeps_one_grasp_per_predicted_object_by_hand():
    # Three grasps along one shaft (object centre predicted near (40, 30)), a grasp on a parallel
    # shaft 18 px beside it (opening 30 px, centre (40, 48)), one of another class on the first.
    g = np.array(
        [
            [40.0, 30.0, 30.0, 10.0, 1.5708],
            [25.0, 30.0, 30.0, 10.0, 1.5708],
            [55.0, 30.0, 30.0, 10.0, 1.5708],
            [40.0, 48.0, 30.0, 10.0, 1.5708],
            [40.0, 30.0, 30.0, 10.0, 1.5708],
        ]
    )
    centres = np.array([[40.0, 30.0], [41.0, 31.0], [38.2, 29.0], [40.0, 48.0], [40.0, 30.0]])
    classes = np.array([0, 0, 0, 0, 1])
    kept = np.array([1, 0, 3, 2, 4])  # by descending score: the end grasp 1 scores best
    # radius 0.5 x 30 px = 15 px: grasps 0 (1.4 px from 1) and 2 (3.4 px) join grasp 1's object;
    # grasp 3 is 17 px away: another object; grasp 4 has another class.
    np.testing.assert_array_equal(nms.group_objects(kept, g, centres, 0.5, classes), [1, 3, 4])
    # Class-agnostic: grasp 4 joins grasp 1's object too.
    np.testing.assert_array_equal(nms.group_objects(kept, g, centres, 0.5), [1, 3])
    # radius 0.1 (3 px): grasp 0 joins grasp 1's object; grasp 2 is 3.4 px from grasp 1's centre
    # and stays, though it is 2.1 px from grasp 0's: a dropped detection claims nothing.
    np.testing.assert_array_equal(nms.group_objects(kept, g, centres, 0.1, classes), [1, 3, 2, 4])
    np.testing.assert_array_equal(nms.group_objects(kept, g, centres, 0.0), kept)  # off


def test_postprocess_groups_objects_only_when_asked():
    from jgrasp.eval import config as eval_config
    from jgrasp.eval import run

    # Two grasps at either end of one shaft (no overlap: NMS keeps both), one object centre.
    g = np.array([[20.0, 30.0, 30.0, 10.0, 1.5708], [44.0, 30.0, 30.0, 10.0, 1.5708]], np.float32)
    cls, score = np.zeros(2, np.int64), np.array([0.6, 0.9], np.float32)
    centres = np.array([[32.0, 30.0], [33.0, 30.0]], np.float32)
    cfg = eval_config.default()
    assert cfg.group_radius == 0.0
    np.testing.assert_allclose(run.postprocess(g, cls, score, cfg)["score"], [0.9, 0.6], rtol=1e-6)
    cfg.group_radius = 0.5
    grouped = run.postprocess(g, cls, score, cfg, centres)
    np.testing.assert_array_equal(grouped["grasps"], g[1:])
    with pytest.raises(ValueError, match="object centres"):
        run.postprocess(g, cls, score, cfg)


def test_unmirror_by_hand_and_onto_each_rectangles_mirror_image():
    """``x → S − x``, ``θ → −θ`` (pixel centres at +0.5); each rectangle's corners are the mirror
    images of the mirrored rectangle's (a reference: the polygons themselves)."""
    s = 100
    hand = {
        "grasps": np.array([[[10.0, 20.0, 30.0, 8.0, 0.3]]], np.float32),
        "object_centre": np.array([[[12.0, 25.0]]], np.float32),
        "score": np.array([[0.9]], np.float32),
        "cls": np.array([[2]], np.int32),
    }
    got = {k: np.asarray(v) for k, v in decode.unmirror(hand, s).items()}
    np.testing.assert_allclose(got["grasps"], [[[90.0, 20.0, 30.0, 8.0, -0.3]]], rtol=1e-6)
    np.testing.assert_allclose(got["object_centre"], [[[88.0, 25.0]]])
    assert got["score"][0, 0] == np.float32(0.9) and got["cls"][0, 0] == 2
    g = random_grasps(np.random.default_rng(3), 40)
    g[:, 4] = np.random.default_rng(4).uniform(-np.pi / 2, np.pi / 2, 40)
    cands = {"grasps": g[None], "object_centre": g[None, :, :2], "score": np.ones((1, 40))}
    back = np.asarray(decode.unmirror(cands, s)["grasps"])[0]
    mirrored = geometry.grasps_to_corners(g)
    mirrored[..., 0] = s - mirrored[..., 0]

    def corner_sets(c):  # each rectangle's four corners, in one order
        return np.sort(np.round(c, 4).view(np.complex128)[..., 0], axis=1)

    np.testing.assert_allclose(
        corner_sets(geometry.grasps_to_corners(back)), corner_sets(mirrored), atol=1e-3
    )


def test_merge_is_the_union_sorted_by_score():
    a = {"score": np.array([[0.9, 0.2]]), "cls": np.array([[1, 2]]), "grasps": np.eye(2)[None]}
    b = {"score": np.array([[0.5, 0.4]]), "cls": np.array([[3, 4]]), "grasps": -np.eye(2)[None]}
    got = {k: np.asarray(v) for k, v in decode.merge(a, b).items()}
    np.testing.assert_allclose(got["score"], [[0.9, 0.5, 0.4, 0.2]], rtol=1e-6)
    np.testing.assert_array_equal(got["cls"], [[1, 3, 4, 2]])
    np.testing.assert_array_equal(got["grasps"], [[[1, 0], [-1, 0], [0, -1], [0, 1]]])
