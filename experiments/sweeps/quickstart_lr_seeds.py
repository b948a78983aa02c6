"""Learning rate × seed on the quickstart set-up: 3 lr × 4 seeds = 12 runs in ONE vmapped program.

Run it::

    make sweep SWEEP=quickstart_lr_seeds

``results.csv``: a row per run, and mean ± std over the 4 seeds of each lr; ``results.md``: a row
per lr (3e-3, 1e-3, 3e-4 around the quickstart's own 2e-3), mean ± std over its seeds.
"""

from __future__ import annotations

import itertools

LRS = (3e-3, 1e-3, 3e-4)
SEEDS = (0, 1, 2, 3)


def get_sweep():
    return "quickstart", [{"optim.lr": lr, "seed": s} for lr, s in itertools.product(LRS, SEEDS)]
