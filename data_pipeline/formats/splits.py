"""The split rule of the public-format loaders: a stable hash of the image id.

A user folder of Cornell / Jacquard / YOLO-OBB images has no split of its own
(or one we should not trust to be the same across machines), so each image is
put in train / val / test by ``sha256(image_id)``: deterministic, independent
of file order, of the file system and of ``PYTHONHASHSEED``, and stable when
images are added or removed (no other image changes split). The fractions are
7 : 1.5 : 1.5.

The split is image-wise: Cornell and Jacquard show the same object in several
images, so images of one object can land in different splits (the common
"image-wise" protocol of the literature). Pass an object id as the key for an
object-wise split.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

SPLITS = ("train", "val", "test")
SPLIT_FRACTIONS = (0.70, 0.15, 0.15)
ALL = "all"
"""Pseudo-split: every image (for exporting or evaluating a whole folder)."""


def hash_fraction(key: str) -> float:
    """A stable number in [0, 1) for ``key``: the first 8 bytes of its sha256, over 2⁶⁴."""
    digest = hashlib.sha256(key.encode("utf-8")).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def split_of(key: str, fractions: tuple[float, float, float] = SPLIT_FRACTIONS) -> str:
    """``"train"``, ``"val"`` or ``"test"`` for an image id (or any grouping key)."""
    u = hash_fraction(key)
    edge = 0.0
    for split, frac in zip(SPLITS, fractions, strict=True):
        edge += frac
        if u < edge:
            return split
    return SPLITS[-1]  # float round-off when the fractions sum to just under 1


def check_split(split: str) -> str:
    if split not in SPLITS + (ALL,):
        raise ValueError(f"split must be one of {SPLITS + (ALL,)}, got {split!r}")
    return split


def select(keys: Iterable[str], split: str) -> list[int]:
    """Indices of ``keys`` that fall in ``split`` (all of them for ``"all"``), in order."""
    check_split(split)
    return [i for i, k in enumerate(keys) if split == ALL or split_of(k) == split]
