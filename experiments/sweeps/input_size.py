"""The network's input side, 320 px (as rendered) and 448 px (upsampled), 3 seeds each.

Run it::

    make sweep SWEEP=input_size

The quickstart's scenes are rendered at 320 px, where a grasp rectangle is ~11 px by ~30 px and
a centre error of 1.6 px already costs a quarter of its IoU. Letterboxing them to 448 px adds no
detail but makes the stride-8 grid 1.4x finer on the objects. Training keeps its 192 px crops
(``data.train_crop``), so 80 % of the steps cost the same, and the whole-frame tail and
evaluation cost ~2x. Rows run one after another (the input shape differs); the seeds of a row
train together in one vmapped program, each on its own data order.

Every row trains and is scored on the labels of its README table, ``jgrasp-synth-2``
(``experiments.sweeps.SYNTH2_DATA``: its own data folder, made on first use).
"""

from __future__ import annotations

import itertools

from experiments.sweeps import QUICKSTART_1000_STEPS, SYNTH2_DATA

SIZES = (320, 448)
SEEDS = (0, 1, 2)


def get_sweep():
    return "quickstart", [
        {**QUICKSTART_1000_STEPS, **SYNTH2_DATA, "data.image_size": size, "seed": s}
        for size, s in itertools.product(SIZES, SEEDS)
    ]
