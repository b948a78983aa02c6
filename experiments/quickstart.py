"""Quickstart: a first real model in minutes on a laptop CPU.

Run it (makes the 1200-scene dataset first if ``data/quickstart`` is missing, or completes a
smaller one of the same settings)::

    make train EXP=quickstart
    make train EXP=quickstart ARGS="--config.optim.lr=3e-4 --config.train.steps=2000"

320 px RGB-D + edge + grasp-prior input (Eq. 1), the ``quickstart`` scenes preset (1200 scenes,
split 7:1.5:1.5: 840 train, 180 val and 180 test images), model variant ``n`` with every paper
module on, batch 8, AdamW 2e-3 with warm-up and cosine decay. The first 80 % of the 1750 steps
train on 192 px crops around the objects (``config.data.train_crop``: a crop step is several times
cheaper than a whole-frame one), the last 350 on whole frames, which evaluation sees; then the test
split is evaluated. The schedule is sized for about a quarter of an hour on a 2-core CPU, training
and evaluation, and was chosen by the side-by-side runs in README
§ Results (``make sweep SWEEP=quickstart_budget``), which also hold its measured time and scores.
The loss adds the ProbIoU box term to Eq. 13's and trains objectness towards each positive's
ProbIoU (``loss.box_iou``, ``loss.obj_target``; ``make sweep SWEEP=iou_terms``); the paper's Eq. 13
alone is ``--config.loss.box_iou=none --config.loss.obj_target=binary``. The head also learns where
the centre of the object each grasp belongs to lies (``loss.object_centre_weight``), and evaluation
keeps one grasp per object (``eval.group_radius``; off: ``--config.eval.group_radius=0``), and the
head classifies the grasp angle into 36 bins, decoded from their mode (``model.angle_bins``; the
regressed angle alone: ``--config.model.angle_bins=0``). Each image's candidates are joined by its
mirror image's (``eval.flip_tta``; off: ``--config.eval.flip_tta=False``) and each kept grasp is
the score-weighted mean of the candidates that overlap it (``eval.vote_iou``; off:
``--config.eval.vote_iou=0``); the exported predictor does the same. The scenes are labelled
every 4 mm along each part, on its top face (``scenes.grasp_positions``,
``scenes.grasp_height``), and a near-round irregular part also across every 15° near its
outline's minimum width (``scenes.closing_step_deg``; off:
``--config.scenes.closing_step_deg=0``). Where the CPU multiplies bfloat16 in hardware
(AVX512-BF16, AMX) the convolutions round their operands to bfloat16
(``model.conv_precision="auto"``; float32 everywhere:
``--config.model.conv_precision=float32``). The model is undertrained at this budget.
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
    # 1400 cheap crop steps, then 350 whole-frame steps: more steps in the same time than whole
    # frames alone, and the whole-frame tail matches what evaluation sees (README § Results).
    c.data.train_crop = 192
    c.data.train_crop_fraction = 0.8
    c.model.variant = "n"
    # bfloat16 convolution operands where the CPU multiplies bfloat16 and oneDNN runs the
    # convolutions, float32 elsewhere: faster steps, the same scores over 3 seeds (README § Train
    # step, ``make sweep SWEEP=conv_precision``).
    c.model.conv_precision = "auto"
    # IoU-aware terms beside Eq. 13's (``experiments.base`` keeps the paper's Eq. 13 alone): at
    # this budget they fit the thin grasp rectangles better (README § Results, ``iou_terms``).
    c.loss.box_iou = "probiou"
    c.loss.obj_target = "probiou"
    # One grasp per object: object-matched scoring counts a second grasp on a found part as a false
    # positive, and NMS keeps it (the two do not overlap). Radius chosen on the val split among
    # 0.25-1.0 opening widths (README § Results, "One grasp per object").
    c.loss.object_centre_weight = 0.25
    c.eval.group_radius = 0.5
    # Test-time averaging (README § Results "Labels on the surface, every 4 mm", three seeds each):
    # box voting makes each kept rectangle the score-weighted mean of the candidates overlapping it
    # by rotated IoU >= 0.5 (0.3 and 0.7 measured too), and the mirror image's candidates join the
    # image's, at twice the network's time per image.
    c.eval.vote_iou = 0.5
    c.eval.flip_tta = True
    # The angle from 36 bins of 2θ, not the regressed (sin 2θ, cos 2θ), which learns a mean of the
    # directions a part can be closed in (README § Results "Angle bins", ``angle_bins``).
    c.model.angle_bins = 36
    # Above the paper's 1e-3: the budget is short; chosen by side-by-side runs (README § Results).
    c.optim.lr = 2e-3
    c.optim.warmup_steps = 20
    c.optim.ema_decay = 0.99
    # Two step programs are compiled: crops, then whole frames at step 1400.
    c.train.steps = 1750
    c.train.log_every = 10
    c.train.eval_every = 200
    c.train.val_batches = 0
    c.train.checkpoint_every = 50
    c.train.keep_last = 2
    return c
