"""The simulated parallel-jaw gripper.

Easy grasps succeed, empty ones close on nothing; pose mapping.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from data_pipeline.synth import camera as cam_lib
from data_pipeline.synth import gripper, labels
from tests.test_synth_scenes import hand_scene


@pytest.fixture(scope="module")
def hand():
    spec, rendered = hand_scene()
    return json.dumps(spec), spec, rendered


def test_pixel_grasp_round_trips_through_the_3d_pose():
    camera = {
        "eye": [0.05, -0.03, 0.7],
        "target": [0.0, 0.0, 0.0],
        "up": [0.6, 0.8, 0.0],
        "fov_deg": 48.0,
        "near": 0.05,
        "far": 2.0,
        "width": 160,
        "height": 160,
    }
    K, T = cam_lib.intrinsics(camera), cam_lib.extrinsics(camera)
    centre, closing = np.array([0.02, 0.01, 0.0]), np.array([np.cos(0.4), np.sin(0.4), 0.0])
    g = cam_lib.grasp_pose_to_pixels(centre, closing, 0.05, 0.02, K, T)
    # Depth of the table plane z = 0 at every pixel: ray–plane intersection.
    uv = np.stack(np.meshgrid(np.arange(160) + 0.5, np.arange(160) + 0.5), -1).reshape(-1, 2)
    rays = np.c_[(uv - K[:2, 2]) / K[0, 0], np.ones(len(uv))] @ T[:3, :3].T
    depth = (-T[2, 3] / rays[:, 2]).reshape(160, 160).astype(np.float32)
    c2, d2, opening, jaw = cam_lib.pixels_to_grasp_pose(g, depth, K, T)
    np.testing.assert_allclose(c2, centre, atol=2e-3)  # the depth patch median of a tilted plane
    assert abs(abs(d2 @ closing) - 1) < 1e-3
    assert opening == pytest.approx(0.05, rel=0.02) and jaw == pytest.approx(0.02, rel=0.02)


def test_easy_isolated_box_is_lifted(hand):
    spec_json, spec, r = hand
    g, _, _ = labels.geometric_grasps(
        spec, r, np.array([False, True]), np.random.default_rng(0), 3, 0.3
    )
    result = gripper.execute_grasp(spec_json, g[0], r["depth"], r["K"], r["T_base_cam"])
    assert result == {"success": True, "reason": "ok", "object": 1}


def test_grasp_in_empty_space_closes_on_nothing(hand):
    spec_json, _, r = hand
    # 0.15 m from everything, on the bare table.
    (uv,), _ = cam_lib.project(np.array([[0.12, -0.12, 0.0]]), r["K"], r["T_base_cam"])
    result = gripper.execute_grasp(
        spec_json, [uv[0], uv[1], 10.0, 4.0, 0.3], r["depth"], r["K"], r["T_base_cam"]
    )
    assert result == {"success": False, "reason": "empty_close", "object": -1}


def test_fingers_landing_on_a_part_collide_on_approach(hand):
    spec_json, _, r = hand
    # Block B is 3 cm wide; a 1 cm opening puts the fingers on top of it.
    (uv,), _ = cam_lib.project(np.array([[-0.12, 0.1, 0.03]]), r["K"], r["T_base_cam"])
    f = float(r["K"][0, 0])
    result = gripper.execute_grasp(
        spec_json, [uv[0], uv[1], 0.01 * f / 0.57, 4.0, 0.0], r["depth"], r["K"], r["T_base_cam"]
    )
    assert result["reason"] == "collision_on_approach" and not result["success"]


def test_generator_labels_replay_through_execute_grasp():
    from data_pipeline.formats import native
    from data_pipeline.synth import config as synth_config
    from data_pipeline.synth import generate

    cfg = synth_config.preset("tiny")
    cfg.image_size = 128
    cfg.sim_trials_per_object = 1
    cfg.scenario_mix.in_box = cfg.scenario_mix.assembly = cfg.scenario_mix.mixed_stacking = 0.0
    s = native.decode_sample(native.encode_sample(generate.scene_sample(cfg, 0, 2)), "roundtrip")
    trials = json.loads(s["scene_spec"])["labels"]["trials"]
    assert len(trials) >= 1 and len(s["grasps"]) == sum(t["success"] for t in trials)
    assert (s["grasp_quality"] == 1.0).all()
    spec = json.loads(s["scene_spec"])
    for g, j in zip(s["grasps"], s["grasp_object"], strict=True):
        r = gripper.execute_grasp(s["scene_spec"], g, s["depth"], s["K"], s["T_base_cam"])
        assert r["success"] and r["object"] == spec["labels"]["object_index"][j]
