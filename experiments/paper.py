"""Paper: the training set-up of section 3.1 (a GPU job; days on a CPU).

Run it::

    make train EXP=paper
    make train EXP=paper ARGS="--config.optim.lr=3e-4"     # any field can be overridden

640×640 input, batch 32, initial lr 0.001, 240 epochs, on the ``paper``
scenes preset: 18,240 synthetic RGB-D scenes split 7:1.5:1.5 (the paper's
count and split; its data is private). Model variant ``s`` with every paper
module on. The paper repeats each result 20 times: ``make sweep SWEEP=seeds20``.
Multi-GPU: all local devices by ``jax.pmap`` (``--config.train.devices=shard_map``
for the mesh version); multi-host: see the README.
"""

from __future__ import annotations

from data_pipeline.synth import config as scenes_config
from experiments.base import base_config


def get_config():
    c = base_config("paper")
    c.scenes = scenes_config.preset("paper")
    c.data.root = "data/paper"
    c.data.image_size = 640
    c.data.batch_size = 32
    c.data.num_workers = 8
    c.model.variant = "s"
    c.optim.lr = 1e-3
    c.optim.warmup_steps = 1000
    c.optim.ema_decay = 0.9999
    c.train.steps = 0  # -> epochs
    c.train.epochs = 240
    c.train.log_every = 100
    c.train.eval_every = 2000
    c.train.checkpoint_every = 2000
    c.train.keep_last = 3
    return c
