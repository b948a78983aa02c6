"""Defaults of ``config.scenes``: the synthetic scene generator (:mod:`data_pipeline.synth`).

``default()`` is the section every experiment starts from (the ``quickstart``
preset); :func:`preset` returns the named size presets. Every field is
documented where it is set. Scene ``i`` of a dataset depends only on
``(scenes.seed, i)`` and these fields, so the dataset is a pure function of
the config and a generator run can be resumed exactly; the training seed
``config.seed`` does not enter it.
"""

from __future__ import annotations

import ml_collections

from data_pipeline.vocabulary import PART_CLASSES, SCENARIOS

PRESETS = ("tiny", "quickstart", "paper")
# config.scenes.grasp_positions: where along a part the grasp candidates lie
# (data_pipeline.synth.labels.along_positions)
GRASP_POSITIONS = ("even", "random", "spaced")
# config.scenes.mesh_opening: how wide a mesh part's grasp opens and where its centre lies across
# the part (data_pipeline.synth.labels.across_part)
MESH_OPENINGS = ("hull", "box")
# config.scenes.mesh_closing: the direction a mesh part's jaws close in
# (data_pipeline.synth.labels.candidate_poses)
MESH_CLOSINGS = ("footprint", "box")
# config.scenes.square_closing: which sides the jaws close across on a part whose top-down sides
# are within labels.SQUARE_RATIO of each other (data_pipeline.synth.labels.candidate_poses)
SQUARE_CLOSINGS = ("both", "shorter")
# config.scenes.grasp_height: the height a grasp candidate's centre is planned at
# (data_pipeline.synth.labels.candidate_poses)
GRASP_HEIGHTS = ("box_top", "surface")


def default() -> ml_collections.ConfigDict:
    """The ``config.scenes`` section (equal to ``preset("quickstart")``)."""
    c = ml_collections.ConfigDict()
    # Name of the size preset these numbers came from (recorded in the manifest)
    c.preset = "quickstart"

    # --- Size of the dataset ------------------------------------------------------------------
    # Scenes in all splits together; split 7:1.5:1.5 by scene index (generate.split_of). 1200
    # (840 train images) rather than 300: the quickstart's 1750 steps fitted 210 train images
    # better than new ones (README § Results, "Scenes at the quickstart's budget")
    c.num_scenes = 1200
    # Rendered side in pixels (square); the pipeline letterboxes to config.data.image_size
    c.image_size = 320
    c.shard_size = 16  # scenes per shard = unit of work and of resume
    c.num_workers = 2  # generator processes (multiprocessing "spawn"); 0 = in the calling process
    # Scene i is drawn from numpy SeedSequence((seed, i)); config.seed (training) is not used, so
    # runs over training seeds share one dataset.
    c.seed = 0

    # --- Scene content ------------------------------------------------------------------------
    # Relative frequency of each scenario (keyed by name). Scenes follow it by a golden-ratio
    # sequence (scenes.scenario_of), so even a few consecutive scenes cover the mix evenly.
    c.scenario_mix = ml_collections.ConfigDict({name: 1.0 for name in SCENARIOS})
    # Inclusive [min, max] parts per scenario; mixed_stacking is the dense, occluded pile.
    c.objects_per_scene = ml_collections.ConfigDict(
        {
            "part_sorting": (3, 7),
            "in_box": (4, 9),
            "assembly": (3, 6),
            "mixed_stacking": (7, 12),
        }
    )
    # Relative frequency of each part class (vocabulary.PART_CLASSES names).
    c.class_mix = ml_collections.ConfigDict(
        {"shaft": 1.0, "plate": 1.0, "bracket": 1.0, "block": 1.0, "irregular": 1.0}
    )
    # Probability that a shaft/plate/bracket/block is metal (specular, depth holes)
    c.metal_prob = 0.6
    # Simulated seconds the parts fall and settle before the camera fires (0.5 for piles)
    c.settle_s = 0.4

    # --- Camera and sensor --------------------------------------------------------------------
    c.camera_height_m = (0.55, 0.75)  # camera height above the table, uniform range, metres
    c.camera_tilt_deg = 12.0  # max tilt of the optical axis from vertical, degrees
    c.fov_deg = (46.0, 52.0)  # vertical (= horizontal) field of view range, degrees
    c.depth_noise_m = 0.0008  # depth noise σ at 1 m, metres; grows with z² (structured-light like)
    # Fraction of pixels lost as random small holes; metal highlights lose more
    c.depth_hole_rate = 0.02
    c.rgb_noise = 3.0  # σ of Gaussian RGB sensor noise, in 8-bit levels

    # --- Grasp labels -------------------------------------------------------------------------
    # Geometric candidates per object (before filtering): ceil(n / boxes) along each grasp box,
    # rounded up to odd with grasp_positions = "even" (not read by "spaced", whose spacing sets
    # the count), plus one across its long side where it fits
    c.candidates_per_object = 6
    c.min_quality = 0.3  # geometric candidates scoring below this are not labelled
    # Where along a part the candidates lie (GRASP_POSITIONS, data_pipeline.synth.labels):
    # "spaced" every grasp_spacing_m, so that the matched IoU measures the detector rather than
    # the gaps between a long part's labels (README § Results "Labels every 4 mm"); "even", a
    # fixed count per grasp box, every dataset from jgrasp-synth-3 to the quickstart's of
    # 2026-12-24; the datasets jgrasp-synth-1 and -2 were made with "random"
    c.grasp_positions = "spaced"
    # With grasp_positions = "spaced": the distance between neighbouring candidates along the
    # part, metres (a fifth of the 20 mm jaw: ~2 px at 320 px); unused, and not hashed into the
    # dataset's fingerprint, otherwise
    c.grasp_spacing_m = 0.004
    # Opening and centre of a mesh part's (irregular) candidates (MESH_OPENINGS,
    # data_pipeline.synth.labels): "hull" spans the part's convex hull where the jaws close;
    # "box", the datasets up to jgrasp-synth-3, spans its principal box, which the blob fills
    # about half of
    c.mesh_opening = "hull"
    # Closing direction of a mesh part's candidates (MESH_CLOSINGS, data_pipeline.synth.labels):
    # "footprint" closes across the shorter side of the part's top-down outline (its convex
    # hull's minimum-area rectangle on the table, parts.mesh_footprint_box); "box", the datasets
    # up to jgrasp-synth-4, across the horizontal minor axis of its 3-D principal box, which the
    # image need not show
    c.mesh_closing = "footprint"
    # A near-square part (top-down sides within labels.SQUARE_RATIO of each other, mesh parts'
    # footprints included; SQUARE_CLOSINGS): "both" labels the jaws closing across either side,
    # each at evenly spaced positions, since the image hardly tells which side is shorter and
    # either grasp holds; "shorter", the datasets up to jgrasp-synth-5, only across the shorter
    # side
    c.square_closing = "both"
    # > 0: a mesh part (irregular) with mesh_closing = "footprint" is also labelled across every
    # direction, at this step in degrees from its outline's minimum width, across which the
    # outline is at most labels.SQUARE_RATIO times that width (one grasp at the outline's middle
    # each): a round blob holds across any direction, which the minimum-width labels alone do
    # not say (README § Results "Near-round blobs"). 0: off, every dataset before 2026-12-25
    # (afternoon); hashed into the dataset's fingerprint only when > 0
    c.closing_step_deg = 15.0
    # Height of a candidate's planned centre (GRASP_HEIGHTS, data_pipeline.synth.labels):
    # "surface", the box's top surface where each candidate lies; "box_top", every dataset to the
    # quickstart's of 2026-12-24, the highest point of the part's grasp box, the same for all its
    # candidates. They differ on a tilted part (a plate leaning on another in a pile), whose lower
    # candidates "box_top" plans centimetres above the part, so the pose check drops them (README
    # § Results "Grasps planned on the surface"). Hashed into the dataset's fingerprint only when
    # "surface".
    c.grasp_height = "surface"
    # Simulated gripper trials per object (the best-scoring candidates are tried).
    # 0 = geometric labels only (label mode "geometric": grasp_quality is the geometric score).
    # > 0 = label mode "simulated": only candidates that lifted their part are kept, with
    # grasp_quality 1.0.
    c.sim_trials_per_object = 0
    # Objects with fewer visible pixels (at 320 px; scaled by area) get no labels
    c.min_visible_px = 40
    return c


def preset(name: str) -> ml_collections.ConfigDict:
    """The ``config.scenes`` section of a size preset.

    * ``tiny``: 8 scenes at 128 px, one shard of 4 per split where possible; seconds. For tests.
    * ``quickstart``: 1200 scenes at 320 px, geometric labels; minutes on 2 cores.
    * ``paper``: 18,240 scenes at 640×640 (the paper's section 3 count), simulated labels.
    """
    c = default()
    if name == "tiny":
        c.preset = "tiny"
        c.num_scenes = 8
        c.image_size = 128
        c.shard_size = 2
        c.num_workers = 0
        c.min_visible_px = 40
    elif name == "quickstart":
        pass
    elif name == "paper":
        c.preset = "paper"
        c.num_scenes = 18240
        c.image_size = 640
        c.shard_size = 64
        c.num_workers = 16
        c.sim_trials_per_object = 3
    else:
        raise ValueError(f"unknown scenes preset {name!r}; choose one of {PRESETS}")
    return c


def validate(c: ml_collections.ConfigDict) -> None:
    """Raises ``ValueError`` naming the ``config.scenes`` field that is out of range."""

    def fail(field, why):
        value = c.get(field)
        shown = "" if isinstance(value, ml_collections.ConfigDict) else f" = {value!r}"
        raise ValueError(f"config.scenes.{field}{shown}: {why}")

    for field in ("num_scenes", "image_size", "shard_size"):
        if int(c[field]) < 1:
            fail(field, "must be >= 1")
    if int(c.num_workers) < 0:
        fail("num_workers", "must be >= 0 (0 = generate in this process)")
    for field, names in (("scenario_mix", SCENARIOS), ("class_mix", PART_CLASSES)):
        unknown = set(c[field].keys()) - set(names)
        if unknown:
            fail(field, f"unknown names {sorted(unknown)}; valid: {names}")
        weights = [float(c[field].get(n, 0.0)) for n in names]
        if min(weights) < 0 or sum(weights) <= 0:
            fail(field, "weights must be >= 0 with a positive sum")
    for name in SCENARIOS:
        if float(c.scenario_mix.get(name, 0.0)) > 0:
            lo, hi = (int(v) for v in c.objects_per_scene[name])
            if not 1 <= lo <= hi:
                fail("objects_per_scene", f"{name} needs 1 <= min <= max, got ({lo}, {hi})")
    if int(c.sim_trials_per_object) < 0 or int(c.candidates_per_object) < 1:
        fail("sim_trials_per_object", "trials must be >= 0 and candidates_per_object >= 1")
    if str(c.grasp_positions) not in GRASP_POSITIONS:
        fail("grasp_positions", f"must be one of {GRASP_POSITIONS}")
    # Below a millimetre the candidates (each scored on the rendered masks) would only multiply.
    if str(c.grasp_positions) == "spaced" and not float(c.get("grasp_spacing_m", 0.0)) >= 0.001:
        fail("grasp_spacing_m", 'must be >= 0.001 (1 mm) with grasp_positions = "spaced"')
    if str(c.mesh_opening) not in MESH_OPENINGS:
        fail("mesh_opening", f"must be one of {MESH_OPENINGS}")
    if str(c.mesh_closing) not in MESH_CLOSINGS:
        fail("mesh_closing", f"must be one of {MESH_CLOSINGS}")
    if not 0.0 <= float(c.get("closing_step_deg", 0.0)) < 90.0:
        fail("closing_step_deg", "must be in [0, 90) degrees (0: off)")
    if str(c.square_closing) not in SQUARE_CLOSINGS:
        fail("square_closing", f"must be one of {SQUARE_CLOSINGS}")
    if str(c.get("grasp_height", "box_top")) not in GRASP_HEIGHTS:
        fail("grasp_height", f"must be one of {GRASP_HEIGHTS}")
    if not 0.0 <= float(c.min_quality) <= 1.0:
        fail("min_quality", "must be in [0, 1]")
