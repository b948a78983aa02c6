"""Table 3 slices and Table 4 object areas from a hand-built synthetic sample."""

from __future__ import annotations

import json

import numpy as np
import pytest

from jgrasp.eval import config as eval_config
from jgrasp.eval import slices


def _sample(metal, tilt_deg, visible_px, with_masks=True):
    """Objects 0..n-1 kept (spec objects 10+j), object j has ``visible_px[j]`` visible pixels."""
    h = w = 20
    mask = np.zeros(h * w, np.int32)
    start = 0
    for j, n in enumerate(visible_px):
        mask[start : start + n] = j + 1
        start += n
    t = np.deg2rad(tilt_deg)
    spec = {
        "objects": [{"part": {"metal": False}}] * 10 + [{"part": {"metal": m}} for m in metal],
        "labels": {"object_index": [10 + j for j in range(len(metal))]},
        "camera": {"eye": [0.3 * np.sin(t), 0.0, 0.1 + 0.3 * np.cos(t)], "target": [0.0, 0.0, 0.1]},
    }
    sample = {"scene_spec": json.dumps(spec), "instance_mask": mask.reshape(h, w)}
    if with_masks:
        amodal = np.zeros((len(metal), h, w), bool)
        for j in range(len(metal)):
            amodal[j, : j + 1, :] = True  # object j covers (j + 1) rows of 20 px
        sample["amodal_masks"] = amodal
    return sample


def test_camera_tilt_and_metal_fraction_by_hand():
    s = _sample([True, False], 10.0, [30, 10])
    spec = json.loads(s["scene_spec"])
    assert slices.camera_tilt_deg(spec["camera"]) == pytest.approx(10.0, abs=1e-9)
    assert slices.camera_tilt_deg({"eye": [0, 0, 1], "target": [0, 0, 0]}) == 0.0
    assert slices.metal_fraction(spec, s["instance_mask"]) == pytest.approx(0.75)
    with pytest.raises(ValueError, match="coincide"):
        slices.camera_tilt_deg({"eye": [1, 2, 3], "target": [1, 2, 3]})


def test_scene_slices_follow_the_thresholds():
    cfg = eval_config.default()
    assert slices.scene_slices(_sample([True, False], 10.0, [30, 10]), cfg) == {
        "strong_reflection": True,
        "pose_deflection": True,
    }
    assert slices.scene_slices(_sample([True, False], 5.0, [10, 30]), cfg) == {
        "strong_reflection": False,
        "pose_deflection": False,
    }
    cfg.reflection_metal_fraction, cfg.deflection_tilt_deg = 0.2, 4.0
    assert slices.scene_slices(_sample([True, False], 5.0, [10, 30]), cfg) == {
        "strong_reflection": True,
        "pose_deflection": True,
    }
    assert (
        slices.scene_slices({"instance_mask": np.zeros((2, 2), np.int32)}, cfg) == {}
    )  # public data
    partial = {
        "scene_spec": json.dumps({"camera": {"eye": [0, 0, 1], "target": [0, 0, 0]}}),
        "instance_mask": np.zeros((2, 2), np.int32),
    }
    assert slices.scene_slices(partial, cfg) == {
        "pose_deflection": False
    }  # no metal settings stored


def test_annotate_adds_slices_and_object_areas():
    cfg = eval_config.default()
    source = [_sample([True, False], 10.0, [30, 10]), _sample([False], 0.0, [5], with_masks=False)]
    results = [
        {"index": 0, "gt_object": np.array([1, 0, 1])},
        {"index": 1, "gt_object": np.array([0])},
    ]
    slices.annotate(results, source, cfg)
    np.testing.assert_array_equal(results[0]["gt_object_area"], [40.0, 20.0, 40.0])
    assert results[0]["slices"]["strong_reflection"] and results[0]["slices"]["pose_deflection"]
    assert "gt_object_area" not in results[1]  # no amodal masks: rectangle areas are used
    assert results[1]["slices"] == {"strong_reflection": False, "pose_deflection": False}
