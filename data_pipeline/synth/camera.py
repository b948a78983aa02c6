"""The pinhole camera of the generator, and THE mapping between 3-D gripper poses and pixel grasps.

Frames:

* ``base``: the robot base = the world frame of the simulation; the table top is
  ``z = 0``, ``z`` up, metres.
* ``cam``: OpenCV camera frame: ``x`` right, ``y`` down, ``z`` along the optical
  axis (forward), metres. ``T_base_cam`` (4x4) maps cam coordinates to base.
* pixels: jgrasp.geometry's convention, ``u = fx·x/z + cx`` with pixel ``(col,
  row)`` centred at ``(col + 0.5, row + 0.5)``; ``K = [[f, 0, W/2], [0, f, H/2],
  [0, 0, 1]]``, which is exactly where OpenGL (PyBullet) puts pixel centres.

A camera is a JSON-able dict (stored in ``scene_spec``)::

    {"eye": [x, y, z], "target": [x, y, z], "up": [x, y, z], "fov_deg": f,
     "near": n, "far": f, "width": W, "height": H}

A top-down parallel-jaw grasp in 3-D is ``(centre [3] base, closing direction
[3] base unit and horizontal, opening m, jaw m)``; :func:`grasp_pose_to_pixels`
and :func:`pixels_to_grasp_pose` are the only conversions between it and the
pixel rectangle ``(cx, cy, w, h, θ)``.
"""

from __future__ import annotations

import numpy as np
import pybullet

from jgrasp import geometry

# OpenGL camera (x right, y up, z backward) -> OpenCV camera (x right, y down, z forward).
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def view_matrix(camera: dict) -> list[float]:
    """PyBullet's column-major 4x4 world -> OpenGL-camera matrix (16 floats)."""
    return pybullet.computeViewMatrix(camera["eye"], camera["target"], camera["up"])


def focal_px(camera: dict) -> float:
    """Focal length in pixels from the vertical field of view."""
    return 0.5 * camera["height"] / np.tan(np.deg2rad(camera["fov_deg"]) / 2)


def intrinsics(camera: dict) -> np.ndarray:
    """``K [3, 3] float64`` (pixels) of ``camera``; square pixels, principal point at the centre."""
    f = focal_px(camera)
    return np.array([[f, 0.0, camera["width"] / 2], [0.0, f, camera["height"] / 2], [0.0, 0.0, 1.0]])


def extrinsics(camera: dict) -> np.ndarray:
    """``T_base_cam [4, 4] float64``: OpenCV camera frame -> base frame, metres."""
    t_gl_base = np.asarray(view_matrix(camera), np.float64).reshape(4, 4).T
    return np.linalg.inv(_GL_TO_CV @ t_gl_base)


def projection_matrix(camera: dict, window: tuple[int, int, int, int] | None = None) -> list[float]:
    """PyBullet's column-major OpenGL projection (16 floats) for the whole image or a pixel window.

    ``window = (u0, v0, width, height)`` renders only that sub-rectangle of the
    image (an off-axis frustum) at the same pixel grid: rendering an object
    alone inside its own bounding box costs its area, not the image's.
    """
    W, H = camera["width"], camera["height"]
    u0, v0, ww, wh = (0, 0, W, H) if window is None else window
    f, n, fa = focal_px(camera), camera["near"], camera["far"]
    p = np.zeros((4, 4))
    p[0, 0] = 2 * f / ww
    p[0, 2] = 1 - (W - 2 * u0) / ww
    p[1, 1] = 2 * f / wh
    p[1, 2] = (H - 2 * v0) / wh - 1
    p[2, 2] = -(fa + n) / (fa - n)
    p[2, 3] = -2 * fa * n / (fa - n)
    p[3, 2] = -1.0
    return p.T.reshape(-1).tolist()


def zbuffer_to_depth(zbuf: np.ndarray, camera: dict) -> np.ndarray:
    """OpenGL z-buffer in [0, 1] -> metric depth along the optical axis, metres (far plane -> ``far``)."""
    n, f = camera["near"], camera["far"]
    return (f * n / (f - (f - n) * np.asarray(zbuf, np.float64))).astype(np.float32)


def project(points_base: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[N, 3]`` base points -> (``[N, 2]`` pixels (u, v), ``[N]`` depth z in metres)."""
    pts = np.asarray(points_base, np.float64).reshape(-1, 3)
    t_cam_base = np.linalg.inv(np.asarray(T_base_cam, np.float64))
    pc = pts @ t_cam_base[:3, :3].T + t_cam_base[:3, 3]
    uv = (pc @ np.asarray(K, np.float64).T)[:, :2] / pc[:, 2:3]
    return uv, pc[:, 2]


def backproject(uv: np.ndarray, z: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray) -> np.ndarray:
    """Pixels ``[N, 2]`` with depths ``[N]`` (metres along the axis) -> ``[N, 3]`` base points."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    z = np.asarray(z, np.float64).reshape(-1)
    K = np.asarray(K, np.float64)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    pc = np.stack([x, y, z], axis=1)
    T = np.asarray(T_base_cam, np.float64)
    return pc @ T[:3, :3].T + T[:3, 3]


def grasp_pose_to_pixels(centre, closing_dir, opening_m: float, jaw_m: float, K, T_base_cam) -> np.ndarray:
    """A top-down 3-D grasp -> its pixel rectangle ``[5]`` (cx, cy, w, h, θ) in the geometry.py convention.

    The jaw direction is ``z_base × closing``; ``w``/``h`` are the projected
    lengths of the opening/jaw segments through the centre, θ the image angle
    of the projected closing direction.
    """
    c = np.asarray(centre, np.float64)
    u = np.asarray(closing_dir, np.float64)
    u = u / np.linalg.norm(u)
    v = np.cross([0.0, 0.0, 1.0], u)
    pts = np.stack([c, c - u * opening_m / 2, c + u * opening_m / 2, c - v * jaw_m / 2, c + v * jaw_m / 2])
    uv, _ = project(pts, K, T_base_cam)
    d_close = uv[2] - uv[1]
    w = np.linalg.norm(d_close)
    h = np.linalg.norm(uv[4] - uv[3])
    theta = geometry.wrap_angle(np.arctan2(d_close[1], d_close[0]))
    return np.array([uv[0, 0], uv[0, 1], w, h, theta])


def pixels_to_grasp_pose(grasp_px, depth: np.ndarray, K, T_base_cam, patch: int = 2):
    """Pixel grasp ``(cx, cy, w, h, θ)`` + depth map -> ``(centre [3], closing [3], opening m, jaw m)`` in base.

    The centre's depth is the 25th percentile of the valid (> 0) depth readings
    within ``patch`` pixels of the centre (sensor holes are skipped): biased to
    the nearest surface, because a thin part (a bracket web, a shaft) may cover
    only a pixel or two of the patch and the fingers must straddle *it*, not
    the table beside it (a median would back-project the centre onto the table,
    shifted sideways along the viewing ray by centimetres). Opening and jaw
    are the back-projected lengths at that depth; the closing direction is
    made horizontal (the gripper approaches along −z of the base).
    Raises ``ValueError`` if there is no valid depth near the centre.
    """
    cx, cy, w, h, theta = (float(v) for v in np.asarray(grasp_px, np.float64).reshape(5))
    H, W = depth.shape
    col, row = int(np.clip(np.floor(cx), 0, W - 1)), int(np.clip(np.floor(cy), 0, H - 1))
    win = depth[max(row - patch, 0):row + patch + 1, max(col - patch, 0):col + patch + 1]
    valid = win[win > 0]
    if valid.size == 0:
        raise ValueError(f"no valid depth within {patch} px of grasp centre ({cx:.1f}, {cy:.1f})")
    z = float(np.percentile(valid, 25))
    du = np.array([np.cos(theta), np.sin(theta)])
    dv = np.array([-np.sin(theta), np.cos(theta)])
    c2 = np.array([cx, cy])
    uv = np.stack([c2, c2 - du * w / 2, c2 + du * w / 2, c2 - dv * h / 2, c2 + dv * h / 2])
    pts = backproject(uv, np.full(5, z), K, T_base_cam)
    closing = pts[2] - pts[1]
    closing[2] = 0.0
    opening = float(np.linalg.norm(pts[2, :2] - pts[1, :2]))
    jaw = float(np.linalg.norm(pts[4] - pts[3]))
    return pts[0], closing / max(np.linalg.norm(closing), 1e-12), opening, jaw
