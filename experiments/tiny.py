"""Tiny: seconds on a CPU, for tests and smoke checks (not a meaningful model).

Run it::

    make train EXP=tiny
    make train EXP=tiny ARGS="--config.train.steps=20"

8 synthetic scenes (the ``tiny`` scenes preset, 128 px renders) letterboxed
to 64 px, model variant ``n`` with its widths cut to a sixteenth and one block per stage
(every paper module on), a handful of
steps with checkpoints and validation every 2 steps.
"""

from __future__ import annotations

from data_pipeline.synth import config as scenes_config
from experiments.base import base_config


def get_config():
    c = base_config("tiny")
    c.scenes = scenes_config.preset("tiny")
    c.data.root = "data/tiny"
    c.data.image_size = 64
    c.data.batch_size = 2
    c.data.num_workers = 0
    c.model.variant = "n"
    c.model.width_multiple = 0.0625
    c.model.depth_multiple = 1.0
    c.model.backbone_depths = (
        1,
        1,
        1,
        1,
    )  # one C3 bottleneck per stage: compile time is the cost here
    c.model.neck_depth = 1
    c.model.rotation_orientations = 4
    # The quickstart's one-grasp-per-object decoding, so the tests run train -> eval -> export ->
    # predictor with it on.
    c.loss.object_centre_weight = 0.25
    c.eval.group_radius = 0.5
    c.optim.lr = 1e-3
    c.optim.warmup_steps = 2
    c.train.steps = 6
    c.train.log_every = 2
    c.train.eval_every = 2
    c.train.checkpoint_every = 2
    c.train.keep_last = 2
    c.train.fast_compile = (
        True  # tests are compile-bound: less XLA time per step (README § Results)
    )
    c.train.progress_bar = False
    c.train.evaluate_at_end = False
    # make system-report EXP=tiny: a quick check of the online layer, not the paper's run sizes.
    c.system.report.latency_frames = 20
    c.system.report.cycles = 20
    c.system.report.ablation_frames = 20
    c.system.report.overload_frames = 1000
    return c
