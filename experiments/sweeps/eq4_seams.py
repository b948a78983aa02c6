"""Eq. 4 in the attention target, on and off, 3 seeds each on the quickstart set-up.

Run it::

    make sweep SWEEP=eq4_seams

Rows: the quickstart as shipped (``data.targets.att_seam_px = 0``: Eq. 4 unused) and with the
seams between adjacent objects lowered in L_att's target (``att_seam_px = 4`` input pixels,
``data_pipeline.targets.attention_target``). The setting is a data one, so the two rows run one
after another; the seeds of a row train together in one vmapped program, each on its own data
order.

Every row trains and is scored on the labels of its README table, ``jgrasp-synth-2``
(``experiments.sweeps.SYNTH2_DATA``: its own data folder, made on first use).
"""

from __future__ import annotations

import itertools

from experiments.sweeps import QUICKSTART_1000_STEPS, SYNTH2_DATA

SEAM_PX = (0, 4)
SEEDS = (0, 1, 2)


def get_sweep():
    return "quickstart", [
        {**QUICKSTART_1000_STEPS, **SYNTH2_DATA, "data.targets.att_seam_px": px, "seed": s}
        for px, s in itertools.product(SEAM_PX, SEEDS)
    ]
