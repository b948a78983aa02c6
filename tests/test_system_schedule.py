"""Eq. 14 scheduling: the weighted score by hand, stale and superseded frames, the bounded queue."""

from __future__ import annotations

import numpy as np
import pytest

from jgrasp.system import schedule
from jgrasp.system.config import get_config
from jgrasp.system.schedule import Frame, QueueState


def _cfg(**over):
    cfg = get_config().schedule
    cfg.update(over)
    return cfg


def _push_all(frames, cfg, state=None):
    state = state or QueueState()
    for f in frames:
        state = schedule.push(state, f, cfg)
    return state


def test_score_hand_worked():
    cfg = _cfg(
        w_confidence=0.5,
        w_freshness=0.3,
        w_priority=0.2,
        freshness_decay_per_s=10.0,
        prior_confidence=0.5,
    )
    frames = (Frame(0, 1.0, "a", 0.0), Frame(1, 0.9, "b", 0.5))
    s = schedule.scores(frames, now=1.0, confidence={"b": 0.8}, boost={"b": 0.75}, cfg=cfg)
    # a: 0.5·0.5 (prior) + 0.3·e^0 + 0.2·0;  b: 0.5·0.8 + 0.3·e^(−1) + 0.2·min(0.5 + 0.75, 1).
    np.testing.assert_allclose(s, [0.25 + 0.3, 0.4 + 0.3 * np.exp(-1.0) + 0.2], atol=1e-12)


def test_confidence_of_the_source_decides_between_equally_fresh_frames():
    cfg = _cfg(max_age_s=1.0)
    state = _push_all([Frame(0, 1.0, "left"), Frame(1, 1.0, "right")], cfg)
    state = schedule.report_confidence(state, "left", 0.2)
    state = schedule.report_confidence(state, "right", 0.9)
    state, picked = schedule.select(state, now=1.0, cfg=cfg)
    assert picked.frame_id == 1
    state, picked = schedule.select(state, now=1.0, cfg=cfg)
    assert picked.frame_id == 0 and schedule.select(state, 1.0, cfg)[1] is None


def test_priority_can_outweigh_freshness():
    cfg = _cfg(
        max_age_s=1.0, w_confidence=0.0, w_freshness=0.3, w_priority=0.7, freshness_decay_per_s=1.0
    )
    state = _push_all([Frame(0, 0.9, "a", priority=1.0), Frame(1, 1.0, "b", priority=0.0)], cfg)
    assert schedule.select(state, 1.0, cfg)[1].frame_id == 0
    # With no priority weight the newer frame wins.
    assert schedule.select(state, 1.0, _cfg(max_age_s=1.0, w_priority=0.0))[1].frame_id == 1


def test_feedback_boost_changes_the_pick():
    cfg = _cfg(max_age_s=1.0)
    state = _push_all([Frame(0, 0.99, "a"), Frame(1, 1.0, "b")], cfg)
    assert schedule.select(state, 1.0, cfg)[1].frame_id == 1
    assert schedule.select(state, 1.0, cfg, boost={"a": 0.5})[1].frame_id == 0


def test_stale_frames_are_dropped_and_counted():
    cfg = _cfg(max_age_s=0.25, queue_size=8)
    state = _push_all([Frame(i, t, f"cam{i}") for i, t in enumerate([0.0, 0.1, 0.2, 0.5])], cfg)
    state, picked = schedule.select(state, now=0.55, cfg=cfg)
    # Ages 0.55, 0.45, 0.35 s are over 0.25 s; only the frame at 0.5 s (age 0.05 s) remains.
    assert picked.frame_id == 3
    assert state.counts["stale"] == 3 and state.counts["scheduled"] == 1 and state.frames == ()
    # A stale frame is never scheduled, even when it is all there is.
    state = schedule.push(state, Frame(9, 0.6, "cam9"), cfg)
    state, picked = schedule.select(state, now=2.0, cfg=cfg)
    assert picked is None and state.counts["stale"] == 4


def test_older_frames_of_a_scheduled_source_are_superseded():
    cfg = _cfg(max_age_s=1.0, w_priority=0.9, w_freshness=0.1, w_confidence=0.0)
    # The older frame has the priority, so it goes first; the newer one is still valid after it.
    state = _push_all([Frame(0, 0.9, "cam", priority=1.0), Frame(1, 1.0, "cam")], cfg)
    state, picked = schedule.select(state, 1.0, cfg)
    assert picked.frame_id == 0
    state, picked = schedule.select(state, 1.0, cfg)
    assert picked.frame_id == 1
    # Now the reverse: after the newest frame of a source, its older ones would go back in time.
    state = _push_all([Frame(2, 1.1, "cam"), Frame(3, 1.2, "cam")], cfg, state)
    state, picked = schedule.select(state, 1.2, _cfg(max_age_s=1.0))
    assert picked.frame_id == 3
    state, picked = schedule.select(state, 1.2, cfg)
    assert picked is None and state.counts["superseded"] == 1


def test_the_queue_is_bounded_and_overflow_counted():
    cfg = _cfg(queue_size=4, max_age_s=100.0)
    state = _push_all([Frame(i, 0.01 * i, "cam") for i in range(1000)], cfg)
    assert [f.frame_id for f in state.frames] == [996, 997, 998, 999]
    assert state.counts["overflow"] == 996 and state.counts["pushed"] == 1000


def test_state_is_not_mutated():
    cfg = _cfg()
    state = schedule.push(QueueState(), Frame(0, 0.0), cfg)
    before = (state.frames, dict(state.counts), dict(state.confidence))
    schedule.select(schedule.report_confidence(state, "cam0", 0.3), 0.1, cfg)
    assert (state.frames, dict(state.counts), dict(state.confidence)) == before


@pytest.mark.parametrize("mu", [1.0, 10.0])
def test_freshness_halves_every_ln2_over_mu(mu):
    cfg = _cfg(w_confidence=0.0, w_freshness=1.0, w_priority=0.0, freshness_decay_per_s=mu)
    s = schedule.scores(
        (Frame(0, 0.0), Frame(1, np.log(2) / mu)),
        now=np.log(2) / mu,
        confidence={},
        boost={},
        cfg=cfg,
    )
    np.testing.assert_allclose(s, [0.5, 1.0], atol=1e-12)
