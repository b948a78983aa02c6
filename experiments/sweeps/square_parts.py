"""Near-square parts on the quickstart: their labels and the alternative targets, 3 seeds each.

Run it::

    make sweep SWEEP=square_parts

Rows: the labels of then (``jgrasp-synth-6``: a near-square part's jaws close across either side)
with the single target the claim priority keeps, those labels with ``loss.alternative_targets``
(each positive regressed towards whichever of its cell's two directions the prediction is closer
to), and the labels before (``jgrasp-synth-5``: across the shorter side only, in
``data/quickstart_synth5``), all on the 300 scenes of their time (``data/quickstart_300`` holds
those labels of them). README § Results "Near-square parts" measured the first two rows as single
runs, three seeds each, and scored one checkpoint per label set on both; this sweep is the same
comparison as vmapped replicas, with the older labels beside them. The last row scores on its own
labels, so it differs from the first by benchmark and detector together. The rows differ in data or
in a loss switch, so they train as three vmapped groups of three replicas, each seed on its own
data order.
"""

from __future__ import annotations

from experiments.sweeps import BEFORE_ANGLE_BINS, QUICKSTART_300_SCENES

SEEDS = (0, 1, 2)
# The 300 scenes the README's single runs trained on, before the quickstart's 1200.
SYNTH6_DATA = {**QUICKSTART_300_SCENES, "data.root": "data/quickstart_300"}
SYNTH5_DATA = {
    **QUICKSTART_300_SCENES,
    "scenes.square_closing": "shorter",
    "data.root": "data/quickstart_synth5",
}
ROWS = (
    {**SYNTH6_DATA, "loss.alternative_targets": False},
    {**SYNTH6_DATA, "loss.alternative_targets": True, "data.targets.alternatives": True},
    {**SYNTH5_DATA, "loss.alternative_targets": False},
)


def get_sweep():
    return "quickstart", [{**BEFORE_ANGLE_BINS, **row, "seed": s} for row in ROWS for s in SEEDS]
