"""Every object of an image weighing the same in the positives (``data.targets.object_balance =
1``), 3 seeds.

Run it::

    make sweep SWEEP=object_balance

A part's positives grow with its count of labelled grasps: one labelled once claims 3 head
cells, one labelled every 4 mm along its length 8-12 (medians), so the parts with few valid
grasps (most of them in the piles, whose neighbours block the fingers) carry little of the loss,
and the detector finds them least (README § Results, "Parts with few labels"). This row trains
the quickstart on the labels of :mod:`experiments.sweeps.round_closings` (its first row, the base
here: the same data, code path and seeds) with each positive's weight scaled by ``n̄ / n_o``
(``data_pipeline.targets``, rule 5), at the same step count. Seeds 0, 1 and 2 as one vmapped
program, each on its own data order.
"""

from __future__ import annotations

from experiments.sweeps import round_closings

SEEDS = round_closings.SEEDS
BALANCED = {"data.targets.object_balance": 1.0}


def get_sweep():
    return "quickstart", [{**round_closings.DATA, **BALANCED, "seed": s} for s in SEEDS]
