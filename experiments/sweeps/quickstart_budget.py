"""The quickstart's schedule at the wall time it had before the faster step, 3 seeds.

Run it::

    make sweep SWEEP=quickstart_budget

Issue 15's kernels made the quickstart's 1000 steps ~1.45x faster (8 min 23 s of training for
the commit before it, 5 min 47 s after, README § Train step). The rows spend that time again on
learning: the 1000 steps it had (800 on 192 px crops, 200 on whole frames), 1750 steps at the
same crop share (its default since this sweep), and 1950 steps with 90 % of them on crops (a
crop step costs ~0.47x a whole-frame one). The step counts are sized from the logged step times
(~0.22 s per crop step, ~0.47 s per whole-frame step, ~30 s of validation and checkpoints) to
about the old 8 min 23 s; the seeds of a row train together in one vmapped program, each on its
own data order, so a row's wall time here is not a single run's: README § Results has the single
run's, measured with ``make train EXP=quickstart``. The rows keep the loss of then (Eq. 13 alone,
``QUICKSTART_EQ13_LOSS``; the ProbIoU terms are the quickstart's default since ``iou_terms``).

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
    {"train.steps": 1000},
    {},  # 1750 steps: the quickstart's default since this sweep
    {"train.steps": 1950, "data.train_crop_fraction": 0.9},
)


def get_sweep():
    return "quickstart", [
        {
            **QUICKSTART_EQ13_LOSS,
            **BEFORE_OBJECT_CENTRES,
            **BEFORE_ANGLE_BINS,
            **SYNTH3_DATA,
            **row,
            "seed": s,
        }
        for row in ROWS
        for s in SEEDS
    ]
