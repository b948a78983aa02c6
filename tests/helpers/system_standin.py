"""Stand-ins for the stream-runner tests: a flat-table camera, fixed-detection and oracle
predictors, and executors that answer every packet the same way.

The predictor is not what these tests are about (the Predictor has its own), so
they use objects with the same ``predict(rgb, depth, name)`` method returning
:class:`jgrasp.export.predictor.Detections`, the Predictor's own result type.
"""

from __future__ import annotations

import time

import numpy as np

from data_pipeline.vocabulary import PART_CLASSES
from jgrasp.export.predictor import Detections
from jgrasp.system.frames import SensorFrame
from jgrasp.system.oracle import OraclePredictor, TruthTap  # noqa: F401 - re-exported for the tests

SIZE = 64
HEIGHT_M = 0.6  # camera height above the table top (z = 0)
FOCAL_PX = 80.0


def camera():
    """``(K, T_base_cam)``: straight down from ``HEIGHT_M`` above the base origin, image ``x`` along
    base ``+x`` (so image ``y`` down is base ``-y``; camera z is base ``-z``)."""
    K = np.array([[FOCAL_PX, 0, SIZE / 2], [0, FOCAL_PX, SIZE / 2], [0, 0, 1]], np.float64)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, HEIGHT_M]
    return K, T


def pixel_to_table(u: float, v: float) -> np.ndarray:
    """Hand-worked: pixel ``(u, v)`` on the table seen by :func:`camera` -> base point (m)."""
    x = (u - SIZE / 2) / FOCAL_PX * HEIGHT_M
    y = (v - SIZE / 2) / FOCAL_PX * HEIGHT_M
    return np.array([x, -y, 0.0])


class TableSource:
    """``n`` frames of a flat table (depth ``HEIGHT_M``) seen by :func:`camera`; ``hole(k)`` says
    which frames have a depth hole (NaN) around ``hole_at`` (px)."""

    def __init__(self, n: int, hole=lambda k: False, hole_at=(40.0, 24.0), source_id: str = "cam0"):
        self.n, self.hole, self.hole_at, self.source_id = n, hole, hole_at, source_id
        self.k = 0
        self.closed = False
        self.K, self.T = camera()

    def read(self, now):
        if self.k >= self.n:
            return None
        k = self.k
        self.k += 1
        depth = np.full((SIZE, SIZE), HEIGHT_M, np.float32)
        if self.hole(k):
            u, v = (int(c) for c in self.hole_at)
            depth[v - 4 : v + 5, u - 4 : u + 5] = np.nan
        rgb = np.full((SIZE, SIZE, 3), 128, np.uint8)
        return SensorFrame(
            rgb=rgb,
            depth=depth,
            K=self.K,
            T_base_cam=self.T,
            timestamp=float(now),
            frame_id=k,
            source_id=self.source_id,
            name=f"table frame {k}",
        )

    def close(self):
        self.closed = True


class FixedPredictor:
    """Always the same detections; ``extra_on_first``: one more, only on the first call (a one-frame
    false positive); ``sleep_s``: a fixed inference time."""

    def __init__(self, grasps, cls, score, extra_on_first=None, sleep_s: float = 0.0):
        self.grasps = np.asarray(grasps, np.float64).reshape(-1, 5)
        self.cls, self.score = np.asarray(cls, np.int64), np.asarray(score, np.float64)
        self.extra, self.sleep_s, self.calls = extra_on_first, sleep_s, 0

    def predict(self, rgb, depth, name=""):
        if self.sleep_s:
            time.sleep(self.sleep_s)
        g, c, s = self.grasps, self.cls, self.score
        if self.extra is not None and self.calls == 0:
            g = np.concatenate([g, np.asarray(self.extra, np.float64).reshape(1, 5)])
            c, s = np.append(c, 1), np.append(s, 0.95)
        self.calls += 1
        return Detections(g, c, s, PART_CLASSES)


class AnswerAll:
    """An executor answering every published packet with ``result`` at the next poll."""

    def __init__(self, result: str):
        self.result, self.pending, self.published = result, [], []

    def publish(self, packets, frame):
        self.published.extend(packets)
        self.pending += [
            {
                "track_id": p.track_id,
                "frame_id": p.frame_id,
                "source_id": frame.source_id,
                "result": self.result,
            }
            for p in packets
        ]

    def poll_feedback(self):
        out, self.pending = self.pending, []
        return out
