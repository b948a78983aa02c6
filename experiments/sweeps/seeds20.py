"""The paper's "average of 20 repeated experiments": the paper set-up with seeds 0..19.

Run it::

    make sweep SWEEP=seeds20

All 20 runs differ only in ``seed``, so they train together: one program, the
step vmapped over 20 replicas, one compile, one pass over the data (the data
order is seed 0's; each replica's seed drives its initialisation and in-step
randomness). ``runs/sweeps/seeds20/results.csv`` has a row per seed and the
mean ± std over the 20.
"""

from __future__ import annotations

BASE = "paper"
NUM_SEEDS = 20


def get_sweep():
    return BASE, [{"seed": s} for s in range(NUM_SEEDS)]
