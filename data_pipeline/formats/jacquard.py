"""Jacquard grasp dataset reader (Depierre, Dellandréa, Chen 2018).

Folder layout (any nesting; files are found by ``**/*_grasps.txt``)::

    <object>/<n>_<object>_RGB.png              RGB, 1024 x 1024
    <object>/<n>_<object>_perfect_depth.tiff   rendered depth, float32 metres
    <object>/<n>_<object>_stereo_depth.tiff    simulated stereo depth, float32 metres (may hold NaN)
    <object>/<n>_<object>_mask.png             object mask (0 background)
    <object>/<n>_<object>_grasps.txt           one grasp per line: x;y;θ;w;h

Grasp lines are ``x;y;θ in degrees;opening;jaw size`` in pixel indices of
the 1024² image, y down. Verified against ggcnn (dougsm/ggcnn,
utils/dataset_processing/grasp.py, ``load_from_jacquard_file``): it builds
``Grasp(center=(y, x), angle=-θ·π/180, length=w, width=h)``, where ``length``
is the extent along the grasp axis (the opening it regresses as width) and
``width`` the jaw; ggcnn's angle is anticlockwise on screen and its
``as_gr`` steps along ``(cos a, −sin a)`` in (x, y). With ``a = −θ`` the
closing direction is ``(cos θ, sin θ)`` in image axes: Jacquard's θ already
is jgrasp's θ (from +x towards +y, y down). So ``(cx, cy, w, h, θ) =
(x + ½, y + ½, w, h, radians(θ))`` (the ½ moves pixel indices to our
pixel-centre convention).

The mask gives one object per image: every grasp belongs to object 0 and the
instance mask is ``mask > 0`` (label 1). Jacquard objects carry no part class:
``class_id`` (default 0) is used for all.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from data_pipeline.formats import common
from data_pipeline.sample import Sample, SampleError, make_sample
from jgrasp.core import geometry

DEPTH_CHOICES = ("perfect", "stereo", "none")
_SUFFIX = "_grasps.txt"


def read_grasp_file(path: str) -> np.ndarray:
    """Jacquard ``*_grasps.txt`` -> ``[N, 5]`` (cx, cy, w, h, θ) in jgrasp convention (px, rad)."""
    common.require_file(path, "grasp")
    rows = []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            parts = line.strip().split(";")
            try:
                if len(parts) != 5:
                    raise ValueError(f"{len(parts)} fields")
                rows.append([float(v) for v in parts])
            except ValueError as e:
                raise SampleError(
                    f"{path}:{lineno}: expected 'x;y;theta;w;h', got {line.strip()!r} ({e})"
                ) from e
    g = np.array(rows, np.float64).reshape(-1, 5)
    x, y, theta_deg, w, h = g.T
    return np.stack(
        [
            x + common.INDEX_TO_CORNER,
            y + common.INDEX_TO_CORNER,
            w,
            h,
            geometry.wrap_angle(geometry.deg2rad(theta_deg)),
        ],
        axis=-1,
    )


class JacquardSource(common.FolderSource):
    """One split of a Jacquard folder as sample dicts (split by ``splits.split_of(image_id)``)."""

    FORMAT = "Jacquard"

    def __init__(
        self,
        root: str,
        split: str = "train",
        *,
        depth: str = "perfect",
        nan_depth: str = "zero",
        degenerate: str = "error",
        class_id: int = 0,
    ):
        super().__init__(root, split, nan_depth=nan_depth, degenerate=degenerate)
        self.depth = common.check_choice("depth", depth, DEPTH_CHOICES)
        self.class_id = int(class_id)
        prefixes = self._find_prefixes("*" + _SUFFIX, _SUFFIX)
        self._items = self._select(prefixes, [os.path.basename(p) for p in prefixes])

    def _load(self, prefix: str) -> Sample:
        grasp_file = prefix + _SUFFIX
        rgb = common.read_rgb(prefix + "_RGB.png")
        h, w = rgb.shape[:2]
        depth = None
        if self.depth != "none":
            depth = self._read_depth(f"{prefix}_{self.depth}_depth.tiff", h, w)
        grasps = read_grasp_file(grasp_file)
        grasps = grasps[common.keep_valid_grasps(grasps, self.degenerate, grasp_file)]
        n = len(grasps)
        return make_sample(
            image_id=os.path.basename(prefix),
            source=grasp_file,
            rgb=rgb,
            depth=depth,
            grasps=grasps,
            grasp_class=np.full(n, self.class_id, np.int32),
            grasp_object=np.zeros(n, np.int32),
            instance_mask=self._mask(prefix + "_mask.png", h, w),
            object_class=np.array([self.class_id]),
            object_visibility=np.ones(1, np.float32),
        )

    @staticmethod
    def _mask(path: str, h: int, w: int) -> np.ndarray:
        if not os.path.isfile(path):  # the mask is a convenience, not needed for the grasps
            return np.zeros((h, w), np.int32)
        mask = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_UNCHANGED)
        if mask is None:
            raise SampleError(f"{path}: cannot decode the mask image (corrupt or truncated?)")
        if mask.ndim == 3:
            mask = mask.max(axis=2)
        if mask.shape != (h, w):
            raise SampleError(f"{path}: mask is {mask.shape}, the RGB image {(h, w)}")
        return (mask > 0).astype(np.int32)
