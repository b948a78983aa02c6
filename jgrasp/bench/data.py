"""Pipeline throughput: ``python -m jgrasp.bench.data [--root data/quickstart] [--batches 6]``.

``--draw batch.png`` also draws one augmented train batch (RGB with the ground
truth rectangles, D, M_e, M_g, and the stride-8 objectness/attention targets).

Prints samples/s of the train pipeline (augmentation, full 6-channel input,
target encoding) for 0 and 2 grain workers at 320 and 640 px. Reads the first
native dataset found (``--root``, default ``data/quickstart`` then ``data/tiny``),
otherwise an in-memory source of painted rectangles
(:func:`data_pipeline.synth.rectangles.synthetic_samples`, 640×480), and says which.

``--stages [--samples 100]`` instead times one train sample stage by stage
(:func:`stage_costs`: read, PNG decode or decode-cache load, draw, warps, photometric jitter,
each Eq. 1 channel, labels, targets, batching), in milliseconds per sample, for
``--crop`` px crops of the ``--size`` px frame and for whole frames, each with the decode
cache off and on (a fresh cache in a temporary folder, built by a first pass that is timed
too), the two interleaved sample by sample and checked to give bit-identical examples.
Needs a native dataset; writes ``--out`` (JSON, with the CPU and the load average).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import os
import tempfile
import time
from collections.abc import Callable, Iterator

import cv2
import grain
import matplotlib
import ml_collections
import numpy as np

from data_pipeline import augment, features, pipeline
from data_pipeline import config as data_config
from data_pipeline import targets as targets_lib
from data_pipeline.formats import decode_cache, native, sources
from data_pipeline.synth.rectangles import synthetic_samples
from jgrasp.bench import results as bench_results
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


# ---------------------------------------------------------------------------------------------
# Per-stage cost of one train sample (--stages)
# ---------------------------------------------------------------------------------------------


_WARP_STAGES = ("warp: RGB", "warp: depth", "warp: prior table")


def _warp_stage(image, *args, nearest: bool = False, **kwargs) -> str:
    """Which of ``_WARP_STAGES`` a call of ``augment.warp_image`` is."""
    del args, kwargs
    if nearest:
        return _WARP_STAGES[1]
    return _WARP_STAGES[0] if np.asarray(image).dtype == np.uint8 else _WARP_STAGES[2]


# (stage, owner, attribute): the functions of one sample's path (ExampleBuilder.random_map and
# what it calls) that are timed. A stage is a function's time minus that of the timed functions
# it calls, so the stages of a sample add up to its whole time; a callable stage names it
# from the call's arguments.
_STAGES: tuple[tuple[str | Callable[..., str], object, str], ...] = (
    ("read: record, unpack, checks", native.NativeSource, "__getitem__"),
    ("read: field decode (PNGs, masks)", native, "_decode_field"),
    ("read: decode-cache load", decode_cache.DecodeCache, "load"),
    ("read: decode-cache write", decode_cache.DecodeCache, "save"),
    ("augment: draw", augment, "draw_augmentation"),
    (_warp_stage, augment, "warp_image"),
    ("warp: inside mask", augment, "inside_mask"),
    ("warp: instance mask", augment, "warp_mask"),
    ("photometric: colour", augment, "jitter_colour"),
    ("photometric: depth noise", augment, "noisy_depth"),
    ("Eq. 1: padding, prior cast", features, "observation_to_input"),
    ("Eq. 1: RGB/255, stacking", features, "input_channels"),
    ("Eq. 1: D", features, "normalised_depth"),
    ("Eq. 1: M_e", features, "edge_map"),
    ("Eq. 1: M_g (resize, blur)", features, "grasp_prior_map"),
    ("Eq. 1: M_g support plane", features, "support_surface"),
    ("labels: transform", augment, "transform_labels"),
    ("targets: attention", targets_lib, "attention_target"),
    ("targets: encode", targets_lib, "encode_targets"),
    ("rest: checks, crop window, gt padding", pipeline.ExampleBuilder, "random_map"),
)
_TOTAL, _BATCH = "total per sample", "batching (grain .batch)"


class _StageTimer:
    """Accumulates the exclusive wall time of each stage (``_STAGES``), in seconds."""

    def __init__(self):
        self.seconds: dict[str, float] = collections.defaultdict(float)
        self._children: list[float] = []  # time spent in timed callees, one slot per open call

    def wrap(self, fn: Callable, stage: str | Callable[..., str]) -> Callable:
        def timed(*args, **kwargs):
            self._children.append(0.0)
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - start
                name = stage(*args, **kwargs) if callable(stage) else stage
                self.seconds[name] += elapsed - self._children.pop()
                if self._children:
                    self._children[-1] += elapsed

        return timed

    @contextlib.contextmanager
    def patched(self) -> Iterator[None]:
        """``_STAGES``' functions replaced by timed ones for the duration of the block."""
        originals = [(owner, attr, getattr(owner, attr)) for _, owner, attr in _STAGES]
        try:
            for (stage, owner, attr), (_, _, fn) in zip(_STAGES, originals, strict=True):
                setattr(owner, attr, self.wrap(fn, stage))
            yield
        finally:
            for owner, attr, fn in originals:
                setattr(owner, attr, fn)


_OFF, _BUILD, _ON = "decode every read", "cache: first pass", "cache: later passes"


def stage_costs(
    root: str, *, size: int, crop: int, samples: int, batch_size: int = 8, seed: int = 0
) -> dict:
    """Milliseconds per train sample of each stage (``_STAGES``), decode cache off and on.

    ``samples`` train samples of the native dataset at ``root`` in a shuffled order, each
    built with its own generator at ``size`` px (``crop`` > 0: ``crop`` px crops). The cache
    arm reads a fresh cache in a temporary folder: its first pass over the samples writes
    it, the timed pass reads it, interleaved sample by sample with the uncached arm.

    Batching does not depend on the arm (the examples are the same): it is timed once, on
    four batches, and counted in every arm's total.

    Returns ``{arm: {stage: ms}}`` for the arms ``_OFF``, ``_BUILD``, ``_ON`` (each with
    ``_BATCH`` and ``_TOTAL``, their sum), and ``"identical"``: whether both arms gave
    bit-identical examples.
    """
    cfg = _config(root, size, 0, batch_size)
    cfg.data.train_crop = crop
    prior = features.load_grasp_prior(os.path.join(root, native.GRASP_PRIOR_FILE))
    timers = {arm: _StageTimer() for arm in (_OFF, _BUILD, _ON)}
    kept = []  # examples for the batching
    identical = True
    with tempfile.TemporaryDirectory(prefix="jgrasp-decode-cache-") as cache:
        cfg.data.decode_cache_dir = cache
        builders = {}
        for arm, on in ((_OFF, False), (_ON, True)):
            cfg.data.decode_cache = on
            source = sources.make_source(cfg.data, "train", skip_fields=pipeline.UNREAD_FIELDS)
            builders[arm] = pipeline.ExampleBuilder(source, cfg.data, prior, train=True)
        order = np.random.default_rng(seed).permutation(len(source))[:samples]

        def build(arm: str, timer: str, i: int) -> dict:
            with timers[timer].patched():
                return builders[arm].random_map((0, int(i)), np.random.default_rng([seed, i]))

        for i in order[:4]:  # warm-up (first calls, page cache); the cache is not written yet
            builders[_OFF].random_map((0, int(i)), np.random.default_rng([seed, i]))
        for i in order:
            build(_ON, _BUILD, i)
        for k, i in enumerate(order):
            pair = (_OFF, _ON) if k % 2 == 0 else (_ON, _OFF)  # alternate who goes first
            out = {arm: build(arm, arm, i) for arm in pair}
            identical &= _same(out[_OFF], out[_ON])
            if len(kept) < 4 * batch_size:
                kept.append(out[_OFF])
    batching = _batching_ms(kept, batch_size)
    costs = {}
    for arm, timer in timers.items():
        ms = {stage: 1e3 * s / len(order) for stage, s in timer.seconds.items()}
        ms[_BATCH] = batching
        ms[_TOTAL] = sum(ms.values())
        costs[arm] = ms
    return {**costs, "identical": bool(identical)}


def _batching_ms(examples: list[dict], batch_size: int, repeats: int = 3) -> float:
    """Milliseconds per sample of grain's batching of ``examples`` (whole batches; the
    fastest of ``repeats`` passes, as the first one also pays for fresh memory)."""
    batches = grain.MapDataset.source(examples).batch(batch_size, drop_remainder=True)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for b in range(len(batches)):
            batches[b]
        best = min(best, time.perf_counter() - start)
    return 1e3 * best / max(1, len(batches) * batch_size)


def _same(a, b) -> bool:
    """Bit-identical nested dicts of arrays (dtype, shape and every byte)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def print_stage_costs(costs: dict[str, dict]) -> None:
    """``{mode: stage_costs(...)}`` as a table: a row per stage, per mode the columns
    off (decode every read), 1st (the cache's first pass: decodes and writes it) and on
    (later passes: read it)."""
    width = 8
    stages = [_BATCH, _TOTAL]
    for stage, _, _ in reversed(_STAGES):
        stages[:0] = list(_WARP_STAGES) if callable(stage) else [stage]
    print(f"{'':<38}" + "".join(f"{mode:>{3 * width}}" for mode in costs))
    heads = ("off", "1st", "on") * len(costs)
    print(f"{'ms per sample':<38}" + "".join(f"{h:>{width}}" for h in heads))
    for stage in stages:
        cells = [costs[mode][arm].get(stage) for mode in costs for arm in (_OFF, _BUILD, _ON)]
        if any(c is not None for c in cells):
            text = ("-" if c is None else f"{c:.2f}" for c in cells)
            print(f"{stage:<38}" + "".join(f"{t:>{width}}" for t in text))
    for mode, c in costs.items():
        print(f"{mode}: cached and uncached examples bit-identical: {c['identical']}")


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
    parser.add_argument("--stages", action="store_true", help="time each stage of one sample")
    parser.add_argument("--samples", type=int, default=100, help="--stages: samples timed")
    parser.add_argument("--size", type=int, default=320, help="--stages: frame side, px")
    parser.add_argument("--crop", type=int, default=192, help="--stages: train crop side, px")
    parser.add_argument("--out", default="runs/bench/data_stages.json", help="--stages: JSON")
    args = parser.parse_args()
    root, source, what = _source(args.root or ["data/quickstart", "data/tiny"])
    if args.stages:
        if source is not None:
            raise SystemExit("--stages needs a native dataset: make data EXP=quickstart")
        results = bench_results.start(root=root, samples=args.samples)  # prints the CPU line
        print(f"data: {what}; train mode, channels=full, {args.samples} samples")
        modes = {f"crop {args.crop} of {args.size}": args.crop, f"frame {args.size}": 0}
        results["ms_per_sample"] = {
            mode: stage_costs(root, size=args.size, crop=crop, samples=args.samples)
            for mode, crop in modes.items()
        }
        print_stage_costs(results["ms_per_sample"])
        bench_results.finish(results, args.out)
        return
    bench_results.start()  # prints the CPU line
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
