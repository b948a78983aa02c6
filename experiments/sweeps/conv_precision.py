"""The quickstart with its convolutions on bfloat16 operands (``model.conv_precision``), 3 seeds.

Run it::

    make sweep SWEEP=conv_precision

``"bfloat16"`` rounds each convolution's float32 operands (and, in the backward, its output
gradient) to bfloat16 and accumulates in float32: what oneDNN's bfloat16 kernels run on a CPU
with bfloat16 units (AVX512-BF16, AMX-BF16), where the step is faster (README § Train step).
Whether the rounding costs detection quality at the quickstart's budget: the first row rounds,
the second is the float32 quickstart (what its ``"auto"`` picks on a CPU without bfloat16
multipliers) retrained beside it on the same CPU (the rounding of another CPU makes other
trajectories). Seeds 0, 1 and 2 of a row as one vmapped program, each on
its own data order, on the labels of its table (before the near-round closings:
``experiments.sweeps.SPACED_SURFACE_1200``).
"""

from __future__ import annotations

from experiments.sweeps import SPACED_SURFACE_1200, angle_bins

SEEDS = angle_bins.SEEDS
PRECISIONS = ("bfloat16", "float32")


def get_sweep():
    return "quickstart", [
        {**SPACED_SURFACE_1200, "model.conv_precision": precision, "seed": s}
        for precision in PRECISIONS
        for s in SEEDS
    ]
