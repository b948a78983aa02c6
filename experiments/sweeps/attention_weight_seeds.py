"""Seeds 3, 4 and 5 of ``attention_weight``: Eq. 7's L_att at λ5 = 0.05 instead of 0.25.

Run it::

    make sweep SWEEP=attention_weight_seeds

``make sweep SWEEP=attention_weight`` (seeds 0, 1, 2) scored above the default λ5 = 0.25 by
about two points of mAP@0.5, as λ5 = 0 did, but with a spread that three seeds cannot tell from
the base row's. These three seeds make six, the count the base row has (``ablations`` and
``spatial_attention_seeds``). A file of its own: the runs of one program are named by a digest of
all its runs, so adding seeds to ``attention_weight`` would train its three finished ones again.
"""

from __future__ import annotations

from experiments.sweeps import ablations, attention_weight

SEEDS = (3, 4, 5)


def get_sweep():
    return ablations.BASE, [
        {**ablations.switches(()), "loss.att_weight": attention_weight.ATT_WEIGHT, "seed": s}
        for s in SEEDS
    ]
