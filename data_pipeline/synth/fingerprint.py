"""What identifies a synthetic dataset: the generator version, the root seed and the scene settings.

Kept apart from the generator (which imports pybullet) so that checking whether
a dataset on disk matches an experiment's ``config.scenes`` costs no simulator.
"""

from __future__ import annotations

import hashlib
import json

# Part of the fingerprint: bump it whenever a code change alters scenes
# (2: mesh-part grasp candidates moved onto the part surface, data_pipeline.synth.labels;
# 3: grasp candidates evenly spaced along the part, config.scenes.grasp_positions = "even";
# 4: mesh-part openings fitted across the part's convex hull, config.scenes.mesh_opening =
# "hull"; 5: mesh-part jaws closing across the part's top-down footprint,
# config.scenes.mesh_closing = "footprint"; 6: near-square parts closing across either side,
# config.scenes.square_closing = "both").
GENERATOR_VERSION = "jgrasp-synth-6"
# The versions of datasets made before a field existed, with the value they were all made with:
# such datasets keep their fingerprint.
# jgrasp-synth-5: square_closing = "shorter" (and so every older one); -4: mesh_closing = "box",
# mesh_opening = "hull"; -3: both "box", grasp_positions = "even"; -2: both "box",
# grasp_positions = "random".
_SHORTER_SIDE_VERSION = "jgrasp-synth-5"
_BOX_CLOSING_VERSION = "jgrasp-synth-4"
_BOX_OPENING_VERSION = "jgrasp-synth-3"
_RANDOM_POSITIONS_VERSION = "jgrasp-synth-2"
# Fields carried by the version string of those older datasets, not hashed for them.
_VERSIONED_FIELDS = {
    _SHORTER_SIDE_VERSION: ("square_closing",),
    _BOX_CLOSING_VERSION: ("mesh_closing", "square_closing"),
    _BOX_OPENING_VERSION: ("grasp_positions", "mesh_opening", "mesh_closing", "square_closing"),
    _RANDOM_POSITIONS_VERSION: (
        "grasp_positions",
        "mesh_opening",
        "mesh_closing",
        "square_closing",
    ),
}

# Fields that do not change the data (only how fast or how much of it is made).
_NON_CONTENT_FIELDS = ("num_workers", "num_scenes", "preset")


def root_seed(config) -> int:
    """Root seed of every scene's random streams: ``config.scenes.seed``.

    Not ``config.seed``: runs that differ only in their training seed (repeated-seed studies,
    seed sweeps) train and are scored on one and the same dataset.
    """
    return int(config.scenes.seed)


def generator_version(scenes) -> str:
    """The generator version that makes ``scenes`` (a ``config.scenes``)."""
    if str(scenes.get("square_closing", "shorter")) != "shorter":
        return GENERATOR_VERSION
    if str(scenes.get("mesh_closing", "box")) != "box":
        return _SHORTER_SIDE_VERSION
    if str(scenes.get("mesh_opening", "box")) != "box":
        return _BOX_CLOSING_VERSION
    if str(scenes.get("grasp_positions", "random")) == "random":
        return _RANDOM_POSITIONS_VERSION
    return _BOX_OPENING_VERSION


def fingerprint(config) -> str:
    """16 hex digits hashing what defines every scene's content (version, seed, content fields)."""
    scenes = {
        k: v
        for k, v in config.scenes.to_dict().items()
        if k not in _NON_CONTENT_FIELDS and k != "seed"
    }
    # Datasets made when the root seed was config.seed + scenes.seed_offset (offset 0) keep their
    # fingerprint: the same streams, hashed the same way.
    scenes["seed_offset"] = 0
    # Read only by "spaced" positions: the datasets made before it existed keep their fingerprint.
    if str(scenes.get("grasp_positions")) != "spaced":
        scenes.pop("grasp_spacing_m", None)
    # Off in every dataset before it existed (and read only with the footprint closing): they
    # keep their fingerprint.
    if not (
        float(scenes.get("closing_step_deg", 0.0)) > 0
        and str(scenes.get("mesh_closing")) == "footprint"
    ):
        scenes.pop("closing_step_deg", None)
    # Every dataset before it existed planned its candidates at the box top: they keep theirs.
    if str(scenes.get("grasp_height", "box_top")) == "box_top":
        scenes.pop("grasp_height", None)
    version = generator_version(config.scenes)
    for field in _VERSIONED_FIELDS.get(version, ()):
        scenes.pop(field, None)
    blob = json.dumps(
        {
            "version": version,
            "seed": root_seed(config),
            "scenes": scenes,
        },
        sort_keys=True,
        default=list,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
