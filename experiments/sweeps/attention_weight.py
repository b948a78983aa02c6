"""Eq. 7's L_att at a fifth of its default weight (λ5 = 0.05 instead of 0.25), 3 seeds.

Run it::

    make sweep SWEEP=attention_weight

``make sweep SWEEP=attention_loss`` weighted L_att by 0 and scored above the default λ5 = 0.25
at the same seeds. This row asks whether a small weight keeps that gain while the gate still
learns towards the grasp masks. Spatial attention on, every module on, seeds 0, 1 and 2 of
today's quickstart: compare it with the ablation's base row and with ``attention_loss``. λ5 is
a replica field, so the three seeds train as one vmapped program, each on its own data order.
"""

from __future__ import annotations

from experiments.sweeps import ablations

SEEDS = (0, 1, 2)
ATT_WEIGHT = 0.05


def get_sweep():
    return ablations.BASE, [
        {**ablations.switches(()), "loss.att_weight": ATT_WEIGHT, "seed": s} for s in SEEDS
    ]
