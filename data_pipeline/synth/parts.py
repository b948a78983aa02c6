"""Industrial parts: sampling their geometry and building them as PyBullet bodies.

A part is a JSON-able dict (it goes verbatim into a sample's ``scene_spec``)::

    {"class": "shaft" | "plate" | "bracket" | "block" | "irregular",
     "shapes": [{"kind": "box", "half_extents": [x, y, z], "pos": [..], "quat": [..]},
                {"kind": "cylinder", "radius": r, "length": l, "pos": .., "quat": ..},
                {"kind": "urdf", "path": "random_urdfs/NNN/NNN.urdf", "scale": s}],
     "grasp_boxes": [{"pos": [..], "quat": [..], "half_extents": [..]}, ...],
     "mass": kg, "friction": μ, "rgba": [r, g, b, 1], "metal": bool}

Units are metres, kilograms; quaternions are PyBullet's ``(x, y, z, w)``;
``pos``/``quat`` of a shape are in the part's frame. ``grasp_boxes`` are
oriented boxes (part frame) that bound the graspable pieces of the part: the
geometric grasp sampler (:mod:`data_pipeline.synth.labels`) grasps across them.
For meshes the box is the principal-axes bounding box of the mesh vertices; the labels close
their jaws across the mesh's footprint instead by default (:func:`mesh_footprint_box`).
"""

from __future__ import annotations

import functools
import os

import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from data_pipeline.synth.bullet import pybullet, pybullet_data
from data_pipeline.vocabulary import PART_CLASSES

IDENTITY_QUAT = (0.0, 0.0, 0.0, 1.0)

# random_urdfs/168 has NaN vertices (PyBullet would give it a NaN inertia): never use it.
EXCLUDED_MESHES = frozenset({168})
MESH_IDS = tuple(i for i in range(1000) if i not in EXCLUDED_MESHES)
_MESH_URDF_SCALE = 0.015  # the mesh scale written in every random_urdfs/NNN/NNN.urdf

# Masses from an aluminium-like density, clipped to [20 g, 400 g]: the simulated 40 N gripper
# holds all of them, so whether a grasp works depends on geometry and contacts, not on weight.
DENSITY_KG_M3 = 2700.0
ANGULAR_DAMPING = 0.4  # with rolling/spinning friction: keeps shafts from rolling out of view

METAL_COLOURS = np.array(
    [
        [0.72, 0.72, 0.75],
        [0.62, 0.60, 0.58],
        [0.78, 0.70, 0.52],
        [0.55, 0.57, 0.62],
        [0.80, 0.80, 0.82],
    ]
)
PAINT_COLOURS = np.array(
    [
        [0.85, 0.45, 0.10],
        [0.15, 0.35, 0.75],
        [0.20, 0.55, 0.25],
        [0.80, 0.75, 0.15],
        [0.70, 0.15, 0.15],
        [0.25, 0.25, 0.28],
        [0.10, 0.55, 0.60],
    ]
)


def _box_shape(half_extents, pos=(0.0, 0.0, 0.0), quat=IDENTITY_QUAT) -> dict:
    return {
        "kind": "box",
        "half_extents": [float(v) for v in half_extents],
        "pos": [float(v) for v in pos],
        "quat": [float(v) for v in quat],
    }


def _grasp_box(half_extents, pos=(0.0, 0.0, 0.0), quat=IDENTITY_QUAT) -> dict:
    return {
        "half_extents": [float(v) for v in half_extents],
        "pos": [float(v) for v in pos],
        "quat": [float(v) for v in quat],
    }


def _colour(rng: np.random.Generator, metal: bool) -> list[float]:
    palette = METAL_COLOURS if metal else PAINT_COLOURS
    c = palette[rng.integers(len(palette))] * rng.uniform(0.85, 1.1) + rng.normal(0, 0.03, 3)
    return [*np.clip(c, 0.02, 1.0).round(4).tolist(), 1.0]


def sample_part(class_name: str, rng: np.random.Generator, metal_prob: float) -> dict:
    """Draws one part of ``class_name`` with realistic (cm-scale) dimensions."""
    metal = bool(rng.random() < metal_prob)
    if class_name == "shaft":
        radius = rng.uniform(0.006, 0.016)
        length = rng.uniform(0.06, 0.16)
        shapes = [
            {
                "kind": "cylinder",
                "radius": float(radius),
                "length": float(length),
                "pos": [0.0, 0.0, 0.0],
                "quat": list(IDENTITY_QUAT),
            }
        ]
        boxes = [_grasp_box((radius, radius, length / 2))]
        volume = np.pi * radius**2 * length
    elif class_name == "plate":
        half = (rng.uniform(0.025, 0.06), rng.uniform(0.015, 0.035), rng.uniform(0.002, 0.004))
        shapes, boxes = [_box_shape(half)], [_grasp_box(half)]
        volume = 8 * np.prod(half)
    elif class_name == "block":
        half = rng.uniform(0.012, 0.03, size=3)
        shapes, boxes = [_box_shape(half)], [_grasp_box(half)]
        volume = 8 * np.prod(half)
    elif class_name == "bracket":
        # L-profile extruded along y: a flange (along x) and a web (along z) sharing an edge.
        leg_a, leg_b = rng.uniform(0.03, 0.06), rng.uniform(0.025, 0.05)
        width, thick = rng.uniform(0.02, 0.045), rng.uniform(0.003, 0.006)
        flange = (leg_a / 2, width / 2, thick / 2)
        web = (thick / 2, width / 2, leg_b / 2)
        # Part frame at the middle of the bounding box so the part spawns centred.
        fpos = (0.0, 0.0, -leg_b / 2 + thick / 2)
        wpos = (-leg_a / 2 + thick / 2, 0.0, 0.0)
        shapes = [_box_shape(flange, fpos), _box_shape(web, wpos)]
        boxes = [_grasp_box(flange, fpos), _grasp_box(web, wpos)]
        volume = 8 * (np.prod(flange) + np.prod(web))
    elif class_name == "irregular":
        mesh_id = int(MESH_IDS[rng.integers(len(MESH_IDS))])
        path = f"random_urdfs/{mesh_id:03d}/{mesh_id:03d}.urdf"
        centre, quat, half = _mesh_principal_box(mesh_id)
        # The meshes span 3-14 cm at their URDF scale: rescale so the middle extent is 3-6 cm
        # (a hand-sized casting that the 10 cm gripper can close across).
        scale = float(min(rng.uniform(0.015, 0.03) / sorted(half)[1], 0.08 / max(half)))
        shapes = [{"kind": "urdf", "path": path, "scale": scale}]
        boxes = [_grasp_box(np.asarray(half) * scale, np.asarray(centre) * scale, quat)]
        volume = 8 * np.prod(half) * scale**3 * 0.5  # the blobs fill about half their box
        metal = False
    else:
        raise ValueError(f"unknown part class {class_name!r}; classes are {PART_CLASSES}")
    mass = float(np.clip(DENSITY_KG_M3 * volume, 0.02, 0.4))
    return {
        "class": class_name,
        "shapes": shapes,
        "grasp_boxes": boxes,
        "mass": mass,
        "friction": float(rng.uniform(0.6, 0.9)),
        "rgba": _colour(rng, metal),
        "metal": metal,
    }


def _mesh_id(path: str) -> int:
    """The random_urdfs mesh number of a part shape's ``path`` (``random_urdfs/NNN/NNN.urdf``)."""
    return int(os.path.basename(os.path.dirname(path)))


@functools.cache
def _mesh_vertices(mesh_id: int) -> np.ndarray:
    """``[V, 3]`` finite vertices of a random_urdfs mesh, metres at URDF scale.

    Cached: a pure function of an immutable file of the installed pybullet_data.
    """
    path = os.path.join(
        pybullet_data.getDataPath(), f"random_urdfs/{mesh_id:03d}/{mesh_id:03d}.obj"
    )
    with open(path, encoding="utf-8") as f:
        verts = np.array([line.split()[1:4] for line in f if line.startswith("v ")], np.float64)
    verts = verts[np.isfinite(verts).all(axis=1)] * _MESH_URDF_SCALE
    if len(verts) < 4:
        raise ValueError(f"{path}: mesh has fewer than 4 finite vertices")
    return verts


@functools.cache
def _mesh_hull(mesh_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Convex hull of a random_urdfs mesh at URDF scale: ``(vertices [V, 3], edges [E, 2])``.

    PyBullet collides a dynamic body's mesh as its convex hull, so this is the solid the
    simulated gripper meets.
    """
    verts = _mesh_vertices(mesh_id)
    tri = ConvexHull(verts).simplices
    edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    return verts, np.unique(np.sort(edges, axis=1), axis=0)


def mesh_hull_world(part: dict, pos, quat) -> tuple[np.ndarray, np.ndarray]:
    """A mesh part's convex hull at pose (pos, quat): ``(vertices [V, 3], edges [E, 2])``.

    Base frame; the part frame is the URDF's link frame, as for :func:`grasp_boxes_world`.
    """
    shape = part["shapes"][0]
    if shape["kind"] != "urdf":
        raise ValueError(f"a {part['class']} part has no mesh (its first shape is {shape['kind']})")
    verts, edges = _mesh_hull(_mesh_id(shape["path"]))
    r_part = np.asarray(pybullet.getMatrixFromQuaternion(quat), np.float64).reshape(3, 3)
    return np.asarray(pos, np.float64) + (verts * float(shape["scale"])) @ r_part.T, edges


def mesh_footprint_box(part: dict, pos, quat) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A mesh part's grasp box as seen from above: ``(centre [3], R [3, 3], half extents [3])``.

    The same form as one box of :func:`grasp_boxes_world`, base frame, metres. Horizontally it is
    the narrowest strip holding the part's convex hull (:func:`mesh_hull_world`) projected onto
    the table, cut to the hull's extent along the strip; vertically it spans the hull's height.
    ``R``'s columns are the strip's direction, the direction across it and base z, so a grasp
    across the box closes across the part's minimum width in a top-down view, the outline the
    camera sees, rather than across an axis of the mesh's 3-D principal box, which a tilted or
    near-round blob does not show.
    """
    verts, _ = mesh_hull_world(part, pos, quat)
    ring = verts[ConvexHull(verts[:, :2]).vertices, :2]
    # A convex polygon's minimum width is attained across one of its edges (rotating calipers).
    edges = np.roll(ring, -1, axis=0) - ring
    along = edges / np.linalg.norm(edges, axis=1, keepdims=True)  # [E, 2]
    across = np.stack([-along[:, 1], along[:, 0]], axis=1)
    a, c = ring @ along.T, ring @ across.T  # [V, E]
    k = int(np.argmin(c.max(axis=0) - c.min(axis=0)))
    u, n = along[k], across[k]  # u, n, z right-handed
    a_lo, a_hi = a[:, k].min(), a[:, k].max()
    c_lo, c_hi = c[:, k].min(), c[:, k].max()
    z_lo, z_hi = float(verts[:, 2].min()), float(verts[:, 2].max())
    rot = np.stack([np.r_[u, 0.0], np.r_[n, 0.0], np.array([0.0, 0.0, 1.0])], axis=1)
    centre = np.r_[u * (a_lo + a_hi) / 2 + n * (c_lo + c_hi) / 2, (z_lo + z_hi) / 2]
    half = np.array([(a_hi - a_lo) / 2, (c_hi - c_lo) / 2, (z_hi - z_lo) / 2])
    return centre, rot, half  # half[0] >= half[1]: no direction is narrower than the minimum


def mesh_near_minimum_closings(
    part: dict, pos, quat, step_deg: float, ratio: float, skip_perpendicular: bool = True
) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """The closing directions of a mesh part, other than its minimum width, across which its
    top-down outline is at most ``ratio`` times that width: every ``step_deg`` from the
    minimum-width direction of :func:`mesh_footprint_box` (0° left out, and 90° with
    ``skip_perpendicular``, where the perpendicular is labelled already), each
    as ``(centre [3], closing [3], width)`` (base frame, metres): the middle of the outline's
    extent along and across that direction, at the footprint box's height, the unit closing
    direction (horizontal) and the outline's width across it. A round outline gets many, an
    elongated one none: a parallel-jaw grasp across a direction little wider than the minimum
    holds as the minimum-width one does.
    """
    centre, rot, half = mesh_footprint_box(part, pos, quat)
    verts, _ = mesh_hull_world(part, pos, quat)
    ring = verts[ConvexHull(verts[:, :2]).vertices, :2]
    u, n = rot[:2, 0], rot[:2, 1]
    out = []
    # Directions k·step in (0°, 180°): the k that reaches 180° is the minimum again.
    for k in range(1, int(np.floor((180.0 - 1e-6) / step_deg)) + 1):
        phi = np.deg2rad(k * step_deg)
        if skip_perpendicular and np.isclose(k * step_deg, 90.0):
            continue
        closing = np.cos(phi) * n - np.sin(phi) * u
        along = np.array([-closing[1], closing[0]])
        c, a = ring @ closing, ring @ along
        width = float(c.max() - c.min())
        if width > ratio * 2 * half[1]:
            continue
        middle = closing * (c.max() + c.min()) / 2 + along * (a.max() + a.min()) / 2
        out.append((np.r_[middle, centre[2]], np.r_[closing, 0.0], width))
    return out


@functools.cache
def _mesh_principal_box(mesh_id: int) -> tuple[tuple, tuple, tuple]:
    """Principal-axes bounding box of a random_urdfs mesh, URDF scale: (centre, quat, half extents).

    Cached: a pure function of an immutable file of the installed pybullet_data.
    """
    verts = _mesh_vertices(mesh_id)
    mean = verts.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((verts - mean).T))
    if np.linalg.det(vecs) < 0:
        vecs[:, 0] = -vecs[:, 0]
    local = (verts - mean) @ vecs
    lo, hi = local.min(axis=0), local.max(axis=0)
    centre = mean + vecs @ ((lo + hi) / 2)
    quat = tuple(
        float(v) for v in Rotation.from_matrix(vecs).as_quat()
    )  # (x, y, z, w), as PyBullet
    return tuple(centre.tolist()), quat, tuple(((hi - lo) / 2).tolist())


def create_part_body(client: int, part: dict, pos, quat) -> int:
    """Builds ``part`` (dynamic) in PyBullet ``client`` at pose (pos, quat); returns the body id."""
    kw = {"physicsClientId": client}
    shapes = part["shapes"]
    if shapes[0]["kind"] == "urdf":
        body = pybullet.loadURDF(
            os.path.join(pybullet_data.getDataPath(), shapes[0]["path"]),
            pos,
            quat,
            globalScaling=shapes[0]["scale"],
            **kw,
        )
        pybullet.changeVisualShape(body, -1, rgbaColor=part["rgba"], **kw)
        pybullet.changeDynamics(body, -1, mass=part["mass"], **kw)
    else:
        col_kw = {
            "shapeTypes": [],
            "halfExtents": [],
            "radii": [],
            "lengths": [],
            "collisionFramePositions": [],
            "collisionFrameOrientations": [],
        }
        for s in shapes:
            is_box = s["kind"] == "box"
            col_kw["shapeTypes"].append(pybullet.GEOM_BOX if is_box else pybullet.GEOM_CYLINDER)
            col_kw["halfExtents"].append(s["half_extents"] if is_box else [0, 0, 0])
            col_kw["radii"].append(0.0 if is_box else s["radius"])
            col_kw["lengths"].append(0.0 if is_box else s["length"])
            col_kw["collisionFramePositions"].append(s["pos"])
            col_kw["collisionFrameOrientations"].append(s["quat"])
        col = pybullet.createCollisionShapeArray(**col_kw, **kw)
        vis = pybullet.createVisualShapeArray(
            shapeTypes=col_kw["shapeTypes"],
            halfExtents=col_kw["halfExtents"],
            radii=col_kw["radii"],
            lengths=col_kw["lengths"],
            rgbaColors=[part["rgba"]] * len(shapes),
            visualFramePositions=col_kw["collisionFramePositions"],
            visualFrameOrientations=col_kw["collisionFrameOrientations"],
            **kw,
        )
        body = pybullet.createMultiBody(part["mass"], col, vis, pos, quat, **kw)
    # Rolling and spinning friction plus angular damping: shafts must not roll out of view.
    pybullet.changeDynamics(
        body,
        -1,
        lateralFriction=part["friction"],
        rollingFriction=0.002,
        spinningFriction=0.002,
        angularDamping=ANGULAR_DAMPING,
        linearDamping=0.04,
        **kw,
    )
    return body


def grasp_boxes_world(part: dict, pos, quat) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The part's grasp boxes at pose (pos, quat).

    A list of ``(centre [3], R [3, 3] whose columns are the axes, half extents [3])``.
    """
    r_part = np.asarray(pybullet.getMatrixFromQuaternion(quat), np.float64).reshape(3, 3)
    out = []
    for b in part["grasp_boxes"]:
        r_box = np.asarray(pybullet.getMatrixFromQuaternion(b["quat"]), np.float64).reshape(3, 3)
        centre = np.asarray(pos, np.float64) + r_part @ np.asarray(b["pos"], np.float64)
        out.append((centre, r_part @ r_box, np.asarray(b["half_extents"], np.float64)))
    return out
