"""Tests and smoke checks: 2 seeds × 2 loss weights vmapped together, plus one shape-changing run.

Run it::

    make sweep SWEEP=tiny_sweep
"""

from __future__ import annotations

import itertools


def get_sweep():
    together = [{"seed": s, "loss.att_weight": w} for s, w in itertools.product((0, 1), (0.1, 0.5))]
    alone = [{"seed": 0, "model.rotation_aggregation": False}]
    return "tiny", together + alone
