"""Painted-rectangle samples whose grasps are known exactly: an in-memory source without PyBullet.

Each image is a textured table at 0.8 m with a few filled rectangles raised above it;
every rectangle is one object and its one grasp. No simulator, no files: the input of
the benchmarks when no dataset is on disk (``jgrasp.bench.data``, ``jgrasp.bench.infer``)
and a fixture of the pipeline and evaluation tests, where exact labels matter.
"""

from __future__ import annotations

import numpy as np

from data_pipeline import sample as sample_lib


def synthetic_samples(
    num: int, height: int = 120, width: int = 160, *, seed: int = 0, max_objects: int = 4
) -> list[dict]:
    """``num`` sample dicts (:mod:`data_pipeline.sample`) of random rectangles painted on a table.

    Each object is a filled rectangle (own colour, raised 2-6 cm above a table
    at 0.8 m) with one grasp equal to the rectangle, class ``i % 5``; visible
    masks are the painted pixels (later objects occlude earlier ones); 1 % of
    the depth pixels are sensor holes (0). Images are ``height x width`` px.
    """
    rng = np.random.default_rng(seed)
    out = []
    for k in range(num):
        rgb = (rng.uniform(60, 110, size=(height, width, 3))).astype(np.uint8)
        depth = np.full((height, width), 0.8, np.float32)
        mask = np.zeros((height, width), np.int32)
        m = int(rng.integers(1, max_objects + 1))
        grasps = np.zeros((m, 5), np.float32)
        for i in range(m):
            w, h = rng.uniform(0.1, 0.3) * width, rng.uniform(0.05, 0.15) * height
            cx, cy = rng.uniform(0.25, 0.75) * width, rng.uniform(0.25, 0.75) * height
            grasps[i] = (cx, cy, w, h, rng.uniform(-np.pi / 2, np.pi / 2))
            one = sample_lib.rasterize_grasps(grasps[i : i + 1], height, width) > 0
            rgb[one] = rng.integers(120, 255, size=3)
            depth[one] = 0.8 - rng.uniform(0.02, 0.06)
            mask[one] = i + 1
        depth[rng.uniform(size=depth.shape) < 0.01] = 0.0  # sensor holes
        vis = np.array(
            [
                (mask == i + 1).sum()
                / max((sample_lib.rasterize_grasps(grasps[i : i + 1], height, width) > 0).sum(), 1)
                for i in range(m)
            ],
            np.float32,
        )
        out.append(
            sample_lib.make_sample(
                image_id=f"synthetic-{k:05d}",
                source=f"<synthetic {k}>",
                rgb=rgb,
                depth=depth,
                grasps=grasps,
                grasp_class=np.arange(m) % 5,
                grasp_object=np.arange(m),
                instance_mask=mask,
                object_class=np.arange(m) % 5,
                object_visibility=np.clip(vis, 0, 1),
                scenario=int(k % 4),
            )
        )
    return out
