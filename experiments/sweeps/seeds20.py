"""The paper's "average of 20 repeated experiments": the paper set-up with seeds 0..19.

Run it::

    make sweep SWEEP=seeds20

All 20 runs differ only in ``seed``, so they train together: one program, the
step vmapped over 20 replicas, one compile; each replica's seed drives its
initialisation, its in-step randomness and its own data order and augmentation
(``config.train.replica_data``, per replica by default: the input pipeline then
makes 20 batches per step; ``train.replica_data = "shared"`` in the base config
feeds seed 0's stream to all). ``runs/sweeps/seeds20/results.csv`` has a row per seed and the
mean ± std over the 20, ``results.md`` the mean ± std row.
"""

from __future__ import annotations

BASE = "paper"
NUM_SEEDS = 20


def get_sweep():
    return BASE, [{"seed": s} for s in range(NUM_SEEDS)]
