"""Table 3's scene slices and Table 4's object areas, read from a synthetic sample (host, numpy).

The paper's Table 3 has rows "strong reflection" and "pose deflection" beside its scenarios.
The generator stores, per scene, what decides them (``scene_spec``,
:mod:`data_pipeline.synth.scenes`), so they are slices of the test split, not scenarios:

* **strong_reflection**: at least ``config.eval.reflection_metal_fraction`` of the
  labelled objects' visible pixels belong to metal parts (``objects[i].part.metal``,
  the parts that get specular highlights and depth holes in
  :mod:`data_pipeline.synth.render`).
* **pose_deflection**: the camera's optical axis is tilted from the vertical by at
  least ``config.eval.deflection_tilt_deg`` (from the stored ``camera.eye`` and
  ``camera.target``; the generator draws the tilt uniformly in
  ``[0, scenes.camera_tilt_deg]``). The parts' own tilt is not stored as a number (only
  their settled quaternions, whose rest pose differs per part shape), so this is the
  view's deflection, not the parts'.

Samples without a ``scene_spec`` (public formats), or whose spec lacks a slice's setting,
belong to no slice (an image is in a slice's row only when its setting is known); without
``amodal_masks`` the size bins fall back to the rectangle area
(:mod:`jgrasp.eval.metrics`).
"""

from __future__ import annotations

import json

import numpy as np

SLICE_NAMES = ("strong_reflection", "pose_deflection")


def camera_tilt_deg(camera: dict) -> float:
    """Angle (degrees) between the optical axis (eye -> target) and straight down."""
    axis = np.asarray(camera["target"], np.float64) - np.asarray(camera["eye"], np.float64)
    norm = float(np.linalg.norm(axis))
    if norm == 0:
        raise ValueError("camera eye and target coincide")
    return float(np.degrees(np.arccos(np.clip(-axis[2] / norm, -1.0, 1.0))))


def metal_fraction(spec: dict, instance_mask: np.ndarray) -> float:
    """Fraction of the labelled objects' visible pixels on metal parts (0 when nothing is visible).

    ``instance_mask`` ``[H, W] int``: 0 background, ``j + 1`` = labelled object ``j``, which is
    ``spec["objects"][spec["labels"]["object_index"][j]]``.
    """
    kept = spec["labels"]["object_index"]
    metal = np.array([bool(spec["objects"][i]["part"].get("metal", False)) for i in kept], bool)
    counts = np.bincount(np.asarray(instance_mask, np.int64).ravel(), minlength=len(kept) + 1)[
        1 : len(kept) + 1
    ]
    total = counts.sum()
    return float(counts[metal].sum() / total) if total else 0.0


def scene_slices(sample: dict, eval_cfg) -> dict[str, bool]:
    """``{slice name: bool}`` of one sample (module docstring); ``{}`` without a ``scene_spec``."""
    raw = sample.get("scene_spec")
    if not raw:
        return {}
    spec = json.loads(raw) if isinstance(raw, str) else raw
    out = {}
    # A spec from another generator version may lack a setting: that slice is unknown, not False.
    if "object_index" in spec.get("labels", {}) and "objects" in spec:
        fraction = metal_fraction(spec, sample["instance_mask"])
        out["strong_reflection"] = fraction >= float(eval_cfg.reflection_metal_fraction)
    camera = spec.get("camera", {})
    if "eye" in camera and "target" in camera:
        out["pose_deflection"] = camera_tilt_deg(camera) >= float(eval_cfg.deflection_tilt_deg)
    return out


def object_areas(sample: dict) -> np.ndarray | None:
    """``[M] float64`` amodal-mask area (px², original image) per object; None without masks."""
    masks = sample.get("amodal_masks")
    if masks is None:
        return None
    return np.asarray(masks, bool).reshape(len(masks), -1).sum(axis=1).astype(np.float64)


def annotate(results: list[dict], source, eval_cfg) -> None:
    """Adds ``slices`` and ``gt_object_area`` (metrics' optional keys) to each result, in place.

    ``source[result["index"]]`` must be the sample the result was computed on.
    """
    for r in results:
        sample = source[int(r["index"])]
        slices = scene_slices(sample, eval_cfg)
        if slices:
            r["slices"] = slices
        areas = object_areas(sample)
        obj = np.asarray(r.get("gt_object", []), np.int64).reshape(-1)
        if areas is not None and (not len(obj) or (obj.min() >= 0 and obj.max() < len(areas))):
            r["gt_object_area"] = areas[obj]
