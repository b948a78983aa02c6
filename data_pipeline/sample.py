"""The sample dict: what every reader (synthetic or public format) returns.

One sample is a plain ``dict[str, np.ndarray | str]`` with these keys:

=====================  ===================  =====================================================
key                    shape, dtype         meaning, units
=====================  ===================  =====================================================
``image_id``           str                  stable identifier (file stem or scene id)
``source``             str                  path of the file it came from (for error messages)
``rgb``                [H, W, 3] uint8      colour image, RGB order
``depth``              [H, W] float32       metric depth along the optical axis, metres;
                                            ``0.0`` = no reading (sensor hole). Never NaN:
                                            readers turn NaN into 0 or raise (config).
``instance_mask``      [H, W] int32         visible instance map: 0 background, ``i + 1`` = object i
``grasps``             [N, 5] float32       (cx, cy, w, h, θ): pixels, radians, in the convention
                                            of jgrasp.core.geometry
``grasp_class``        [N] int32            class id of the grasped part (data_pipeline.vocabulary)
``grasp_object``       [N] int32            index of the object each grasp belongs to
``grasp_quality``      [N] float32          1.0 = succeeded in simulation / human label;
                                            geometric candidates carry their score in (0, 1]
``object_class``       [M] int32            class id per object
``object_visibility``  [M] float32          v_i of Eq. 2, in [0, 1]
``adjacency``          [M, M] float32       A_ij of Eq. 4
``K``                  [3, 3] float32       camera intrinsics (pixels); NaN-free, identity-like
                                            default for public data without calibration
``T_base_cam``         [4, 4] float32       camera-to-robot-base rigid transform (metres)
``scenario``           [] int32             scenario id (vocabulary.SCENARIOS), -1 unknown
=====================  ===================  =====================================================

Public formats without masks or objects get one object per grasp, visibility 1
and an instance mask of filled grasp rectangles (:func:`make_sample` does it).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from data_pipeline import features
from data_pipeline.vocabulary import UNKNOWN_SCENARIO
from jgrasp.core import geometry
from jgrasp.core.errors import UserError

Sample = dict[str, Any]

REQUIRED_KEYS = (
    "image_id",
    "source",
    "rgb",
    "depth",
    "instance_mask",
    "grasps",
    "grasp_class",
    "grasp_object",
    "grasp_quality",
    "object_class",
    "object_visibility",
    "adjacency",
    "K",
    "T_base_cam",
    "scenario",
)


class SampleError(UserError):
    """Bad input; the message always names the file and the problem."""


def default_intrinsics(height: int, width: int, fov_deg: float = 60.0) -> np.ndarray:
    """A pinhole K for data that ships none: principal point at the centre, given vertical FoV."""
    f = 0.5 * height / np.tan(np.deg2rad(fov_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=np.float32)


def rasterize_grasps(grasps: np.ndarray, height: int, width: int) -> np.ndarray:
    """Instance map ``[H, W] int32`` of filled grasp rectangles (grasp i -> label i + 1)."""
    mask = np.zeros((height, width), np.int32)
    corners = geometry.grasps_to_corners(grasps)
    # Larger rectangles first, so small ones stay visible where they overlap.
    order = np.argsort(-(grasps[:, 2] * grasps[:, 3])) if len(grasps) else []
    for i in order:
        cv2.fillPoly(mask, [np.round(corners[i] - 0.5).astype(np.int32)], int(i) + 1)
    return mask


def make_sample(
    *,
    image_id: str,
    source: str,
    rgb: np.ndarray,
    depth: np.ndarray | None,
    grasps: np.ndarray,
    grasp_class: np.ndarray | None = None,
    grasp_quality: np.ndarray | None = None,
    grasp_object: np.ndarray | None = None,
    instance_mask: np.ndarray | None = None,
    object_class: np.ndarray | None = None,
    object_visibility: np.ndarray | None = None,
    adjacency: np.ndarray | None = None,
    K: np.ndarray | None = None,
    T_base_cam: np.ndarray | None = None,
    scenario: int = UNKNOWN_SCENARIO,
) -> Sample:
    """Builds a complete, validated sample; fills what a public format lacks.

    Missing objects: one object per grasp (class = grasp class, visibility 1,
    instance mask = filled rectangles, adjacency from Eq. 4).
    Missing depth: zeros (no reading).
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise SampleError(f"{source}: RGB image must be [H, W, 3], got shape {rgb.shape}")
    h, w = rgb.shape[:2]
    grasps = geometry.validate_grasps(np.asarray(grasps, np.float32).reshape(-1, 5), source)
    n = len(grasps)
    grasp_class = (
        np.zeros(n, np.int32) if grasp_class is None else np.asarray(grasp_class, np.int32)
    )
    grasp_quality = (
        np.ones(n, np.float32) if grasp_quality is None else np.asarray(grasp_quality, np.float32)
    )
    if depth is None:
        depth = np.zeros((h, w), np.float32)
    depth = np.asarray(depth, np.float32)
    if depth.shape != (h, w):
        raise SampleError(f"{source}: depth shape {depth.shape} does not match RGB {rgb.shape[:2]}")
    if grasp_object is None:
        grasp_object = np.arange(n, dtype=np.int32)
        object_class = grasp_class.copy()
        object_visibility = np.ones(n, np.float32)
        if instance_mask is None:
            instance_mask = rasterize_grasps(grasps, h, w)
    m = len(object_class)
    if instance_mask is None:
        instance_mask = np.zeros((h, w), np.int32)
    if object_visibility is None:
        object_visibility = np.ones(m, np.float32)
    if adjacency is None:
        centres, angles = _object_centres_angles(grasps, np.asarray(grasp_object), m)
        adjacency = features.adjacency_matrix(centres, angles)
    sample = {
        "image_id": str(image_id),
        "source": str(source),
        "rgb": rgb.astype(np.uint8),
        "depth": depth,
        "instance_mask": np.asarray(instance_mask, np.int32),
        "grasps": grasps,
        "grasp_class": grasp_class,
        "grasp_object": np.asarray(grasp_object, np.int32),
        "grasp_quality": grasp_quality,
        "object_class": np.asarray(object_class, np.int32),
        "object_visibility": np.asarray(object_visibility, np.float32),
        "adjacency": np.asarray(adjacency, np.float32),
        "K": (default_intrinsics(h, w) if K is None else np.asarray(K, np.float32)),
        "T_base_cam": (
            np.eye(4, dtype=np.float32)
            if T_base_cam is None
            else np.asarray(T_base_cam, np.float32)
        ),
        "scenario": np.int32(scenario),
    }
    validate_sample(sample)
    return sample


def _object_centres_angles(grasps, grasp_object, m):
    centres = np.zeros((m, 2), np.float32)
    angles = np.zeros(m, np.float32)
    for j in range(m):
        sel = grasp_object == j
        if sel.any():
            centres[j] = grasps[sel, :2].mean(axis=0)
            angles[j] = grasps[sel, 4][0]
    return centres, angles


def validate_sample(sample: Sample) -> None:
    """Raises :class:`SampleError` naming ``sample['source']`` if a key, shape or value is wrong."""
    src = sample.get("source", "<unknown source>")
    missing = [k for k in REQUIRED_KEYS if k not in sample]
    if missing:
        raise SampleError(f"{src}: sample is missing keys {missing}")
    h, w = sample["rgb"].shape[:2]
    if sample["rgb"].dtype != np.uint8 or sample["rgb"].shape != (h, w, 3):
        raise SampleError(
            f"{src}: rgb must be [H, W, 3] uint8, got {sample['rgb'].shape} {sample['rgb'].dtype}"
        )
    d = sample["depth"]
    if d.shape != (h, w):
        raise SampleError(f"{src}: depth shape {d.shape} does not match RGB {(h, w)}")
    if not np.isfinite(d).all():
        raise SampleError(f"{src}: depth has {int((~np.isfinite(d)).sum())} NaN/inf pixels")
    if (d < 0).any():
        raise SampleError(f"{src}: depth has negative values (min {float(d.min()):.3g} m)")
    if sample["instance_mask"].shape != (h, w):
        raise SampleError(
            f"{src}: instance mask shape {sample['instance_mask'].shape} "
            f"does not match RGB {(h, w)}"
        )
    n = len(sample["grasps"])
    for k in ("grasp_class", "grasp_object", "grasp_quality"):
        if sample[k].shape != (n,):
            raise SampleError(f"{src}: {k} must have shape ({n},), got {sample[k].shape}")
    m = len(sample["object_class"])
    if sample["object_visibility"].shape != (m,) or sample["adjacency"].shape != (m, m):
        raise SampleError(f"{src}: object arrays disagree on the object count {m}")
    if n and (sample["grasp_object"].max() >= m or sample["grasp_object"].min() < 0):
        raise SampleError(f"{src}: grasp_object indexes past the {m} objects")
    if sample["K"].shape != (3, 3) or sample["T_base_cam"].shape != (4, 4):
        raise SampleError(f"{src}: K must be [3, 3] and T_base_cam [4, 4]")
