"""Eq. 17: one number for how fit the online system is to run, from a run's statistics.

``J_sys = ω1 t̄_inf + ω2 σ_fb + ω3 (1 - p̄_succ) + ω4 (1 - r̄_call)``

As written the paper adds milliseconds to rates, so its weights mean nothing
until the units are fixed. Here every term is made dimensionless and bounded to
[0, 1] before weighting:

* latency: ``t̄_inf / (t̄_inf + latency_ref_s)`` with ``t̄_inf`` the mean
  inference latency (s); 0 for an instant model, 0.5 at the reference, → 1 as
  it grows. A saturating ratio rather than a clip, so it still ranks two
  systems that are both over budget;
* jitter: ``σ_fb / (σ_fb + jitter_ref_s)`` with ``σ_fb`` the standard
  deviation (s) of the intervals between consecutive executor feedback
  messages (:func:`jitter_s`), the same saturation;
* failures: ``1 - p̄_succ`` with ``p̄_succ`` = successful / executed grasps
  (0 executed counts as 0 success: a system that never grasps is not good);
* dead calls: ``1 - r̄_call`` with ``r̄_call`` = packets the executor accepted
  and executed / packets released (0 released counts as 0).

The weights ``ω1..ω4`` are divided by their sum, so ``J_sys ∈ [0, 1]``: 0 is an
instant, steady system whose every packet is called and succeeds.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import ml_collections
import numpy as np


@dataclasses.dataclass(frozen=True)
class RunStats:
    """What a run measured: ``inference_s`` per inferred frame (s), ``feedback_times_s``
    arrival time of each executor feedback (s), and the counts."""

    inference_s: Sequence[float]
    feedback_times_s: Sequence[float]
    executed: int
    succeeded: int
    released: int
    called: int


def jitter_s(times_s: Sequence[float]) -> float:
    """σ (s) of the intervals between consecutive ``times_s`` (sorted); needs three or more."""
    t = np.sort(np.asarray(times_s, np.float64))
    if len(t) < 3:
        raise ValueError(f"jitter needs at least 3 timestamps (2 intervals), got {len(t)}")
    return float(np.std(np.diff(t)))


def saturate(x: float, ref: float) -> float:
    """``x / (x + ref)`` in [0, 1) for ``x ≥ 0``: 0.5 at ``x = ref``."""
    if ref <= 0:
        raise ValueError(f"reference scale must be positive, got {ref}")
    return float(x) / (float(x) + float(ref))


def _rate(num: int, den: int) -> float:
    return num / den if den > 0 else 0.0


def system_cost(stats: RunStats, cfg: ml_collections.ConfigDict) -> dict[str, float]:
    """Eq. 17 with normalised terms (module docstring); ``cfg``: ``config.system.cost``.

    Returns the raw statistics (``t_inf_s``, ``sigma_fb_s``, ``p_succ``,
    ``r_call``), the four terms (``term_latency``, ``term_jitter``,
    ``term_failure``, ``term_dead_call``) and ``J_sys``.
    """
    if len(stats.inference_s) == 0:
        raise ValueError("system cost needs at least one inference latency")
    if stats.succeeded > stats.executed or stats.called > stats.released:
        raise ValueError(
            f"inconsistent counts: {stats.succeeded} successes of {stats.executed} "
            f"executed, {stats.called} called of {stats.released} released"
        )
    w = np.asarray(cfg.weights, np.float64)
    if w.shape != (4,) or (w < 0).any() or w.sum() <= 0:
        raise ValueError(
            f"config.system.cost.weights must be 4 non-negative numbers, got {cfg.weights}"
        )
    out = {
        "t_inf_s": float(np.mean(stats.inference_s)),
        "sigma_fb_s": jitter_s(stats.feedback_times_s),
        "p_succ": _rate(stats.succeeded, stats.executed),
        "r_call": _rate(stats.called, stats.released),
    }
    terms = {
        "term_latency": saturate(out["t_inf_s"], cfg.latency_ref_s),
        "term_jitter": saturate(out["sigma_fb_s"], cfg.jitter_ref_s),
        "term_failure": 1.0 - out["p_succ"],
        "term_dead_call": 1.0 - out["r_call"],
    }
    out.update(terms)
    out["J_sys"] = float(np.dot(w / w.sum(), list(terms.values())))
    return out
