"""Piles listed twice in every train epoch (``data.scenario_repeats.mixed_stacking = 2``), 3 seeds.

Run it::

    make sweep SWEEP=pile_repeats

The dense piles of ``mixed_stacking`` are the scenario the detector finds worst (README § Results,
"Why mixed_stacking lags"), and a quarter of the training images. This row trains the quickstart
on the labels of :mod:`experiments.sweeps.round_closings` (its first row, the base here: the same
data, code path and seeds; all factors 1 is that run's data order bit for bit) with each pile scene
listed twice per epoch (two in five training images are piles), at the same step count. Seeds 0,
1 and 2 as one vmapped program, each on its own data order.
"""

from __future__ import annotations

from experiments.sweeps import round_closings

SEEDS = round_closings.SEEDS
PILES_TWICE = {"data.scenario_repeats.mixed_stacking": 2}


def get_sweep():
    return "quickstart", [{**round_closings.DATA, **PILES_TWICE, "seed": s} for s in SEEDS]
