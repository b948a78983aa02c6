"""Grasp rectangles: the one place that fixes the label convention.

Convention (used by every loader, the generator, the targets, the head and the
evaluator):

* Image coordinates in pixels, origin at the top-left pixel corner, ``x`` to the
  right, ``y`` down. A pixel ``(col, row)`` has its centre at ``(col + 0.5,
  row + 0.5)``.
* A grasp is ``(cx, cy, w, h, θ)``:

  - ``(cx, cy)``: rectangle centre, pixels;
  - ``w``: opening width, the extent *along the closing direction* of the jaws
    (how far the fingers open), pixels;
  - ``h``: jaw size, the extent *perpendicular* to the closing direction
    (how wide each finger is), pixels;
  - ``θ``: angle of the closing direction, radians, measured from ``+x``
    towards ``+y``. Because ``y`` points down this is clockwise on screen.

* A parallel-jaw grasp is unchanged by a half turn, so ``θ`` is π-periodic
  and is kept in ``[-π/2, π/2)`` by :func:`wrap_angle`. The network therefore
  regresses ``(sin 2θ, cos 2θ)`` rather than the ``(sin θ, cos θ)`` of the
  paper's Eq. 3 (two identical grasps would otherwise get different targets).
* Corners are ordered ``c - u·w/2 - v·h/2``, ``c + u·w/2 - v·h/2``,
  ``c + u·w/2 + v·h/2``, ``c - u·w/2 + v·h/2`` with ``u = (cos θ, sin θ)`` the
  closing direction and ``v = (-sin θ, cos θ)``: edges 0→1 and 2→3 run along
  the closing direction (length ``w``), 1→2 and 3→0 are the jaws (length ``h``).

Degrees appear only at the edges (file formats, reports), converted here.
"""

from __future__ import annotations

import numpy as np
import shapely

from jgrasp.core.errors import UserError

GRASP_FIELDS = ("cx", "cy", "w", "h", "theta")


class DegenerateGraspError(UserError):
    """A grasp rectangle with non-finite values or non-positive size."""


def wrap_angle(theta):
    """Wraps a grasp angle (radians) into ``[-π/2, π/2)``: θ is π-periodic."""
    theta = np.asarray(theta, dtype=np.float64)
    return (theta + np.pi / 2) % np.pi - np.pi / 2


def angle_difference(a, b):
    """Smallest absolute difference of two π-periodic angles, radians in [0, π/2]."""
    d = np.abs(wrap_angle(np.asarray(a, np.float64) - np.asarray(b, np.float64)))
    return np.minimum(d, np.pi - d)


def deg2rad(deg):
    return np.deg2rad(np.asarray(deg, dtype=np.float64))


def rad2deg(rad):
    return np.rad2deg(np.asarray(rad, dtype=np.float64))


def validate_grasps(grasps: np.ndarray, source: str = "<array>") -> np.ndarray:
    """Checks ``[N, 5]`` grasps; raises :class:`DegenerateGraspError` naming ``source``.

    Returns the grasps as float32 with θ wrapped.
    """
    g = np.asarray(grasps, dtype=np.float64)
    if g.ndim != 2 or g.shape[1] != 5:
        raise DegenerateGraspError(
            f"{source}: grasps must be [N, 5] (cx, cy, w, h, θ), got {g.shape}"
        )
    bad = ~np.isfinite(g).all(axis=1)
    if bad.any():
        raise DegenerateGraspError(
            f"{source}: grasp {int(np.argmax(bad))} has non-finite values {g[bad][0]}"
        )
    small = (g[:, 2] <= 0) | (g[:, 3] <= 0)
    if small.any():
        i = int(np.argmax(small))
        raise DegenerateGraspError(
            f"{source}: grasp {i} is degenerate (w={g[i, 2]:.3g}, h={g[i, 3]:.3g})"
        )
    g[:, 4] = wrap_angle(g[:, 4])
    return g.astype(np.float32)


def grasp_axes(theta):
    """Unit closing (``u``) and jaw (``v``) directions: angles ``[...]`` -> ``[..., 2]`` each."""
    theta = np.asarray(theta, dtype=np.float64)
    u = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    v = np.stack([-np.sin(theta), np.cos(theta)], axis=-1)
    return u, v


def grasps_to_corners(grasps) -> np.ndarray:
    """``[..., 5]`` (cx, cy, w, h, θ) -> ``[..., 4, 2]`` corners (x, y) in the documented order."""
    g = np.asarray(grasps, dtype=np.float64)
    c = g[..., None, 0:2]
    u, v = grasp_axes(g[..., 4])
    hw = (g[..., 2] / 2)[..., None, None]
    hh = (g[..., 3] / 2)[..., None, None]
    su = np.array([-1.0, 1.0, 1.0, -1.0])[:, None]
    sv = np.array([-1.0, -1.0, 1.0, 1.0])[:, None]
    return c + su * hw * u[..., None, :] + sv * hh * v[..., None, :]


def corners_to_grasps(corners, jaw_edge_first: bool = False) -> np.ndarray:
    """``[..., 4, 2]`` corners -> ``[..., 5]`` grasps.

    By default edge 0→1 is taken as the closing direction (``w``) and edge 1→2
    as the jaw (``h``), the inverse of :func:`grasps_to_corners`. With
    ``jaw_edge_first`` edge 0→1 is a jaw (Cornell ``cpos`` files are *not* this: their
    edge 0→1 is the opening, see data_pipeline.formats.cornell).
    The corners need not form an exact rectangle: ``w`` and ``h`` are the mean
    lengths of opposite edges and the centre is the mean of the corners.
    """
    p = np.asarray(corners, dtype=np.float64)
    e01 = p[..., 1, :] - p[..., 0, :]
    e32 = p[..., 2, :] - p[..., 3, :]
    e12 = p[..., 2, :] - p[..., 1, :]
    e03 = p[..., 3, :] - p[..., 0, :]
    if jaw_edge_first:
        close_a, close_b, jaw_a, jaw_b = e12, e03, e01, e32
    else:
        close_a, close_b, jaw_a, jaw_b = e01, e32, e12, e03
    closing = (close_a + close_b) / 2
    w = (np.linalg.norm(close_a, axis=-1) + np.linalg.norm(close_b, axis=-1)) / 2
    h = (np.linalg.norm(jaw_a, axis=-1) + np.linalg.norm(jaw_b, axis=-1)) / 2
    theta = wrap_angle(np.arctan2(closing[..., 1], closing[..., 0]))
    c = p.mean(axis=-2)
    return np.stack([c[..., 0], c[..., 1], w, h, theta], axis=-1)


def grasp_polygons(grasps) -> np.ndarray:
    """``[N, 5]`` grasps -> shapely polygons ``[N]`` (object array)."""
    corners = grasps_to_corners(np.asarray(grasps, dtype=np.float64).reshape(-1, 5))
    return shapely.polygons(np.concatenate([corners, corners[:, :1]], axis=1))


def rotated_iou_matrix(a, b) -> np.ndarray:
    """Pairwise rotated IoU of grasps ``a [N, 5]`` and ``b [M, 5]`` -> ``[N, M]`` float64.

    Exact polygon intersection with shapely 2's vectorised operations.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 5)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 5)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    pa, pb = grasp_polygons(a), grasp_polygons(b)
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    union = (a[:, 2] * a[:, 3])[:, None] + (b[:, 2] * b[:, 3])[None, :] - inter
    return inter / np.maximum(union, 1e-12)


def rotated_iou_pairs(a, b) -> np.ndarray:
    """Rotated IoU of each grasp ``a[i]`` with ``b[i]``: ``[N, 5]`` twice -> ``[N]`` float64."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 5)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 5)
    if a.shape != b.shape:
        raise ValueError(
            f"rotated_iou_pairs needs as many grasps on each side, got {len(a)}, {len(b)}"
        )
    if len(a) == 0:
        return np.zeros(0)
    inter = shapely.area(shapely.intersection(grasp_polygons(a), grasp_polygons(b)))
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    return inter / np.maximum(union, 1e-12)


def transform_grasps(grasps, affine: np.ndarray) -> np.ndarray:
    """Maps ``[N, 5]`` grasps through a 2x3 pixel affine (rotation, uniform scale, flips, shift).

    The centre is mapped exactly; ``w`` and ``h`` are scaled by the lengths of
    the mapped axes and θ follows the mapped closing direction, so flips (which
    reverse orientation) are handled correctly.
    """
    g = np.asarray(grasps, dtype=np.float64).reshape(-1, 5)
    m = np.asarray(affine, dtype=np.float64).reshape(2, 3)
    lin = m[:, :2]
    centre = g[:, :2] @ lin.T + m[:, 2]
    u, v = grasp_axes(g[:, 4])
    mu = u @ lin.T
    mv = v @ lin.T
    w = g[:, 2] * np.linalg.norm(mu, axis=-1)
    h = g[:, 3] * np.linalg.norm(mv, axis=-1)
    theta = wrap_angle(np.arctan2(mu[:, 1], mu[:, 0]))
    return np.stack([centre[:, 0], centre[:, 1], w, h, theta], axis=-1).astype(np.float32)
