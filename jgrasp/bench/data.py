"""Pipeline throughput: ``python -m jgrasp.bench.data [--root data/quickstart] [--batches 6]``.

``--draw batch.png`` also draws one augmented train batch (RGB with the ground
truth rectangles, D, M_e, M_g, and the stride-8 objectness/attention targets).

Prints samples/s of the train pipeline (augmentation, full 6-channel input,
target encoding) for 0 and 2 grain workers at 320 and 640 px. Reads the first
native dataset found (``--root``, default ``data/quickstart`` then ``data/tiny``),
otherwise an in-memory source of painted rectangles
(:func:`data_pipeline.synth.rectangles.synthetic_samples`, 640×480), and says which.
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import matplotlib
import ml_collections
import numpy as np

from data_pipeline import config as data_config
from data_pipeline import pipeline
from data_pipeline.synth.rectangles import synthetic_samples
from jgrasp.core import geometry, grid

matplotlib.use("Agg")  # files only
import matplotlib.pyplot as plt  # noqa: E402  (after the headless backend is chosen)


def _config(root: str, size: int, workers: int, batch_size: int):
    c = ml_collections.ConfigDict({"seed": 0})
    c.data = data_config.default()
    c.data.root = root
    c.data.image_size = size
    c.data.num_workers = workers
    c.data.batch_size = batch_size
    return c


def _source(roots: list[str]):
    """``(root, None, description)`` of the first native dataset found, else an in-memory one."""
    for root in roots:
        if os.path.exists(os.path.join(root, "manifest.json")):
            return root, None, f"native dataset {root}"
    return (
        "<in-memory>",
        synthetic_samples(64, 480, 640),
        "in-memory synthetic source (64 samples, 640x480)",
    )


def measure(root: str, size: int, workers: int, batches: int, batch_size: int, source) -> float:
    """Samples/s of the train iterator after one warm-up batch (worker start-up excluded)."""
    it = pipeline.make_iterator(
        _config(root, size, workers, batch_size), "train", train=True, source=source
    )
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
    """Draws up to ``rows`` examples of a batch as a PNG: a row per example, a column per map."""
    image = batch["image"]
    b, size, _, c = image.shape
    rows = min(rows, b)
    level0 = grid.level_slices(size)[0]
    g0 = size // grid.STRIDES[0]
    names = ["RGB + gt", "D", "M_e", "M_g"][: 1 + max(0, c - 3)] + ["obj (s=8)", "att (s=8)"]
    fig, axes = plt.subplots(
        rows, len(names), figsize=(2.2 * len(names), 2.2 * rows), squeeze=False
    )
    for r in range(rows):
        rgb = np.ascontiguousarray((image[r, ..., :3] * 255).astype(np.uint8))
        gt = batch["gt_grasps"][r][batch["gt_valid"][r]]
        for corners in geometry.grasps_to_corners(gt):
            cv2.polylines(rgb, [np.round(corners - 0.5).astype(np.int32)], True, (255, 0, 0), 1)
            cv2.line(
                rgb, *[tuple(np.round(p - 0.5).astype(int)) for p in corners[:2]], (0, 255, 0), 1
            )
        maps = [rgb] + [image[r, ..., 3 + k] for k in range(c - 3)]
        maps += [
            batch["targets"]["obj"][r, level0].reshape(g0, g0),
            batch["targets"]["att"][r, level0].reshape(g0, g0),
        ]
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
    parser.add_argument(
        "--root",
        action="append",
        default=None,
        help="dataset folder(s) to try in order (default: data/quickstart, data/tiny)",
    )
    parser.add_argument("--batches", type=int, default=6)
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument("--draw", default=None, help="also draw one 320 px train batch to this PNG")
    args = parser.parse_args()
    root, source, what = _source(args.root or ["data/quickstart", "data/tiny"])
    print(
        f"data: {what}; train mode, channels=full, batch_size={args.batch_size}, "
        f"{args.batches} timed batches after 1 warm-up"
    )
    if args.draw:
        batch = next(
            pipeline.make_iterator(
                _config(root, 320, 0, args.batch_size), "train", train=True, source=source
            )
        )
        draw_batch(batch, args.draw)
        print(f"wrote {args.draw}")
    print(f"{'size':>6} {'workers':>8} {'samples/s':>10}")
    for size in (320, 640):
        for workers in (0, 2):
            rate = measure(root, size, workers, args.batches, args.batch_size, source)
            print(f"{size:>6} {workers:>8} {rate:>10.1f}", flush=True)


if __name__ == "__main__":
    main()
