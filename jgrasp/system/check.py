"""The consistency check a track passes before it becomes a task packet.

The paper names the check (Fig. 5, Table 7's "coordinate mapping
verification") but not its rules; these are the rules, applied in this order,
the first that fails giving the track's :class:`Reason`:

1. ``too_few_frames``: the track is not confirmed or was matched in fewer than
   ``min_hits`` frames, so a one-frame false positive is never released;
2. ``not_seen_this_frame``: the track missed the current frame (its geometry is
   history, the scene may have changed);
3. ``low_score``: its presence score is below the live score threshold
   (``min_score``, moved by feedback);
4. ``track_disagrees``: this frame's detection is more than
   ``max_centre_dev_frac`` × the track's ``max(w, h)`` from the filtered centre,
   or more than ``max_angle_dev_rad`` (π-periodic) from its angle;
5. ``outside_image``: the filtered centre lies outside the depth map;
6. ``depth_invalid``: the depth at the centre pixel is a hole (0) or not
   finite. No packet is made: a position from a wrong depth would send the
   gripper to the wrong place. (Holes *around* a valid centre are skipped by
   :func:`~data_pipeline.synth.camera.centre_depth`, which reads the depth over
   ``depth_patch`` px);
7. ``outside_workspace``: the 3-D centre (Eq. 16) is outside the configured
   box ``workspace_min``..``workspace_max`` (base frame, m);
8. ``outside_stroke``: the opening plus ``finger_clearance_m`` on each side is
   wider than ``stroke_max_m``, or the opening is under ``stroke_min_m``.

A track that passes is ``released`` with its base-frame grasp. Every reason is
counted by the caller (:func:`tally`); the check itself is pure.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Iterable, Mapping

import ml_collections
import numpy as np

from jgrasp.core import geometry
from jgrasp.system import packet as packet_lib
from jgrasp.system.buffer import Track


class Reason(str, enum.Enum):
    """Outcome of the check for one track; the value is what logs and reports print."""

    RELEASED = "released"
    TOO_FEW_FRAMES = "too_few_frames"
    NOT_SEEN_THIS_FRAME = "not_seen_this_frame"
    LOW_SCORE = "low_score"
    TRACK_DISAGREES = "track_disagrees"
    OUTSIDE_IMAGE = "outside_image"
    DEPTH_INVALID = "depth_invalid"
    OUTSIDE_WORKSPACE = "outside_workspace"
    OUTSIDE_STROKE = "outside_stroke"


@dataclasses.dataclass(frozen=True)
class Verdict:
    """The reason and, only when released, the base-frame grasp."""

    reason: Reason
    grasp: packet_lib.BaseGrasp | None = None


def check_track(
    track: Track,
    depth: np.ndarray,
    K: np.ndarray,
    T_base_cam: np.ndarray,
    cfg: ml_collections.ConfigDict,
    min_score: float | None = None,
) -> Verdict:
    """Applies the rules of the module docstring to ``track`` on this frame.

    ``depth [H, W]`` float m along the optical axis (0 or NaN = no reading),
    ``K [3, 3]`` px, ``T_base_cam [4, 4]`` m; ``min_score``: the live score
    threshold from the feedback state (default ``cfg.min_score``).
    """
    min_score = cfg.min_score if min_score is None else min_score
    if not track.confirmed or track.hits < cfg.min_hits:
        return Verdict(Reason.TOO_FEW_FRAMES)
    if track.detection is None:
        return Verdict(Reason.NOT_SEEN_THIS_FRAME)
    if track.score < min_score:
        return Verdict(Reason.LOW_SCORE)
    box = track.box
    size = max(float(box[2]), float(box[3]))
    off = float(np.hypot(*(track.detection[:2] - box[:2])))
    turn = float(geometry.angle_difference(track.detection[4], box[4]))
    if off > cfg.max_centre_dev_frac * size or turn > cfg.max_angle_dev_rad:
        return Verdict(Reason.TRACK_DISAGREES)
    depth = np.asarray(depth)
    H, W = depth.shape
    if not (0 <= box[0] < W and 0 <= box[1] < H):
        return Verdict(Reason.OUTSIDE_IMAGE)
    at_centre = float(depth[int(box[1]), int(box[0])])
    if not (np.isfinite(at_centre) and at_centre > 0):
        return Verdict(Reason.DEPTH_INVALID)  # so the patch of to_base holds a valid reading too
    grasp = packet_lib.to_base(box, depth, K, T_base_cam, patch=cfg.depth_patch)
    lo, hi = np.asarray(cfg.workspace_min, np.float64), np.asarray(cfg.workspace_max, np.float64)
    if not (np.all(grasp.position >= lo) and np.all(grasp.position <= hi)):
        return Verdict(Reason.OUTSIDE_WORKSPACE)
    if (
        grasp.opening + 2 * cfg.finger_clearance_m > cfg.stroke_max_m
        or grasp.opening < cfg.stroke_min_m
    ):
        return Verdict(Reason.OUTSIDE_STROKE)
    return Verdict(Reason.RELEASED, grasp)


def tally(counts: Mapping[str, int], reasons: Iterable[Reason]) -> dict[str, int]:
    """``counts`` plus one per reason (keys are the reasons' string values, all present)."""
    out = {r.value: 0 for r in Reason} | dict(counts)
    for r in reasons:
        out[Reason(r).value] += 1
    return out
