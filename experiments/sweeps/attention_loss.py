"""Eq. 7's gate without its loss term: spatial attention on, L_att weighted 0 (λ5 = 0), 3 seeds.

Run it::

    make sweep SWEEP=attention_loss

``make sweep SWEEP=ablations`` and ``spatial_attention_seeds`` switch Eq. 7's spatial attention
and its L_att term off together, and that row scores above all modules on. This row keeps the
gate and drops only the term, so that the two can be told apart: compare it with those two rows
at seeds 0, 1 and 2 (same set-up, today's quickstart). λ5 is a replica field, so the three seeds
train as one vmapped program, each on its own data order.
"""

from __future__ import annotations

from experiments.sweeps import ablations

SEEDS = (0, 1, 2)


def get_sweep():
    return ablations.BASE, [
        {**ablations.switches(()), "loss.att_weight": 0.0, "seed": s} for s in SEEDS
    ]
