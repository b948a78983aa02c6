"""Labels every 4 mm along a part (``scenes.grasp_positions = "spaced"``) instead of a fixed count
per part, 3 seeds.

Run it::

    make sweep SWEEP=label_spacing
    make sweep SWEEP=angle_bins      # its base: the first row there, the same seeds and recipe

On today's quickstart the matched detections' largest error is their centre along the jaws,
which on a grasp across a bar is along the bar (README § Results, "Labels every 4 mm"): made
exact it alone would lift the mean IoU from 0.71 to 0.78, and it grows with the distance between
a part's neighbouring labels (7 per grasp box of a one-box part, so 3 px apart at the median and
up to 10 px on long parts), a quarter of it at the median, as a rectangle placed anywhere between
two labels would be.
One row: today's quickstart on the same 1200 scenes, whose labels lie every
:data:`SPACING_M` along each part (a dataset of its own, :data:`DATA`), seeds 0, 1 and 2 as one
vmapped program, each on its own data order, trained and scored on those labels. The base is
``angle_bins``' binned row, trained and scored on the labels of then
(``experiments.sweeps.SYNTH6_1200``), so it is not trained twice here.
"""

from __future__ import annotations

from experiments.sweeps import ablations, angle_bins

SEEDS = angle_bins.SEEDS
SPACING_M = 0.004
# The same scenes with the other labels, in a folder of their own (made on first use).
DATA = {
    "scenes.grasp_positions": "spaced",
    "scenes.grasp_spacing_m": SPACING_M,
    "data.root": "data/quickstart_spaced",
}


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
