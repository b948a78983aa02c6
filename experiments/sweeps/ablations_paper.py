"""The ablation table at the paper's set-up (experiments/paper.py); see ablations.py.

Run it::

    make sweep SWEEP=ablations_paper
"""

from __future__ import annotations

from experiments.sweeps import ablations


def get_sweep():
    return ablations.get_sweep(base="paper", seeds=(0,))
