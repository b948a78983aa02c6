"""Heavier localisation terms on the quickstart: L_box (λ3) or L_ang (λ4) at 3x, 3 seeds each.

Run it::

    make sweep SWEEP=loss_weights

The quickstart's errors are mostly localisation: with its poorly placed detections fixed by
an oracle its test mAP@0.5 would gain ~30 points (README § Results). Rows: ``loss.box_weight``
(λ3, centre + size) 3.0 instead of 1.0, and ``loss.angle_weight`` (λ4) 3.0 instead of 1.0. Loss
weights do not change shapes, so all six runs train together as one vmapped program, each seed
on its own data order. The shipped recipe is the 320 px row of ``make sweep SWEEP=input_size``
(the same configuration and seeds, trained as a 3-replica group) and is not repeated here.

Every row trains and is scored on the labels of its README table, ``jgrasp-synth-2``
(``experiments.sweeps.SYNTH2_DATA``: its own data folder, made on first use).
"""

from __future__ import annotations

from experiments.sweeps import QUICKSTART_1000_STEPS, SYNTH2_DATA

SEEDS = (0, 1, 2)
SWITCHES = ({"loss.box_weight": 3.0}, {"loss.angle_weight": 3.0})


def get_sweep():
    return "quickstart", [
        {**QUICKSTART_1000_STEPS, **SYNTH2_DATA, **switch, "seed": s}
        for switch in SWITCHES
        for s in SEEDS
    ]
