"""Sweep files: ``get_sweep()`` returns a base experiment and one override dict per run."""

# The quickstart's loss before ``make sweep SWEEP=iou_terms`` made the ProbIoU terms its
# default: the paper's Eq. 13 alone. The sweeps recorded with it keep it, so each still trains
# what its README table measured.
QUICKSTART_EQ13_LOSS = {"loss.box_iou": "none", "loss.obj_target": "binary"}

# The quickstart before it learned object centres and kept one grasp per object (README § Results
# "One grasp per object"): every sweep recorded before keeps neither, so its table still holds.
BEFORE_OBJECT_CENTRES = {"loss.object_centre_weight": 0.0, "eval.group_radius": 0.0}

# The quickstart's head before ``make sweep SWEEP=angle_bins`` made it take the angle from 36 bins
# (README § Results "Angle bins"): every sweep recorded before regresses it, as its table measured.
BEFORE_ANGLE_BINS = {"model.angle_bins": 0}

# The quickstart's recipe when README § Results recorded the sweeps made before
# ``make sweep SWEEP=quickstart_budget`` (1750 steps since): its schedule and its loss.
QUICKSTART_1000_STEPS = {
    "train.steps": 1000,
    **QUICKSTART_EQ13_LOSS,
    **BEFORE_OBJECT_CENTRES,
    **BEFORE_ANGLE_BINS,
}

# The quickstart's labels before README § Results "Near-round blobs" made
# ``scenes.closing_step_deg = 15`` the default (2026-12-25, afternoon): irregular parts closed
# across their outline's minimum width (and its perpendicular where near-square) alone. The sweeps
# recorded on the labels of between (every 4 mm, on the surface) keep them, in a data folder of
# their own (made on first use), so each still trains and scores on the dataset of its table.
BEFORE_ROUND_CLOSINGS = {"scenes.closing_step_deg": 0.0}
SPACED_SURFACE_1200 = {**BEFORE_ROUND_CLOSINGS, "data.root": "data/quickstart_spaced_surface"}

# The quickstart's labels before README § Results "Labels on the surface, every 4 mm" made them
# ``scenes.grasp_positions = "spaced"`` and ``scenes.grasp_height = "surface"``: a fixed count of
# candidates per grasp box, planned at the box's highest point. Every sweep recorded before keeps
# them, in the data folders of its time (the 1200 scenes in ``SYNTH6_1200``'s), so each still
# trains and scores on the dataset of its README table.
# The same sweeps score without box voting and test-time mirroring, which the quickstart's
# evaluation took on in the same change (``eval.vote_iou``, ``eval.flip_tta``).
SYNTH6_LABELS = {
    "scenes.grasp_positions": "even",
    "scenes.grasp_height": "box_top",
    **BEFORE_ROUND_CLOSINGS,  # no labels of then had them
}
BEFORE_TEST_TIME_AVERAGING = {"eval.vote_iou": 0.0, "eval.flip_tta": False}
SYNTH6_1200 = {**SYNTH6_LABELS, **BEFORE_TEST_TIME_AVERAGING, "data.root": "data/quickstart_synth6"}

# The quickstart's dataset size before README § Results "Scenes at the quickstart's budget"
# made it 1200 scenes: every sweep recorded before trains and scores on 300, in a folder of its own
# (a data folder holds one scene count: experiment.ensure_dataset), labelled and scored as then.
QUICKSTART_300_SCENES = {"scenes.num_scenes": 300, **SYNTH6_LABELS, **BEFORE_TEST_TIME_AVERAGING}

# The labels the recorded sweeps were measured on, before ``config.scenes.mesh_opening = "hull"``
# (``jgrasp-synth-4``), ``config.scenes.mesh_closing = "footprint"`` (``jgrasp-synth-5``, README
# § Results "Synthetic labels of irregular parts") and ``config.scenes.square_closing = "both"``
# (``jgrasp-synth-6``, README § Results "Near-square parts"): each in a data
# folder of its own, made on first use, so each sweep still trains and scores on the dataset of its
# README table. ``jgrasp-synth-3``: evenly spaced positions, box openings; ``jgrasp-synth-2``:
# random positions, box openings.
SYNTH3_DATA = {
    **QUICKSTART_300_SCENES,
    "scenes.square_closing": "shorter",
    "scenes.mesh_closing": "box",
    "scenes.mesh_opening": "box",
    "data.root": "data/quickstart_synth3",
}
SYNTH2_DATA = {
    **QUICKSTART_300_SCENES,
    "scenes.grasp_positions": "random",
    "scenes.square_closing": "shorter",
    "scenes.mesh_closing": "box",
    "scenes.mesh_opening": "box",
    "data.root": "data/quickstart_synth2",
}
