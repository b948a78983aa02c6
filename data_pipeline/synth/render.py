"""Rendering a settled scene: RGB, metric depth, visible and amodal masks, K, T_base_cam.

PyBullet's TinyRenderer (CPU) draws the raw images; because it has almost no
specular response, metal parts get a Blinn-Phong highlight computed here from
normals of the depth map, and the sensor is imitated afterwards: RGB noise,
depth noise growing with z², and depth holes (random speckle, depth
discontinuities, and many more on specular highlights of metal, as on a real
structured-light / stereo sensor).

Amodal masks are rendered per object with every other body moved out of the
way, through an off-axis projection restricted to the object's projected
bounding box: the same pixel grid as the full image at the cost of the
object's own area.
"""

from __future__ import annotations

import cv2
import numpy as np

from data_pipeline.formats.native import DEPTH_UNIT_M
from data_pipeline.synth import camera as cam_lib
from data_pipeline.synth.bullet import pybullet

_PARKED = (0.0, 0.0, -100.0)  # far behind the table: out of every frustum


def sample_camera(rng: np.random.Generator, scenes_cfg, support_z: float) -> dict:
    """A camera looking down at the workspace with height, tilt, roll and FoV jitter."""
    h = rng.uniform(*scenes_cfg.camera_height_m)
    tilt = np.deg2rad(rng.uniform(0.0, scenes_cfg.camera_tilt_deg))
    azimuth = rng.uniform(-np.pi, np.pi)
    target = np.array([*rng.uniform(-0.02, 0.02, 2), support_z])
    eye = target + np.array(
        [h * np.tan(tilt) * np.cos(azimuth), h * np.tan(tilt) * np.sin(azimuth), h]
    )
    roll = rng.uniform(
        -np.pi, np.pi
    )  # image rotation about the optical axis: all grasp angles occur
    side = int(scenes_cfg.image_size)
    return {
        "eye": eye.tolist(),
        "target": target.tolist(),
        "up": [float(np.cos(roll)), float(np.sin(roll)), 0.0],
        "fov_deg": float(rng.uniform(*scenes_cfg.fov_deg)),
        "near": 0.05,
        "far": 2.0,
        "width": side,
        "height": side,
    }


def sample_appearance(rng: np.random.Generator) -> dict:
    """Light direction and strengths, surface texture and metal shininess of one scene."""
    elevation = rng.uniform(np.deg2rad(40), np.deg2rad(90))
    azimuth = rng.uniform(-np.pi, np.pi)
    light = [
        np.cos(elevation) * np.cos(azimuth),
        np.cos(elevation) * np.sin(azimuth),
        np.sin(elevation),
    ]
    return {
        "light_dir": [float(v) for v in light],
        "ambient": float(rng.uniform(0.45, 0.65)),
        "diffuse": float(rng.uniform(0.35, 0.55)),
        "specular": float(rng.uniform(0.05, 0.2)),
        "shininess": float(rng.uniform(60.0, 200.0)),
        "highlight": float(rng.uniform(0.35, 0.6)),
        "texture_strength": float(rng.uniform(0.05, 0.2)),
        "texture_seed": int(rng.integers(2**31)),
    }


def _render(client: int, camera: dict, appearance: dict, window=None, shadow: bool = True):
    W, H = (camera["width"], camera["height"]) if window is None else window[2:]
    _, _, rgba, zbuf, seg = pybullet.getCameraImage(
        W,
        H,
        cam_lib.view_matrix(camera),
        cam_lib.projection_matrix(camera, window),
        renderer=pybullet.ER_TINY_RENDERER,
        shadow=int(shadow),
        lightDirection=appearance["light_dir"],
        lightAmbientCoeff=appearance["ambient"],
        lightDiffuseCoeff=appearance["diffuse"],
        lightSpecularCoeff=appearance["specular"],
        physicsClientId=client,
    )
    return (
        np.asarray(rgba, np.uint8).reshape(H, W, 4),
        np.asarray(zbuf, np.float32).reshape(H, W),
        np.asarray(seg, np.int32).reshape(H, W),
    )


def _object_window(client: int, body: int, camera: dict, K, T_base_cam, pad: int = 2):
    """Pixel window ``(u0, v0, w, h)`` around ``body``'s projected AABB; None if off-image."""
    a0, a1 = (np.asarray(v) for v in pybullet.getAABB(body, physicsClientId=client))
    corners = np.array(
        [[x, y, z] for x in (a0[0], a1[0]) for y in (a0[1], a1[1]) for z in (a0[2], a1[2])]
    )
    uv, z = cam_lib.project(corners, K, T_base_cam)
    if (z <= camera["near"]).any():
        return (0, 0, camera["width"], camera["height"])
    u0 = int(np.clip(np.floor(uv[:, 0].min()) - pad, 0, camera["width"]))
    v0 = int(np.clip(np.floor(uv[:, 1].min()) - pad, 0, camera["height"]))
    u1 = int(np.clip(np.ceil(uv[:, 0].max()) + pad, 0, camera["width"]))
    v1 = int(np.clip(np.ceil(uv[:, 1].max()) + pad, 0, camera["height"]))
    if u1 - u0 < 1 or v1 - v0 < 1:
        return None
    return (u0, v0, u1 - u0, v1 - v0)


def amodal_masks(
    client: int, bodies: list[int], other_bodies: list[int], camera: dict
) -> np.ndarray:
    """``[M, H, W] bool``: each object's full silhouette as if nothing occluded it.

    Moves every body away, then brings each object back alone and renders its
    bounding-box window. The client's poses are left changed: call last.
    """
    kw = {"physicsClientId": client}
    K, T = cam_lib.intrinsics(camera), cam_lib.extrinsics(camera)
    poses = [pybullet.getBasePositionAndOrientation(b, **kw) for b in bodies]
    windows = [_object_window(client, b, camera, K, T) for b in bodies]
    for b in [*bodies, *other_bodies]:
        pybullet.resetBasePositionAndOrientation(b, _PARKED, (0, 0, 0, 1), **kw)
    masks = np.zeros((len(bodies), camera["height"], camera["width"]), bool)
    neutral = {"light_dir": [0, 0, 1], "ambient": 1.0, "diffuse": 0.0, "specular": 0.0}
    for i, (b, pose, win) in enumerate(zip(bodies, poses, windows, strict=True)):
        if win is None:
            continue
        pybullet.resetBasePositionAndOrientation(b, *pose, **kw)
        _, _, seg = _render(client, camera, neutral, window=win, shadow=False)
        u0, v0, w, h = win
        masks[i, v0 : v0 + h, u0 : u0 + w] = seg == b
        pybullet.resetBasePositionAndOrientation(b, _PARKED, (0, 0, 0, 1), **kw)
    return masks


def _camera_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth ``[H, W]`` metres -> camera-frame points ``[H, W, 3]`` (pixel centres)."""
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    return np.stack(
        [(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], axis=-1
    )


def depth_normals(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit surface normals ``[H, W, 3]`` from a depth map: camera frame, facing the camera."""
    p = _camera_points(depth, K)
    dx = np.gradient(p, axis=1)
    dy = np.gradient(p, axis=0)
    n = np.cross(dx, dy)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    facing = (n * p).sum(-1, keepdims=True) > 0
    return np.where(facing, -n, n)


def blinn_phong_highlight(depth, K, light_dir_cam, shininess: float) -> np.ndarray:
    """Specular term ``max(n·h, 0)^shininess`` per pixel ``[H, W]``, directional light, pinhole."""
    p = _camera_points(depth, K)
    view = -p / np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), 1e-12)
    half = view + np.asarray(light_dir_cam, np.float64)
    half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-12)
    n = depth_normals(depth, K)
    return np.clip((n * half).sum(-1), 0.0, 1.0) ** shininess


def _low_frequency_noise(rng: np.random.Generator, shape, cells: int) -> np.ndarray:
    coarse = rng.standard_normal((cells, cells)).astype(np.float32)
    return cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def render_scene(
    client: int,
    spec: dict,
    bodies: list[int],
    static_bodies: list[int],
    rng: np.random.Generator,
    scenes_cfg,
) -> dict:
    """Renders the settled scene of ``spec`` (its ``camera`` and ``appearance`` filled in).

    Returns ``rgb [H, W, 3] uint8``, ``depth [H, W] float32`` metres (0 = hole),
    quantised to the native format's 0.1 mm, ``depth_clean`` (no noise/holes),
    ``visible [H, W] int32`` (object index + 1, 0 elsewhere), ``amodal [M, H, W] bool``,
    ``K [3, 3]``, ``T_base_cam [4, 4]``.
    Moves bodies in ``client`` (amodal pass): the client is spent afterwards.
    """
    camera, appearance = spec["camera"], spec["appearance"]
    K, T = cam_lib.intrinsics(camera), cam_lib.extrinsics(camera)
    rgba, zbuf, seg = _render(client, camera, appearance)
    depth_clean = cam_lib.zbuffer_to_depth(zbuf, camera)
    H, W = depth_clean.shape

    visible = np.zeros((H, W), np.int32)
    metal = np.zeros((H, W), bool)
    for i, (b, obj) in enumerate(zip(bodies, spec["objects"], strict=True)):
        sel = seg == b
        visible[sel] = i + 1
        if obj["part"]["metal"]:
            metal |= sel
    table = seg == static_bodies[0]

    rgb = rgba[..., :3].astype(np.float32)
    tex_rng = np.random.default_rng(appearance["texture_seed"])
    texture = 0.7 * _low_frequency_noise(tex_rng, (H, W), 6) + 0.3 * cv2.GaussianBlur(
        tex_rng.standard_normal((H, W)).astype(np.float32), (0, 0), 0.7
    )
    rgb[table] *= 1.0 + appearance["texture_strength"] * texture[table][:, None]
    # Brushed/turned metal: fine streaks (noise smeared along one image direction).
    streaks = cv2.blur(tex_rng.standard_normal((H, W)).astype(np.float32), (9, 1))
    rgb[metal] *= 1.0 + 0.15 * streaks[metal][:, None]

    # Metal: Blinn-Phong highlight from depth normals (TinyRenderer has almost none).
    light_cam = np.linalg.inv(T)[:3, :3] @ np.asarray(appearance["light_dir"], np.float64)
    spec_term = blinn_phong_highlight(depth_clean, K, light_cam, appearance["shininess"])
    highlight = np.where(metal, spec_term, 0.0).astype(np.float32)
    rgb += 255.0 * appearance["highlight"] * highlight[..., None]
    rgb += rng.normal(0.0, scenes_cfg.rgb_noise, rgb.shape).astype(np.float32)
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)

    # Depth sensor: noise ∝ z², speckle holes, holes at discontinuities and on metal highlights.
    depth = depth_clean + rng.normal(0.0, 1.0, (H, W)).astype(np.float32) * (
        scenes_cfg.depth_noise_m * depth_clean**2
    )
    blobs = _low_frequency_noise(rng, (H, W), max(H // 3, 2))
    speckle = blobs > np.quantile(blobs, 1.0 - scenes_cfg.depth_hole_rate)  # exactly that fraction
    edges = cv2.morphologyEx(depth_clean, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0.01
    holes = (
        speckle
        | (edges & (rng.random((H, W)) < 0.3))
        | ((highlight > 0.5) & (rng.random((H, W)) < 0.6))
    )
    depth = np.where(holes, 0.0, np.maximum(depth, 0.0))
    # Quantise exactly as the native format stores depth, so the grasps checked here against this
    # depth map are re-executed bit-identically from a decoded sample (gripper.execute_grasp).
    depth = (
        np.round(depth / DEPTH_UNIT_M).astype(np.uint16).astype(np.float64) * DEPTH_UNIT_M
    ).astype(np.float32)

    amodal = amodal_masks(client, bodies, static_bodies, camera)
    return {
        "rgb": rgb,
        "depth": depth,
        "depth_clean": depth_clean,
        "visible": visible,
        "amodal": amodal,
        "K": K.astype(np.float32),
        "T_base_cam": T.astype(np.float32),
    }
