"""A tiny native dataset for the train tests: random images with a few grasp rectangles.

Written with the formats stage's own writer (``native.write_shard``) so the
real pipeline reads it; faster and fully deterministic compared with running
the PyBullet generator inside every test.
"""

from __future__ import annotations

import os

import numpy as np

from data_pipeline import features
from data_pipeline.formats import native
from data_pipeline.sample import make_sample

SPLITS = {"train": 6, "val": 2, "test": 2}


def write_dataset(root: str, size: int = 64, seed: int = 0, shift: float = 0.0) -> str:
    """``shift``: moves every grasp centre by ``shift * size`` px (> 1: labels off the image)."""
    rng = np.random.default_rng(seed)
    train_sets = []
    for split, n in SPLITS.items():
        samples = []
        for i in range(n):
            k = int(rng.integers(1, 4))
            centres = rng.uniform(0.25 * size, 0.75 * size, (k, 2)) + shift * size
            wh = rng.uniform(0.1 * size, 0.3 * size, (k, 2))
            theta = rng.uniform(-np.pi / 2, np.pi / 2, (k, 1))
            grasps = np.concatenate([centres, wh, theta], axis=1).astype(np.float32)
            rgb = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
            depth = rng.uniform(0.5, 0.7, (size, size)).astype(np.float32)
            samples.append(
                make_sample(
                    image_id=f"{split}{i}",
                    source=f"{root}/{split}{i}",
                    rgb=rgb,
                    depth=depth,
                    grasps=grasps,
                    grasp_class=rng.integers(0, 5, k).astype(np.int32),
                    scenario=int(rng.integers(0, 4)),
                )
            )
            if split == "train":
                train_sets.append((grasps, np.ones(k, np.float32), (size, size)))
        native.write_shard(native.shard_path(root, split, 0), samples)
    native.write_grasp_prior(root, features.grasp_prior_from_grasps(train_sets))
    native.write_manifest(root, {"name": "train-test stand-in", "splits": dict(SPLITS)})
    assert os.path.exists(os.path.join(root, "manifest.json"))
    return root
