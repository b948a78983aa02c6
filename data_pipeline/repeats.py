"""Scenario repeat factors: the train split's index list with each scene listed r times.

``config.data.scenario_repeats`` maps every scenario name (:data:`vocabulary.SCENARIOS`) to an
integer r >= 1: a train epoch lists each sample of that scenario r times, so with
``mixed_stacking = 2`` and the generator's even mix two in five training images are piles
instead of one in four. It is LVIS's repeat-factor sampling with the factor set per scenario
(the scene type the evaluation's Table 3 reports) instead of per class. The val and test splits
are never repeated, the repeated copies are shuffled with the rest and each draws its own
augmentation (grain's ``random_map`` seeds by stream position), and the step count of a run does
not change: the scenarios that are not repeated get fewer steps (``train.epochs``, where a run
sets it instead of ``train.steps``, still counts passes over the split as stored).

All factors 1 (the default) is the plain index list ``0 .. n-1``: the data order of a run
without the option, bit for bit, and nothing read.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from absl import logging

from data_pipeline import vocabulary
from data_pipeline.sample import SampleError
from jgrasp.core.errors import ConfigError


def repeat_factors(data_cfg) -> dict[str, int]:
    """``config.data.scenario_repeats`` as ``{scenario name: r}``, checked; ``{}`` when absent
    (configs of older runs) or all 1."""
    raw = data_cfg.get("scenario_repeats", None)
    if raw is None:
        return {}
    factors = dict(raw.items()) if hasattr(raw, "items") else None
    if factors is None:
        raise ConfigError(f"config.data.scenario_repeats = {raw!r}: must map scenario names to r")
    for name, r in factors.items():
        if name not in vocabulary.SCENARIOS:
            raise ConfigError(
                f"config.data.scenario_repeats.{name}: not a scenario "
                f"(one of {', '.join(vocabulary.SCENARIOS)})"
            )
        if not isinstance(r, int) or isinstance(r, bool) or r < 1:
            raise ConfigError(
                f"config.data.scenario_repeats.{name} = {r!r}: must be an integer >= 1"
            )
    return {k: v for k, v in factors.items() if v != 1}


def scenario_ids(source, *, skip_bad: bool = False) -> np.ndarray:
    """``[n] int`` scenario id of every sample of ``source`` (-1 unknown).

    Native sources decode the one field (:meth:`NativeSource.read_field`); any other source
    is read whole, sample by sample. ``skip_bad`` (``config.data.bad_sample = "skip"``): a
    sample that fails to read gets -1 (listed once, as the pipeline then skips it) and a
    warning, instead of the error.
    """
    read = getattr(source, "read_field", None)

    def one(i: int) -> int:
        try:
            return int(read(i, "scenario") if read is not None else source[i]["scenario"])
        except SampleError as e:
            if not skip_bad:
                raise
            logging.warning("scenario_repeats: %s; listed once", e)
            return vocabulary.UNKNOWN_SCENARIO

    return np.array([one(i) for i in range(len(source))], np.int64)


def repeated_indices(source, factors: Mapping[str, int], *, skip_bad: bool = False) -> np.ndarray:
    """``[m] int64``: ``0 .. len(source)-1`` in order, each index listed r times in a row (r its
    scenario's factor, 1 for scenarios not in ``factors``); ``factors`` as from
    :func:`repeat_factors`, ``skip_bad`` as in :func:`scenario_ids`.

    Raises ConfigError naming the source when a factor is set on data without scenario ids (the
    public formats store none; told by the first sample, before the rest is read): the factors
    would silently do nothing.
    """
    n = len(source)
    if not factors:
        return np.arange(n, dtype=np.int64)
    if n and getattr(source, "read_field", None) is None:
        try:
            first = int(source[0]["scenario"])
        except SampleError:
            first = 0  # unreadable: the full pass below decides
        if first == vocabulary.UNKNOWN_SCENARIO:
            raise ConfigError(_no_scenarios(factors, source))
    ids = scenario_ids(source, skip_bad=skip_bad)
    if not np.any(ids >= 0):
        raise ConfigError(_no_scenarios(factors, source))
    table = np.ones(len(vocabulary.SCENARIOS) + 1, np.int64)  # last slot: unknown (-1)
    for name, r in factors.items():
        table[vocabulary.scenario_id(name)] = r
    return np.repeat(np.arange(n, dtype=np.int64), table[ids])


def _no_scenarios(factors: Mapping[str, int], source) -> str:
    return (
        f"config.data.scenario_repeats {dict(factors)}: {source!r} has no sample with a known "
        "scenario (only the synthetic data stores one); set every factor to 1"
    )
