"""CPU long: the largest dataset and schedule a 2-core CPU trains in about two hours.

Run it (makes the 2400-scene dataset first if ``data/cpu_long`` is missing; an
interrupted run resumes from its last checkpoint when started again)::

    make train EXP=cpu_long
    make train EXP=cpu_long ARGS="--config.loss.box_iou=none --config.loss.obj_target=binary \
        --config.workdir=runs/cpu_long_eq13"
    make train EXP=cpu_long ARGS="--config.scenes.grasp_positions=even \
        --config.scenes.grasp_height=box_top --config.scenes.closing_step_deg=0 \
        --config.eval.vote_iou=0 --config.eval.flip_tta=False \
        --config.train.steps=12000 --config.data.root=data/cpu_long_synth6 \
        --config.workdir=runs/cpu_long_synth6"

The quickstart's recipe (320 px Eq. 1 input, variant ``n``, every paper module on, batch 8,
AdamW with warm-up and cosine decay, 80 % of the steps on 192 px crops, the rest on whole
frames, one grasp per object at evaluation) on 2x its scenes (2400: 1680 train images) for 11.4x
the steps (20,000 against 1750: about 95 epochs): what this network reaches on this data when
the budget stops being the limit (12,000 steps until 2026-12-24: a run folder of then would resume
into the longer schedule, with a warning). The first command is today's default recipe (with the
quickstart's ProbIoU box term and objectness target), the second the paper's Eq. 13 loss alone,
in its own run folder (the same folder would resume the first run), the third the same scenes
with the labels, the decoding and the 12,000 steps of before 2026-12-24's ``make sweep
SWEEP=surface_labels`` (a fixed count of candidates per grasp box, planned at its highest point;
no box voting or mirror image; its own data and run folders), which the README's recorded rows
of this experiment before 2026-12-24 (afternoon) were trained and scored on; README § Results
holds the measured figures. The angle comes from 36 bins
(``model.angle_bins``, inherited from the quickstart; README § Long CPU experiment, seventh
row); ``--config.model.angle_bins=0`` trains the regressed angle of the rows before it. Since
its fourteenth row the irregular parts are also labelled across the directions near their minimum
width (``scenes.closing_step_deg`` 15, inherited from the scene defaults); the rows before it were
made with ``--config.scenes.closing_step_deg=0``, rows 8-12 on a ``data/cpu_long`` made before
then (README § Results' introduction: move such a folder to ``data/cpu_long_spaced_surface``).
"""

from __future__ import annotations

from experiments import quickstart


def get_config():
    c = quickstart.get_config()
    c.name = "cpu_long"
    c.workdir = "runs/cpu_long"
    c.scenes.num_scenes = 2400
    c.data.root = "data/cpu_long"
    c.optim.warmup_steps = 200
    c.train.steps = 20_000
    c.train.eval_every = 2000
    c.train.checkpoint_every = 250
    return c
