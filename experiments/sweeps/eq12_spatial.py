"""Eq. 12 with per-location rotation weights (``model.rotation_weights = "spatial"``), 3 seeds.

Run it::

    make sweep SWEEP=eq12_spatial
    make sweep SWEEP=angle_bins      # its base: the first row there, the same seeds and recipe

Issue 17 asks for the paper's ω_k^(θ) (the weights of the K rotated kernels read from each
location's features) as the default if it measures at least as well as ``"global"`` (one ω per
block, folded into a single 3×3 kernel). Two rows, each today's quickstart (every paper module on,
the angle from 36 bins) with ``"spatial"``, seeds 0, 1 and 2 trained as one vmapped program, each
on its own data order:

* equal steps: the quickstart's 1750;
* equal wall time: :data:`EQUAL_TIME_STEPS`, the 1750 steps scaled by the two programs' logged
  step times (``metrics.jsonl`` medians, 3 replicas, this machine kind: ``"global"`` 0.87 s per
  crop step and 1.98 s per whole-frame step, ``"spatial"`` 1.38 s and 3.39 s, so 1.64x the
  quickstart's 1909 s, from the unrounded medians), with the same 80 % on crops and its own
  cosine schedule (README § Results discusses how fair that budget is).

The base is ``angle_bins``' binned row, the same overrides but these, so it is not trained twice.
"""

from __future__ import annotations

from experiments.sweeps import ablations, angle_bins

SEEDS = angle_bins.SEEDS
EQUAL_TIME_STEPS = 1070


def get_sweep():
    spatial = {
        **ablations.switches(()),
        "model.angle_bins": angle_bins.ANGLE_BINS,
        "model.rotation_weights": "spatial",
    }
    return ablations.BASE, [
        *({**spatial, "seed": s} for s in SEEDS),
        *({**spatial, "train.steps": EQUAL_TIME_STEPS, "seed": s} for s in SEEDS),
    ]
