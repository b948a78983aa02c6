"""The pinhole camera of the generator, and THE mapping between 3-D gripper poses and pixel grasps.

Frames:

* ``base``: the robot base = the world frame of the simulation; the table top is
  ``z = 0``, ``z`` up, metres.
* ``cam``: OpenCV camera frame: ``x`` right, ``y`` down, ``z`` along the optical
  axis (forward), metres. ``T_base_cam`` (4x4) maps cam coordinates to base.
* pixels: jgrasp.core.geometry's convention, ``u = fx·x/z + cx`` with pixel ``(col,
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

from data_pipeline.synth.bullet import pybullet
from jgrasp.core import geometry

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
    return np.array(
        [[f, 0.0, camera["width"] / 2], [0.0, f, camera["height"] / 2], [0.0, 0.0, 1.0]]
    )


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
    """OpenGL z-buffer in [0, 1] -> depth along the optical axis, metres (far plane -> ``far``)."""
    n, f = camera["near"], camera["far"]
    return (f * n / (f - (f - n) * np.asarray(zbuf, np.float64))).astype(np.float32)


def project(
    points_base: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``[N, 3]`` base points -> (``[N, 2]`` pixels (u, v), ``[N]`` depth z in metres)."""
    pts = np.asarray(points_base, np.float64).reshape(-1, 3)
    t_cam_base = np.linalg.inv(np.asarray(T_base_cam, np.float64))
    pc = pts @ t_cam_base[:3, :3].T + t_cam_base[:3, 3]
    uv = (pc @ np.asarray(K, np.float64).T)[:, :2] / pc[:, 2:3]
    return uv, pc[:, 2]


def _camera_rays(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels ``[N, 2]`` -> viewing rays ``K⁻¹ ũ`` ``[N, 3]``, camera frame, scaled to ``z = 1``.

    ``K`` has no skew (as :func:`intrinsics` builds it).
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    K = np.asarray(K, np.float64)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=1)


def backproject(uv: np.ndarray, z: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray) -> np.ndarray:
    """Pixels ``[N, 2]`` with depths ``[N]`` (metres along the axis) -> ``[N, 3]`` base points.

    ``R (z K⁻¹ ũ) + t`` with ``T_base_cam = [R | t]``: the paper's Eq. 16 position.
    """
    z = np.asarray(z, np.float64).reshape(-1)
    pc = _camera_rays(uv, K) * z[:, None]
    T = np.asarray(T_base_cam, np.float64)
    return pc @ T[:3, :3].T + T[:3, 3]


def backproject_to_height(
    uv: np.ndarray, height: float, K: np.ndarray, T_base_cam: np.ndarray
) -> np.ndarray:
    """Pixels ``[N, 2]`` -> ``[N, 3]`` base points where their rays meet ``z_base = height`` (m).

    NaN rows where a ray runs (nearly) parallel to the plane or meets it behind the camera.
    """
    T = np.asarray(T_base_cam, np.float64)
    rays = _camera_rays(uv, K) @ T[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (height - T[2, 3]) / rays[:, 2]
    s = np.where((np.abs(rays[:, 2]) > 1e-9) & (s > 0), s, np.nan)
    return T[:3, 3] + s[:, None] * rays


def centre_depth(depth: np.ndarray, cx: float, cy: float, patch: int = 2) -> float:
    """Depth (m along the optical axis) read for a grasp centre ``(cx, cy)`` px; NaN if none.

    The 25th percentile of the valid (finite, > 0) readings within ``patch``
    pixels of the centre pixel: sensor holes are skipped and the estimate is
    biased to the nearest surface, because a thin part (a bracket web, a shaft)
    may cover only a pixel or two of the patch and the fingers must straddle
    *it*, not the table beside it (a median would back-project the centre onto
    the table, shifted sideways along the viewing ray by centimetres).
    """
    H, W = depth.shape
    col, row = int(np.clip(np.floor(cx), 0, W - 1)), int(np.clip(np.floor(cy), 0, H - 1))
    win = np.asarray(
        depth[max(row - patch, 0) : row + patch + 1, max(col - patch, 0) : col + patch + 1]
    )
    valid = win[np.isfinite(win) & (win > 0)]
    return float(np.percentile(valid, 25)) if valid.size else float("nan")


def grasp_pose_to_pixels(
    centre, closing_dir, opening_m: float, jaw_m: float, K, T_base_cam
) -> np.ndarray:
    """A top-down 3-D grasp -> pixel rectangle ``[5]`` (cx, cy, w, h, θ), geometry.py convention.

    The jaw direction is ``z_base × closing``; ``w``/``h`` are the projected
    lengths of the opening/jaw segments through the centre, θ the image angle
    of the projected closing direction.
    """
    c = np.asarray(centre, np.float64)
    u = np.asarray(closing_dir, np.float64)
    u = u / np.linalg.norm(u)
    v = np.cross([0.0, 0.0, 1.0], u)
    pts = np.stack(
        [c, c - u * opening_m / 2, c + u * opening_m / 2, c - v * jaw_m / 2, c + v * jaw_m / 2]
    )
    uv, _ = project(pts, K, T_base_cam)
    d_close = uv[2] - uv[1]
    w = np.linalg.norm(d_close)
    h = np.linalg.norm(uv[4] - uv[3])
    theta = geometry.wrap_angle(np.arctan2(d_close[1], d_close[0]))
    return np.array([uv[0, 0], uv[0, 1], w, h, theta])


def pixels_to_grasp_pose(grasp_px, depth: np.ndarray, K, T_base_cam, patch: int = 2):
    """Pixel grasp ``(cx, cy, w, h, θ)`` + depth -> ``(centre [3], closing [3], opening m, jaw m)``.

    In the base frame; the inverse of :func:`grasp_pose_to_pixels`. The centre
    is the centre pixel back-projected at :func:`centre_depth`. The grasp is
    top-down (the gripper approaches along −z of the base), so its closing and
    jaw segments lie in the horizontal plane through the centre: the rays
    through their image end points are intersected with that plane. This gives a
    tilted camera's closing direction exactly and its opening up to
    perspective's second order (the projected centre is not the projected
    segment's midpoint). The jaw is only approximate on a tilted camera: the
    rectangle's jaw axis is drawn at right angles to the closing direction in
    the *image*, which is not the table's right angle under a tilt. End points
    placed at the centre's *depth* would lie in the fronto-parallel plane,
    tilted out of the table plane, and bias yaw and opening by degrees and
    millimetres on a tilted camera. Where the plane cannot be used (a ray
    parallel to it), the end points fall back to the centre's depth.

    Raises ``ValueError`` if there is no valid depth near the centre.
    """
    cx, cy, w, h, theta = (float(v) for v in np.asarray(grasp_px, np.float64).reshape(5))
    z = centre_depth(depth, cx, cy, patch)
    if not np.isfinite(z):
        raise ValueError(f"no valid depth within {patch} px of grasp centre ({cx:.1f}, {cy:.1f})")
    du = np.array([np.cos(theta), np.sin(theta)])
    dv = np.array([-np.sin(theta), np.cos(theta)])
    c2 = np.array([cx, cy])
    uv = np.stack([c2, c2 - du * w / 2, c2 + du * w / 2, c2 - dv * h / 2, c2 + dv * h / 2])
    centre = backproject(uv[:1], [z], K, T_base_cam)[0]
    ends = backproject_to_height(uv[1:], centre[2], K, T_base_cam)
    if not np.isfinite(ends).all():
        ends = backproject(uv[1:], np.full(4, z), K, T_base_cam)
    closing = ends[1] - ends[0]
    closing[2] = 0.0
    opening = float(np.linalg.norm(ends[1, :2] - ends[0, :2]))
    jaw = float(np.linalg.norm(ends[3] - ends[2]))
    return centre, closing / max(np.linalg.norm(closing), 1e-12), opening, jaw
