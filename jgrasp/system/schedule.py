"""Eq. 14: which queued frame enters inference at a tick.

``π_t = argmax_{k ∈ B_t} w_c s_k + w_f exp(-μ (τ_t - τ_k)) + w_q q_k``

* ``B_t``: a bounded queue of frames (``schedule.queue_size``). Pushing into a
  full queue drops its oldest frame (counted ``overflow``): memory stays bounded
  however fast frames arrive.
* ``τ_t - τ_k``: the frame's age in seconds at the tick; ``μ``
  (``freshness_decay_per_s``, 1/s) its decay. A frame older than
  ``max_age_s`` is stale: dropped at the tick, never scheduled (counted
  ``stale``). A frame not newer than the last one scheduled from its own source
  is dropped too (counted ``superseded``): the temporal buffer must see each
  source's frames in time order, and a newer view of the scene has been used.
* ``s_k``, the confidence. A frame has no detection confidence before inference
  (the paper's ``s_k`` does not exist yet when it is needed), so here it is the
  confidence of what the frame would update: the last presence score the
  temporal buffer reported for the frame's *source* (a camera, or a region of
  one; see :func:`report_confidence`), ``prior_confidence`` before any report.
  Frames of one source share it, so with a single camera the pick reduces to
  freshness and priority (the newest frame, unless a priority says otherwise).
* ``q_k``: the frame's priority in [0, 1] plus the feedback's boost for its
  source (:mod:`jgrasp.system.feedback`), clipped to [0, 1].
* The weights are ``w_confidence``, ``w_freshness``, ``w_priority``: the paper's
  α, β, γ already name the Eq. 8, 10 and 11 weights. Ties go to the newer frame.

Pure: every function takes a :class:`QueueState` and returns a new one.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import ml_collections
import numpy as np

COUNTERS = ("pushed", "scheduled", "overflow", "stale", "superseded")


@dataclasses.dataclass(frozen=True)
class Frame:
    """One queued RGB-D frame: ``timestamp`` s (capture time), ``priority`` in [0, 1],
    ``source`` the camera/region it shows, ``data`` opaque to the scheduler."""

    frame_id: int
    timestamp: float
    source: str = "cam0"
    priority: float = 0.0
    data: Any = None


@dataclasses.dataclass(frozen=True)
class QueueState:
    """The queue (oldest first), the confidence last reported per source, the last
    scheduled timestamp per source, and the counters of :data:`COUNTERS`."""

    frames: tuple[Frame, ...] = ()
    confidence: Mapping[str, float] = dataclasses.field(default_factory=dict)
    last_scheduled: Mapping[str, float] = dataclasses.field(default_factory=dict)
    counts: Mapping[str, int] = dataclasses.field(
        default_factory=lambda: dict.fromkeys(COUNTERS, 0)
    )


def _count(state: QueueState, **inc: int) -> dict[str, int]:
    counts = dict(state.counts)
    for k, v in inc.items():
        counts[k] = counts.get(k, 0) + v
    return counts


def push(state: QueueState, frame: Frame, cfg: ml_collections.ConfigDict) -> QueueState:
    """Adds ``frame``; a full queue (``cfg.queue_size``) first drops its oldest frame."""
    frames = state.frames
    overflow = max(len(frames) + 1 - cfg.queue_size, 0)
    frames = frames[overflow:] + (frame,)
    return dataclasses.replace(
        state, frames=frames, counts=_count(state, pushed=1, overflow=overflow)
    )


def report_confidence(state: QueueState, source: str, score: float) -> QueueState:
    """Records the presence score in [0, 1] the buffer gave ``source``'s tracks after inference."""
    return dataclasses.replace(state, confidence={**state.confidence, source: float(score)})


def scores(
    frames: tuple[Frame, ...],
    now: float,
    confidence: Mapping[str, float],
    boost: Mapping[str, float],
    cfg: ml_collections.ConfigDict,
) -> np.ndarray:
    """Eq. 14's weighted score ``[N] float64`` of each frame at time ``now`` (s)."""
    age = np.array([now - f.timestamp for f in frames], np.float64)
    s = np.array([confidence.get(f.source, cfg.prior_confidence) for f in frames], np.float64)
    q = np.clip([f.priority + boost.get(f.source, 0.0) for f in frames], 0.0, 1.0)
    fresh = np.exp(-cfg.freshness_decay_per_s * np.maximum(age, 0.0))
    return cfg.w_confidence * s + cfg.w_freshness * fresh + cfg.w_priority * q


def drop_stale(state: QueueState, now: float, cfg: ml_collections.ConfigDict) -> QueueState:
    """Removes (and counts) frames older than ``cfg.max_age_s`` at ``now`` (s) or older than
    their source's last scheduled frame."""
    keep, stale, late = [], 0, 0
    for f in state.frames:
        if now - f.timestamp > cfg.max_age_s:
            stale += 1
        elif f.timestamp <= state.last_scheduled.get(f.source, -np.inf):
            late += 1
        else:
            keep.append(f)
    return dataclasses.replace(
        state, frames=tuple(keep), counts=_count(state, stale=stale, superseded=late)
    )


def select(
    state: QueueState,
    now: float,
    cfg: ml_collections.ConfigDict,
    boost: Mapping[str, float] | None = None,
) -> tuple[QueueState, Frame | None]:
    """One tick at ``now`` (s): drops stale frames, then pops the Eq. 14 argmax (None if empty).

    ``boost``: per-source priority boost from the feedback state.
    """
    state = drop_stale(state, now, cfg)
    if not state.frames:
        return state, None
    frame_scores = scores(state.frames, now, state.confidence, boost or {}, cfg)
    timestamps = np.array([f.timestamp for f in state.frames])
    best = int(np.lexsort((timestamps, frame_scores))[-1])  # highest score, then newest
    frame = state.frames[best]
    rest = state.frames[:best] + state.frames[best + 1 :]
    last = {**state.last_scheduled, frame.source: frame.timestamp}
    state = dataclasses.replace(
        state, frames=rest, last_scheduled=last, counts=_count(state, scheduled=1)
    )
    return state, frame
