"""The ablation table: every paper module switched off in turn, plus all off and all on.

Run it::

    make sweep SWEEP=ablations            # on the quickstart set-up (CPU-sized)
    make sweep SWEEP=ablations_paper      # the same table at the paper's set-up

Rows: ``full`` (all modules on), ``baseline`` (all off: the plain CSP detector;
second, so that a sweep cut short still says what the modules give together), then
one row per module off (Eq. 5 scale coding, Eq. 6 channel attention, Eq. 7 spatial
attention + its L_att term, Eq. 8 weighted fusion, Eq. 10 gradient enhancement,
Eq. 11 context compensation, Eq. 12 rotation aggregation). Each row changes the
network, so rows run one after another; the three seeds of one row (``SEEDS``) train
together in one vmapped program, each on its own data order
(``train.replica_data = "per_replica"``), so a row's mean ± std is over seeds that
really differ. Finished rows are skipped when the command is started again, so the
nine rows may be run over several sittings.
"""

from __future__ import annotations

import itertools

from experiments.sweeps import BEFORE_ANGLE_BINS, SYNTH6_1200
from jgrasp.model import config as model_config

BASE = "quickstart"
SEEDS = (0, 1, 2)

MODULES = model_config.PAPER_MODULES


def switches(off: tuple[str, ...], *, quickstart_data: bool = True) -> dict:
    """Overrides turning the modules in ``off`` off (and the rest on), with the head of the
    table's time (README § Results "Paper modules": before the angle bins) and, where
    ``quickstart_data``, the quickstart's labels and data folder of then (``SYNTH6_1200``)."""
    out = {f"model.{m}": m not in off for m in MODULES}
    # L_att needs the spatial-attention map: off with the module.
    out["loss.attention_loss"] = "spatial_attention" not in off
    out.update(BEFORE_ANGLE_BINS)
    if quickstart_data:
        out.update(SYNTH6_1200)
    return out


def rows() -> list[tuple[str, tuple[str, ...]]]:
    return [("full", ()), ("baseline", MODULES), *[(f"no_{m}", (m,)) for m in MODULES]]


def get_sweep(base: str = BASE, seeds=SEEDS):
    runs = [
        {**switches(off, quickstart_data=base == BASE), "seed": seed}
        for (_, off), seed in itertools.product(rows(), seeds)
    ]
    return base, runs
