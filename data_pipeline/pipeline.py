"""The grain input pipeline: sample dicts on disk -> batches of network inputs and head targets.

Flow of one element (all host-side numpy, in grain worker processes when
``config.data.num_workers > 0``)::

    source index ──► source[i] (sample dict, data_pipeline.sample; native data: its PNG
                     fields decoded once and then read from the decode cache,
                     config.data.decode_cache, formats.decode_cache)
                 ──► one affine = letterbox ∘ (rotation, flips, zoom/shift; train only),
                     then (train, config.data.train_crop > 0) a crop × crop window of that frame
                     around the grasps (augment.crop_window):
                     RGB, depth and the instance mask resampled once into the S × S input;
                     grasps through the same matrix, those whose centre leaves the input dropped
                 ──► photometric jitter, depth noise                  (train only)
                 ──► S = concat(RGB, D, M_e, M_g)  (Eq. 1, channel set = config.data.channels),
                     computed in the input frame (features.observation_to_input)
                 ──► head targets (targets.encode_targets, attention = targets.attention_target)
                 ──► gt_* padded to config.data.max_grasps
    then batch (config.data.batch_size) ──► worker processes ──► iterator

The channels of ``batch["image"]`` and their normalisation are :mod:`data_pipeline.features`'s;
the grasp prior is ``<root>/grasp_prior.npy`` (uniform where the data has none).

Randomness: shuffling uses a seed derived from ``config.seed``; augmentation
uses grain's ``random_map``, whose per-element generator is seeded from
(derived seed, element position in the repeated, shuffled stream), i.e. from
(seed, epoch, index). Batching happens on the random-access dataset before
the worker processes, so a batch is the same set of elements in the same
order for any ``num_workers``.

Replicas (``replica_seeds``, a vmapped sweep group's seeds): one train stream per seed, each
exactly the stream a run with ``config.seed = seed`` reads alone, their batches stacked on a
leading replica axis (every leaf ``[R, B, ...]``) inside the same grain dataset, so one
iterator, one set of worker processes and one checkpointed position serve all replicas.

Train: shuffled, reshuffled every epoch, ``num_epochs`` (None = forever), last
partial batch dropped; ``config.data.scenario_repeats`` lists a scenario's samples r times per
epoch (:mod:`data_pipeline.repeats`). Eval: fixed order, one pass, the last batch padded with
``valid = False`` rows so every image is seen exactly once.

Batch (leading dim ``B = config.data.batch_size``; ``P`` = grid locations, ``N = max_grasps``):

==================  ===================  ==================================================
key                 shape, dtype         meaning
==================  ===================  ==================================================
``image``           [B, S, S, C] f32     normalised input, channels as in data_pipeline.features
``targets``         dict of [B, P, ...]  obj, cls, box, angle, weight, att (data_pipeline.targets)
``gt_grasps``       [B, N, 5] f32        (cx, cy, w, h, θ) in input pixels after letterbox
``gt_class``        [B, N] int32         class id, 0 where padded
``gt_object``       [B, N] int32         index of the grasp's object in the sample
                                         (``grasp_object``): the alternative grasps of one
                                         object share it; -1 where padded
``gt_valid``        [B, N] bool          real grasp (not padding)
``gt_visibility``   [B, N] f32           v_i of the grasp's object (Eq. 2)
``scenario``        [B] int32            vocabulary.SCENARIOS id, -1 unknown
``letterbox``       [B, 3] f32           (scale, pad_x, pad_y): original px =
                                         (input px − pad)/scale; in train mode "original" is
                                         the augmented image
``index``           [B] int32            sample index in the split, -1 for padding rows
``valid``           [B] bool             False for eval padding rows and skipped bad samples
==================  ===================  ==================================================
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import cv2
import grain
import ml_collections
import numpy as np
from absl import logging

from data_pipeline import augment, features, repeats
from data_pipeline import config as data_config
from data_pipeline import targets as targets_lib
from data_pipeline.formats import native, sources
from data_pipeline.sample import SampleError
from jgrasp.core import geometry, grid

_SHUFFLE_STREAM, _AUGMENT_STREAM = 0, 1
_MAX_SKIP_TRIES = 32


# Sample fields no example is built from (the evaluation's slices read them from the source):
# a native record's amodal masks cost a zlib inflate and an unpack per read.
UNREAD_FIELDS = ("amodal_masks",)


def derived_seed(seed: int, stream: int) -> int:
    """An independent 32-bit seed per use of the one root ``config.seed``."""
    return int(np.random.SeedSequence([int(seed), stream]).generate_state(1)[0])


def preprocess(
    rgb: np.ndarray,
    depth: np.ndarray,
    data_cfg: ml_collections.ConfigDict,
    prior: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """One raw observation -> ``(image [S, S, C] float32, letterbox [3])``, as in eval batches.

    For inference outside the pipeline (ONNX predictor, online layer).
    """
    h, w = depth.shape
    affine, letterbox = augment.letterbox_affine(h, w, data_cfg.image_size)
    return features.observation_to_input(rgb, depth, affine, data_cfg, prior), letterbox


# ---------------------------------------------------------------------------------------------
# One element
# ---------------------------------------------------------------------------------------------


class ExampleBuilder:
    """Source index (+ generator) -> one un-batched training/eval example (dict of numpy arrays).

    Picklable (holds the source, which stores paths only, and the config as a
    plain dict), so grain can ship it to worker processes. Used through
    :meth:`random_map` (train) and :meth:`map` (eval).
    """

    def __init__(
        self,
        source,
        data_cfg: ml_collections.ConfigDict,
        prior: np.ndarray | None,
        *,
        train: bool,
        crop_batches: int | None = None,
    ):
        self._source = source
        self._cfg = ml_collections.ConfigDict(data_cfg.to_dict())
        self._prior = prior
        self._train = train
        self._size = int(data_cfg.image_size)
        self._num_skipped = 0  # per process
        if data_cfg.bad_sample not in ("error", "skip"):
            raise ValueError(
                f"config.data.bad_sample must be 'error' or 'skip', got {data_cfg.bad_sample!r}"
            )
        if data_cfg.nan_depth not in ("error", "zero"):
            raise ValueError(
                f"config.data.nan_depth must be 'error' or 'zero', got {data_cfg.nan_depth!r}"
            )
        data_config.num_input_channels(data_cfg.channels)
        geometry = data_cfg.augment.get("whole_frame_geometry", "full")  # absent in older runs
        if geometry not in data_config.WHOLE_FRAME_GEOMETRIES:
            raise ValueError(
                "config.data.augment.whole_frame_geometry must be one of "
                f"{data_config.WHOLE_FRAME_GEOMETRIES}, got {geometry!r}"
            )
        self._flips_only = geometry == "flips"
        grid.level_shapes(self._size)  # raises if not a multiple of 32
        self._crop = int(data_cfg.train_crop) if train else 0
        if self._crop and (not 0 < self._crop <= self._size or self._crop % grid.STRIDES[-1]):
            raise ValueError(
                f"config.data.train_crop = {self._crop}: must be 0 or a multiple of "
                f"{grid.STRIDES[-1]} <= config.data.image_size = {self._size}"
            )
        # Stream positions below this are cropped (None: all); whole batches keep shapes uniform.
        self._crop_elements = (
            None if crop_batches is None else int(crop_batches) * int(data_cfg.batch_size)
        )

    # grain entry points -----------------------------------------------------------------------

    def random_map(self, item: tuple[int, int], rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Train: ``(stream position, source index)`` -> element; a bad sample is an error or (skip)
        replaced by the next good one. The position decides whether the element is cropped."""
        position, index = item
        cropped = self._crop_elements is None or int(position) < self._crop_elements
        crop = self._crop if cropped else 0
        n = len(self._source)
        for attempt in range(_MAX_SKIP_TRIES):
            i = (int(index) + attempt) % n
            try:
                return self.example(self._read(i), i, rng, crop=crop)
            except Exception as e:  # noqa: BLE001 - re-raised with the file named, or counted
                self._handle_bad(i, e)
        raise SampleError(
            f"{self._describe_source()}: {_MAX_SKIP_TRIES} consecutive bad samples "
            f"from index {index}; is the dataset corrupt?"
        )

    def map(self, index: int) -> dict[str, np.ndarray]:
        """Eval: builds element ``index`` unaugmented.

        ``-1`` (padding) or a skipped sample gives ``valid=False``.
        """
        if index < 0:
            return self.padding_example(-1)
        try:
            return self.example(self._read(index), index, None)
        except Exception as e:  # noqa: BLE001
            self._handle_bad(index, e)
            return self.padding_example(index)

    # the transform ----------------------------------------------------------------------------

    def example(
        self, sample: dict[str, Any], index: int, rng: np.random.Generator | None, crop: int = 0
    ) -> dict[str, np.ndarray]:
        """The whole per-sample transform (see module docstring); ``rng=None`` = no augmentation.

        ``crop > 0``: the output is a ``crop × crop`` window of the ``image_size`` frame
        (``config.data.train_crop``), with labels and letterbox moved with it; ``crop = 0`` (a
        whole frame) with ``config.data.augment.whole_frame_geometry = "flips"`` keeps only the
        draw's flips of its geometry.
        """
        cfg, size = self._cfg, self._size
        src = sample.get("source", "<unknown source>")
        try:
            rgb, depth = sample["rgb"], self._checked_depth(sample["depth"], src)
            sample_grasps = geometry.validate_grasps(sample["grasps"], src)
            h, w = depth.shape
            aug = (
                augment.draw_augmentation(rng, cfg.augment, h, w)
                if rng is not None and cfg.augment.enabled
                else augment.Augmentation()
            )
            if not crop and self._flips_only:
                aug = aug.flips_only()  # drawn in full first: the random stream stays the same
            lb_affine, letterbox = augment.letterbox_affine(h, w, size)
            affine = augment.compose(lb_affine, aug.affine(h, w))
            if crop:
                jitter = rng.uniform(-1.0, 1.0, size=2) if rng is not None else np.zeros(2)
                x0, y0 = augment.crop_window(
                    augment.apply_to_points(affine, sample_grasps[:, :2]),
                    size,
                    crop,
                    jitter * float(cfg.train_crop_jitter) * crop,
                )
                affine = augment.compose([[1.0, 0.0, -x0], [0.0, 1.0, -y0]], affine)
                letterbox = letterbox - np.array([0.0, x0, y0], np.float32)
                size = crop
            image = features.observation_to_input(
                rgb, depth, affine, cfg, self._prior, aug=aug, rng=rng, size=size
            )
            mask = augment.warp_mask(sample["instance_mask"], affine, size)
            grasps, keep = augment.transform_labels(sample_grasps, affine, size)

            visibility = np.asarray(sample["object_visibility"], np.float32)
            grasp_object = np.asarray(sample["grasp_object"], np.int32)
            grasp_vis = visibility[grasp_object] if len(grasps) else np.zeros(0, np.float32)
            grasps, cls, grasp_object = (
                grasps[keep],
                sample["grasp_class"][keep],
                grasp_object[keep],
            )
            quality, grasp_vis = sample["grasp_quality"][keep], grasp_vis[keep]
            head_targets = targets_lib.encode_targets(
                grasps,
                cls,
                quality,
                grasp_vis,
                targets_lib.attention_target(
                    mask,
                    visibility,
                    sample["adjacency"],
                    seam_px=int(cfg.targets.get("att_seam_px", 0)),
                ),
                size,
                size_ratio=cfg.targets.size_ratio,
                min_weight=cfg.targets.min_weight,
                grasp_object=grasp_object,
                grasps_per_object=int(cfg.targets.grasps_per_object),
                max_gt=int(cfg.targets.get("max_gt", 0)),
                object_balance=float(cfg.targets.get("object_balance", 0.0)),
                alternatives=bool(cfg.targets.get("alternatives", False)),
            )
            gt = self._padded_ground_truth(grasps, cls, grasp_object, quality, grasp_vis, src)
        except SampleError:
            raise
        except geometry.DegenerateGraspError as e:  # already names the file
            raise SampleError(f"{e} (sample {index})") from e
        except Exception as e:  # noqa: BLE001 - the message must name the file
            raise SampleError(f"{src}: sample {index}: {type(e).__name__}: {e}") from e
        return {
            "image": image,
            "targets": head_targets,
            **gt,
            "scenario": np.int32(sample["scenario"]),
            "letterbox": letterbox,
            "index": np.int32(index),
            "valid": np.bool_(True),
        }

    def padding_example(self, index: int) -> dict[str, np.ndarray]:
        """An all-zero element with ``valid=False`` (eval padding, skipped eval samples)."""
        size, n = self._size, int(self._cfg.max_grasps)
        c = data_config.num_input_channels(self._cfg.channels)
        empty = targets_lib.encode_targets(
            np.zeros((0, 5)),
            np.zeros(0, np.int32),
            np.zeros(0),
            np.zeros(0),
            np.zeros((size, size), np.float32),
            size,
            max_gt=int(self._cfg.targets.get("max_gt", 0)),
            alternatives=bool(self._cfg.targets.get("alternatives", False)),
        )
        return {
            "image": np.zeros((size, size, c), np.float32),
            "targets": empty,
            "gt_grasps": np.zeros((n, 5), np.float32),
            "gt_class": np.zeros(n, np.int32),
            "gt_object": np.full(n, -1, np.int32),
            "gt_valid": np.zeros(n, bool),
            "gt_visibility": np.zeros(n, np.float32),
            "scenario": np.int32(-1),
            "letterbox": np.array([1.0, 0.0, 0.0], np.float32),
            "index": np.int32(index),
            "valid": np.bool_(False),
        }

    # helpers ----------------------------------------------------------------------------------

    def _read(self, index: int) -> dict[str, Any]:
        try:
            return self._source[index]
        except SampleError:
            raise
        except Exception as e:  # noqa: BLE001 - a reader bug or corrupt record without a file name
            raise SampleError(f"{self._describe_source()}[{index}]: {type(e).__name__}: {e}") from e

    def _handle_bad(self, index: int, error: Exception) -> None:
        if self._cfg.bad_sample != "skip":
            raise error
        self._num_skipped += 1
        logging.warning(
            "Skipping bad sample %d (%d skipped so far in process %d): %s",
            index,
            self._num_skipped,
            os.getpid(),
            error,
        )

    def _checked_depth(self, depth: np.ndarray, src: str) -> np.ndarray:
        depth = np.asarray(depth, np.float32)
        bad = ~np.isfinite(depth)
        if bad.any():
            if self._cfg.nan_depth == "error":
                raise SampleError(
                    f"{src}: depth has {int(bad.sum())} NaN/inf pixels "
                    f"(config.data.nan_depth='error')"
                )
            depth = np.where(bad, 0.0, depth).astype(np.float32)
        return depth

    def _padded_ground_truth(self, grasps, cls, obj, quality, vis, src) -> dict[str, np.ndarray]:
        n = int(self._cfg.max_grasps)
        if len(grasps) > n:
            logging.log_first_n(
                logging.WARNING,
                "%s: %d grasps > config.data.max_grasps=%d; keeping the "
                "best by quality (reported for the first 5 such images only)",
                5,
                src,
                len(grasps),
                n,
            )
            order = np.argsort(-np.asarray(quality), kind="stable")[:n]
            grasps, cls, obj, vis = grasps[order], cls[order], obj[order], vis[order]
        k = len(grasps)
        out = {
            "gt_grasps": np.zeros((n, 5), np.float32),
            "gt_class": np.zeros(n, np.int32),
            "gt_object": np.full(n, -1, np.int32),
            "gt_valid": np.zeros(n, bool),
            "gt_visibility": np.zeros(n, np.float32),
        }
        out["gt_grasps"][:k] = grasps
        out["gt_class"][:k] = cls
        out["gt_object"][:k] = obj
        out["gt_valid"][:k] = True
        out["gt_visibility"][:k] = vis
        return out

    def _describe_source(self) -> str:
        return getattr(self._source, "root", None) or type(self._source).__name__


class _Indices:
    """A random-access list of source indices (grain source); ``-1`` entries are eval padding."""

    def __init__(self, indices: Sequence[int]):
        self._indices = np.asarray(indices, np.int64)

    def __len__(self) -> int:
        return len(self._indices)

    def __getitem__(self, i: int) -> int:
        return int(self._indices[i])


class _StackedReplicas:
    """Random access to R batched streams at once: element i = their i-th batches stacked,
    every leaf ``[R, B, ...]`` (a grain source, so the stack runs inside the worker processes)."""

    def __init__(self, streams: Sequence[grain.MapDataset]):
        if not streams:
            raise ValueError("replica_seeds is empty: give one seed per replica")
        self._streams = list(streams)

    def __len__(self) -> int:
        return min(len(s) for s in self._streams)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return _stack([s[i] for s in self._streams])


def _stack(trees: list[Any]) -> Any:
    """Nested dicts of arrays (same structure) -> one such dict, leaves stacked on a new axis 0."""
    if isinstance(trees[0], dict):
        return {k: _stack([t[k] for t in trees]) for k in trees[0]}
    return np.stack(trees)


def _init_worker(worker_index: int, worker_count: int) -> None:
    del worker_index, worker_count
    cv2.setNumThreads(
        1
    )  # parallelism comes from the worker processes; 2+ OpenCV threads each oversubscribe


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------


def _with_position(position: int, index: int) -> tuple[int, int]:
    return position, index


def make_dataset(
    config: ml_collections.ConfigDict,
    split: str,
    *,
    train: bool,
    num_epochs: int | None = None,
    process_index: int = 0,
    process_count: int = 1,
    source=None,
    crop_batches: int | None = None,
    replica_seeds: Sequence[int] | None = None,
) -> grain.IterDataset:
    """The batched grain dataset of ``split`` (see the module docstring for the batch layout).

    Args:
      config: the experiment config; reads ``config.seed`` and ``config.data``.
      split: "train", "val" or "test".
      train: shuffle + augment + drop the last partial batch (True), or one fixed-order pass with
        the last batch padded (False).
      num_epochs: train passes over the data, None = forever. Eval always makes one pass.
      process_index, process_count: this host's shard of the split (pass ``jax.process_index()``,
        ``jax.process_count()``): host k reads indices k, k + count, ...; all hosts yield the same
        number of batches.
      source: a random-access source of sample dicts (``__len__``, ``__getitem__``); default
        ``data_pipeline.formats.sources.make_source(config.data, split)`` without
        :data:`UNREAD_FIELDS`.
      crop_batches: train with ``config.data.train_crop > 0``: the first this many batches are
        crops, the later ones whole frames (None: every batch is cropped). The trainer passes
        ``train_crop_fraction`` of its steps (``jgrasp.train.loop.crop_batches``).
      replica_seeds: train only: one stream per seed in place of ``config.seed``'s, stacked
        (every leaf ``[R, B, ...]``, replica r = the stream of ``replica_seeds[r]``); see the
        module docstring. None: the one stream of ``config.seed`` (leaves ``[B, ...]``).
    """
    data_cfg = config.data
    if source is None:
        source = sources.make_source(data_cfg, split, skip_fields=UNREAD_FIELDS)
    if len(source) == 0:
        raise SampleError(f"{data_cfg.root}: split {split!r} is empty")
    prior = (
        features.load_grasp_prior(os.path.join(data_cfg.root, native.GRASP_PRIOR_FILE))
        if data_cfg.channels == "full"
        else None
    )
    builder = ExampleBuilder(source, data_cfg, prior, train=train, crop_batches=crop_batches)
    batch_size = int(data_cfg.batch_size)
    n = len(source)
    # Hosts step in lockstep, so every host must yield the same number of batches: train drops
    # the < process_count samples that do not divide evenly, eval pads all hosts to one length.
    # Repeats (train only) are listed before the host split, so hosts still share one length.
    order = np.arange(n)
    if train and (factors := repeats.repeat_factors(data_cfg)):
        order = repeats.repeated_indices(
            source, factors, skip_bad=data_cfg.get("bad_sample", "error") == "skip"
        )
        logging.info(
            "scenario_repeats %s: a train epoch lists %d samples of %d", factors, len(order), n
        )
    usable = n if not train else len(order) // process_count * process_count
    shard = order[:usable][process_index::process_count]

    if train:
        if num_epochs is not None and len(shard) * num_epochs < batch_size:
            raise ValueError(
                f"{data_cfg.root}: split {split!r} has {len(shard)} samples on this host; "
                f"{num_epochs} epoch(s) do not fill one batch of {batch_size}"
            )

        def stream(seed: int) -> grain.MapDataset:
            return (
                grain.MapDataset.source(_Indices(shard))
                .shuffle(seed=derived_seed(seed, _SHUFFLE_STREAM))
                .repeat(num_epochs)
                # The stream position rides along (train_crop's switch); random_map's
                # per-element generators are seeded by position, so they are the same with
                # or without it.
                .map_with_index(_with_position)
                .random_map(builder.random_map, seed=derived_seed(seed, _AUGMENT_STREAM))
                .batch(batch_size, drop_remainder=True)
            )

        if replica_seeds is None:
            ds = stream(config.seed)
        else:
            ds = grain.MapDataset.source(_StackedReplicas([stream(s) for s in replica_seeds]))
    else:
        if replica_seeds is not None:
            raise ValueError("replica_seeds: per-replica streams are for training only")
        per_host = -(-n // process_count)
        padded = np.full(-(-per_host // batch_size) * batch_size, -1)
        padded[: len(shard)] = shard
        ds = grain.MapDataset.source(_Indices(padded)).map(builder.map).batch(batch_size)

    workers = int(data_cfg.num_workers)
    # With workers, each one buffers worker_buffer_size finished batches; a read-ahead inside the
    # workers as well would only multiply the memory held (workers x buffers x batch bytes).
    ds = ds.to_iter_dataset(
        grain.ReadOptions(
            num_threads=max(1, int(data_cfg.num_threads)) if workers == 0 else 1,
            prefetch_buffer_size=int(data_cfg.prefetch_buffer_size) if workers == 0 else 0,
        )
    )
    if workers > 0:
        ds = ds.mp_prefetch(
            grain.MultiprocessingOptions(
                num_workers=workers, per_worker_buffer_size=int(data_cfg.worker_buffer_size)
            ),
            worker_init_fn=_init_worker,
        )
    return ds


def make_iterator(
    config: ml_collections.ConfigDict,
    split: str,
    *,
    train: bool,
    num_epochs: int | None = None,
    process_index: int = 0,
    process_count: int = 1,
    source=None,
    crop_batches: int | None = None,
    replica_seeds: Sequence[int] | None = None,
) -> grain.DatasetIterator:
    """``iter(make_dataset(...))``: a grain iterator with ``get_state()`` / ``set_state(state)``.

    Checkpoint it with orbax through ``grain.checkpoint.CheckpointSave(iterator)`` /
    ``grain.checkpoint.CheckpointRestore(iterator)`` (handler
    ``grain.checkpoint.CheckpointHandler``); restoring into a fresh iterator yields exactly the
    batch that would have come next. With ``num_workers > 0`` call ``iterator.close()`` (or drop
    it) when done to stop the workers.
    """
    return iter(
        make_dataset(
            config,
            split,
            train=train,
            num_epochs=num_epochs,
            process_index=process_index,
            process_count=process_count,
            source=source,
            crop_batches=crop_batches,
            replica_seeds=replica_seeds,
        )
    )
