"""Grasp geometry: hand-worked cases, round trips, and shapely as the reference."""

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from jgrasp.core import geometry


def test_corners_hand_worked_axis_aligned():
    # Closing direction along +x: opening width 4 spans x, jaw size 2 spans y.
    corners = geometry.grasps_to_corners(np.array([10.0, 20.0, 4.0, 2.0, 0.0]))
    np.testing.assert_allclose(corners, [[8, 19], [12, 19], [12, 21], [8, 21]], atol=1e-12)


def test_corners_hand_worked_quarter_turn():
    # θ = +π/2 - ε: closing direction points down the image (+y).
    g = np.array([0.0, 0.0, 4.0, 2.0, np.pi / 2 - 1e-9])
    c = geometry.grasps_to_corners(g)
    np.testing.assert_allclose(c[1] - c[0], [0, 4], atol=1e-6)  # edge 0->1 = closing, length w
    np.testing.assert_allclose(c[2] - c[1], [-2, 0], atol=1e-6)  # edge 1->2 = jaw, length h


def test_corners_round_trip_random():
    rng = np.random.default_rng(0)
    g = np.column_stack(
        [
            rng.uniform(0, 300, 50),
            rng.uniform(0, 300, 50),
            rng.uniform(1, 80, 50),
            rng.uniform(1, 40, 50),
            rng.uniform(-np.pi / 2, np.pi / 2, 50),
        ]
    )
    back = geometry.corners_to_grasps(geometry.grasps_to_corners(g))
    np.testing.assert_allclose(back[:, :4], g[:, :4], atol=1e-9)
    assert np.all(geometry.angle_difference(back[:, 4], g[:, 4]) < 1e-9)


def test_jaw_edge_first_swaps_width_and_height():
    corners = geometry.grasps_to_corners(np.array([0.0, 0.0, 4.0, 2.0, 0.0]))
    rolled = np.roll(corners, -1, axis=0)  # now edge 0->1 is a jaw
    g = geometry.corners_to_grasps(rolled, jaw_edge_first=True)
    np.testing.assert_allclose(g[:4], [0, 0, 4, 2], atol=1e-12)
    assert geometry.angle_difference(g[4], 0.0) < 1e-12


def test_wrap_angle_is_pi_periodic_and_in_range():
    t = np.linspace(-10, 10, 1001)
    w = geometry.wrap_angle(t)
    assert np.all(w >= -np.pi / 2) and np.all(w < np.pi / 2)
    np.testing.assert_allclose(np.sin(2 * w), np.sin(2 * t), atol=1e-9)
    assert geometry.wrap_angle(np.pi / 2) == pytest.approx(-np.pi / 2)


def test_angle_difference_modulo_pi():
    assert geometry.angle_difference(0.1, 0.1 + np.pi) == pytest.approx(0.0, abs=1e-12)
    assert geometry.angle_difference(np.deg2rad(85), np.deg2rad(-85)) == pytest.approx(
        np.deg2rad(10)
    )


def test_rotated_iou_against_shapely():
    rng = np.random.default_rng(1)
    a = np.column_stack(
        [
            rng.uniform(40, 60, 20),
            rng.uniform(40, 60, 20),
            rng.uniform(5, 30, 20),
            rng.uniform(5, 30, 20),
            rng.uniform(-1.5, 1.5, 20),
        ]
    )
    b = a[::-1] + rng.normal(0, 2, a.shape)
    iou = geometry.rotated_iou_matrix(a, b)
    for i in range(len(a)):
        for j in range(len(b)):
            pa = Polygon(geometry.grasps_to_corners(a[i]))
            pb = Polygon(geometry.grasps_to_corners(b[j]))
            ref = pa.intersection(pb).area / pa.union(pb).area
            assert iou[i, j] == pytest.approx(ref, abs=1e-9)


def test_rotated_iou_hand_worked_half_offset_squares():
    a = np.array([[0.0, 0.0, 2.0, 2.0, 0.0]])
    b = np.array([[1.0, 0.0, 2.0, 2.0, 0.0]])
    assert geometry.rotated_iou_matrix(a, b)[0, 0] == pytest.approx(1 / 3)
    # A half turn is the same grasp.
    c = a.copy()
    c[0, 4] = np.pi - 1e-12
    assert geometry.rotated_iou_matrix(a, c)[0, 0] == pytest.approx(1.0)
    assert geometry.rotated_iou_matrix(a, np.zeros((0, 5))).shape == (1, 0)


def test_transform_grasps_rotation_flip_scale():
    g = np.array([[10.0, 0.0, 4.0, 2.0, 0.0]])
    rot90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])  # x,y -> -y, x: a quarter turn toward +y
    out = geometry.transform_grasps(g, rot90)
    np.testing.assert_allclose(out[0, :4], [0, 10, 4, 2], atol=1e-5)
    assert geometry.angle_difference(out[0, 4], np.pi / 2) < 1e-6
    flip = np.array([[-1.0, 0.0, 100.0], [0.0, 1.0, 0.0]])
    g2 = np.array([[10.0, 5.0, 4.0, 2.0, 0.3]])
    out = geometry.transform_grasps(g2, flip)
    np.testing.assert_allclose(out[0, :4], [90, 5, 4, 2], atol=1e-5)
    assert geometry.angle_difference(out[0, 4], -0.3) < 1e-6
    scale = np.array([[2.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    np.testing.assert_allclose(
        geometry.transform_grasps(g2, scale)[0, :4], [20, 10, 8, 4], atol=1e-5
    )
    # The transformed polygon equals the transformed corners.
    corners = geometry.grasps_to_corners(g2[0]) @ flip[:, :2].T + flip[:, 2]
    ref = Polygon(corners)
    got = geometry.grasp_polygons(out)[0]
    assert shapely.equals_exact(shapely.normalize(got), shapely.normalize(ref), tolerance=1e-4)


@pytest.mark.parametrize(
    "bad, msg",
    [
        ([[1, 2, 0, 3, 0]], "degenerate"),
        ([[1, 2, 3, -1, 0]], "degenerate"),
        ([[np.nan, 2, 3, 1, 0]], "non-finite"),
        ([[1, 2, 3]], "must be"),
    ],
)
def test_validate_grasps_names_source(bad, msg):
    with pytest.raises(geometry.DegenerateGraspError, match=msg) as err:
        geometry.validate_grasps(np.array(bad, dtype=float), "labels/img7.txt")
    assert "labels/img7.txt" in str(err.value)
