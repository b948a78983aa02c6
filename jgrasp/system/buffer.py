"""Eq. 15: the short temporal buffer, one track per grasp target.

The paper's update is ``m_t = λ m_{t-1} + (1 - λ) z_t 1(p_t > ξ)``. As written
it has two faults, repaired here:

* a frame that misses the target (or scores ≤ ξ) multiplies the state by λ,
  pulling the target's centre, size and angle towards zero;
* it starts from ``m_0 = 0``, so the first frames are biased towards zero
  (after one frame the state is ``(1 - λ) z``).

So the buffer keeps weighted sums and their weight instead, and reports their
ratio (a weight-normalised, bias-corrected exponential average)::

    S_t = λ S_{t-1} + g_t z_t,   W_t = λ W_{t-1} + g_t,   m_t = S_t / W_t,
    g_t = (1 - λ) p_t 1(p_t > ξ)   on a frame that matched the target;
    S_t = S_{t-1}, W_t = W_{t-1}   on a frame that missed it.

A miss leaves ``m_t`` where it was, the first match gives ``m_1 = z_1``
exactly, and a match with a higher score pulls harder. ``z = (cx, cy, w, h, cos 2θ, sin 2θ)``: the
angle is averaged on the doubled-angle circle, never as a raw number, because
θ is π-periodic (raw averages of θ = 1.55 and θ = -1.55, two grasps 0.04 rad
apart, would give 0, a grasp at right angles to both); the filtered angle is
``atan2(S_sin, S_cos) / 2``. The class is voted: each class accumulates the
same ``g_t`` weights, the largest wins.

The track's *presence score* is a separate bias-corrected average of the
matched detection's score, 0 on a miss, so a target that stops being seen loses
confidence while its geometry holds still: this is what the consistency check
and the scheduler's confidence (Eq. 14's ``s_k``) read.

Association, per frame: detections scoring ≤ ξ are dropped first (the gate of
Eq. 15: they neither update, keep alive, nor start a track). Then the cost of a
(track, detection) pair is ``(1 - rotated IoU) + centre_cost · d / size +
class_mismatch_cost · [class differs from the track's vote]`` with ``d`` the
centre distance and ``size`` the track's ``max(w, h)`` (px); pairs with
``d / size > max_centre_frac`` or IoU < ``min_iou`` are not allowed. The
assignment minimising the total cost comes from
``scipy.optimize.linear_sum_assignment``. The class enters as a cost rather
than a hard gate so that a one-frame class flicker keeps the track and is
outvoted.

Life cycle: an unmatched detection starts a tentative track; a track matched
in ``birth_hits`` frames is confirmed; a tentative track dies at its first
miss (a one-frame false positive is gone the next frame), a confirmed one after
``death_misses`` consecutive misses.

Pure: :func:`update` takes a :class:`Tracks` and returns a new one.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import ml_collections
import numpy as np
from scipy.optimize import linear_sum_assignment

from jgrasp.core import geometry
from jgrasp.system.detections import Detections

_NOT_ALLOWED = 1e6  # cost of a gated-out pair: never chosen over an allowed one


@dataclasses.dataclass(frozen=True)
class Track:
    """One target. ``sums [6]``/``weight``: Eq. 15's weighted sums of
    (cx, cy, w, h px, cos 2θ, sin 2θ) and their weight; ``votes``: class -> weight;
    ``presence``/``presence_weight``: the presence score's sum and weight;
    ``detection [5]``/``detection_score``: this frame's matched detection (None on a miss)."""

    track_id: int
    sums: np.ndarray
    weight: float
    votes: Mapping[int, float]
    presence: float
    presence_weight: float
    hits: int = 1
    misses: int = 0
    confirmed: bool = False
    frame_id: int = -1
    detection: np.ndarray | None = None
    detection_score: float = 0.0

    @property
    def box(self) -> np.ndarray:
        """Filtered ``[5]`` (cx, cy, w, h px, θ rad in [-π/2, π/2))."""
        m = self.sums / self.weight
        theta = geometry.wrap_angle(0.5 * np.arctan2(m[5], m[4]))
        return np.array([m[0], m[1], m[2], m[3], float(theta)])

    @property
    def angle_agreement(self) -> float:
        """Length of the mean doubled-angle vector in [0, 1]: 1 = every match had the same θ."""
        return float(np.hypot(self.sums[4], self.sums[5]) / self.weight)

    @property
    def cls(self) -> int:
        """The voted class (ties: the lower index)."""
        return min(self.votes, key=lambda c: (-self.votes[c], c))

    @property
    def score(self) -> float:
        """Presence score in [0, 1]."""
        return self.presence / self.presence_weight


@dataclasses.dataclass(frozen=True)
class Tracks:
    """All tracks of one source, the next id, and counters
    (``gated``: detections dropped by ξ; ``born``, ``confirmed``, ``died``)."""

    tracks: tuple[Track, ...] = ()
    next_id: int = 0
    counts: Mapping[str, int] = dataclasses.field(
        default_factory=lambda: {"gated": 0, "born": 0, "confirmed": 0, "died": 0}
    )


def _z(box: np.ndarray) -> np.ndarray:
    return np.array([box[0], box[1], box[2], box[3], np.cos(2 * box[4]), np.sin(2 * box[4])])


def association_cost(
    tracks: tuple[Track, ...], dets: Detections, cfg: ml_collections.ConfigDict
) -> tuple[np.ndarray, np.ndarray]:
    """(cost ``[T, D]``, allowed ``[T, D] bool``) of pairing tracks with detections (module doc)."""
    if not tracks or not len(dets):
        return np.zeros((len(tracks), len(dets))), np.zeros((len(tracks), len(dets)), bool)
    tb = np.stack([t.box for t in tracks])
    iou = geometry.rotated_iou_matrix(tb, dets.boxes)
    size = np.maximum(tb[:, 2:4].max(axis=1), 1e-6)
    rel = np.linalg.norm(tb[:, None, :2] - dets.boxes[None, :, :2], axis=-1) / size[:, None]
    other = np.array([t.cls for t in tracks])[:, None] != dets.cls[None, :]
    cost = (1.0 - iou) + cfg.centre_cost * rel + cfg.class_mismatch_cost * other
    allowed = (rel <= cfg.max_centre_frac) & (iou >= cfg.min_iou)
    return cost, allowed


def associate(
    tracks: tuple[Track, ...], dets: Detections, cfg: ml_collections.ConfigDict
) -> list[tuple[int, int]]:
    """Minimum-cost (track index, detection index) pairs among the allowed ones."""
    cost, allowed = association_cost(tracks, dets, cfg)
    if not allowed.any():
        return []
    rows, cols = linear_sum_assignment(np.where(allowed, cost, _NOT_ALLOWED))
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if allowed[r, c]]


def _matched(
    t: Track,
    box: np.ndarray,
    cls: int,
    score: float,
    frame_id: int,
    lam: float,
    cfg: ml_collections.ConfigDict,
) -> Track:
    g = (1.0 - lam) * score
    votes = {c: lam * v for c, v in t.votes.items()}
    votes[cls] = votes.get(cls, 0.0) + g
    hits = t.hits + 1
    return dataclasses.replace(
        t,
        sums=lam * t.sums + g * _z(box),
        weight=lam * t.weight + g,
        votes=votes,
        presence=lam * t.presence + (1.0 - lam) * score,
        presence_weight=lam * t.presence_weight + (1.0 - lam),
        hits=hits,
        misses=0,
        confirmed=t.confirmed or hits >= cfg.birth_hits,
        frame_id=frame_id,
        detection=np.array(box, np.float64),
        detection_score=float(score),
    )


def _missed(t: Track, frame_id: int, lam: float) -> Track:
    return dataclasses.replace(
        t,
        presence=lam * t.presence,
        presence_weight=lam * t.presence_weight + (1.0 - lam),
        misses=t.misses + 1,
        frame_id=frame_id,
        detection=None,
        detection_score=0.0,
    )


def _born(
    track_id: int,
    box: np.ndarray,
    cls: int,
    score: float,
    frame_id: int,
    lam: float,
    cfg: ml_collections.ConfigDict,
) -> Track:
    g = (1.0 - lam) * score
    return Track(
        track_id=track_id,
        sums=g * _z(box),
        weight=g,
        votes={cls: g},
        presence=(1.0 - lam) * score,
        presence_weight=1.0 - lam,
        hits=1,
        misses=0,
        confirmed=cfg.birth_hits <= 1,
        frame_id=frame_id,
        detection=np.array(box, np.float64),
        detection_score=float(score),
    )


def update(
    state: Tracks,
    dets: Detections,
    frame_id: int,
    cfg: ml_collections.ConfigDict,
    retention_threshold: float | None = None,
) -> Tracks:
    """One frame of Eq. 15: gate by ξ, associate, update, miss, birth, confirm, death.

    ``retention_threshold``: the live ξ from the feedback state (default
    ``cfg.retention_threshold``). ``frame_id``: the frame's id, stored on every track.
    """
    xi = cfg.retention_threshold if retention_threshold is None else retention_threshold
    lam = float(cfg.retention)
    if not 0.0 <= lam < 1.0:
        raise ValueError(f"config.system.buffer.retention must be in [0, 1), got {lam}")
    keep = dets.score > xi
    kept = Detections(dets.boxes[keep], dets.cls[keep], dets.score[keep])
    pairs = dict(associate(state.tracks, kept, cfg))
    counts = dict(state.counts)
    counts["gated"] += int((~keep).sum())
    out, used = [], set(pairs.values())
    for i, t in enumerate(state.tracks):
        if i in pairs:
            j = pairs[i]
            new = _matched(
                t, kept.boxes[j], int(kept.cls[j]), float(kept.score[j]), frame_id, lam, cfg
            )
            counts["confirmed"] += int(new.confirmed and not t.confirmed)
            out.append(new)
            continue
        new = _missed(t, frame_id, lam)
        if (not t.confirmed) or new.misses >= cfg.death_misses:
            counts["died"] += 1
        else:
            out.append(new)
    next_id = state.next_id
    for j in range(len(kept)):
        if j in used:
            continue
        new = _born(
            next_id, kept.boxes[j], int(kept.cls[j]), float(kept.score[j]), frame_id, lam, cfg
        )
        counts["born"] += 1
        counts["confirmed"] += int(new.confirmed)
        out.append(new)
        next_id += 1
    return Tracks(tracks=tuple(out), next_id=next_id, counts=counts)


def confidence(state: Tracks) -> float:
    """The best presence score of a confirmed track, 0 if none: Eq. 14's ``s_k`` for the
    next frame of this source (:func:`jgrasp.system.schedule.report_confidence`)."""
    return max((t.score for t in state.tracks if t.confirmed), default=0.0)
