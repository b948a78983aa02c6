"""Three more seeds for the two rows of ``ablations`` that differ most: all on, and Eq. 7 off.

Run it::

    make sweep SWEEP=spatial_attention_seeds

In ``make sweep SWEEP=ablations`` (seeds 0, 1, 2) the row with Eq. 7's spatial attention and
its L_att term off scored the most above the base row, by about two of the base row's spreads,
while the base row was the lowest of the sweep. Seeds 3, 4 and 5 of the same two rows, on the
same set-up (today's quickstart), say whether that gap holds over six seeds per row. Each row
trains its three seeds as one vmapped program, each seed on its own data order, as in
``ablations``; the two rows change the network, so they run one after the other.
"""

from __future__ import annotations

from experiments.sweeps import ablations

SEEDS = (3, 4, 5)
ROWS = ((), ("spatial_attention",))


def get_sweep():
    return ablations.BASE, [{**ablations.switches(off), "seed": s} for off in ROWS for s in SEEDS]
