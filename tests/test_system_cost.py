"""Eq. 17 system cost: every term normalised to [0, 1] before weighting, from run statistics."""

from __future__ import annotations

import numpy as np
import pytest

from jgrasp.system import cost
from jgrasp.system.config import get_config


def _cfg(**over):
    cfg = get_config().cost
    cfg.update(over)
    return cfg


def _stats(**over):
    base = dict(
        inference_s=[0.04, 0.06],
        feedback_times_s=[0.0, 1.0, 2.0, 3.0],
        executed=10,
        succeeded=8,
        released=20,
        called=15,
    )
    return cost.RunStats(**{**base, **over})


def test_hand_worked_cost():
    # t̄ = 0.05 s = the reference -> 0.5; intervals 1, 1, 1 s -> σ = 0 -> 0;
    # 1 − 8/10 = 0.2; 1 − 15/20 = 0.25; equal weights -> (0.5 + 0 + 0.2 + 0.25) / 4.
    out = cost.system_cost(_stats(), _cfg(latency_ref_s=0.05, jitter_ref_s=0.005))
    assert out["t_inf_s"] == pytest.approx(0.05) and out["sigma_fb_s"] == 0.0
    assert out["term_latency"] == pytest.approx(0.5) and out["term_jitter"] == 0.0
    assert out["term_failure"] == pytest.approx(0.2) and out["term_dead_call"] == pytest.approx(
        0.25
    )
    assert out["J_sys"] == pytest.approx(0.95 / 4)


def test_jitter_is_the_std_of_the_intervals():
    # Intervals 1, 3 s: std 1 s, whatever order the messages arrive in.
    assert cost.jitter_s([4.0, 0.0, 1.0]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="at least 3"):
        cost.jitter_s([0.0, 1.0])
    out = cost.system_cost(_stats(feedback_times_s=[0.0, 1.0, 4.0]), _cfg(jitter_ref_s=1.0))
    assert out["term_jitter"] == pytest.approx(0.5)


def test_terms_are_bounded_whatever_the_units_would_have_been():
    # A 10 s latency would dominate a sum of milliseconds and rates; normalised, it stays below 1.
    out = cost.system_cost(_stats(inference_s=[10.0]), _cfg())
    assert 0.99 < out["term_latency"] < 1.0
    assert 0.0 <= out["J_sys"] <= 1.0
    # and it still ranks: a slower system over budget costs more.
    slower = cost.system_cost(_stats(inference_s=[20.0]), _cfg())
    assert slower["J_sys"] > out["J_sys"]


def test_weights_are_normalised_by_their_sum():
    a = cost.system_cost(_stats(), _cfg(weights=(1.0, 2.0, 3.0, 4.0)))
    b = cost.system_cost(_stats(), _cfg(weights=(10.0, 20.0, 30.0, 40.0)))
    assert a["J_sys"] == pytest.approx(b["J_sys"])
    only_latency = cost.system_cost(_stats(), _cfg(weights=(1.0, 0.0, 0.0, 0.0)))
    assert only_latency["J_sys"] == pytest.approx(only_latency["term_latency"])


def test_a_run_that_never_grasps_is_not_a_good_run():
    out = cost.system_cost(_stats(executed=0, succeeded=0, released=0, called=0), _cfg())
    assert out["term_failure"] == 1.0 and out["term_dead_call"] == 1.0


@pytest.mark.parametrize(
    "over, msg",
    [
        ({"succeeded": 11}, "inconsistent"),
        ({"inference_s": []}, "at least one"),
    ],
)
def test_bad_statistics_are_errors(over, msg):
    with pytest.raises(ValueError, match=msg):
        cost.system_cost(_stats(**over), _cfg())


def test_bad_weights_are_errors():
    with pytest.raises(ValueError, match="weights"):
        cost.system_cost(_stats(), _cfg(weights=(1.0, -1.0, 0.0, 0.0)))
    assert np.isfinite(cost.saturate(0.0, 1.0))
    with pytest.raises(ValueError, match="positive"):
        cost.saturate(1.0, 0.0)
