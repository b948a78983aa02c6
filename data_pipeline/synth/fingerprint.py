"""What identifies a synthetic dataset: the generator version, the root seed and the scene settings.

Kept apart from the generator (which imports pybullet) so that checking whether
a dataset on disk matches an experiment's ``config.scenes`` costs no simulator.
"""

from __future__ import annotations

import hashlib
import json

# Part of the fingerprint: bump it whenever a code change alters scenes
# (2: mesh-part grasp candidates moved onto the part surface, data_pipeline.synth.labels;
# 3: grasp candidates evenly spaced along the part, config.scenes.grasp_positions = "even").
GENERATOR_VERSION = "jgrasp-synth-3"
# The version of datasets made with grasp_positions = "random", which is what every dataset before
# that field existed used: they keep their fingerprint.
_RANDOM_POSITIONS_VERSION = "jgrasp-synth-2"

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
    if str(scenes.get("grasp_positions", "random")) == "random":
        return _RANDOM_POSITIONS_VERSION
    return GENERATOR_VERSION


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
    # grasp_positions is carried by the version (generator_version).
    scenes.pop("grasp_positions", None)
    blob = json.dumps(
        {
            "version": generator_version(config.scenes),
            "seed": root_seed(config),
            "scenes": scenes,
        },
        sort_keys=True,
        default=list,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
