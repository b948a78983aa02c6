"""Irregular parts also labelled across the directions near their outline's minimum width
(``scenes.closing_step_deg``), 3 seeds.

Run it::

    make sweep SWEEP=round_closings

A blob's labels close its jaws across the minimum width of its top-down outline (and across
the perpendicular where the outline is near-square), while a round blob holds across any
direction: a detector that picks another one matches no label (README § Results, "Near-round
blobs"). The first row labels the same 1200 scenes every :data:`STEP_DEG` degrees from the
minimum-width direction wherever the outline is at most ``labels.SQUARE_RATIO`` times as wide (a
dataset of its own, :data:`DATA`), trained and scored on those labels; the second is the
quickstart of then (the labels without the added closings,
``experiments.sweeps.SPACED_SURFACE_1200``, since ``closing_step_deg`` 15 is the default)
retrained beside it on the same CPU. Seeds 0, 1 and 2 of a row as one vmapped
program, each on its own data order.
"""

from __future__ import annotations

from experiments.sweeps import SPACED_SURFACE_1200, angle_bins

SEEDS = angle_bins.SEEDS
STEP_DEG = 15.0
# The same scenes with the added labels, in a folder of their own (made on first use).
DATA = {"scenes.closing_step_deg": STEP_DEG, "data.root": "data/quickstart_closings15"}


def get_sweep():
    return "quickstart", [
        *({**DATA, "seed": s} for s in SEEDS),
        *({**SPACED_SURFACE_1200, "seed": s} for s in SEEDS),
    ]
