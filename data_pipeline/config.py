"""Defaults of ``config.data``: where the dataset lives and how a sample becomes a batch.

Read by :mod:`data_pipeline.pipeline` (and, for the shared fields ``root``,
``image_size``, ``channels`` and ``num_classes``, by the model, train and eval
stages). Every field is documented where it is set.
"""

from __future__ import annotations

import ml_collections

from data_pipeline.vocabulary import SCENARIOS

CHANNEL_SETS: dict[str, tuple[str, ...]] = {
    "rgb": ("r", "g", "b"),
    "rgbd": ("r", "g", "b", "depth"),
    "full": ("r", "g", "b", "depth", "edge", "prior"),
}
"""Input channels per ``config.data.channels``, in tensor order (Eq. 1: RGB, D, M_e, M_g)."""

WHOLE_FRAME_GEOMETRIES = ("full", "flips")
"""``config.data.augment.whole_frame_geometry``: what of its geometry a whole-frame training batch
keeps (:meth:`data_pipeline.augment.Augmentation.flips_only`)."""


def num_input_channels(channels: str) -> int:
    """3, 4 or 6 for ``"rgb"``, ``"rgbd"``, ``"full"``."""
    if channels not in CHANNEL_SETS:
        raise ValueError(
            f"config.data.channels must be one of {sorted(CHANNEL_SETS)}, got {channels!r}"
        )
    return len(CHANNEL_SETS[channels])


def image_shape(data_cfg) -> tuple[int, int, int]:
    """``(S, S, C_in)`` of one network input: ``data.image_size`` square, Eq. 1's channels."""
    size = int(data_cfg.image_size)
    return (size, size, num_input_channels(data_cfg.channels))


def default() -> ml_collections.ConfigDict:
    """The ``config.data`` section."""
    c = ml_collections.ConfigDict()

    # --- Dataset -----------------------------------------------------------------------------
    c.root = "data/quickstart"  # dataset folder (native: manifest.json + shards + grasp_prior.npy)
    # Dataset format: "native" | "cornell" | "jacquard" | "yolo_obb" (formats.sources.make_source)
    c.format = "native"
    c.num_classes = 5  # part classes (data_pipeline.vocabulary.PART_CLASSES)
    # NaN/inf depth pixels: "zero" -> hole (0 m), "error" -> SampleError naming the file
    c.nan_depth = "zero"
    # Public formats: zero-size/non-finite rectangle -> "error" | "skip" it
    c.degenerate_grasps = "error"
    # Cornell depth source: "auto" | "tiff" | "pcd" | "none" (formats.cornell)
    c.cornell_depth = "auto"
    c.jacquard_depth = "perfect"  # Jacquard depth: "perfect" | "stereo" | "none" (formats.jacquard)
    c.missing_labels = "error"  # YOLO-OBB image without a label file: "error" | "empty" (no grasps)
    # Unreadable/invalid sample: "error" raises (naming the file), "skip" logs and counts it;
    # train then uses the next good sample, eval marks it valid=False.
    c.bad_sample = "error"
    # Train epochs list each sample of a scenario this many times (an integer >= 1; val and test
    # are never repeated): more steps on the scenes a detector finds hardest, the others fewer
    # (data_pipeline.repeats). All 1: the plain data order.
    c.scenario_repeats = ml_collections.ConfigDict({name: 1 for name in SCENARIOS})
    # Native format: keep each record's decoded RGB, depth and instance mask on disk after its
    # first read (formats.decode_cache: atomic, checksummed, rebuilt when a shard changes) and
    # read them back instead of decoding the PNGs again; the batches are bit-identical. Costs
    # 11 bytes per pixel on disk (1.07 MiB per 320 × 320 scene, ~4× the shards) for the splits
    # read. Saves ~4 ms per 320 × 320 sample (a 192 px crop costs ~13 ms) from its second read.
    c.decode_cache = True
    c.decode_cache_dir = ""  # its folder; "" = <root>/decode_cache

    # --- Network input -----------------------------------------------------------------------
    c.image_size = 320  # square input side S in pixels, a multiple of 32 (the coarsest stride)
    c.channels = "full"  # "rgb" (3) | "rgbd" (4) | "full" (6): RGB, D, M_e, M_g of Eq. 1
    # Depth channel D = clip((depth_m − median of valid depth) / depth_scale, ±depth_clip);
    # holes -> 0.
    c.depth_scale = 0.1  # metres per unit of the normalised depth channel
    c.depth_clip = 5.0  # |D| bound after scaling (so far-away outliers cannot dominate)
    # Value of letterbox padding and of pixels rotated in from outside, all channels
    c.pad_value = 0.0
    # Train on square crops of this side (px, a multiple of 32, <= image_size) of the augmented
    # image_size frame; 0 = the whole frame. A crop step costs ~(crop / image_size)² of a
    # whole-frame step. The window is centred on the labelled grasps' bounding box, moved by
    # U(−j, j) · crop per axis (j = train_crop_jitter) and kept inside the frame
    # (augment.crop_window).
    c.train_crop = 0
    c.train_crop_jitter = 0.125
    # Fraction of the run's steps (the first ones) that train on crops; the rest see the whole
    # frame. The network is evaluated on the whole frame, and its GroupNorm and attention
    # statistics differ there: trained on crops only, the size regression stays off at eval, and a
    # whole-frame tail of 20 % of the steps brings it back (README § Results).
    c.train_crop_fraction = 0.8

    # --- Batching ----------------------------------------------------------------------------
    c.batch_size = 8  # per host; eval keeps the last partial batch, padded, with batch["valid"]
    # Nmax: gt_* arrays padded/truncated to this many grasps (best quality kept, logged)
    c.max_grasps = 128
    c.num_workers = 0  # grain worker processes; 0 = transform in the calling process
    # Host memory held ≈ num_workers × worker_buffer_size × one batch (B·S²·C·4 bytes + targets).
    # Finished batches each worker keeps ready (grain MultiprocessingOptions)
    c.worker_buffer_size = 2
    # num_workers == 0 only: batches read ahead in-process (grain ReadOptions)
    c.prefetch_buffer_size = 2
    c.num_threads = 1  # num_workers == 0 only: in-process reader threads (grain ReadOptions)

    # --- Augmentation (train only; each op drawn independently per sample) --------------------
    a = c.augment = ml_collections.ConfigDict()
    a.enabled = True  # master switch; eval never augments
    a.rotation_prob = 1.0  # probability of a rotation about the image centre
    a.rotation_range_deg = 180.0  # angle ~ U(−range, +range) degrees; 180 = any angle
    a.hflip_prob = 0.5  # mirror left-right
    a.vflip_prob = 0.0  # mirror top-bottom (rotation by any angle already covers most of it)
    a.scale_prob = 1.0  # probability of a random zoom + shift (the crop)
    a.scale_range = (0.75, 1.25)  # zoom factor ~ U(lo, hi) about the image centre
    a.translate_frac = 0.1  # shift ~ U(−f, f) · image side, per axis, after the zoom
    # Geometry of the whole-frame training batches: "full" (the rotation, zoom and shift above, as
    # on crops) or "flips" (only the mirror flips: the frames keep the camera's own perspective and
    # scale, which evaluation sees, as detectors switch their strongest augmentation off for the
    # last epochs). Every batch is whole-frame where config.data.train_crop = 0.
    a.whole_frame_geometry = "full"
    a.photometric_prob = 0.8  # probability of colour jitter (applied to RGB before M_e is computed)
    a.brightness = 0.15  # additive brightness delta ~ U(−b, b), RGB in [0, 1]
    a.contrast = 0.25  # contrast factor ~ U(1 − c, 1 + c) about the image mean
    a.saturation = 0.3  # saturation factor ~ U(1 − s, 1 + s) about the grey image
    a.depth_noise_prob = 0.5  # probability of depth noise
    a.depth_noise_std = 0.002  # Gaussian noise std on valid depth, metres
    a.depth_dropout = 0.01  # fraction of valid depth pixels turned into holes (sensor dropouts)

    # --- Target encoding (data_pipeline.targets.encode_targets) ------------------------------
    t = c.targets = ml_collections.ConfigDict()
    # A grasp of size max(w, h) goes to the first level with ratio · stride >= size
    t.size_ratio = 8.0
    t.min_weight = 0.25  # floor of the visibility weight of a positive
    # Exponent α of the per-object factor (n̄ / n_o)^α on the positives' weights (targets.py
    # rule 5: n_o the cells object o kept, n̄ their mean in the image): 0 = off, 1 = every object
    # of an image weighs the same (times its visibility) however many grasps it has labelled.
    # The rule assigner's positives only (not with loss.assigner = "tal").
    t.object_balance = 0.0
    # Objectness positives per object: its k best grasps (0 = every grasp); see targets.py
    t.grasps_per_object = 0
    # Padded gt slots carried in the targets (gt_box/gt_cls/gt_weight) for loss.assigner="tal";
    # 0 = none.
    t.max_gt = 0
    # Each cell's alternative grasp in another direction carried in the targets (box_alt,
    # angle_alt, objc_alt; targets.py rule 4), what loss.alternative_targets reads; False = none.
    t.alternatives = False
    # Eq. 4 in the attention target: pixels within this many input pixels of an adjacent
    # object j get v_i·(1 − A_ij) (targets.attention_target); 0 = off, Eq. 4 unused.
    t.att_seam_px = 0
    return c
