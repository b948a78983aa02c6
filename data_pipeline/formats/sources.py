"""``make_source``: the one place that turns ``config.data`` into a random-access Source.

Fields read from ``data_cfg`` (``config.data``):

* ``format``: ``"native"`` | ``"cornell"`` | ``"jacquard"`` | ``"yolo_obb"``;
* ``root``: the dataset folder;
* ``nan_depth``: ``"zero"`` | ``"error"`` (public formats; native data has no NaN);
* ``degenerate_grasps`` (optional, default ``"error"``): ``"error"`` | ``"skip"``;
* ``jacquard_depth`` (optional, default ``"perfect"``): ``"perfect"`` | ``"stereo"`` | ``"none"``;
* ``cornell_depth`` (optional, default ``"auto"``): ``"auto"`` | ``"tiff"`` | ``"pcd"`` |
  ``"none"``;
* ``missing_labels`` (optional, default ``"error"``): YOLO-OBB images without a label file,
  ``"error"`` | ``"empty"`` (an image without grasps);
* ``decode_cache`` (optional, default True), ``decode_cache_dir`` (optional, default ``""`` =
  ``<root>/decode_cache``): native only, where decoded PNG fields are kept between reads
  (:mod:`data_pipeline.formats.decode_cache`); the public formats decode every read.

Every Source has ``__len__`` and ``__getitem__(i) -> sample dict`` and pickles
as paths and options (grain's ``RandomAccessDataSource`` protocol).
"""

from __future__ import annotations

import os
from collections.abc import Collection

from data_pipeline import vocabulary
from data_pipeline.formats import cornell, jacquard, native, yolo_obb
from jgrasp.core.errors import ConfigError

FORMATS = ("native", "cornell", "jacquard", "yolo_obb")


def make_source(data_cfg, split: str, skip_fields: Collection[str] = ()):
    """The Source of ``split`` ("train" | "val" | "test"; public formats also "all").

    ``skip_fields``: optional sample fields the caller does not read, left undecoded where the
    format stores them (native ``amodal_masks``; the public formats have none of them).
    """
    fmt, root = data_cfg.format, data_cfg.root
    nan_depth = data_cfg.get("nan_depth", "zero")
    degenerate = data_cfg.get("degenerate_grasps", "error")
    if fmt == "native":
        return native.NativeSource(
            root, split, cache_dir=decode_cache_dir(data_cfg), skip_fields=skip_fields
        )
    elif fmt == "cornell":
        return cornell.CornellSource(
            root,
            split,
            depth=data_cfg.get("cornell_depth", "auto"),
            nan_depth=nan_depth,
            degenerate=degenerate,
        )
    elif fmt == "jacquard":
        return jacquard.JacquardSource(
            root,
            split,
            depth=data_cfg.get("jacquard_depth", "perfect"),
            nan_depth=nan_depth,
            degenerate=degenerate,
        )
    elif fmt == "yolo_obb":
        return yolo_obb.YoloObbSource(
            root,
            split,
            nan_depth=nan_depth,
            degenerate=degenerate,
            missing_labels=data_cfg.get("missing_labels", "error"),
        )
    raise ValueError(f"config.data.format must be one of {FORMATS}, got {fmt!r}")


def decode_cache_dir(data_cfg) -> str | None:
    """The native decode-cache folder ``config.data`` asks for, None when the cache is off.

    ``decode_cache`` (optional, default True) switches it; ``decode_cache_dir`` (optional,
    default "") names the folder, "" = ``<root>/decode_cache``.
    """
    if not data_cfg.get("decode_cache", True):
        return None
    return data_cfg.get("decode_cache_dir", "") or os.path.join(data_cfg.root, "decode_cache")


def dataset_num_classes(data_cfg) -> tuple[int | None, str]:
    """``(class count, where it comes from)`` of the dataset; ``None`` if the format has no names.

    YOLO-OBB: the names of ``data.yaml``; native (synthetic): the part vocabulary; Cornell and
    Jacquard carry no classes (every grasp is class 0).
    """
    if data_cfg.format == "yolo_obb":
        return len(yolo_obb.read_class_names(data_cfg.root)), os.path.join(
            data_cfg.root, yolo_obb.DATA_YAML
        )
    if data_cfg.format == "native":
        return len(
            vocabulary.PART_CLASSES
        ), "the synthetic part vocabulary (data_pipeline.vocabulary)"
    return None, ""


def check_num_classes(data_cfg) -> None:
    """Raises ConfigError when ``config.data.num_classes`` differs from the dataset's class count.

    A dataset with more classes would train its extra ids as all-zero one-hot targets; one with
    fewer would train heads that never see a positive. Checked once at start-up.
    """
    n, where = dataset_num_classes(data_cfg)
    if n is not None and n != int(data_cfg.num_classes):
        raise ConfigError(
            f"config.data.num_classes = {data_cfg.num_classes} but {where} names {n} classes: "
            f"set --config.data.num_classes={n}"
        )
