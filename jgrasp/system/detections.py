"""One frame's detections as the online layer takes them in.

The predictor returns one dict per detection,
``{cx, cy, w, h, theta, cls, class_name, score}`` (original image pixels,
radians); :func:`from_dicts` takes exactly that (extra keys are ignored), so
this package does not import the predictor.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping

import numpy as np

from jgrasp.core import geometry


@dataclasses.dataclass(frozen=True)
class Detections:
    """``boxes [N, 5] float64`` (cx, cy, w, h px, θ rad wrapped to [-π/2, π/2)),
    ``cls [N] int64`` class index, ``score [N] float64`` in [0, 1]."""

    boxes: np.ndarray
    cls: np.ndarray
    score: np.ndarray

    def __post_init__(self):
        n = len(self.boxes)
        if self.boxes.shape != (n, 5) or self.cls.shape != (n,) or self.score.shape != (n,):
            raise ValueError(
                f"detections: boxes {self.boxes.shape}, cls {self.cls.shape}, "
                f"score {self.score.shape} do not agree"
            )

    def __len__(self) -> int:
        return len(self.boxes)


def make(boxes, cls, score, source: str = "<detections>") -> Detections:
    """Validated :class:`Detections` (degenerate rectangles raise, naming ``source``)."""
    boxes = np.array(boxes, np.float64).reshape(-1, 5)
    geometry.validate_grasps(
        boxes, source
    )  # raises on NaN or non-positive size; float32 copy unused
    boxes[:, 4] = geometry.wrap_angle(boxes[:, 4])
    score = np.asarray(score, np.float64).reshape(-1)
    bad = ~(np.isfinite(score) & (score >= 0) & (score <= 1))
    if bad.any():
        raise ValueError(
            f"{source}: detection {int(np.argmax(bad))} has score "
            f"{float(score[bad][0])}, not in [0, 1]"
        )
    return Detections(boxes, np.asarray(cls, np.int64).reshape(-1), score)


def from_dicts(items: Iterable[Mapping], source: str = "<detections>") -> Detections:
    """The predictor's per-detection dicts -> :class:`Detections`."""
    items = list(items)
    boxes = [[d["cx"], d["cy"], d["w"], d["h"], d["theta"]] for d in items]
    return make(
        np.asarray(boxes, np.float64).reshape(-1, 5),
        [int(d["cls"]) for d in items],
        [float(d["score"]) for d in items],
        source,
    )


def empty() -> Detections:
    return Detections(np.zeros((0, 5)), np.zeros(0, np.int64), np.zeros(0))
