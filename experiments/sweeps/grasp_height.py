"""Grasp candidates planned on the part's top surface (``scenes.grasp_height = "surface"``)
instead of its grasp box's highest point, 3 seeds.

Run it::

    make sweep SWEEP=grasp_height
    make sweep SWEEP=angle_bins      # its base: the first row there, the same seeds and recipe

Every dataset so far planned all candidates of a grasp box at the box's highest point. On a
tilted part, a plate or a shaft leaning on another in ``mixed_stacking``'s pile, the lower
candidates then lie centimetres above the part, the sensor depth reads their centre back
2-3 cm lower, and the pose check (``labels.MAX_Z_ERROR_M``, 15 mm) drops them: the pile's plates
keep one label at the median, the other scenarios' seven (README § Long CPU experiment, "Why
mixed_stacking lags"). One row: today's quickstart on the same 1200 scenes labelled with
candidates on the surface (a dataset of its own, :data:`DATA`), seeds 0, 1 and 2 as one vmapped
program, each on its own data order, trained and scored on those labels. The base is
``angle_bins``' binned row, trained and scored on the labels of then
(``experiments.sweeps.SYNTH6_1200``), so it is not trained twice here.
"""

from __future__ import annotations

from experiments.sweeps import ablations, angle_bins

SEEDS = angle_bins.SEEDS
# The same scenes with the other labels, in a folder of their own (made on first use).
DATA = {"scenes.grasp_height": "surface", "data.root": "data/quickstart_surface"}


def get_sweep():
    return ablations.BASE, [
        {
            **ablations.switches(()),
            "model.angle_bins": angle_bins.ANGLE_BINS,
            **DATA,
            "seed": s,
        }
        for s in SEEDS
    ]
