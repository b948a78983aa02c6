"""Where the labelled grasps lie along a part: evenly spaced (today) or at random (before), 3 seeds.

Run it::

    make sweep SWEEP=grasp_positions

``config.scenes.grasp_positions`` (:func:`data_pipeline.synth.labels.along_positions`): the
same 300 quickstart scenes, the same images, labelled with candidates evenly spaced along each
part (``data/quickstart_synth3``, ``jgrasp-synth-3``) or drawn at random positions along it
(``data/quickstart_synth2``, ``jgrasp-synth-2``, made on first use). Each row is scored on its own
labels, so the rows measure two benchmarks as much as two detectors: the point is whether the
detector can learn where the labels are. The middle row keeps only each object's best-scoring
grasp as an objectness positive (``data.targets.grasps_per_object = 1``), which on evenly spaced
labels is usually the middle one. Rows run one after another (their data differ); the seeds of
a row train together in one vmapped program, each on its own data order. Both datasets have the
box openings of mesh parts of their time (``experiments.sweeps.SYNTH3_DATA``, ``SYNTH2_DATA``).
"""

from __future__ import annotations

from experiments.sweeps import QUICKSTART_1000_STEPS, SYNTH2_DATA, SYNTH3_DATA

SEEDS = (0, 1, 2)
ROWS = (
    SYNTH3_DATA,
    {**SYNTH3_DATA, "data.targets.grasps_per_object": 1},
    SYNTH2_DATA,
)


def get_sweep():
    return "quickstart", [
        {**QUICKSTART_1000_STEPS, **row, "seed": s} for row in ROWS for s in SEEDS
    ]
