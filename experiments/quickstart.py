"""Quickstart: a first real model in minutes on a laptop CPU.

Run it (makes the 300-scene dataset first if ``data/quickstart`` is missing)::

    make train EXP=quickstart
    make train EXP=quickstart ARGS="--config.optim.lr=3e-4 --config.train.steps=2000"

320 px RGB-D + edge + grasp-prior input (Eq. 1), the ``quickstart`` scenes
preset (300 scenes, split 7:1.5:1.5), model variant ``n`` with every paper
module on, batch 8, AdamW 2e-3 with warm-up and cosine decay. The first 80 %
of the 1000 steps train on 192 px crops around the objects
(``config.data.train_crop``: ~2.8x the images/s of whole 320 px frames), the
last 200 on whole frames, which evaluation sees; then the test split is evaluated.

Measured on this project's 2-core CPU from a fresh clone (one seed): 1000 steps train
in 8 min 40 s (10 min 28 s for the whole command, creating .venv and the data included)
and reach test mAP@0.5 29.0 % (35.6 % pooled over all 300 images), rectangle top-1 80 %,
simulated grasp success top-1 90 %. With ``ARGS="--config.train.steps=1950
--config.data.train_crop_fraction=0.88 --config.train.eval_every=250"`` (15 min 54 s of
training) 39.5 % (45.4 % pooled), rectangle top-1 91 %. Side by side on the dataset
before the irregular-label fix (generator jgrasp-synth-1): this schedule 30.8 % (35.9 %
pooled); 400 whole-frame steps, the former default (5 min 51 s), 24.4 % (23.5 % pooled);
1000 crop steps without the whole-frame tail 24.4 % (27.1 % pooled); 900 whole-frame steps
(13.5 min) 37.1 % (37.8 % pooled). The model is undertrained at these budgets, far from
the 0.8 the project aims for.
"""

from __future__ import annotations

from data_pipeline.synth import config as scenes_config
from experiments.base import base_config


def get_config():
    c = base_config("quickstart")
    c.scenes = scenes_config.preset("quickstart")
    c.data.root = "data/quickstart"
    c.data.image_size = 320
    c.data.batch_size = 8
    c.data.num_workers = 1
    # 1000 steps: 800 on 192 px crops (~0.4 s each), 200 on whole frames (~0.85 s each). Side by side
    # with 400 whole-frame steps: pooled test+val+train mAP@0.5 35.9 % vs 23.5 % for 1.5x the time.
    c.data.train_crop = 192
    c.data.train_crop_fraction = 0.8
    c.model.variant = "n"
    # 2e-3 beat 1e-3 in side-by-side 200- and 400-step runs (val loss 1.40 vs 1.55 and 1.245 vs
    # 1.279; test mAP@0.5 at 400 steps 15.5 % vs 12.7 %; one seed each).
    c.optim.lr = 2e-3
    c.optim.warmup_steps = 20
    c.optim.ema_decay = 0.99
    # bench.train on 2 cores: n at 320 px 11.8 images/s, on 192 px crops 33.5 images/s; two compiles
    # (crops, then whole frames at step 800; ~14 s each cold, ~2 s from the compilation cache).
    c.train.steps = 1000
    c.train.log_every = 10
    c.train.eval_every = 200
    c.train.val_batches = 0
    c.train.checkpoint_every = 50
    c.train.keep_last = 2
    return c
