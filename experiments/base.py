"""Defaults every experiment starts from; each section is owned by the stage that reads it."""

from __future__ import annotations

import ml_collections


def base_config(name: str) -> ml_collections.ConfigDict:
    """The full experiment config, sections:

    * ``scenes``: synthetic scene generator (data_pipeline.synth.config)
    * ``data``: dataset location, input channels, augmentation, targets (data_pipeline.config)
    * ``model``, ``loss``: network and Eq. 9/13 weights (jgrasp.model.config)
    * ``optim``, ``train``: optimiser and loop (jgrasp.train.config)
    * ``eval``: decoding and metrics (jgrasp.eval.config)
    * ``system``: the online layer of section 2.4, ``make stream`` / ``make system-report``
      (jgrasp.system.config)
    """
    from data_pipeline import config as data_config
    from data_pipeline.synth import config as scenes_config
    from jgrasp.eval import config as eval_config
    from jgrasp.model import config as model_config
    from jgrasp.system import config as system_config
    from jgrasp.train import config as train_config

    c = ml_collections.ConfigDict()
    c.name = name
    c.seed = 0
    c.workdir = f"runs/{name}"
    c.scenes = scenes_config.default()
    c.data = data_config.default()
    c.model = model_config.model_default()
    c.loss = model_config.loss_default()
    c.optim = train_config.optim_default()
    c.train = train_config.train_default()
    c.eval = eval_config.default()
    c.system = system_config.get_config()
    return c
