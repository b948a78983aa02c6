"""Executor feedback: what a grasp's outcome changes in the next decisions.

The paper's feedback unit "writes back" the gripper state and result "for
correcting the next detection threshold and target selection strategy". Here
that is three live quantities, held in a :class:`FeedbackState` that the other
blocks take as arguments:

* ``score_threshold``: the presence score a track needs to be released
  (:func:`jgrasp.system.check.check_track`'s ``min_score``);
* ``retention_threshold``: Eq. 15's ξ, the score a detection needs to enter
  the buffer (:func:`jgrasp.system.buffer.update`'s ``retention_threshold``);
* ``priority_boost[source]``: added to Eq. 14's ``q_k`` for frames of that
  source (:func:`jgrasp.system.schedule.select`'s ``boost``).

Each result kind (:data:`RESULTS`) moves the three by the amounts configured
in ``config.system.feedback.<kind>`` = (Δ score threshold, Δ ξ, Δ boost), each
clipped to its configured range. A failed grasp (slip, miss, collision) makes
the layer stricter and asks for a fresh view of its source soon; a success
relaxes a little and lets the boost fade. :func:`apply` returns what changed,
old and new value, so the runner can log every adjustment.

Not done here: the grasp-prior map ``M_g`` (Eq. 1) is not updated online; it
stays the training split's statistics. Updating it needs the executed grasp's
pixel footprint and a decision on how fast the prior may drift, left for a
later change.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import ml_collections
import numpy as np

RESULTS = ("success", "slip", "miss", "collision")


@dataclasses.dataclass(frozen=True)
class FeedbackState:
    """The live thresholds (scores in [0, 1]) and per-source priority boosts."""

    score_threshold: float
    retention_threshold: float
    priority_boost: Mapping[str, float] = dataclasses.field(default_factory=dict)


def initial_state(system_cfg: ml_collections.ConfigDict) -> FeedbackState:
    """The configured thresholds (``check.min_score``, ``buffer.retention_threshold``), no boost."""
    return FeedbackState(
        score_threshold=float(system_cfg.check.min_score),
        retention_threshold=float(system_cfg.buffer.retention_threshold),
    )


def apply(
    cfg: ml_collections.ConfigDict, state: FeedbackState, result: str, source: str = "cam0"
) -> tuple[FeedbackState, dict[str, tuple[float, float]]]:
    """One executor result -> (new state, ``{quantity: (old, new)}`` for what changed).

    ``cfg``: ``config.system.feedback``; ``result``: one of :data:`RESULTS`;
    ``source``: the camera/region the executed packet came from.
    """
    if result not in RESULTS:
        raise ValueError(f"executor result {result!r} is not one of {RESULTS}")
    d_score, d_xi, d_boost = (float(v) for v in cfg[result])
    old_boost = float(state.priority_boost.get(source, 0.0))
    new = FeedbackState(
        score_threshold=float(np.clip(state.score_threshold + d_score, *cfg.score_range)),
        retention_threshold=float(np.clip(state.retention_threshold + d_xi, *cfg.retention_range)),
        priority_boost={
            **state.priority_boost,
            source: float(np.clip(old_boost + d_boost, 0.0, cfg.priority_boost_max)),
        },
    )
    pairs = {
        "score_threshold": (state.score_threshold, new.score_threshold),
        "retention_threshold": (state.retention_threshold, new.retention_threshold),
        f"priority_boost[{source}]": (old_boost, new.priority_boost[source]),
    }
    return new, {k: v for k, v in pairs.items() if v[0] != v[1]}
