"""Eq. 16 task packets: hand-worked camera poses, tilted cameras, the JSON schema and round trip."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from data_pipeline.synth import camera as cam_lib
from jgrasp.core import geometry
from jgrasp.system import packet


def _down_camera(phi: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """K (f = 100 px, 100 x 100 px) and a camera at (0, 0, height) looking straight down,
    its x axis at base angle ``phi``."""
    K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 50.0], [0.0, 0.0, 1.0]])
    x = [np.cos(phi), np.sin(phi), 0.0]
    y = [np.sin(phi), -np.cos(phi), 0.0]  # = z × x with z = −z_base: a right-handed camera
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, [0.0, 0.0, -1.0]])
    T[:3, 3] = [0.0, 0.0, height]
    return K, T


def _tilted_camera(tilt_deg: float, azimuth: float, roll: float, size: int = 320) -> dict:
    t = np.deg2rad(tilt_deg)
    eye = [0.6 * np.tan(t) * np.cos(azimuth), 0.6 * np.tan(t) * np.sin(azimuth), 0.6]
    return {
        "eye": eye,
        "target": [0.0, 0.0, 0.0],
        "up": [np.cos(roll), np.sin(roll), 0.0],
        "fov_deg": 50.0,
        "near": 0.05,
        "far": 2.0,
        "width": size,
        "height": size,
    }


def _plane_depth(K, T, height: float, size: int) -> np.ndarray:
    """Depth along the optical axis of the plane z_base = height at every pixel centre."""
    uv = np.stack(np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5), -1).reshape(-1, 2)
    rays = np.c_[(uv - K[:2, 2]) / K[0, 0], np.ones(len(uv))] @ T[:3, :3].T
    return ((height - T[2, 3]) / rays[:, 2]).reshape(size, size)


def test_known_pixel_maps_to_known_point():
    K, T = _down_camera(0.0, 1.0)  # camera x = base x, camera y = −base y
    depth = np.full((100, 100), 1.0)
    depth[60:80, 40:60] = 0.8  # a 20 cm tall block under pixels (40..59, 60..79)
    # Pixel (60, 50) at depth 1: camera (0.1, 0, 1) -> base (0.1, 0, 0), on the table.
    g = packet.to_base([60.0, 50.0, 10.0, 5.0, 0.0], depth, K, T)
    np.testing.assert_allclose(g.position, [0.1, 0.0, 0.0], atol=1e-12)
    # Pixel (50, 70) on the block at depth 0.8: camera (0, 0.16, 0.8) -> base (0, −0.16, 0.2).
    g = packet.to_base([50.0, 70.0, 10.0, 5.0, 0.0], depth, K, T)
    np.testing.assert_allclose(g.position, [0.0, -0.16, 0.2], atol=1e-12)
    # 10 px of opening at 0.8 m with f = 100 px: 8 cm; 5 px of jaw: 4 cm.
    assert g.opening == pytest.approx(0.08, abs=1e-12) and g.jaw == pytest.approx(0.04, abs=1e-12)


def test_straight_down_yaw_is_camera_angle_minus_theta():
    # The image is the table seen from below (y down, θ clockwise):
    # yaw = φ − θ, not the paper's φ + θ.
    phi, theta = 0.5, 0.3
    K, T = _down_camera(phi, 0.6)
    g = packet.to_base([50.0, 50.0, 20.0, 8.0, theta], np.full((100, 100), 0.6), K, T)
    assert geometry.angle_difference(g.yaw, phi - theta) < 1e-12
    paper = theta + np.arctan2(T[1, 0], T[0, 0])
    assert geometry.angle_difference(paper, g.yaw) > 0.5


@pytest.mark.parametrize("tilt_deg", [0.0, 12.0, 30.0, 45.0])
def test_round_trip_with_grasp_pose_to_pixels_on_tilted_cameras(tilt_deg):
    size = 320
    cam = _tilted_camera(tilt_deg, azimuth=0.7, roll=0.3, size=size)
    K, T = cam_lib.intrinsics(cam), cam_lib.extrinsics(cam)
    height = 0.02  # the top of a 2 cm part
    depth = _plane_depth(K, T, height, size)
    rng = np.random.default_rng(int(tilt_deg))
    worst_paper = 0.0
    for _ in range(12):
        # A centre on a pixel centre, so the depth read there is exact.
        px = np.floor(rng.uniform(80, 240, 2)) + 0.5
        centre = cam_lib.backproject_to_height(px[None], height, K, T)[0]
        yaw = rng.uniform(-np.pi / 2, np.pi / 2)
        closing = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        box = cam_lib.grasp_pose_to_pixels(centre, closing, 0.06, 0.02, K, T)
        np.testing.assert_allclose(box[:2], px, atol=1e-9)
        g = packet.to_base(box, depth, K, T, patch=0)
        np.testing.assert_allclose(g.position, centre, atol=1e-9)
        assert geometry.angle_difference(g.yaw, yaw) < 1e-9
        assert -np.pi / 2 <= g.yaw < np.pi / 2
        # The opening is exact up to perspective's second order; the jaw only near straight down.
        assert g.opening == pytest.approx(0.06, rel=5e-3)
        if tilt_deg <= 12.0:
            assert g.jaw == pytest.approx(0.02, rel=1e-2)
        worst_paper = max(
            worst_paper,
            float(geometry.angle_difference(box[4] + np.arctan2(T[1, 0], T[0, 0]), yaw)),
        )
    assert worst_paper > 0.1  # the paper's θ + atan2(r21, r11) is off by radians here


def test_depth_hole_at_the_centre_raises_before_any_position():
    K, T = _down_camera(0.0, 1.0)
    depth = np.full((100, 100), 1.0)
    depth[45:56, 45:56] = np.nan
    with pytest.raises(ValueError, match="no valid depth"):
        packet.to_base([50.0, 50.0, 10.0, 5.0, 0.0], depth, K, T, patch=2)


def _packet() -> packet.TaskPacket:
    g = packet.BaseGrasp(
        position=np.array([0.1, -0.2, 0.03]),
        closing=np.array([0.0, 1.0, 0.0]),
        yaw=float(np.pi / 2 - 1e-3),
        opening=0.05,
        jaw=0.02,
    )
    return packet.make_packet(
        g, cls=2, class_name="bracket", score=0.875, timestamp=12.5, track_id=7, frame_id=301
    )


def test_json_round_trip_is_exact_and_schema_valid():
    p = _packet()
    text = packet.to_json(p)
    assert packet.from_json(text) == p
    d = json.loads(text)
    assert d["version"] == packet.SCHEMA_VERSION
    assert set(packet.JSON_SCHEMA["required"]) == {
        f.name for f in dataclasses.fields(packet.TaskPacket)
    }
    assert set(d) == set(packet.JSON_SCHEMA["properties"])
    json.dumps(packet.JSON_SCHEMA)  # the schema itself is JSON


@pytest.mark.parametrize(
    "change, field",
    [
        ({"yaw": 2.0}, "yaw"),
        ({"position": [0.0, 0.0]}, "position"),
        ({"cls": 1.5}, "cls"),
        ({"score": 1.2}, "score"),
        ({"opening": 0.0}, "opening"),
        ({"version": packet.SCHEMA_VERSION + 1}, "version"),
        ({"timestamp": float("nan")}, "timestamp"),
        ({"track_id": True}, "track_id"),
    ],
)
def test_invalid_packets_are_rejected_naming_the_field(change, field):
    d = {**packet.to_dict(_packet()), **change}
    with pytest.raises(packet.PacketError, match=field):
        packet.from_json(json.dumps(d))


def test_missing_and_unknown_fields_are_rejected():
    d = packet.to_dict(_packet())
    del d["frame_id"]
    d["colour"] = "red"
    with pytest.raises(packet.PacketError, match="frame_id.*colour"):
        packet.validate(d)
