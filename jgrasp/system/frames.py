"""One RGB-D frame as a source hands it to the stream runner.

A source is anything with ``read(now) -> SensorFrame | None`` (``None``: it has
no more frames) and ``close()``; ``now`` is the runner's clock (s), which the
source stamps on the frame as its capture time unless it has a recorded one.
A source that also executes packets (the synthetic cell) is an executor too
(:mod:`jgrasp.system.runner`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class SensorFrame:
    """``rgb [H, W, 3] uint8``; ``depth [H, W] float32`` m along the optical axis (0 or NaN =
    no reading); ``K [3, 3]`` px; ``T_base_cam [4, 4]`` camera -> base, m; ``timestamp`` s
    (capture time on the runner's clock); ``frame_id`` unique per source and increasing;
    ``source_id`` the camera it comes from; ``name`` what error messages call it (a file);
    ``extras`` what a source adds for its own use (the synthetic cell's ground truth)."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_base_cam: np.ndarray
    timestamp: float
    frame_id: int
    source_id: str = "cam0"
    name: str = ""
    extras: Mapping[str, Any] = dataclasses.field(default_factory=dict)


def check_frame(f: SensorFrame) -> None:
    """Raises ``ValueError`` naming the frame when its shapes or types do not fit.

    The shapes and types are those :class:`SensorFrame` documents.
    """
    name = f.name or f"{f.source_id} frame {f.frame_id}"
    rgb, depth = np.asarray(f.rgb), np.asarray(f.depth)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(
            f"{name}: expected an RGB image [H, W, 3] uint8, got {rgb.dtype} {rgb.shape}"
        )
    if depth.shape != rgb.shape[:2]:
        raise ValueError(
            f"{name}: depth is {depth.shape}, the image {rgb.shape[:2]}: they must match"
        )
    if np.shape(f.K) != (3, 3) or np.shape(f.T_base_cam) != (4, 4):
        raise ValueError(
            f"{name}: K must be [3, 3] and T_base_cam [4, 4], got {np.shape(f.K)} and "
            f"{np.shape(f.T_base_cam)}"
        )
    if not (np.isfinite(f.K).all() and np.isfinite(f.T_base_cam).all()):
        raise ValueError(f"{name}: K or T_base_cam holds NaN or inf")
