"""``make_source``: the one place that turns ``config.data`` into a random-access Source.

Fields read from ``data_cfg`` (``config.data``):

* ``format``: ``"native"`` | ``"cornell"`` | ``"jacquard"`` | ``"yolo_obb"``;
* ``root``: the dataset folder;
* ``nan_depth``: ``"zero"`` | ``"error"`` (public formats; native data has no NaN);
* ``degenerate_grasps`` (optional, default ``"error"``): ``"error"`` | ``"skip"``;
* ``jacquard_depth`` (optional, default ``"perfect"``): ``"perfect"`` | ``"stereo"`` | ``"none"``;
* ``cornell_depth`` (optional, default ``"auto"``): ``"auto"`` | ``"tiff"`` | ``"pcd"`` | ``"none"``.

Every Source has ``__len__`` and ``__getitem__(i) -> sample dict`` and pickles
as paths and options (grain's ``RandomAccessDataSource`` protocol).
"""

from __future__ import annotations

from data_pipeline.formats import cornell, jacquard, native, yolo_obb

FORMATS = ("native", "cornell", "jacquard", "yolo_obb")


def make_source(data_cfg, split: str):
    """The Source of ``split`` ("train" | "val" | "test"; public formats also "all")."""
    fmt, root = data_cfg.format, data_cfg.root
    nan_depth = data_cfg.get("nan_depth", "zero")
    degenerate = data_cfg.get("degenerate_grasps", "error")
    if fmt == "native":
        return native.NativeSource(root, split)
    elif fmt == "cornell":
        return cornell.CornellSource(root, split, depth=data_cfg.get("cornell_depth", "auto"),
                                     nan_depth=nan_depth, degenerate=degenerate)
    elif fmt == "jacquard":
        return jacquard.JacquardSource(root, split, depth=data_cfg.get("jacquard_depth", "perfect"),
                                       nan_depth=nan_depth, degenerate=degenerate)
    elif fmt == "yolo_obb":
        return yolo_obb.YoloObbSource(root, split, nan_depth=nan_depth, degenerate=degenerate)
    raise ValueError(f"config.data.format must be one of {FORMATS}, got {fmt!r}")
