"""Grasp labels: geometric parallel-jaw candidates, scored, optionally checked in simulation.

Candidates are top-down grasps built in 3-D from each part's grasp boxes
(:mod:`data_pipeline.synth.parts`): the jaws close across the box's shorter
horizontal extent (across a shaft, across a plate's width, across a bracket
leg), at positions spread along the longer one (:func:`along_positions`), with the
opening = part width + 2 × :data:`CLEARANCE_M`; a second family closes across
the longer extent when it fits the gripper. Each 3-D grasp goes to pixels through
:func:`camera.grasp_pose_to_pixels` (the one mapping), then is scored on the
rendered masks:

``quality = seat · position · visible · clear``, with

* ``seat``: how level the grasped face is (``0.5 + 0.5 |axis_up · z|``);
* ``position``: 1 at the middle of the part, down to 0.6 at the ends; 0.7 × for the long-axis
  family;
* ``visible``: fraction of the part's amodal pixels inside the rectangle that are visible;
* ``clear``: 1 − 3 × the fraction of finger-footprint pixels taken by *other* things standing
  higher than the finger tips (clipped at 0).

Only candidates whose centre pixel shows the part itself, whose 3-D pose is
recovered from the *sensor* depth (:func:`camera.pixels_to_grasp_pose`, the
path the evaluator's :func:`gripper.execute_grasp` takes) to within
:data:`MAX_XY_ERROR_M` horizontally and :data:`MAX_Z_ERROR_M` vertically, and
whose quality reaches ``config.scenes.min_quality`` are kept. The pose check
drops grasps on features too thin or too holed for the depth map to locate,
e.g. the top edge of a bracket's web seen from above.

A mesh part (``irregular``) is only bounded by its grasp box: the surface under
a candidate's centre can lie 3 cm below the box's top. Its candidates are
therefore moved down their viewing ray onto the surface, read from the
noise-free depth with the evaluator's own procedure (:func:`_onto_surface`),
before they are scored and checked. Planned at the box top, many irregular
candidates that do lift their part in the simulated gripper failed the pose
check, and fully visible irregular parts were left without a label; on the
surface they are labelled, and the other classes' labels are unchanged
(counts in README § Results).

The blob also fills only about half of its box, so an opening of the box's width is wider
than the part where the jaws close, by an amount that changes along the part and that no
image shows, and the box's middle need not be the part's. With ``config.scenes.mesh_opening
= "hull"`` (the default since ``jgrasp-synth-4``) each mesh candidate is therefore refitted
across the part (:func:`across_part`): within the slab the jaws sweep, the part's convex hull
(PyBullet's collision shape for it) spans some width along the closing direction; the opening
becomes that width plus the clearance each side, centred on it, and the centre then goes onto
the surface there. ``"box"`` keeps the box's opening (the datasets up to ``jgrasp-synth-3``).
Box-shaped parts fill their boxes: their labels are the same either way.

Which way a mesh candidate's jaws close is ``config.scenes.mesh_closing``. The principal box's
horizontal minor axis (``"box"``, the datasets up to ``jgrasp-synth-4``) is an axis of the
mesh's 3-D vertex cloud: for a tilted or near-round blob the image does not show it, and on 30
quickstart scenes half the irregular labels closed more than 20° away from the shorter side of
the part's outline (README § Results). ``"footprint"`` (the default since ``jgrasp-synth-5``)
builds the mesh's candidates on one box standing on the table instead, the narrowest strip
holding its convex hull seen from above, cut to the hull's extent along it
(:func:`parts.mesh_footprint_box`): the jaws close across the outline's minimum width, at evenly
spaced positions along the strip, and across the strip's length where that fits the gripper, as
for the other classes. That box is level, so the ``seat``
factor is 1 for these candidates (a blob's top is not a face of its principal box either way).
A round blob holds across any direction, not only across its minimum width and the
perpendicular: with ``config.scenes.closing_step_deg`` > 0 it also gets one candidate at the
middle of its outline across every direction at that step where the outline is at most
:data:`SQUARE_RATIO` times its minimum width (:func:`parts.mesh_near_minimum_closings`), ranked
by how much wider (README § Results "Near-round blobs").

On a near-square part, one whose top-down sides are within :data:`SQUARE_RATIO` of each other
(a block's top, a round blob's footprint), which side is the shorter is a few percent of its
width that the image hardly shows, and either grasp holds. With ``config.scenes.square_closing
= "both"`` (the default since ``jgrasp-synth-6``) its jaws close across either side, each family
at evenly spaced positions along the other; ``"shorter"`` (the datasets up to
``jgrasp-synth-5``) labels only the jaws closing across the shorter side, so a detector that
picked the other one, or averaged the two directions, matched nothing (README § Results).
"""

from __future__ import annotations

import cv2
import numpy as np

from data_pipeline.synth import camera as cam_lib
from data_pipeline.synth import config as synth_config
from data_pipeline.synth import gripper as gripper_lib
from data_pipeline.synth import parts as parts_lib
from jgrasp.core import geometry

CLEARANCE_M = 0.01  # free space each side between the part and an open finger
# Largest distance between a candidate's centre and its centre read back from the sensor depth.
MAX_XY_ERROR_M = 0.005
MAX_Z_ERROR_M = 0.015

# Where along a grasp box's long axis the candidates of the cross family lie
# (``config.scenes.grasp_positions``, one of :data:`config.GRASP_POSITIONS`), as fractions
# ``t`` of the reach:
#
# * ``"even"`` (the default until 2026-12-24): ``t`` evenly spaced over [−0.7, 0.7], an odd count
#   so the middle is one of them; a fixed function of the part's extent, which the camera sees, so
#   a detector can learn where the labelled rectangles are (occluded positions are dropped by the
#   scoring).
# * ``"random"`` (datasets ``jgrasp-synth-1``/``-2``): ``t`` uniform in [−0.7, 0.7], drawn from the
#   label stream. A rectangle on the part between two draws then matches no label: the jaw
#   side is ~11 px at 320 px, so a 4 px shift along the part already takes the IoU under 0.5,
#   whatever the network sees (README § Results, "Where the labels lie").
# * ``"spaced"`` (the default): ``t`` at every multiple of ``config.scenes.grasp_spacing_m`` within
#   [−0.7, 0.7] of the reach, the middle included: a fixed distance between neighbouring labels
#   whatever the part's length, so that a rectangle between two of them is never more than half
#   that distance from one. With ``"even"`` the count is fixed and the spacing grows with the
#   part (3 px median, up to 10 px on long shafts at 320 px).
_REACH_FRACTION = 0.7
# A part whose top-down sides are within this ratio of each other is near-square
# (config.scenes.square_closing); a longer one also gets one grasp across its length.
SQUARE_RATIO = 1.2


def along_positions(
    n: int,
    positions: str,
    rng: np.random.Generator,
    reach_m: float = 0.0,
    spacing_m: float = 0.0,
) -> np.ndarray:
    """``[m]`` fractions ``t`` of the reach at which one grasp box's candidates lie.

    ``"even"``: ``m = n`` rounded up to odd; ``"random"``: ``n`` uniform draws from ``rng``;
    ``"spaced"``: ``t = k · spacing_m / reach_m`` for every integer ``k`` with ``|t| ≤ 0.7``
    (``reach_m``, ``spacing_m`` in metres; ``[0]`` for a part with no reach).
    """
    if positions == "random":
        return rng.uniform(-_REACH_FRACTION, _REACH_FRACTION, n)
    if positions == "spaced":
        if not spacing_m > 0:
            raise ValueError(f"config.scenes.grasp_spacing_m must be > 0, got {spacing_m}")
        if reach_m <= 0:
            return np.zeros(1)
        # The small tolerance keeps a position that lands on the bound by arithmetic.
        k = int(np.floor(_REACH_FRACTION * reach_m / spacing_m + 1e-9))
        return np.arange(-k, k + 1) * spacing_m / reach_m
    if positions != "even":
        raise ValueError(
            f"config.scenes.grasp_positions must be one of {synth_config.GRASP_POSITIONS}, "
            f"got {positions!r}"
        )
    m = n + 1 - n % 2
    return np.linspace(-_REACH_FRACTION, _REACH_FRACTION, m) if m > 1 else np.zeros(1)


def candidate_poses(
    part: dict,
    pos,
    quat,
    rng: np.random.Generator,
    n: int,
    positions: str = "even",
    mesh_closing: str = "footprint",
    square_closing: str = "both",
    spacing_m: float = 0.0,
    grasp_height: str = "box_top",
    closing_step_deg: float = 0.0,
) -> list[dict]:
    """About ``n`` 3-D top-down grasps on a part at pose (pos, quat), at :func:`along_positions`
    (``spacing_m``: their distance with ``positions = "spaced"``, metres).

    ``closing_step_deg`` > 0 (``config.scenes.closing_step_deg``; mesh parts with
    ``mesh_closing = "footprint"``): also one grasp at the middle of the outline across every
    direction :func:`parts.mesh_near_minimum_closings` finds at that step, where the outline is
    at most :data:`SQUARE_RATIO` times its minimum width (the module docstring), its prior the
    minimum width over its own.

    ``grasp_height`` (one of :data:`config.GRASP_HEIGHTS`): ``"box_top"`` plans every candidate
    of a grasp box at the box's highest point, ``"surface"`` each at the box's top surface above
    its own point (:func:`box_top_at`); the two differ on a tilted box.

    Each is ``{"centre": [3] top-surface point, "closing": [3] horizontal unit,
    "opening": m, "prior": score in (0, 1]}`` in base coordinates. A mesh part's grasps are built
    on :func:`parts.mesh_footprint_box` with ``mesh_closing = "footprint"``, on its principal box
    with ``"box"`` (the module docstring). On a near-square part (``square_closing``, one of
    :data:`config.SQUARE_CLOSINGS`) the jaws close across either side with ``"both"``.
    """
    if square_closing not in synth_config.SQUARE_CLOSINGS:
        raise ValueError(
            f"config.scenes.square_closing must be one of {synth_config.SQUARE_CLOSINGS}, "
            f"got {square_closing!r}"
        )
    if mesh_closing not in synth_config.MESH_CLOSINGS:
        raise ValueError(
            f"config.scenes.mesh_closing must be one of {synth_config.MESH_CLOSINGS}, "
            f"got {mesh_closing!r}"
        )
    if grasp_height not in synth_config.GRASP_HEIGHTS:
        raise ValueError(
            f"config.scenes.grasp_height must be one of {synth_config.GRASP_HEIGHTS}, "
            f"got {grasp_height!r}"
        )
    if closing_step_deg < 0:
        raise ValueError(
            f"config.scenes.closing_step_deg must be >= 0 (0: off), got {closing_step_deg!r}"
        )
    if _is_mesh(part) and mesh_closing == "footprint":
        boxes = [parts_lib.mesh_footprint_box(part, pos, quat)]
    else:
        boxes = parts_lib.grasp_boxes_world(part, pos, quat)
        closing_step_deg = 0.0
    per_box = max(1, int(np.ceil(n / len(boxes))))
    out = []
    z = np.array([0.0, 0.0, 1.0])
    for centre, rot, half in boxes:
        ups = np.abs(rot.T @ z)
        k_up = int(np.argmax(ups))
        top = centre[2] + float((ups * half).sum())
        horiz = [k for k in range(3) if k != k_up]
        dirs = []
        for k in horiz:
            d = rot[:, k].copy()
            d[2] = 0.0
            dirs.append(d / max(np.linalg.norm(d), 1e-9))
        extent = [
            float(np.abs(rot.T @ d) @ half) for d in dirs
        ]  # footprint half extent along each dir
        long_i = int(np.argmax(extent))
        d_long = dirs[long_i]
        d_close = np.cross(z, d_long)
        e_long, e_close = extent[long_i], float(np.abs(rot.T @ d_close) @ half)
        seat = 0.5 + 0.5 * float(ups[k_up])
        square = e_long <= SQUARE_RATIO * e_close
        families = [(d_long, d_close, e_long, e_close)]
        if square and square_closing == "both":
            families.append((d_close, d_long, e_close, e_long))
        for d_along, d_shut, e_along, e_shut in families:
            if 2 * e_shut + 2 * CLEARANCE_M > gripper_lib.MAX_OPENING_M:
                continue
            reach = max(e_along - gripper_lib.JAW_M / 2, 0.0)
            for t in along_positions(per_box, positions, rng, reach, spacing_m) * reach:
                c = centre + d_along * t
                out.append(
                    {
                        "centre": [
                            c[0],
                            c[1],
                            _centre_height(c, centre, rot, half, top, grasp_height),
                        ],
                        "closing": d_shut.tolist(),
                        "opening": 2 * e_shut + 2 * CLEARANCE_M,
                        "prior": seat * (1.0 - 0.4 * abs(t) / max(e_along, 1e-9)),
                    }
                )
        if 2 * e_long + 2 * CLEARANCE_M <= gripper_lib.MAX_OPENING_M and not square:
            out.append(
                {
                    "centre": [
                        centre[0],
                        centre[1],
                        _centre_height(centre, centre, rot, half, top, grasp_height),
                    ],
                    "closing": d_long.tolist(),
                    "opening": 2 * e_long + 2 * CLEARANCE_M,
                    "prior": 0.7 * seat,
                }
            )
    if closing_step_deg > 0:
        ((_, _, half),) = boxes
        # With "both" a near-square outline is labelled across its perpendicular already; an
        # oblong one is wider than SQUARE_RATIO across it either way.
        for c, closing, width in parts_lib.mesh_near_minimum_closings(
            part, pos, quat, closing_step_deg, SQUARE_RATIO, square_closing == "both"
        ):
            if width + 2 * CLEARANCE_M > gripper_lib.MAX_OPENING_M:
                continue
            out.append(
                {
                    # The footprint box stands level: its top face is its highest point, so
                    # both grasp_height settings plan the candidate at the box's height.
                    "centre": [c[0], c[1], c[2] + float(half[2])],
                    "closing": closing.tolist(),
                    "opening": width + 2 * CLEARANCE_M,
                    "prior": 2 * float(half[1]) / width,
                }
            )
    return out


def box_top_at(xy, centre, rot, half) -> float | None:
    """Height (base z, metres) of the box's top surface above the horizontal point ``xy``.

    The box: ``centre [3]``, ``rot [3, 3]`` (its axes as columns), ``half [3]`` half extents.
    The highest point of the box on the vertical line through ``xy``; ``None`` where the line
    misses the box.
    """
    centre, rot, half = (np.asarray(a, np.float64) for a in (centre, rot, half))
    a = rot.T @ (np.array([xy[0], xy[1], 0.0]) - centre)  # the line's z = 0 point, box frame
    b = rot.T @ np.array([0.0, 0.0, 1.0])  # its direction, box frame
    lo, hi = -np.inf, np.inf
    for k in range(3):
        if abs(b[k]) < 1e-12:
            if abs(a[k]) > half[k]:
                return None
            continue
        s0, s1 = sorted(((-half[k] - a[k]) / b[k], (half[k] - a[k]) / b[k]))
        lo, hi = max(lo, s0), min(hi, s1)
    return float(hi) if hi >= lo else None


def _centre_height(point, centre, rot, half, top: float, grasp_height: str) -> float:
    """Planned height of a candidate above ``point[:2]`` on the box (``centre``, ``rot``,
    ``half``) whose highest point is at ``top`` (:func:`candidate_poses`' ``grasp_height``)."""
    if grasp_height == "box_top":
        return top
    surface = box_top_at(point[:2], centre, rot, half)
    return top if surface is None else surface


def _rect_mask(grasp: np.ndarray, shape) -> np.ndarray:
    mask = np.zeros(shape, np.uint8)
    corners = geometry.grasps_to_corners(grasp)
    cv2.fillPoly(mask, [np.round(corners - 0.5).astype(np.int32)], 1)
    return mask.astype(bool)


def score_candidate(
    grasp_px: np.ndarray,
    obj: int,
    visible: np.ndarray,
    amodal: np.ndarray,
    depth_clean: np.ndarray,
    K,
    T_base_cam,
    tip_z: float,
    finger_px: float,
) -> float:
    """Mask-based factor (``visible · clear``) of the geometric quality of one grasp of ``obj``.

    ``visible [H, W]`` instance map (index + 1), ``amodal [H, W]`` bool of the
    object, ``depth_clean`` metres (noise-free), ``tip_z`` base height of the
    finger tips, ``finger_px`` finger thickness in pixels. A finger-footprint
    pixel is blocked when it shows anything but the object (another part, a
    fixture, a tray wall) standing more than 3 mm above the finger tips.
    """
    H, W = visible.shape
    cx, cy = grasp_px[:2]
    col, row = int(np.floor(cx)), int(np.floor(cy))
    if not (0 <= col < W and 0 <= row < H) or visible[row, col] != obj + 1:
        return 0.0
    rect = _rect_mask(grasp_px, (H, W))
    part = rect & amodal
    vis_frac = float((part & (visible == obj + 1)).sum()) / max(int(part.sum()), 1)
    u = np.array([np.cos(grasp_px[4]), np.sin(grasp_px[4])])
    blocked = total = 0
    for side in (-1.0, 1.0):
        c = grasp_px[:2] + side * u * (grasp_px[2] / 2 + finger_px / 2)
        foot = _rect_mask(
            np.array([c[0], c[1], max(finger_px, 1.0), grasp_px[3], grasp_px[4]]), (H, W)
        )
        total += int(foot.sum())
        rows, cols = np.nonzero(foot & (visible != obj + 1))
        if len(rows):
            pts = cam_lib.backproject(
                np.stack([cols + 0.5, rows + 0.5], 1), depth_clean[rows, cols], K, T_base_cam
            )
            blocked += int((pts[:, 2] > tip_z + 0.003).sum())
    clear = max(0.0, 1.0 - 3.0 * blocked / max(total, 1))
    return vis_frac * clear


def _recoverable(grasp_px: np.ndarray, centre, rendered: dict) -> bool:
    """True if the sensor depth reads the grasp's 3-D centre back close to where it was planned."""
    try:
        c, _, _, _ = cam_lib.pixels_to_grasp_pose(
            grasp_px, rendered["depth"], rendered["K"], rendered["T_base_cam"]
        )
    except ValueError:  # only holes around the centre
        return False
    d = c - np.asarray(centre, np.float64)
    return float(np.hypot(d[0], d[1])) <= MAX_XY_ERROR_M and abs(float(d[2])) <= MAX_Z_ERROR_M


def _is_mesh(part: dict) -> bool:
    return any(shape["kind"] == "urdf" for shape in part["shapes"])


def _onto_surface(grasp_px: np.ndarray, cand: dict, obj: int, rendered: dict) -> dict:
    """``cand`` with its centre moved onto the part's surface (noise-free depth), if visible there.

    Uses :func:`camera.pixels_to_grasp_pose`, the evaluator's read-back, on ``depth_clean``: the
    centre stays on the same viewing ray (same pixel), only its depth along the ray changes.
    """
    visible = rendered["visible"]
    col, row = int(np.floor(grasp_px[0])), int(np.floor(grasp_px[1]))
    if (
        not (0 <= row < visible.shape[0] and 0 <= col < visible.shape[1])
        or visible[row, col] != obj + 1
    ):
        return cand  # the centre check rejects it anyway
    try:
        centre, _, _, _ = cam_lib.pixels_to_grasp_pose(
            grasp_px, rendered["depth_clean"], rendered["K"], rendered["T_base_cam"]
        )
    except ValueError:
        return cand
    return {**cand, "centre": centre.tolist()}


def slab_extent(points: np.ndarray, edges: np.ndarray, centre, closing, jaw_m: float):
    """``(lo, hi)`` metres: a convex solid's extent along ``closing`` within the jaw slab, or None.

    The solid is given by its vertices ``points [V, 3]`` and hull edges ``edges [E, 2]`` (vertex
    indices); the slab is the vertical one ``|(p − centre) · v| ≤ jaw_m / 2``, ``v = z × closing``
    (``closing`` a horizontal unit vector), i.e. the volume the closing fingers sweep. The
    extreme points of a convex solid cut by two planes are its vertices inside the slab and its
    edges' crossings of the planes; ``lo``/``hi`` are their extremes of ``(p − centre) · closing``.
    None when the slab misses the solid.
    """
    u = np.asarray(closing, np.float64)
    v = np.cross([0.0, 0.0, 1.0], u)
    rel = np.asarray(points, np.float64) - np.asarray(centre, np.float64)
    along, across = rel @ u, rel @ v
    half = jaw_m / 2
    values = [along[np.abs(across) <= half]]
    a, b = np.asarray(edges, np.int64).T
    for plane in (-half, half):
        da, db = across[a] - plane, across[b] - plane
        crossing = da * db < 0
        t = da[crossing] / (da[crossing] - db[crossing])
        values.append(along[a[crossing]] + t * (along[b[crossing]] - along[a[crossing]]))
    values = np.concatenate(values)
    if not len(values):
        return None
    return float(values.min()), float(values.max())


def across_part(cand: dict, hull: tuple[np.ndarray, np.ndarray]) -> dict | None:
    """A mesh part's candidate refitted across the part: ``cand`` with a new centre and opening.

    ``hull``: the part's convex hull in base coordinates (:func:`parts.mesh_hull_world`), the
    collision shape PyBullet gives a dynamic mesh body. Within the slab the jaws sweep
    (:func:`slab_extent`, jaw :data:`gripper.JAW_M`) the hull spans ``[lo, hi]`` along the
    closing direction: the centre moves there horizontally to the span's middle and the opening
    becomes the span plus :data:`CLEARANCE_M` each side. None where the slab misses the part or
    the opening exceeds :data:`gripper.MAX_OPENING_M`.
    """
    span = slab_extent(*hull, cand["centre"], cand["closing"], gripper_lib.JAW_M)
    if span is None:
        return None
    lo, hi = span
    opening = hi - lo + 2 * CLEARANCE_M
    if opening > gripper_lib.MAX_OPENING_M:
        return None
    centre = np.asarray(cand["centre"], np.float64) + np.asarray(cand["closing"]) * (lo + hi) / 2
    return {**cand, "centre": centre.tolist(), "opening": opening}


def geometric_grasps(
    spec: dict,
    rendered: dict,
    keep: np.ndarray,
    rng: np.random.Generator,
    n_per_object: int,
    min_quality: float,
    positions: str = "even",
    mesh_opening: str = "hull",
    mesh_closing: str = "footprint",
    square_closing: str = "both",
    spacing_m: float = 0.0,
    grasp_height: str = "box_top",
    closing_step_deg: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scored pixel grasps of the objects with ``keep[i]`` (``positions``, ``spacing_m``:
    :func:`along_positions`;
    ``mesh_opening``, ``mesh_closing`` and ``square_closing``: the module docstring, one of
    :data:`config.MESH_OPENINGS`, :data:`config.MESH_CLOSINGS` and :data:`config.SQUARE_CLOSINGS`;
    ``grasp_height``, ``closing_step_deg``: :func:`candidate_poses`).

    Returns ``(grasps [N, 5], object index [N], quality [N])``.

    Per object the candidates are sorted by quality (best first).
    """
    if mesh_opening not in synth_config.MESH_OPENINGS:
        raise ValueError(
            f"config.scenes.mesh_opening must be one of {synth_config.MESH_OPENINGS}, "
            f"got {mesh_opening!r}"
        )
    K, T = rendered["K"], rendered["T_base_cam"]
    visible, amodal, depth_clean = rendered["visible"], rendered["amodal"], rendered["depth_clean"]
    grasps, owners, quality = [], [], []
    for i, obj in enumerate(spec["objects"]):
        if not keep[i]:
            continue
        found = []
        mesh = _is_mesh(obj["part"])
        if mesh and mesh_opening == "hull":
            hull = parts_lib.mesh_hull_world(obj["part"], obj["pos"], obj["quat"])
        for cand in candidate_poses(
            obj["part"],
            obj["pos"],
            obj["quat"],
            rng,
            n_per_object,
            positions,
            mesh_closing,
            square_closing,
            spacing_m,
            grasp_height,
            closing_step_deg,
        ):
            g = cam_lib.grasp_pose_to_pixels(
                cand["centre"], cand["closing"], cand["opening"], gripper_lib.JAW_M, K, T
            )
            if mesh:
                cand = _onto_surface(g, cand, i, rendered)
                g = cam_lib.grasp_pose_to_pixels(
                    cand["centre"], cand["closing"], cand["opening"], gripper_lib.JAW_M, K, T
                )
                if mesh_opening == "hull":
                    cand = across_part(cand, hull)
                    if cand is None:
                        continue
                    # The centre moved across the part: onto its surface there, as above.
                    g = cam_lib.grasp_pose_to_pixels(
                        cand["centre"], cand["closing"], cand["opening"], gripper_lib.JAW_M, K, T
                    )
                    cand = _onto_surface(g, cand, i, rendered)
                    g = cam_lib.grasp_pose_to_pixels(
                        cand["centre"], cand["closing"], cand["opening"], gripper_lib.JAW_M, K, T
                    )
            tip_z = max(
                cand["centre"][2] - gripper_lib.DESCEND_BELOW_TOP_M,
                spec["support_z"] + gripper_lib.SUPPORT_CLEARANCE_M,
            )
            finger_px = g[2] * gripper_lib.FINGER_THICKNESS_M / cand["opening"]
            q = cand["prior"] * score_candidate(
                g, i, visible, amodal[i], depth_clean, K, T, tip_z, finger_px
            )
            if (
                q >= min_quality
                and g[2] > 1.0
                and g[3] > 1.0
                and _recoverable(g, cand["centre"], rendered)
            ):
                found.append((q, g))
        found.sort(key=lambda item: -item[0])
        for q, g in found:
            grasps.append(g)
            owners.append(i)
            quality.append(q)
    return (
        np.asarray(grasps, np.float32).reshape(-1, 5),
        np.asarray(owners, np.int32),
        np.asarray(quality, np.float32),
    )


def simulated_grasps(
    spec: dict, rendered: dict, grasps: np.ndarray, owners: np.ndarray, trials_per_object: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
    """Tries the best ``trials_per_object`` candidates of each object with the simulated gripper.

    ``grasps``/``owners`` as from :func:`geometric_grasps` (best first per object).
    Returns (successful grasps [N', 5], their objects [N'], quality = 1 [N'],
    a trial record per attempted grasp ``{"object": index into spec["objects"], "grasp", "reason",
    "success"}``).
    A trial counts as a success only if the intended object is the one lifted;
    lifting a different part is recorded with reason ``"other_object"``.
    The records travel in the sample's ``scene_spec`` (``labels.trials``): the
    shard itself is the cache of trial results, and a resumed run never redoes
    the trials of a finished shard.
    """
    records, keep = [], []
    if len(grasps) == 0:
        return grasps, owners, np.zeros(0, np.float32), records
    with gripper_lib.TrialScene(spec) as scene:
        tried = {}
        for n, (g, obj) in enumerate(zip(grasps, owners, strict=True)):
            if tried.get(int(obj), 0) >= trials_per_object:
                continue
            tried[int(obj)] = tried.get(int(obj), 0) + 1
            r = scene.execute(g, rendered["depth"], rendered["K"], rendered["T_base_cam"])
            ok = r["success"] and r["object"] == int(obj)
            records.append(
                {
                    "object": int(obj),
                    "grasp": [round(float(v), 4) for v in g],
                    "reason": r["reason"] if ok or not r["success"] else "other_object",
                    "success": bool(ok),
                }
            )
            if ok:
                keep.append(n)
    keep = np.asarray(keep, np.int64)
    return grasps[keep], owners[keep], np.ones(len(keep), np.float32), records
