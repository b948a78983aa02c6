"""The angle from 36 bins of 2θ (``model.angle_bins``) instead of the regressed vector, 3 seeds.

Run it::

    make sweep SWEEP=angle_bins

On today's quickstart the detections with the largest angle errors are those whose regressed
``(sin 2θ, cos 2θ)`` is shortest (README § Results, "Angle bins"): the vector learns a mean of
the closing directions a part allows. The first row adds a head of 36 angle-bin logits (5° of θ
each, a cross-entropy against a circular Gaussian of one bin, ``loss.angle_bin_*``) and decodes
the angle from their mode (the quickstart's default since); the second is the base without bins
(the ablation's base row, retrained beside it: the ablation's own ran on another CPU, whose
rounding makes other trajectories). Every module on, seeds 0, 1 and 2; each row's three seeds
train as one vmapped program, each on its own data order.
"""

from __future__ import annotations

from experiments.sweeps import ablations

SEEDS = (0, 1, 2)
ANGLE_BINS = 36


def get_sweep():
    # Bins first (the row this sweep is about), then the regressed angle of the ablation's base.
    return ablations.BASE, [
        {**ablations.switches(()), "model.angle_bins": bins, "seed": s}
        for bins in (ANGLE_BINS, 0)
        for s in SEEDS
    ]
