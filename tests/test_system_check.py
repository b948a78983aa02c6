"""The consistency check before release: each rule on a hand-built frame; buffer -> check."""

from __future__ import annotations

import numpy as np
import pytest

from jgrasp.system import buffer, check, detections
from jgrasp.system.check import Reason
from jgrasp.system.config import get_config

# A camera 0.6 m above the table looking straight down, f = 200 px, 200 x 200 px.
K = np.array([[200.0, 0.0, 100.0], [0.0, 200.0, 100.0], [0.0, 0.0, 1.0]])
T = np.eye(4)
T[:3, :3] = np.diag([1.0, -1.0, -1.0])
T[:3, 3] = [0.0, 0.0, 0.6]
TABLE = np.full((200, 200), 0.6)  # 1 px = 3 mm on the table


def _cfgs(**check_over):
    cfg = get_config()
    cfg.buffer.birth_hits = 3
    cfg.check.min_hits = 3
    cfg.check.update(check_over)
    return cfg


def _dets(*rows):
    a = np.asarray(rows, np.float64).reshape(-1, 7)
    return detections.make(a[:, :5], a[:, 5].astype(int), a[:, 6])


def _track(cfg, row=(100.0, 100.0, 12.0, 6.0, 0.2, 1, 0.9), frames=3):
    state = buffer.Tracks()
    for i in range(frames):
        state = buffer.update(state, _dets(row), i, cfg.buffer)
    return state.tracks[0]


def test_a_consistent_track_is_released_with_its_base_grasp():
    cfg = _cfgs()
    v = check.check_track(_track(cfg), TABLE, K, T, cfg.check)
    assert v.reason is Reason.RELEASED
    np.testing.assert_allclose(v.grasp.position, [0.0, 0.0, 0.0], atol=1e-9)
    assert v.grasp.opening == pytest.approx(12 * 0.003)


@pytest.mark.parametrize("hole", [0.0, np.nan, np.inf])
def test_a_depth_hole_at_the_centre_gives_no_packet(hole):
    cfg = _cfgs()
    depth = TABLE.copy()
    depth[100, 100] = hole  # only the centre pixel: the patch around it is valid
    v = check.check_track(_track(cfg), depth, K, T, cfg.check)
    assert v.reason is Reason.DEPTH_INVALID and v.grasp is None


def test_holes_around_a_valid_centre_do_not_block_it():
    cfg = _cfgs(depth_patch=2)
    depth = TABLE.copy()
    depth[90:111, 90:111] = 0.0
    depth[100, 100] = 0.6  # the patch's only reading
    v = check.check_track(_track(cfg), depth, K, T, cfg.check)
    assert v.reason is Reason.RELEASED
    np.testing.assert_allclose(v.grasp.position, [0.0, 0.0, 0.0], atol=1e-9)


def test_too_few_frames():
    cfg = _cfgs()
    v = check.check_track(_track(cfg, frames=2), TABLE, K, T, cfg.check)
    assert v.reason is Reason.TOO_FEW_FRAMES
    cfg.check.min_hits = 4  # confirmed by the buffer, but the check asks for more
    v = check.check_track(_track(cfg, frames=3), TABLE, K, T, cfg.check)
    assert v.reason is Reason.TOO_FEW_FRAMES


def test_not_seen_this_frame():
    cfg = _cfgs()
    state = buffer.Tracks()
    row = (100.0, 100.0, 12.0, 6.0, 0.2, 1, 0.9)
    for i in range(3):
        state = buffer.update(state, _dets(row), i, cfg.buffer)
    state = buffer.update(state, detections.empty(), 3, cfg.buffer)
    v = check.check_track(state.tracks[0], TABLE, K, T, cfg.check)
    assert v.reason is Reason.NOT_SEEN_THIS_FRAME


def test_low_score_uses_the_live_threshold():
    cfg = _cfgs()
    t = _track(cfg, row=(100.0, 100.0, 12.0, 6.0, 0.2, 1, 0.6))
    assert check.check_track(t, TABLE, K, T, cfg.check, min_score=0.5).reason is Reason.RELEASED
    assert check.check_track(t, TABLE, K, T, cfg.check, min_score=0.7).reason is Reason.LOW_SCORE


def test_a_detection_far_from_its_track_is_held_back():
    cfg = _cfgs(max_angle_dev_rad=0.3)
    cfg.buffer.max_centre_frac = 1.0
    state = buffer.Tracks()
    for i in range(3):
        state = buffer.update(state, _dets((100.0, 100.0, 12.0, 6.0, 0.2, 1, 0.9)), i, cfg.buffer)
    turned = buffer.update(
        state, _dets((100.0, 100.0, 12.0, 6.0, 0.2 + 0.8, 1, 0.9)), 3, cfg.buffer
    )
    # The buffer still matched it (IoU of a 0.8 rad turn ≥ min_iou), but disagrees with the track.
    assert turned.tracks[0].detection is not None
    assert (
        check.check_track(turned.tracks[0], TABLE, K, T, cfg.check).reason is Reason.TRACK_DISAGREES
    )
    shifted = buffer.update(state, _dets((108.0, 100.0, 12.0, 6.0, 0.2, 1, 0.9)), 3, cfg.buffer)
    assert (
        check.check_track(shifted.tracks[0], TABLE, K, T, cfg.check).reason
        is Reason.TRACK_DISAGREES
    )


def test_outside_workspace_image_and_stroke():
    cfg = _cfgs(workspace_min=(-0.1, -0.1, -0.01), workspace_max=(0.1, 0.1, 0.2))
    # Pixel 170 -> x = (170 − 100) · 3 mm = 0.21 m, outside the 0.1 m box.
    far = _track(cfg, row=(170.0, 100.0, 12.0, 6.0, 0.2, 1, 0.9))
    assert check.check_track(far, TABLE, K, T, cfg.check).reason is Reason.OUTSIDE_WORKSPACE
    off = _track(cfg, row=(210.0, 100.0, 12.0, 6.0, 0.2, 1, 0.9))
    assert check.check_track(off, TABLE, K, T, cfg.check).reason is Reason.OUTSIDE_IMAGE
    # 27 px = 81 mm of opening + 2 × 4 mm clearance > the 85 mm stroke; 25 px (75 + 8 mm) fits.
    wide = _track(cfg, row=(100.0, 100.0, 27.0, 6.0, 0.2, 1, 0.9))
    assert check.check_track(wide, TABLE, K, T, cfg.check).reason is Reason.OUTSIDE_STROKE
    fits = _track(cfg, row=(100.0, 100.0, 25.0, 6.0, 0.2, 1, 0.9))
    assert check.check_track(fits, TABLE, K, T, cfg.check).reason is Reason.RELEASED


def test_a_one_frame_false_positive_is_never_released():
    cfg = _cfgs()
    target = (100.0, 100.0, 12.0, 6.0, 0.2, 1, 0.9)
    ghost = (60.0, 140.0, 10.0, 5.0, -0.7, 3, 0.99)  # more confident than the real target
    released, reasons = set(), []
    state = buffer.Tracks()
    for i in range(8):
        frame = _dets(target, ghost) if i == 4 else _dets(target)
        state = buffer.update(state, frame, i, cfg.buffer)
        for t in state.tracks:
            v = check.check_track(t, TABLE, K, T, cfg.check)
            reasons.append(v.reason)
            if v.reason is Reason.RELEASED:
                released.add(t.track_id)
    assert released == {0}
    counts = check.tally({}, reasons)
    assert counts["released"] == 6  # frames 2..7
    assert counts["too_few_frames"] == 2 + 1  # the target in frames 0-1, the ghost in frame 4
    assert sum(counts.values()) == len(reasons) and set(counts) == {r.value for r in Reason}
