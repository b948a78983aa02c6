"""The generator's own labels as detections: the closed loop with perfect perception.

An upper bound for the task success of a model in the synthetic cell
(:class:`~jgrasp.system.sources.SyntheticCell` with ``cell.truth`` on), and a way
to test the loop without a trained network. :class:`TruthTap` wraps the cell as
the source and keeps the labels of the last frames by frame name, which is what
the runner passes to ``predict`` as ``name``; :class:`OraclePredictor` answers
with each visible part's best label.
"""

from __future__ import annotations

import collections

import numpy as np

from data_pipeline.vocabulary import PART_CLASSES
from jgrasp.export.predictor import Detections


class TruthTap:
    """A :class:`~jgrasp.system.sources.SyntheticCell` (``cell.truth`` on) as a source.

    The source keeps the labels of its last ``keep`` frames by frame name (and ``frames``: the
    id, parts left and scene of each).
    """

    def __init__(self, cell, keep: int = 64):
        self.cell, self.truth = cell, collections.OrderedDict()
        self.keep = keep
        self.frames = []

    def read(self, now):
        f = self.cell.read(now)
        if f is not None:
            self.truth[f.name] = f.extras["truth"]
            self.frames.append(
                {"frame_id": f.frame_id, "parts": f.extras["parts"], "scene": f.extras["scene"]}
            )
            while len(self.truth) > self.keep:
                self.truth.popitem(last=False)
        return f

    def close(self):
        self.cell.close()


class OraclePredictor:
    """The best generator label of each visible part of the frame, score 0.9 (module docstring)."""

    def __init__(self, tap: TruthTap):
        self.tap = tap

    def predict(self, rgb, depth, name=""):
        t = self.tap.truth[name]
        best = {}
        for i, obj in enumerate(t["object"]):
            if obj not in best or t["quality"][i] > t["quality"][best[obj]]:
                best[obj] = i
        idx = np.array(sorted(best.values()), np.int64)
        g = (
            np.asarray(t["grasps"], np.float64).reshape(-1, 5)[idx]
            if len(idx)
            else np.zeros((0, 5))
        )
        cls = t["cls"][idx] if len(idx) else np.zeros(0, np.int64)
        return Detections(g, cls, np.full(len(idx), 0.9), PART_CLASSES)
