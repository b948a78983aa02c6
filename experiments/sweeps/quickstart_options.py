"""Two options on today's quickstart (1750 steps, ProbIoU terms), 3 seeds each.

Run it::

    make sweep SWEEP=quickstart_options

Rows: the quickstart as shipped; a peak learning rate of 3e-3 instead of 2e-3 (chosen at 400
steps, README § Results; the train split scores no better than test, so the model underfits
and a larger step may pay); Eq. 12 with per-location rotation weights (``model.rotation_weights
= "spatial"``, the paper's ω_k^(θ)), which issue 17 asks to make the default if it measures at
least as well as ``"global"``. The first two rows differ only in the learning rate, a replica
field, so their six replicas train together in one vmapped program (each seed on its own data
order); the third changes the parameters and trains after them.

Every row trains and is scored on the labels of its README table, ``jgrasp-synth-3``
(``experiments.sweeps.SYNTH3_DATA``: its own data folder, made on first use), without the
object-centre term and one-grasp-per-object decoding of later (``BEFORE_OBJECT_CENTRES``).
"""

from __future__ import annotations

from experiments.sweeps import BEFORE_ANGLE_BINS, BEFORE_OBJECT_CENTRES, SYNTH3_DATA

SEEDS = (0, 1, 2)
ROWS = (
    {},
    {"optim.lr": 3e-3},
    {"model.rotation_weights": "spatial"},
)


def get_sweep():
    return "quickstart", [
        {**BEFORE_OBJECT_CENTRES, **BEFORE_ANGLE_BINS, **SYNTH3_DATA, **row, "seed": s}
        for row in ROWS
        for s in SEEDS
    ]
