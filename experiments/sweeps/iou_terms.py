"""The ProbIoU box term and objectness target on today's quickstart schedule, 3 seeds.

Run it::

    make sweep SWEEP=iou_terms

At the quickstart's 1000 steps the two IoU-aware options (``loss.box_iou = "probiou"``: the
Gaussian rotated-box term of ``jgrasp.train.box_gaussian`` beside Eq. 13's; ``loss.obj_target
= "probiou"``: objectness trained towards the predicted box's ProbIoU) gave +1.7 points of
mAP@0.5 inside the seed spread, and at ``cpu_long``'s 12,000 steps better geometry at the same
mAP@0.5 (README § Results). This sweep asks the same at the 1750 steps the quickstart trains
since ``make sweep SWEEP=quickstart_budget``. Loss options do not change shapes, but they are
not replica fields, so the rows run one after another; the seeds of a row train together in
one vmapped program, each on its own data order. Since this sweep the two options are the
quickstart's default, so the first row spells out the Eq. 13 loss it compared them with.

Every row trains and is scored on the labels of its README table, ``jgrasp-synth-3``
(``experiments.sweeps.SYNTH3_DATA``: its own data folder, made on first use), without the
object-centre term and one-grasp-per-object decoding of later (``BEFORE_OBJECT_CENTRES``).
"""

from __future__ import annotations

from experiments.sweeps import (
    BEFORE_ANGLE_BINS,
    BEFORE_OBJECT_CENTRES,
    QUICKSTART_EQ13_LOSS,
    SYNTH3_DATA,
)

SEEDS = (0, 1, 2)
ROWS = (
    QUICKSTART_EQ13_LOSS,  # the quickstart's loss when this sweep ran
    {},  # the ProbIoU terms: the quickstart's default since this sweep
)


def get_sweep():
    return "quickstart", [
        {**BEFORE_OBJECT_CENTRES, **BEFORE_ANGLE_BINS, **SYNTH3_DATA, **row, "seed": s}
        for row in ROWS
        for s in SEEDS
    ]
