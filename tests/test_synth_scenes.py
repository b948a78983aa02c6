"""Synthetic scenes: determinism, valid samples per scenario, camera conventions, masks, grasps."""

from __future__ import annotations

import json

import numpy as np
import pybullet
import pytest

from data_pipeline import features
from data_pipeline.sample import validate_sample
from data_pipeline.synth import camera as cam_lib
from data_pipeline.synth import config as synth_config
from data_pipeline.synth import generate, labels, render, scenes
from data_pipeline.vocabulary import SCENARIOS

SIDE = 128


def _cfg(**overrides):
    c = synth_config.preset("tiny")
    c.image_size = SIDE
    for k, v in overrides.items():
        setattr(c, k, v)
    return c


def _first_index(cfg, scenario: str, seed: int = 0) -> int:
    return next(i for i in range(200) if generate.scene_scenario(cfg, seed, i) == scenario)


@pytest.fixture(scope="module")
def samples_per_scenario():
    cfg = _cfg()
    return {name: generate.scene_sample(cfg, 0, _first_index(cfg, name)) for name in SCENARIOS}


def test_same_seed_gives_identical_arrays():
    cfg = _cfg()
    a, b = generate.scene_sample(cfg, 3, 5), generate.scene_sample(cfg, 3, 5)
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], np.ndarray):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            assert a[k] == b[k], k
    c = generate.scene_sample(cfg, 4, 5)
    assert not np.array_equal(a["rgb"], c["rgb"])


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_each_scenario_renders_a_valid_sample(samples_per_scenario, scenario):
    s = samples_per_scenario[scenario]
    validate_sample(s)
    assert SCENARIOS[int(s["scenario"])] == scenario
    m = len(s["object_class"])
    assert m >= 1 and s["instance_mask"].max() == m
    valid = s["depth"][s["depth"] > 0]
    assert valid.size > 0.8 * s["depth"].size  # holes are a minority
    assert 0.3 < np.percentile(valid, 1) and np.percentile(valid, 99) < 1.0  # camera 0.55-0.75 m up
    assert s["amodal_masks"].shape == (m, SIDE, SIDE) and s["amodal_masks"].dtype == bool
    # Visible pixels of an object are part of its amodal mask.
    for j in range(m):
        assert not ((s["instance_mask"] == j + 1) & ~s["amodal_masks"][j]).any()
    assert ((0 <= s["object_visibility"]) & (s["object_visibility"] <= 1)).all()
    np.testing.assert_allclose(np.diag(s["adjacency"]), 1.0)
    spec = json.loads(s["scene_spec"])
    assert spec["scenario"] == scenario and len(spec["labels"]["object_index"]) == m


def test_grasp_centres_lie_on_their_objects(samples_per_scenario):
    total = 0
    for s in samples_per_scenario.values():
        g, obj = s["grasps"], s["grasp_object"]
        total += len(g)
        cols, rows = np.floor(g[:, 0]).astype(int), np.floor(g[:, 1]).astype(int)
        assert s["amodal_masks"][obj, rows, cols].all()
        assert (s["instance_mask"][rows, cols] == obj + 1).all()
        assert ((s["grasp_quality"] >= 0.3) & (s["grasp_quality"] <= 1)).all()
        np.testing.assert_array_equal(s["grasp_class"], s["object_class"][obj])
    assert total > 0


def test_mixed_stacking_has_occlusion(samples_per_scenario):
    s = samples_per_scenario["mixed_stacking"]
    assert s["object_visibility"].min() < 0.95


# --------------------------------------------------------------------------- a hand-built scene


def _box_part(half, rgba=(0.8, 0.2, 0.2, 1.0)):
    return {
        "class": "block",
        "shapes": [
            {"kind": "box", "half_extents": list(half), "pos": [0, 0, 0], "quat": [0, 0, 0, 1]}
        ],
        "grasp_boxes": [{"half_extents": list(half), "pos": [0, 0, 0], "quat": [0, 0, 0, 1]}],
        "mass": 0.1,
        "friction": 0.8,
        "rgba": list(rgba),
        "metal": False,
    }


def hand_scene():
    """Table; block A (4x3x4 cm) at the origin, half under a floating static plate; block B apart.

    Camera straight down from 0.6 m, up vector +y. Returns (spec, rendered).
    """
    spec = {
        "version": scenes.SPEC_VERSION,
        "scenario": "part_sorting",
        "support_z": 0.0,
        "statics": [
            {
                "kind": "box",
                "half_extents": [0.6, 0.6, 0.02],
                "pos": [0, 0, -0.02],
                "quat": [0, 0, 0, 1],
                "rgba": [0.5, 0.5, 0.5, 1],
            },
            {
                "kind": "box",
                "half_extents": [0.03, 0.05, 0.002],
                "pos": [0.03, 0.0, 0.15],
                "quat": [0, 0, 0, 1],
                "rgba": [0.2, 0.2, 0.8, 1],
            },
        ],
        "objects": [
            {"part": _box_part((0.02, 0.015, 0.02)), "pos": [0.0, 0.0, 0.02], "quat": [0, 0, 0, 1]},
            {
                "part": _box_part((0.015, 0.015, 0.015)),
                "pos": [-0.12, 0.1, 0.015],
                "quat": [0, 0, 0, 1],
            },
        ],
        "camera": {
            "eye": [0.0, 0.0, 0.6],
            "target": [0.0, 0.0, 0.0],
            "up": [0.0, 1.0, 0.0],
            "fov_deg": 50.0,
            "near": 0.05,
            "far": 2.0,
            "width": SIDE,
            "height": SIDE,
        },
        "appearance": render.sample_appearance(np.random.default_rng(0)),
    }
    client = scenes.connect()
    try:
        static_ids, bodies = scenes.build_from_spec(client, spec)
        rendered = render.render_scene(
            client, spec, bodies, static_ids, np.random.default_rng(0), _cfg()
        )
    finally:
        pybullet.disconnect(client)
    return spec, rendered


@pytest.fixture(scope="module")
def hand():
    return hand_scene()


def test_projection_matches_pybullet_fov_matrix():
    camera = {"fov_deg": 50.0, "near": 0.05, "far": 2.0, "width": SIDE, "height": SIDE}
    np.testing.assert_allclose(
        cam_lib.projection_matrix(camera),
        pybullet.computeProjectionMatrixFOV(50.0, 1.0, 0.05, 2.0),
        atol=1e-6,
    )


def test_camera_conventions_on_the_hand_scene(hand):
    spec, r = hand
    K, T = r["K"], r["T_base_cam"]
    # Straight down from 0.6 m: the camera sits at the eye, its optical axis is −z of the base.
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.6], atol=1e-6)
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-6)
    # Block B's top centre projects into B's visible mask, and the depth there is 0.6 − 0.03 m.
    (uv,), (z,) = cam_lib.project(np.array([[-0.12, 0.1, 0.03]]), K, T)
    col, row = int(uv[0]), int(uv[1])
    assert r["visible"][row, col] == 2
    assert abs(r["depth_clean"][row, col] - 0.57) < 2e-3 and abs(z - 0.57) < 1e-6
    # Back-projection inverts projection.
    np.testing.assert_allclose(
        cam_lib.backproject(uv[None], [z], K, T)[0], [-0.12, 0.1, 0.03], atol=1e-6
    )


def test_visibility_of_occluded_and_free_objects(hand):
    _, r = hand
    v_a = features.visibility(r["visible"] == 1, r["amodal"][0])
    v_b = features.visibility(r["visible"] == 2, r["amodal"][1])
    assert 0.2 < v_a < 0.8  # half hidden under the plate
    assert v_b == pytest.approx(1.0, abs=1e-6)
    # The windowed amodal render of a free object equals its visible pixels exactly.
    np.testing.assert_array_equal(r["amodal"][1], r["visible"] == 2)


def test_geometric_grasps_close_across_the_short_side(hand):
    spec, r = hand
    g, owner, q = labels.geometric_grasps(
        spec, r, np.array([False, True]), np.random.default_rng(0), 6, 0.3
    )
    assert len(g) >= 1 and (owner == 1).all()
    # B is a 3x3 cm cube: opening = 3 cm + 2 × 1 cm clearance = 5 cm at 0.57 m; jaw 2 cm.
    f = float(r["K"][0, 0])
    np.testing.assert_allclose(g[:, 2], 0.05 * f / 0.57, rtol=0.02)
    np.testing.assert_allclose(g[:, 3], 0.02 * f / 0.57, rtol=0.02)


@pytest.mark.parametrize("mesh", [False, True], ids=["primitive", "mesh"])
def test_mesh_candidates_are_planned_on_the_surface_not_the_box_top(hand, mesh):
    """A grasp box 2 cm taller than the part (a mesh is only bounded by its box).

    Planned at the box top, the sensor read-back is 2 cm lower than the plan: a primitive part
    (whose box is exact, so that mismatch means a feature the depth cannot locate) loses the
    label. A mesh part's candidates move onto the surface first and keep it, sized at the
    surface's depth (0.57 m), not the box top's (0.55 m).
    """
    import copy

    spec, r = hand
    spec = copy.deepcopy(spec)
    part = spec["objects"][1]["part"]  # block B: a 3 cm cube, top at z = 0.03
    part["grasp_boxes"] = [
        {"half_extents": [0.015, 0.015, 0.025], "pos": [0, 0, 0.01], "quat": [0, 0, 0, 1]}
    ]
    if mesh:
        part["shapes"] = [{"kind": "urdf", "path": "random_urdfs/000/000.urdf", "scale": 1.0}]
    # "box": the opening and closing stay the grasp box's (the "hull" refit and the footprint
    # closing are tested below).
    g, owner, _ = labels.geometric_grasps(
        spec,
        r,
        np.array([False, True]),
        np.random.default_rng(0),
        6,
        0.3,
        mesh_opening="box",
        mesh_closing="box",
    )
    if not mesh:
        assert len(g) == 0
        return
    assert len(g) >= 1 and (owner == 1).all()
    f = float(r["K"][0, 0])
    np.testing.assert_allclose(g[:, 2], 0.05 * f / 0.57, rtol=0.01)


def _cube_hull(side: float = 1.0):
    from scipy.spatial import ConvexHull

    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    corners *= side / 2
    tri = ConvexHull(corners).simplices
    edges = np.unique(np.sort(np.concatenate([tri[:, :2], tri[:, 1:], tri[:, ::2]]), 1), axis=0)
    return corners, edges


def test_slab_extent_by_hand():
    """A unit cube: across it along x the slab |y| ≤ 0.1 spans [−0.5, 0.5]; along the diagonal
    it reaches the corners, ±√2/2; a slab beside the cube misses it. A flat triangle whose
    corners all lie outside the slab |y| ≤ 0.1 is spanned by its edges' crossings: the edges
    from (±1, −1) to (0, 2) cross y = −0.1 at x = ∓0.7."""
    cube, edges = _cube_hull()
    x = [1.0, 0.0, 0.0]
    np.testing.assert_allclose(labels.slab_extent(cube, edges, [0, 0, 0], x, 0.2), [-0.5, 0.5])
    np.testing.assert_allclose(labels.slab_extent(cube, edges, [0.2, 0.3, 0], x, 0.2), [-0.7, 0.3])
    diagonal = [np.sqrt(0.5), np.sqrt(0.5), 0.0]
    np.testing.assert_allclose(
        labels.slab_extent(cube, edges, [0, 0, 0], diagonal, 0.2), [-np.sqrt(0.5), np.sqrt(0.5)]
    )
    assert labels.slab_extent(cube, edges, [0, 0.7, 0], x, 0.2) is None
    triangle = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 2.0, 0.0]])
    tri_edges = np.array([[0, 1], [1, 2], [0, 2]])
    np.testing.assert_allclose(
        labels.slab_extent(triangle, tri_edges, [0, 0, 0], x, 0.2), [-0.7, 0.7]
    )


def test_across_part_centres_the_opening_on_the_part():
    """A 4 cm cube at the origin, a candidate planned 1 cm off its middle along the closing
    direction with a box's 8 cm opening: refitted, it sits on the middle and opens 4 cm plus
    the clearance each side; a cube wider than the gripper opens gives None."""
    from data_pipeline.synth import gripper

    hull = _cube_hull(0.04)
    cand = {"centre": [0.01, 0.005, 0.02], "closing": [1.0, 0.0, 0.0], "opening": 0.08, "prior": 1}
    fitted = labels.across_part(cand, hull)
    np.testing.assert_allclose(fitted["centre"], [0.0, 0.005, 0.02], atol=1e-12)
    assert fitted["opening"] == pytest.approx(0.04 + 2 * labels.CLEARANCE_M)
    assert fitted["closing"] == cand["closing"] and fitted["prior"] == 1
    wide = _cube_hull(gripper.MAX_OPENING_M)
    assert labels.across_part(cand, wide) is None


def test_mesh_hull_world_is_bounded_by_the_parts_grasp_box():
    """The hull and the grasp box come from the same vertices: at any pose the hull's extent
    along each box axis is the box's."""
    from data_pipeline.synth import parts

    part = parts.sample_part("irregular", np.random.default_rng(3), metal_prob=0.0)
    pos, quat = [0.1, -0.05, 0.02], pybullet.getQuaternionFromEuler([0.3, -0.2, 1.1])
    points, edges = parts.mesh_hull_world(part, pos, quat)
    ((centre, rot, half),) = parts.grasp_boxes_world(part, pos, quat)
    local = (points - centre) @ rot
    np.testing.assert_allclose(np.abs(local).max(axis=0), half, rtol=1e-6)
    assert edges.shape[1] == 2 and edges.max() < len(points)
    with pytest.raises(ValueError, match="no mesh"):
        parts.mesh_hull_world(_box_part((0.01, 0.01, 0.01)), pos, quat)


def test_mesh_labels_open_across_the_hull_not_the_box(hand):
    """Block B of the hand scene (a 3 cm cube at 0.57 m) given a mesh shape and a grasp box
    5 cm across its closing direction (x) and 1 cm off in x: "box" labels open the box's 5 cm +
    clearance (and 8 cm + clearance for the family closing along the box's long side); "hull"
    labels open the mesh hull's span in the jaw slab + clearance, centred on it (read back
    through the camera at the label's own depth)."""
    import copy

    from data_pipeline.synth import gripper, parts

    spec, r = hand
    spec = copy.deepcopy(spec)
    obj = spec["objects"][1]
    shape = {"kind": "urdf", "path": "random_urdfs/000/000.urdf", "scale": 0.5}
    obj["part"]["shapes"] = [shape]
    obj["part"]["grasp_boxes"] = [
        {"half_extents": [0.025, 0.04, 0.015], "pos": [0.01, 0, 0], "quat": [0, 0, 0, 1]}
    ]
    keep = np.array([False, True])
    box, _, _ = labels.geometric_grasps(
        spec, r, keep, np.random.default_rng(0), 6, 0.3, "even", "box", "box"
    )
    hull, _, _ = labels.geometric_grasps(
        spec, r, keep, np.random.default_rng(0), 6, 0.3, "even", "hull", "box"
    )
    assert len(box) >= 1 and len(hull) >= 1
    f = float(r["K"][0, 0])
    openings = np.array([0.05, 0.08]) + 2 * labels.CLEARANCE_M
    np.testing.assert_allclose(np.unique(box[:, 2].round(3)), openings * f / 0.57, rtol=0.01)
    points, edges = parts.mesh_hull_world(obj["part"], obj["pos"], obj["quat"])
    for g in hull:
        centre, closing, opening, _ = cam_lib.pixels_to_grasp_pose(
            g, r["depth_clean"], r["K"], r["T_base_cam"]
        )
        lo, hi = labels.slab_extent(points, edges, centre, closing, gripper.JAW_M)
        assert opening == pytest.approx(hi - lo + 2 * labels.CLEARANCE_M, rel=0.02)
        assert abs(lo + hi) / 2 < 0.002  # centred across the hull (within 2 mm)
    assert hull[:, 2].min() < box[:, 2].min()
    with pytest.raises(ValueError, match="mesh_opening"):
        labels.geometric_grasps(spec, r, keep, np.random.default_rng(0), 6, 0.3, "even", "fit")


def _yaw_quat(phi: float, quat) -> list[float]:
    """``quat`` turned by ``phi`` about base z (PyBullet's (x, y, z, w))."""
    return list(
        pybullet.multiplyTransforms(
            [0, 0, 0], [0, 0, np.sin(phi / 2), np.cos(phi / 2)], [0, 0, 0], quat
        )[1]
    )


def test_mesh_footprint_box_is_the_narrowest_strip_holding_the_outline():
    """A tilted irregular part: its footprint box holds every hull vertex, is upright, and is as
    narrow across as a brute-force search over 3600 directions finds the part's top-down outline
    (the reference); turned by 0.7 rad about a vertical axis, the box turns with it."""
    from data_pipeline.synth import parts

    part = parts.sample_part("irregular", np.random.default_rng(5), metal_prob=0.0)
    pos, quat = [0.1, -0.05, 0.02], pybullet.getQuaternionFromEuler([0.4, -0.3, 0.9])
    points, _ = parts.mesh_hull_world(part, pos, quat)
    centre, rot, half = parts.mesh_footprint_box(part, pos, quat)
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0) and np.allclose(rot[:, 2], [0, 0, 1])
    local = (points - centre) @ rot
    assert (np.abs(local) <= half + 1e-9).all()  # the box holds the hull ...
    np.testing.assert_allclose(np.abs(local).max(axis=0), half, rtol=1e-9)  # ... tightly
    phis = np.linspace(0, np.pi, 3600, endpoint=False)
    across = points[:, :2] @ np.stack([np.cos(phis), np.sin(phis)])
    widths = across.max(axis=0) - across.min(axis=0)
    assert 2 * half[1] == pytest.approx(widths.min(), rel=1e-3)
    assert 2 * half[1] <= widths.min() + 1e-12  # no direction is narrower
    assert half[1] <= half[0]  # columns: along the part, across it, up

    phi = 0.7
    turn = np.array([[np.cos(phi), -np.sin(phi), 0], [np.sin(phi), np.cos(phi), 0], [0, 0, 1]])
    centre2, rot2, half2 = parts.mesh_footprint_box(part, turn @ pos, _yaw_quat(phi, quat))
    # (1e-8 m: PyBullet's quaternion arithmetic rounds the turned pose at ~1e-10 m)
    np.testing.assert_allclose(centre2, turn @ centre, atol=1e-8)
    np.testing.assert_allclose(half2, half, atol=1e-8)
    np.testing.assert_allclose(np.abs(np.sum(rot2 * (turn @ rot), axis=0)), 1.0, atol=1e-6)


def test_mesh_candidates_close_across_the_footprint():
    """With ``mesh_closing = "footprint"`` an irregular part's jaws close across its footprint
    box (the cross family) or along it (the family across the long side); with ``"box"`` across
    its principal box, which for this tilted part points elsewhere. Primitive parts are the same
    either way; another value is refused by name."""
    from data_pipeline.synth import parts

    part = parts.sample_part("irregular", np.random.default_rng(5), metal_prob=0.0)
    pose = ([0.1, -0.05, 0.02], pybullet.getQuaternionFromEuler([0.4, -0.3, 0.9]))
    _, rot, half = parts.mesh_footprint_box(part, *pose)
    footprint = labels.candidate_poses(part, *pose, np.random.default_rng(0), 6, "even")
    assert footprint  # the default
    for c in footprint:
        closing = np.asarray(c["closing"])
        across, along = abs(closing @ rot[:, 1]), abs(closing @ rot[:, 0])
        assert max(across, along) == pytest.approx(1.0, abs=1e-9)
        if along > 0.5:
            assert c["opening"] == pytest.approx(2 * half[0] + 2 * labels.CLEARANCE_M)
        else:
            assert c["opening"] == pytest.approx(2 * half[1] + 2 * labels.CLEARANCE_M)
    assert sum(abs(np.asarray(c["closing"]) @ rot[:, 1]) > 0.5 for c in footprint) >= 3
    box = labels.candidate_poses(part, *pose, np.random.default_rng(0), 6, "even", "box")
    for c in box:
        assert abs(np.asarray(c["closing"]) @ rot[:, 1]) < 0.99  # not the footprint's
    bar = _box_part((0.05, 0.01, 0.01))
    bar_pose = ([0.1, 0.2, 0.01], [0, 0, 0, 1])
    assert labels.candidate_poses(
        bar, *bar_pose, np.random.default_rng(0), 3, "even", "footprint"
    ) == labels.candidate_poses(bar, *bar_pose, np.random.default_rng(0), 3, "even", "box")
    with pytest.raises(ValueError, match="mesh_closing"):
        labels.candidate_poses(part, *pose, np.random.default_rng(0), 6, "even", "outline")


def test_near_minimum_closings_are_the_directions_little_wider_than_the_minimum():
    """Every ``step`` from the outline's minimum-width direction but 0° and 90°: each direction
    :func:`parts.mesh_near_minimum_closings` returns is at most ``ratio`` times the minimum width
    wide (measured here by projecting the hull's vertices, the reference), at the middle of the
    outline's extent both ways, and every direction of the step it leaves out is wider; a ratio
    of 10 keeps all ten directions, a ratio of 1 none."""
    from data_pipeline.synth import parts

    part = parts.sample_part("irregular", np.random.default_rng(28), metal_prob=0.0)
    pos, quat = [0.1, -0.05, 0.02], pybullet.getQuaternionFromEuler([0.2, -0.1, 0.9])
    points, _ = parts.mesh_hull_world(part, pos, quat)
    _, rot, half = parts.mesh_footprint_box(part, pos, quat)
    minimum = 2 * half[1]

    def width(closing):
        c = points[:, :2] @ closing[:2]
        return c.max() - c.min()

    found = parts.mesh_near_minimum_closings(part, pos, quat, 15.0, 1.2)
    assert found
    angles = []  # in steps from the minimum-width direction
    for centre, closing, w in found:
        assert closing[2] == 0 and np.linalg.norm(closing) == pytest.approx(1.0)
        assert w == pytest.approx(width(closing), rel=1e-9) and minimum <= w <= 1.2 * minimum
        along = np.array([-closing[1], closing[0]])
        for d in (closing[:2], along):
            proj = points[:, :2] @ d
            assert centre[:2] @ d == pytest.approx((proj.max() + proj.min()) / 2, abs=1e-9)
        phi = np.rad2deg(np.arctan2(-closing[:2] @ rot[:2, 0], closing[:2] @ rot[:2, 1]))
        angles.append(float(phi) % 180.0 / 15.0)
    steps = np.round(angles)
    np.testing.assert_allclose(angles, steps, atol=1e-9)
    assert len(set(steps)) == len(steps) and not {0.0, 6.0} & set(steps)
    for k in range(1, 12):
        phi = np.deg2rad(15.0 * k)
        closing = np.cos(phi) * rot[:, 1] - np.sin(phi) * rot[:, 0]
        if k != 6 and not any(np.allclose(closing, c) for _, c, _ in found):
            assert width(closing) > 1.2 * minimum
    assert len(parts.mesh_near_minimum_closings(part, pos, quat, 15.0, 10.0)) == 10
    assert parts.mesh_near_minimum_closings(part, pos, quat, 15.0, 1.0) == []


def test_closing_step_adds_one_grasp_across_each_near_minimum_direction():
    """``closing_step_deg`` > 0 keeps an irregular part's candidates and adds one at the middle of
    the outline across each near-minimum direction: its opening that width plus the clearance
    both sides, its prior the minimum width over its own. Primitive parts, which have no
    outline of their own, are unchanged; a negative step is refused by name."""
    from data_pipeline.synth import parts

    part = parts.sample_part("irregular", np.random.default_rng(28), metal_prob=0.0)
    pose = ([0.1, -0.05, 0.02], pybullet.getQuaternionFromEuler([0.2, -0.1, 0.9]))

    def poses(p, pose, step):
        return labels.candidate_poses(
            p, *pose, np.random.default_rng(0), 6, "spaced", spacing_m=0.004,
            grasp_height="surface", closing_step_deg=step,
        )  # fmt: skip

    base, more = poses(part, pose, 0.0), poses(part, pose, 15.0)
    directions = parts.mesh_near_minimum_closings(part, *pose, 15.0, labels.SQUARE_RATIO)
    assert more[: len(base)] == base and len(more) == len(base) + len(directions) > len(base)
    _, _, half = parts.mesh_footprint_box(part, *pose)
    for cand, (centre, closing, w) in zip(more[len(base) :], directions, strict=True):
        np.testing.assert_allclose(cand["centre"][:2], centre[:2])
        # The footprint box stands level: its top face, whichever grasp_height
        assert cand["centre"][2] == pytest.approx(centre[2] + half[2])
        np.testing.assert_allclose(cand["closing"], closing)
        assert cand["opening"] == pytest.approx(w + 2 * labels.CLEARANCE_M)
        assert cand["prior"] == pytest.approx(2 * half[1] / w)
        assert 1 / labels.SQUARE_RATIO <= cand["prior"] <= 1.0
    square = _box_part((0.02, 0.019, 0.01))
    box_pose = ([0.1, 0.2, 0.01], [0, 0, 0, 1])
    assert poses(square, box_pose, 15.0) == poses(square, box_pose, 0.0)
    boxed = [
        labels.candidate_poses(
            part,
            *pose,
            np.random.default_rng(0),
            6,
            "spaced",
            "box",
            spacing_m=0.004,
            closing_step_deg=step,
        )  # fmt: skip
        for step in (0.0, 15.0)
    ]
    assert boxed[0] == boxed[1]  # the principal box's closings: the option reads the footprint
    with pytest.raises(ValueError, match="closing_step_deg"):
        poses(part, pose, -15.0)


def test_near_minimum_closings_take_the_perpendicular_unless_it_is_labelled_already():
    """``square_closing = "both"`` labels a near-square outline across its perpendicular, so the
    near-minimum closings leave 90° out; with ``"shorter"`` they take it where it is within the
    ratio. Steps that divide 180° never repeat the minimum-width direction."""
    from data_pipeline.synth import parts

    part = parts.sample_part("irregular", np.random.default_rng(28), metal_prob=0.0)
    pose = ([0.1, -0.05, 0.02], pybullet.getQuaternionFromEuler([0.2, -0.1, 0.9]))
    _, rot, _ = parts.mesh_footprint_box(part, *pose)
    wide = parts.mesh_near_minimum_closings(part, *pose, 45.0, 10.0, skip_perpendicular=False)
    assert len(wide) == 3  # 45°, 90°, 135°
    np.testing.assert_allclose(np.abs(wide[1][1] @ rot[:, 0]), 1.0)  # across the strip's length
    assert len(parts.mesh_near_minimum_closings(part, *pose, 45.0, 10.0)) == 2
    for step in (1.0, 0.5, 180.0 / 161):
        found = parts.mesh_near_minimum_closings(part, *pose, step, 10.0)
        m = round(180.0 / step)  # directions k·step, k < m: not 0° (= 180°), nor 90° (even m)
        assert len(found) == m - 1 - (m % 2 == 0), step
        assert all(abs(c @ rot[:, 1]) < 1 - 1e-12 for _, c, _ in found), step


def test_scene_sample_labels_with_the_configured_closing_step(monkeypatch):
    """``config.scenes.closing_step_deg`` reaches the label generator of every scene."""
    from data_pipeline.synth import labels as labels_lib

    seen, real = [], labels_lib.geometric_grasps

    def spy(*args, **kwargs):
        seen.append(kwargs.get("closing_step_deg"))
        return real(*args, **kwargs)

    monkeypatch.setattr(labels_lib, "geometric_grasps", spy)
    generate.scene_sample(_cfg(closing_step_deg=30.0), 0, 0)
    generate.scene_sample(_cfg(closing_step_deg=0.0), 0, 0)
    generate.scene_sample(_cfg(), 0, 0)  # the default: 15
    assert seen == [30.0, 0.0, 15.0]


def test_near_square_parts_close_across_either_side():
    """A 4 x 3.8 cm block top (sides within ``SQUARE_RATIO``) along x at (0.1, 0.2): with
    ``square_closing = "both"`` its jaws close across y at three positions along x and across x
    at three positions along y, the reach of each family its side's half less half a jaw; with
    ``"shorter"`` only across y. A 6 x 4 cm top is not near-square: one grasp across its length
    at the middle, whichever setting. Another value is refused by name."""
    from data_pipeline.synth import gripper

    pose = ([0.1, 0.2, 0.01], [0, 0, 0, 1])
    square = _box_part((0.02, 0.019, 0.01))

    def poses(part, closing):
        return labels.candidate_poses(
            part, *pose, np.random.default_rng(0), 3, "even", "footprint", closing
        )

    both = poses(square, "both")
    across_y = [c for c in both if abs(c["closing"][1]) > 0.99]
    across_x = [c for c in both if abs(c["closing"][0]) > 0.99]
    assert len(across_y) == 3 and len(across_x) == 3 and len(both) == 6
    half_jaw = gripper.JAW_M / 2
    np.testing.assert_allclose(
        [c["centre"][0] for c in across_y], 0.1 + np.array([-0.7, 0, 0.7]) * (0.02 - half_jaw)
    )
    np.testing.assert_allclose(
        [c["centre"][1] for c in across_x], 0.2 + np.array([-0.7, 0, 0.7]) * (0.019 - half_jaw)
    )
    np.testing.assert_allclose([c["opening"] for c in across_y], 0.038 + 2 * labels.CLEARANCE_M)
    np.testing.assert_allclose([c["opening"] for c in across_x], 0.04 + 2 * labels.CLEARANCE_M)
    assert poses(square, "shorter") == across_y
    oblong = _box_part((0.03, 0.02, 0.01))
    assert poses(oblong, "both") == poses(oblong, "shorter")
    lengthwise = [c for c in poses(oblong, "both") if abs(c["closing"][0]) > 0.99]
    assert len(lengthwise) == 1 and lengthwise[0]["centre"][:2] == pytest.approx([0.1, 0.2])
    with pytest.raises(ValueError, match="square_closing"):
        poses(square, "longer")


def test_even_positions_by_hand():
    rng = np.random.default_rng(0)
    np.testing.assert_allclose(labels.along_positions(1, "even", rng), [0.0])
    np.testing.assert_allclose(labels.along_positions(3, "even", rng), [-0.7, 0.0, 0.7])
    # An even count is rounded up to odd, so the middle of the part is always a candidate.
    np.testing.assert_allclose(
        labels.along_positions(6, "even", rng), [-0.7, -7 / 15, -7 / 30, 0.0, 7 / 30, 7 / 15, 0.7]
    )
    t = labels.along_positions(500, "random", np.random.default_rng(1))
    assert len(t) == 500 and t.min() >= -0.7 and t.max() <= 0.7 and len(np.unique(t)) == 500
    with pytest.raises(ValueError, match="grasp_positions"):
        labels.along_positions(3, "uniform", rng)


def test_spaced_positions_by_hand():
    """Every 4 mm within ±0.7 of a 5 cm reach (±35 mm): k = −8..8, whatever the count asked."""
    rng = np.random.default_rng(0)
    t = labels.along_positions(3, "spaced", rng, reach_m=0.05, spacing_m=0.004)
    np.testing.assert_allclose(t * 0.05, np.arange(-8, 9) * 0.004, atol=1e-12)
    # A bound hit exactly (0.7 · 0.04 = 7 · 0.004) keeps its position despite the float product.
    t = labels.along_positions(1, "spaced", rng, reach_m=0.04, spacing_m=0.004)
    assert len(t) == 15 and t.max() == pytest.approx(0.7)
    # Shorter than one spacing each side: the middle alone; no reach: the middle.
    np.testing.assert_allclose(labels.along_positions(5, "spaced", rng, 0.005, 0.004), [0.0])
    np.testing.assert_allclose(labels.along_positions(5, "spaced", rng, 0.0, 0.004), [0.0])
    with pytest.raises(ValueError, match="grasp_spacing_m"):
        labels.along_positions(3, "spaced", rng, reach_m=0.05, spacing_m=0.0)


@pytest.mark.parametrize("positions", synth_config.GRASP_POSITIONS)
def test_candidates_along_a_bar(positions):
    """A 10 x 2 x 2 cm bar along x at (0.1, 0.2): the jaws close along y, the candidates lie on
    its axis at t · reach (reach = 5 cm − half a jaw); "even" and "spaced" ones are the same for
    any label stream, "random" ones are not."""
    from data_pipeline.synth import gripper

    part = _box_part((0.05, 0.01, 0.01))
    pose = ([0.1, 0.2, 0.01], [0, 0, 0, 1])
    spacing = {"spacing_m": 0.004}
    a = labels.candidate_poses(part, *pose, np.random.default_rng(0), 3, positions, **spacing)
    b = labels.candidate_poses(part, *pose, np.random.default_rng(1), 3, positions, **spacing)
    cross = [c for c in a if abs(c["closing"][1]) > 0.99]
    assert len(cross) == (15 if positions == "spaced" else 3)  # ±28 mm every 4 mm
    centres = np.array([c["centre"] for c in cross])
    np.testing.assert_allclose(centres[:, 1:], [[0.2, 0.02]] * len(cross), atol=1e-9)
    np.testing.assert_allclose([c["opening"] for c in cross], 0.02 + 2 * labels.CLEARANCE_M)
    reach = 0.05 - gripper.JAW_M / 2
    t = (centres[:, 0] - 0.1) / reach
    if positions == "even":
        np.testing.assert_allclose(t, [-0.7, 0.0, 0.7], atol=1e-9)
        assert [c["centre"] for c in a] == [c["centre"] for c in b]
    elif positions == "spaced":
        np.testing.assert_allclose(t * reach, np.arange(-7, 8) * 0.004, atol=1e-9)
        assert [c["centre"] for c in a] == [c["centre"] for c in b]
    else:
        assert np.abs(t).max() <= 0.7 + 1e-9
        assert [c["centre"] for c in a] != [c["centre"] for c in b]


def test_box_top_at_by_hand():
    """A level 10 x 2 x 2 cm box at z = 0.1 (top face at 0.11), and the same box turned 30°
    about y: its top face is the plane sin 30° (x − 0.1) + cos 30° (z − 0.1) = 0.01."""
    centre, half = np.array([0.1, 0.2, 0.1]), np.array([0.05, 0.01, 0.01])
    assert labels.box_top_at([0.12, 0.205], centre, np.eye(3), half) == pytest.approx(0.11)
    assert labels.box_top_at([0.2, 0.2], centre, np.eye(3), half) is None  # beyond its end
    th = np.deg2rad(30.0)
    rot = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    for u in (-0.02, 0.0, 0.02):
        expected = 0.1 + (0.01 - np.sin(th) * u) / np.cos(th)
        assert labels.box_top_at([0.1 + u, 0.2], centre, rot, half) == pytest.approx(expected)


@pytest.mark.parametrize("tilt_deg", [0.0, 30.0])
def test_surface_heights_follow_a_tilted_bar_and_box_tops_do_not(tilt_deg):
    """The 10 x 2 x 2 cm bar of test_candidates_along_a_bar, centre z = 0.1, turned ``tilt_deg``
    about y (its +x end down). ``"surface"`` plans each cross-family candidate on its top face
    above the candidate; ``"box_top"`` all at the box's highest point (0.1 + 0.05 sin θ + 0.01 cos
    θ); level, the two are the same (0.11)."""
    from scipy.spatial.transform import Rotation

    part = _box_part((0.05, 0.01, 0.01))
    th = np.deg2rad(tilt_deg)
    quat = Rotation.from_euler("y", tilt_deg, degrees=True).as_quat().tolist()  # x, y, z, w
    pose = ([0.1, 0.2, 0.1], quat)

    def cross(height):
        c = labels.candidate_poses(
            part, *pose, np.random.default_rng(0), 3, "even", grasp_height=height
        )
        return np.array([g["centre"] for g in c if abs(g["closing"][1]) > 0.99])

    surface, box_top = cross("surface"), cross("box_top")
    assert len(surface) == 3
    np.testing.assert_allclose(surface[:, :2], box_top[:, :2])
    u = surface[:, 0] - 0.1
    np.testing.assert_allclose(surface[:, 2], 0.1 + (0.01 - np.sin(th) * u) / np.cos(th))
    np.testing.assert_allclose(box_top[:, 2], 0.1 + 0.05 * np.sin(th) + 0.01 * np.cos(th))
    if tilt_deg == 0.0:
        np.testing.assert_allclose(surface, box_top)
    else:  # the lower end's candidate lies more than the pose check's 15 mm under the box top
        assert (box_top[:, 2] - surface[:, 2]).max() > labels.MAX_Z_ERROR_M
    with pytest.raises(ValueError, match="grasp_height"):
        labels.candidate_poses(part, *pose, np.random.default_rng(0), 3, grasp_height="floor")
