"""Eq. 12 with per-location rotation weights (``model.rotation_weights = "spatial"``), 3 seeds.

Run it::

    make sweep SWEEP=eq12_spatial
    make sweep SWEEP=angle_bins      # its base: the first row there, the same seeds and recipe

Issue 17 asks for the paper's ω_k^(θ) (the weights of the K rotated kernels read from each
location's features) as the default if it measures at least as well as ``"global"`` (one ω per
block, folded into a single 3×3 kernel). One row: today's quickstart (every paper module on, the
angle from 36 bins) with ``"spatial"``, seeds 0, 1 and 2 trained as one vmapped program, each on
its own data order, at the quickstart's 1750 steps: equal steps, not equal wall time (the step
costs ~1.5x; README § Results, "Eq. 12 with per-location weights"). The base is ``angle_bins``'
binned row, the same overrides but this one, so it is not trained twice here.
"""

from __future__ import annotations

from experiments.sweeps import ablations, angle_bins

SEEDS = angle_bins.SEEDS


def get_sweep():
    return ablations.BASE, [
        {
            **ablations.switches(()),
            "model.angle_bins": angle_bins.ANGLE_BINS,
            "model.rotation_weights": "spatial",
            "seed": s,
        }
        for s in SEEDS
    ]
