"""The fixed class and scenario vocabularies (indices are stored on disk: never reorder)."""

PART_CLASSES: tuple[str, ...] = ("shaft", "plate", "bracket", "block", "irregular")
"""Part classes of the synthetic generator, index = class id.

* ``shaft``: cylinders (pins, rods, shafts), metal-like;
* ``plate``: thin boxes (sheet-metal blanks, washers cut square);
* ``bracket``: L-profiles (two fused thin boxes);
* ``block``: chunky boxes (housings, blocks);
* ``irregular``: the ``pybullet_data/random_urdfs`` meshes.
"""

SCENARIOS: tuple[str, ...] = ("part_sorting", "in_box", "assembly", "mixed_stacking")
"""Scene types of the paper's section 3, index = scenario id; -1 = unknown (public data)."""

UNKNOWN_SCENARIO = -1


def class_id(name: str) -> int:
    return PART_CLASSES.index(name)


def scenario_id(name: str) -> int:
    return SCENARIOS.index(name)
