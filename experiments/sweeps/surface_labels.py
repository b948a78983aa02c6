"""The quickstart on the labels planned on the part's surface, every 4 mm, 3 seeds.

Run it::

    make sweep SWEEP=surface_labels
    make sweep SWEEP=angle_bins        # its base: the first row there, on the labels before

Since this sweep the quickstart's scenes are labelled with ``scenes.grasp_positions = "spaced"``
(a candidate every ``scenes.grasp_spacing_m`` along a part, where the labels before put a fixed
count per grasp box) and ``scenes.grasp_height = "surface"`` (each candidate planned on the part's
top face above it, where the labels before planned all at the grasp box's highest point, which
the pose check dropped on tilted parts). ``make sweep SWEEP=label_spacing`` and ``make sweep
SWEEP=grasp_height`` measured each change alone against ``angle_bins``' binned row; this one row
is the quickstart as shipped then with both (in a data folder of its own since the round closings
became the default: ``experiments.sweeps.SPACED_SURFACE_1200``), seeds 0, 1
and 2 as one vmapped program, each on its own data order. The base is ``angle_bins``' binned
row, trained and scored on the labels before (``experiments.sweeps.SYNTH6_1200``).
"""

from __future__ import annotations

from experiments.sweeps import SPACED_SURFACE_1200, angle_bins

SEEDS = angle_bins.SEEDS


def get_sweep():
    return "quickstart", [{**SPACED_SURFACE_1200, "seed": s} for s in SEEDS]
