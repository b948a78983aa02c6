"""Executor feedback: configured amounts, clipped ranges, what changed is returned."""

from __future__ import annotations

import pytest

from jgrasp.system import feedback
from jgrasp.system.config import get_config


def test_initial_state_comes_from_the_block_configs():
    cfg = get_config()
    s = feedback.initial_state(cfg)
    assert s.score_threshold == cfg.check.min_score
    assert s.retention_threshold == cfg.buffer.retention_threshold
    assert dict(s.priority_boost) == {}


def test_each_result_moves_the_thresholds_by_its_configured_amount():
    cfg = get_config()
    cfg.feedback.miss = (0.03, 0.02, 0.2)
    s0 = feedback.FeedbackState(score_threshold=0.4, retention_threshold=0.3)
    s1, changed = feedback.apply(cfg.feedback, s0, "miss", source="cam1")
    assert s1.score_threshold == pytest.approx(0.43) and s1.retention_threshold == pytest.approx(
        0.32
    )
    assert s1.priority_boost == {"cam1": pytest.approx(0.2)}
    assert changed == {
        "score_threshold": (0.4, pytest.approx(0.43)),
        "retention_threshold": (0.3, pytest.approx(0.32)),
        "priority_boost[cam1]": (0.0, pytest.approx(0.2)),
    }
    assert s0.score_threshold == 0.4 and dict(s0.priority_boost) == {}  # pure


def test_a_success_relaxes_and_lets_the_boost_fade():
    cfg = get_config()
    cfg.feedback.success = (-0.01, 0.0, -0.1)
    s0 = feedback.FeedbackState(
        score_threshold=0.5, retention_threshold=0.3, priority_boost={"cam0": 0.15}
    )
    s1, changed = feedback.apply(cfg.feedback, s0, "success")
    assert s1.score_threshold == pytest.approx(0.49)
    assert s1.priority_boost["cam0"] == pytest.approx(0.05)
    assert "retention_threshold" not in changed  # unchanged quantities are not reported
    s2, _ = feedback.apply(cfg.feedback, s1, "success")
    assert s2.priority_boost["cam0"] == 0.0  # clipped at 0


def test_ranges_bound_repeated_failures():
    cfg = get_config()
    s = feedback.initial_state(cfg)
    for _ in range(100):
        s, _ = feedback.apply(cfg.feedback, s, "collision")
    assert s.score_threshold == cfg.feedback.score_range[1]
    assert s.retention_threshold == cfg.feedback.retention_range[1]
    assert s.priority_boost["cam0"] == cfg.feedback.priority_boost_max
    s, changed = feedback.apply(cfg.feedback, s, "collision")
    assert changed == {}


def test_unknown_result_is_an_error():
    cfg = get_config()
    with pytest.raises(ValueError, match="'dropped'.*success"):
        feedback.apply(cfg.feedback, feedback.initial_state(cfg), "dropped")
