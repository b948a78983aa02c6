"""The object-centre term and one grasp per object on the quickstart, 3 seeds each.

Run it::

    make sweep SWEEP=object_centres

Rows: the quickstart without the term and without grouping (``BEFORE_OBJECT_CENTRES``, what it
was before), and the quickstart as shipped (λ6 = ``loss.object_centre_weight`` 0.25,
``eval.group_radius`` 0.5). README § Results "One grasp per object" measured the grouping on one
checkpoint (+3.8 points of test mAP@0.5) and the term against a run without it on one seed each
(rectangle and simulated top-1 lower with it); this sweep is the three-seed comparison of the
whole change, which that section asks for. The rows differ in an evaluation field, so they train
as two vmapped groups of three replicas, each seed on its own data order.
"""

from __future__ import annotations

from experiments.sweeps import BEFORE_ANGLE_BINS, BEFORE_OBJECT_CENTRES, SYNTH6_1200

SEEDS = (0, 1, 2)
ROWS = (BEFORE_OBJECT_CENTRES, {})


def get_sweep():
    # The quickstart of its README section's time: the regressed angle, the labels and decoding
    # before today's (experiments.sweeps.SYNTH6_1200).
    return "quickstart", [
        {**BEFORE_ANGLE_BINS, **SYNTH6_1200, **row, "seed": s} for row in ROWS for s in SEEDS
    ]
