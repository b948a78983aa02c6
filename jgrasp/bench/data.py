"""Input-pipeline throughput: ``python -m jgrasp.bench.data [--root data/quickstart] [--batches 6]``.

``--draw batch.png`` also draws one augmented train batch (RGB with the ground
truth rectangles, D, M_e, M_g, and the stride-8 objectness/attention targets).

Prints samples/s of the train pipeline (augmentation, full 6-channel input,
target encoding) for 0 and 2 grain workers at 320 and 640 px. Reads the first
native dataset found (``--root``, default ``data/quickstart`` then ``data/tiny``),
otherwise an in-memory source of :func:`synthetic_samples` (640×480), and says which.

:func:`synthetic_samples` is also the test fixture of the pipeline tests: a
few filled rectangles per image whose grasps are known exactly.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from data_pipeline import sample as sample_lib


def synthetic_samples(num: int, height: int = 120, width: int = 160, *, seed: int = 0,
                      max_objects: int = 4) -> list[dict]:
    """``num`` sample dicts of random rectangles painted on a textured table.

    Each object is a filled rectangle (own colour, raised 2-6 cm above a table
    at 0.8 m) with one grasp equal to the rectangle, class ``i % 5``; visible
    masks are the painted pixels (later objects occlude earlier ones).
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
            one = sample_lib.rasterize_grasps(grasps[i:i + 1], height, width) > 0
            rgb[one] = rng.integers(120, 255, size=3)
            depth[one] = 0.8 - rng.uniform(0.02, 0.06)
            mask[one] = i + 1
        depth[rng.uniform(size=depth.shape) < 0.01] = 0.0  # sensor holes
        vis = np.array([(mask == i + 1).sum() / max((sample_lib.rasterize_grasps(grasps[i:i + 1], height, width)
                                                      > 0).sum(), 1) for i in range(m)], np.float32)
        out.append(sample_lib.make_sample(
            image_id=f"synthetic-{k:05d}", source=f"<synthetic {k}>", rgb=rgb, depth=depth, grasps=grasps,
            grasp_class=np.arange(m) % 5, grasp_object=np.arange(m), instance_mask=mask,
            object_class=np.arange(m) % 5, object_visibility=np.clip(vis, 0, 1), scenario=int(k % 4)))
    return out


def _config(root: str, size: int, workers: int, batch_size: int):
    import ml_collections

    from data_pipeline import config as data_config

    c = ml_collections.ConfigDict({"seed": 0})
    c.data = data_config.default()
    c.data.root = root
    c.data.image_size = size
    c.data.num_workers = workers
    c.data.batch_size = batch_size
    return c


def _source(roots: list[str]):
    """``(root, None, description)`` for the first native dataset found, else an in-memory source."""
    for root in roots:
        if os.path.exists(os.path.join(root, "manifest.json")):
            return root, None, f"native dataset {root}"
    return "<in-memory>", synthetic_samples(64, 480, 640), "in-memory synthetic source (64 samples, 640x480)"


def measure(root: str, size: int, workers: int, batches: int, batch_size: int, source) -> float:
    """Samples/s of the train iterator after one warm-up batch (worker start-up excluded)."""
    from data_pipeline import pipeline

    it = pipeline.make_iterator(_config(root, size, workers, batch_size), "train", train=True, source=source)
    try:
        next(it)
        start = time.perf_counter()
        for _ in range(batches):
            next(it)
        return batches * batch_size / (time.perf_counter() - start)
    finally:
        if hasattr(it, "close"):
            it.close()


def draw_batch(batch: dict, path: str, rows: int = 4) -> None:
    """Draws up to ``rows`` examples of a batch as a PNG: one row per example, one column per map."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jgrasp.core import geometry, grid

    image = batch["image"]
    b, size, _, c = image.shape
    rows = min(rows, b)
    level0 = grid.level_slices(size)[0]
    g0 = size // grid.STRIDES[0]
    names = ["RGB + gt", "D", "M_e", "M_g"][: 1 + max(0, c - 3)] + ["obj (s=8)", "att (s=8)"]
    fig, axes = plt.subplots(rows, len(names), figsize=(2.2 * len(names), 2.2 * rows), squeeze=False)
    for r in range(rows):
        rgb = np.ascontiguousarray((image[r, ..., :3] * 255).astype(np.uint8))
        gt = batch["gt_grasps"][r][batch["gt_valid"][r]]
        for corners in geometry.grasps_to_corners(gt):
            cv2.polylines(rgb, [np.round(corners - 0.5).astype(np.int32)], True, (255, 0, 0), 1)
            cv2.line(rgb, *[tuple(np.round(p - 0.5).astype(int)) for p in corners[:2]], (0, 255, 0), 1)
        maps = [rgb] + [image[r, ..., 3 + k] for k in range(c - 3)]
        maps += [batch["targets"]["obj"][r, level0].reshape(g0, g0), batch["targets"]["att"][r, level0].reshape(g0, g0)]
        for ax, name, m in zip(axes[r], names, maps, strict=True):
            ax.imshow(m, cmap=None if m.ndim == 3 else "viridis", interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(name, fontsize=8)
        axes[r, 0].set_ylabel(f"index {batch['index'][r]}", fontsize=7)
    fig.suptitle("train batch: closing edges green, jaws red", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", action="append", default=None,
                        help="dataset folder(s) to try in order (default: data/quickstart, data/tiny)")
    parser.add_argument("--batches", type=int, default=6)
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument("--draw", default=None, help="also draw one 320 px train batch to this PNG")
    args = parser.parse_args()
    root, source, what = _source(args.root or ["data/quickstart", "data/tiny"])
    print(f"data: {what}; train mode, channels=full, batch_size={args.batch_size}, "
          f"{args.batches} timed batches after 1 warm-up")
    if args.draw:
        from data_pipeline import pipeline

        batch = next(pipeline.make_iterator(_config(root, 320, 0, args.batch_size), "train", train=True,
                                            source=source))
        draw_batch(batch, args.draw)
        print(f"wrote {args.draw}")
    print(f"{'size':>6} {'workers':>8} {'samples/s':>10}")
    for size in (320, 640):
        for workers in (0, 2):
            rate = measure(root, size, workers, args.batches, args.batch_size, source)
            print(f"{size:>6} {workers:>8} {rate:>10.1f}", flush=True)


if __name__ == "__main__":
    main()
