"""Rotation and zoom switched off on the whole-frame batches, and everywhere; 3 seeds each.

Run it::

    make sweep SWEEP=whole_frame_geometry
    make sweep SWEEP=surface_labels          # its base: the quickstart of then, the same seeds

The quickstart trains its last 350 steps on whole frames, augmented as the crops before them: a
rotation by any angle, a zoom of 0.75-1.25 and a shift, then the flips. Its test frames are
neither rotated nor zoomed: the camera's own perspective and scale. Detectors usually switch
their strongest augmentation off for the last epochs (Ultralytics' ``close_mosaic``). The first
row keeps only the flips (colour and depth noise stay) on those 350 steps
(``data.augment.whole_frame_geometry = "flips"``); the second draws no rotation, zoom or shift
for any batch, crops included (``rotation_prob = scale_prob = 0``): whether the geometry helps at
all at this budget. Seeds 0, 1 and 2 of a row as one vmapped program, each on its own data order.
"""

from __future__ import annotations

from experiments.sweeps import SPACED_SURFACE_1200, angle_bins

SEEDS = angle_bins.SEEDS
ROWS = (
    {"data.augment.whole_frame_geometry": "flips"},
    {"data.augment.rotation_prob": 0.0, "data.augment.scale_prob": 0.0},
)


def get_sweep():
    return "quickstart", [{**SPACED_SURFACE_1200, **row, "seed": s} for row in ROWS for s in SEEDS]
