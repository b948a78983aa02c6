"""Eq. 15 temporal buffer: weight-normalised update, doubled-angle mean, association, life cycle."""

from __future__ import annotations

import numpy as np
import pytest

from jgrasp.core import geometry
from jgrasp.system import buffer, detections
from jgrasp.system.config import get_config


def _cfg(**over):
    cfg = get_config().buffer
    cfg.update(over)
    return cfg


def _dets(*rows):
    """rows of (cx, cy, w, h, θ, cls, score)."""
    a = np.asarray(rows, np.float64).reshape(-1, 7)
    return detections.make(a[:, :5], a[:, 5].astype(int), a[:, 6])


def _run(frames, cfg):
    state = buffer.Tracks()
    for i, d in enumerate(frames):
        state = buffer.update(state, d, i, cfg)
    return state


def test_first_match_gives_the_detection_exactly_no_start_up_bias():
    cfg = _cfg(retention=0.8)
    state = _run([_dets([120.0, 80.0, 40.0, 12.0, 0.3, 1, 0.9])], cfg)
    (t,) = state.tracks
    np.testing.assert_allclose(t.box, [120.0, 80.0, 40.0, 12.0, 0.3], atol=1e-12)
    assert t.score == pytest.approx(0.9)
    # The paper's m_1 = (1 − λ) z_1 would put this target at (24, 16): 5x too close to the origin.
    assert not np.allclose(t.box[:2], 0.2 * np.array([120.0, 80.0]))


def test_weighted_mean_hand_worked():
    # λ = 0.5, scores 1 and 0.5: weights λ(1−λ)·1 = 0.25 and (1−λ)·0.5 = 0.25 -> the plain mean.
    cfg = _cfg(retention=0.5, birth_hits=1)
    state = _run(
        [
            _dets([100.0, 50.0, 40.0, 10.0, 0.0, 0, 1.0]),
            _dets([104.0, 52.0, 44.0, 10.0, 0.0, 0, 0.5]),
        ],
        cfg,
    )
    (t,) = state.tracks
    np.testing.assert_allclose(t.box[:4], [102.0, 51.0, 42.0, 10.0], atol=1e-12)
    # Presence: (0.5·0.5·1 + 0.5·0.5) / (0.5·0.5 + 0.5) = 0.5 / 0.75.
    assert t.score == pytest.approx(0.5 / 0.75)


def test_a_miss_keeps_the_geometry_and_lowers_the_score():
    cfg = _cfg(retention=0.6, birth_hits=1, death_misses=3)
    d = _dets([100.0, 50.0, 40.0, 10.0, 0.2, 0, 0.8])
    state = _run([d, d], cfg)
    before = state.tracks[0]
    state = buffer.update(state, detections.empty(), 2, cfg)
    (after,) = state.tracks
    np.testing.assert_allclose(after.box, before.box, atol=1e-12)  # the paper's λ m would shrink it
    assert after.score < before.score and after.misses == 1 and after.detection is None


def test_angles_average_on_the_doubled_circle_across_the_wrap():
    # 1.55 and −1.55 are 0.04 rad apart as grasps; a raw mean (0) would be at right angles to both.
    cfg = _cfg(retention=0.5, birth_hits=1)
    state = _run(
        [
            _dets([100.0, 50.0, 40.0, 10.0, 1.55, 0, 0.9]),
            _dets([100.0, 50.0, 40.0, 10.0, -1.55, 0, 0.9]),
        ],
        cfg,
    )
    (t,) = state.tracks
    assert geometry.angle_difference(t.box[4], np.pi / 2) < 0.03
    assert t.angle_agreement > 0.99


def test_a_pi_flipped_detection_does_not_flip_the_filtered_angle():
    cfg = _cfg(retention=0.5, birth_hits=1)
    frames = [
        detections.from_dicts(
            [
                {
                    "cx": 100.0,
                    "cy": 50.0,
                    "w": 40.0,
                    "h": 10.0,
                    "theta": th,
                    "cls": 0,
                    "class_name": "shaft",
                    "score": 0.9,
                }
            ]
        )
        for th in (0.3, 0.3 + np.pi, 0.3, 0.3 - np.pi)
    ]
    state = _run(frames, cfg)
    (t,) = state.tracks
    assert t.hits == 4
    assert geometry.angle_difference(t.box[4], 0.3) < 1e-9


def test_assignment_is_the_minimum_total_cost():
    # Tracks A (x=100) and B (x=120) move right by 11 px. Pairing the closest pair first
    # (B with 111) would leave A with 131; the optimal assignment keeps both identities.
    cfg = _cfg(birth_hits=1, max_centre_frac=0.8, min_iou=0.0)
    state = _run(
        [
            _dets([100.0, 50.0, 40.0, 20.0, 0.0, 0, 0.9], [120.0, 50.0, 40.0, 20.0, 0.0, 0, 0.9]),
            _dets([111.0, 50.0, 40.0, 20.0, 0.0, 0, 0.9], [131.0, 50.0, 40.0, 20.0, 0.0, 0, 0.9]),
        ],
        cfg,
    )
    by_id = {t.track_id: t for t in state.tracks}
    assert sorted(by_id) == [0, 1]
    np.testing.assert_allclose(by_id[0].detection[0], 111.0)
    np.testing.assert_allclose(by_id[1].detection[0], 131.0)


def test_association_prefers_the_same_class():
    cfg = _cfg(birth_hits=1)
    state = _run([_dets([100.0, 50.0, 40.0, 20.0, 0.0, 0, 0.9])], cfg)
    # A class-1 detection exactly on the track (cost 0.5) and a class-0 one 4 px off (cost ≈ 0.28).
    state = buffer.update(
        state,
        _dets([100.0, 50.0, 40.0, 20.0, 0.0, 1, 0.9], [104.0, 50.0, 40.0, 20.0, 0.0, 0, 0.9]),
        1,
        cfg,
    )
    by_id = {t.track_id: t for t in state.tracks}
    np.testing.assert_allclose(by_id[0].detection[0], 104.0)
    assert by_id[1].cls == 1 and by_id[1].hits == 1  # the other class started its own track


def test_class_is_voted_through_a_flicker():
    cfg = _cfg(birth_hits=1, class_mismatch_cost=0.5)
    frames = [_dets([100.0, 50.0, 40.0, 20.0, 0.0, c, 0.9]) for c in (2, 2, 2, 4)]
    state = _run(frames, cfg)
    (t,) = state.tracks
    assert t.hits == 4 and t.cls == 2


def test_birth_after_enough_hits_death_after_misses():
    cfg = _cfg(birth_hits=3, death_misses=2)
    d = _dets([100.0, 50.0, 40.0, 20.0, 0.0, 0, 0.9])
    state = buffer.Tracks()
    confirmed = []
    for i, frame in enumerate([d, d, d, detections.empty(), detections.empty()]):
        state = buffer.update(state, frame, i, cfg)
        confirmed.append([t.confirmed for t in state.tracks])
    assert confirmed == [[False], [False], [True], [True], []]
    assert state.counts == {"gated": 0, "born": 1, "confirmed": 1, "died": 1}


def test_one_frame_false_positive_dies_unconfirmed():
    cfg = _cfg(birth_hits=2)
    target = [100.0, 50.0, 40.0, 20.0, 0.0, 0, 0.9]
    ghost = [200.0, 90.0, 30.0, 10.0, 1.0, 3, 0.95]
    state = _run([_dets(target), _dets(target, ghost), _dets(target), _dets(target)], cfg)
    assert [t.track_id for t in state.tracks] == [0]
    assert state.counts["born"] == 2 and state.counts["died"] == 1


def test_detections_at_or_below_xi_are_gated_out():
    cfg = _cfg(retention_threshold=0.3, birth_hits=1)
    state = _run(
        [_dets([100.0, 50.0, 40.0, 20.0, 0.0, 0, 0.3], [10.0, 10.0, 8.0, 4.0, 0.0, 0, 0.31])], cfg
    )
    assert len(state.tracks) == 1 and state.tracks[0].box[0] == pytest.approx(10.0)
    assert state.counts["gated"] == 1
    # The live ξ from feedback overrides the configured one.
    state = buffer.update(
        buffer.Tracks(),
        _dets([10.0, 10.0, 8.0, 4.0, 0.0, 0, 0.31]),
        0,
        cfg,
        retention_threshold=0.5,
    )
    assert state.tracks == () and state.counts["gated"] == 1


def test_confidence_is_the_best_confirmed_presence():
    cfg = _cfg(birth_hits=2)
    state = _run([_dets([100.0, 50.0, 40.0, 20.0, 0.0, 0, 0.9])], cfg)
    assert buffer.confidence(state) == 0.0  # nothing confirmed yet
    state = buffer.update(state, _dets([100.0, 50.0, 40.0, 20.0, 0.0, 0, 0.7]), 1, cfg)
    assert buffer.confidence(state) == pytest.approx(state.tracks[0].score)


def test_predictor_dicts_are_accepted_and_bad_rectangles_rejected():
    d = detections.from_dicts(
        [
            {
                "cx": 1.0,
                "cy": 2.0,
                "w": 3.0,
                "h": 4.0,
                "theta": 2.0,
                "cls": 1,
                "class_name": "plate",
                "score": 0.5,
            }
        ]
    )
    np.testing.assert_allclose(d.boxes, [[1.0, 2.0, 3.0, 4.0, 2.0 - np.pi]])
    assert d.cls.tolist() == [1] and d.score.tolist() == [0.5]
    assert len(detections.from_dicts([])) == 0
    with pytest.raises(geometry.DegenerateGraspError, match="frame 7"):
        detections.make([[1.0, 2.0, 0.0, 4.0, 0.0]], [0], [0.5], source="frame 7")
    with pytest.raises(ValueError, match="frame 8: detection 1 has score nan"):
        detections.make([[1.0, 2.0, 3.0, 4.0, 0.0]] * 2, [0, 0], [0.5, np.nan], source="frame 8")
