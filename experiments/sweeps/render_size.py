"""Scenes rendered at 448 px instead of 320 (``scenes.image_size``), the network fed at that size.

Run it::

    make sweep SWEEP=render_size
    make sweep SWEEP=angle_bins      # its base: the first row there, the same seed and recipe

At 320 px a grasp rectangle is ~11 px by ~30 px, and the matched detections' centre and width
errors of about a pixel each cost the IoU most of what it is short of (README § Results, "Labels
every 4 mm"). Rendered at 448 px the same scenes (the same layouts, parts and camera, focal
length scaled with the side) give rectangles 1.4x larger in pixels: if the errors are set by the
feature grid and stay near a pixel, the IoU rises; if they scale with the rectangle, it does not.
Letterboxing a 320 px render to 448 (``make sweep SWEEP=input_size``) added pixels but no
information and measured the same as 320.

Rows, seed 0 each (the IoU's spread over seeds is ±0.001-0.004 on the quickstart, so one seed
tells an IoU gain of 0.01; mAP@0.5 spreads ±1 point): today's quickstart on the 448 px scenes
(:data:`DATA`, crops of :data:`CROP` px: the multiple of 32 nearest the share of the frame that
192 is of 320, 57 % against 60 %) at its 1750 steps, then at :data:`EQUAL_TIME_STEPS`, the
320 px run's wall time at the 448 px step's cost.
"""

from __future__ import annotations

from experiments.sweeps import ablations, angle_bins

SEEDS = (0,)
SIZE = 448
CROP = 256
# 1750 / 1.66: the equal-steps row's 1400 crop and 350 whole-frame steps at its logged median
# rates take 1.60-1.73x what the 320 px quickstart's take at the rates two runs of it alone on the
# same machine kind logged (README § Results, "Scenes rendered at 448 px").
EQUAL_TIME_STEPS = 1050
# The same 1200 scenes rendered at 448 px, in a folder of their own (made on first use).
DATA = {
    "scenes.image_size": SIZE,
    "data.image_size": SIZE,
    "data.train_crop": CROP,
    "data.root": "data/quickstart_448",
}


def get_sweep():
    return ablations.BASE, [
        {
            **ablations.switches(()),
            "model.angle_bins": angle_bins.ANGLE_BINS,
            **DATA,
            **({} if steps is None else {"train.steps": steps}),
            "seed": s,
        }
        for steps in (None, EQUAL_TIME_STEPS)
        for s in SEEDS
    ]
