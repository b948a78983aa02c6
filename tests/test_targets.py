"""Target encoding (data_pipeline.targets): hand-worked cells, offsets, sizes, angles, conflicts."""

import numpy as np
import pytest

from data_pipeline import targets
from jgrasp.core import grid

SIZE = (
    64  # levels: 8x8 (stride 8, locations 0..63), 4x4 (stride 16, 64..79), 2x2 (stride 32, 80..83)
)


def _encode(grasps, quality=None, weight=None, classes=None, att=None, **kw):
    g = np.asarray(grasps, np.float32).reshape(-1, 5)
    n = len(g)
    return targets.encode_targets(
        g,
        np.arange(n) + 1 if classes is None else np.asarray(classes),
        np.ones(n) if quality is None else np.asarray(quality, np.float64),
        np.ones(n) if weight is None else np.asarray(weight, np.float64),
        np.zeros((SIZE, SIZE), np.float32) if att is None else att,
        SIZE,
        **kw,
    )


def test_shapes_match_the_grid():
    t = _encode(np.zeros((0, 5)))
    p = grid.num_locations(SIZE)
    assert p == 84
    assert {k: v.shape for k, v in t.items()} == {
        "obj": (p,),
        "cls": (p,),
        "box": (p, 4),
        "angle": (p, 2),
        "objc": (p, 2),
        "weight": (p,),
        "att": (p,),
    }
    assert t["obj"].sum() == 0 and (t["angle"] == [0, 1]).all()
    t = _encode(np.zeros((0, 5)), alternatives=True)
    assert {k: t[k].shape for k in ("box_alt", "angle_alt", "objc_alt")} == {
        "box_alt": (p, 4),
        "angle_alt": (p, 2),
        "objc_alt": (p, 2),
    }
    assert (t["angle_alt"] == [0, 1]).all()


def test_a_cells_alternative_is_its_objects_next_grasp_in_another_direction():
    """Object 0 has three grasps centred at (19, 29), cells 25, 26, 34 (the test above): at
    θ = 0.3 (quality 1, kept), 0.35 (0.95: the same direction, not an alternative) and
    0.3 + π/2 (0.9, 24 x 8 px: the alternative of all three cells). Object 1's grasp at (21, 29)
    (θ = 1.5) claims cells 26, 27, 34 after them: another object's grasp is no alternative, and
    cell 27, which only it claims, has none (its ``*_alt`` repeat its own targets)."""
    t = _encode(
        [
            [19.0, 29.0, 16.0, 8.0, 0.3],
            [19.0, 29.0, 16.0, 8.0, 0.35],
            [19.0, 29.0, 24.0, 8.0, 0.3 + np.pi / 2],
            [21.0, 29.0, 16.0, 8.0, 1.5],
        ],
        quality=[1.0, 0.95, 0.9, 0.5],
        grasp_object=np.array([0, 0, 0, 1]),
        alternatives=True,
    )
    np.testing.assert_array_equal(np.flatnonzero(t["obj"]), [25, 26, 27, 34])
    kept, alt = [np.sin(0.6), np.cos(0.6)], [-np.sin(0.6), -np.cos(0.6)]
    np.testing.assert_allclose(t["angle"][[25, 26, 34]], [kept] * 3, atol=1e-6)
    np.testing.assert_allclose(t["angle_alt"][[25, 26, 34]], [alt] * 3, atol=1e-6)
    np.testing.assert_allclose(t["box_alt"][26], [0.375, 0.625, np.log(3.0), 0.0], atol=1e-6)
    np.testing.assert_allclose(t["box_alt"][25], [1.375, 0.625, np.log(3.0), 0.0], atol=1e-6)
    np.testing.assert_allclose(t["objc_alt"][[25, 26, 34]], t["objc"][[25, 26, 34]])
    for key in ("box", "angle", "objc"):
        np.testing.assert_array_equal(t[f"{key}_alt"][27], t[key][27])
        np.testing.assert_array_equal(t[f"{key}_alt"][0], t[key][0])  # no claim: the defaults


def test_grasp_claims_its_cell_and_the_two_nearest_neighbours():
    # Centre (19, 29) on stride 8: fx = 2.375, fy = 3.625 -> cell (2, 3); x-fraction < 0.5 -> left
    # neighbour (1, 3); y-fraction > 0.5 -> lower neighbour (2, 4). Flat index = y * 8 + x.
    theta = 0.3
    t = _encode([[19.0, 29.0, 16.0, 8.0, theta]], weight=[0.6], classes=[3])
    cells = np.flatnonzero(t["obj"])
    np.testing.assert_array_equal(cells, [25, 26, 34])
    np.testing.assert_allclose(t["box"][26], [0.375, 0.625, np.log(2.0), 0.0], atol=1e-6)
    np.testing.assert_allclose(t["box"][25], [1.375, 0.625, np.log(2.0), 0.0], atol=1e-6)
    np.testing.assert_allclose(t["box"][34], [0.375, -0.375, np.log(2.0), 0.0], atol=1e-6)
    np.testing.assert_allclose(t["angle"][cells], [[np.sin(0.6), np.cos(0.6)]] * 3, atol=1e-6)
    np.testing.assert_array_equal(t["cls"][cells], [3, 3, 3])
    np.testing.assert_allclose(t["weight"][cells], 0.6)
    np.testing.assert_allclose(t["weight"].sum(), 1.8, rtol=1e-6)  # nothing else is positive


def test_offsets_decode_back_to_the_centre():
    g = np.array([[45.3, 12.8, 30.0, 11.0, -1.2]])
    t = _encode(g)
    table = grid.location_table(SIZE)
    for k in np.flatnonzero(t["obj"]):
        s = table["stride"][k]
        centre = (np.array([table["gx"][k], table["gy"][k]]) + t["box"][k, :2]) * s
        np.testing.assert_allclose(centre, g[0, :2], atol=1e-4)
        np.testing.assert_allclose(s * np.exp(t["box"][k, 2:]), g[0, 2:4], rtol=1e-5)
        assert -0.5 < t["box"][k, 0] < 1.5 and -0.5 < t["box"][k, 1] < 1.5
        np.testing.assert_allclose(np.arctan2(*t["angle"][k]) / 2, g[0, 4], atol=1e-6)


def test_level_follows_grasp_size():
    # max(w, h) = 100 > 8*8 and <= 8*16 -> stride 16 (locations 64..79); 200 -> stride 32.
    t = _encode([[40.0, 40.0, 100.0, 20.0, 0.0]])
    cells = np.flatnonzero(t["obj"])
    assert len(cells) == 3 and cells.min() >= 64 and cells.max() < 80
    # Centre (40, 40) on stride 16 -> cell (2, 2) = 64 + 2*4 + 2 = 74;
    # fractions 0.5 -> +1 neighbours.
    np.testing.assert_array_equal(cells, [74, 75, 78])
    t = _encode([[40.0, 40.0, 200.0, 20.0, 0.0]])
    assert (np.flatnonzero(t["obj"]) >= 80).all()


def test_conflict_keeps_higher_quality_then_smaller_area():
    same_centre = [[19.0, 29.0, 16.0, 8.0, 0.0], [19.0, 29.0, 12.0, 6.0, 1.0]]
    t = _encode(same_centre, quality=[1.0, 0.5], classes=[1, 2])
    np.testing.assert_array_equal(t["cls"][[25, 26, 34]], [1, 1, 1])  # quality wins over area
    t = _encode(same_centre, quality=[1.0, 1.0], classes=[1, 2])
    np.testing.assert_array_equal(t["cls"][[25, 26, 34]], [2, 2, 2])  # equal quality: smaller area
    np.testing.assert_allclose(t["box"][26, 2:], np.log([12 / 8, 6 / 8]), atol=1e-6)
    t = _encode([same_centre[0], same_centre[0]], classes=[1, 2])
    np.testing.assert_array_equal(t["cls"][[25, 26, 34]], [1, 1, 1])  # all equal: lower index


def test_grasps_per_object_keeps_objectness_on_each_objects_best_grasps():
    # Object 0: three grasps of quality 0.5 / 0.9 / 0.7 in separate cells; object 1: two grasps.
    # Grasp 3's centre is outside the image, so object 1's best *inside* grasp (4) is its positive.
    g = [
        [4.0, 4.0, 8.0, 4.0, 0.0],
        [28.0, 4.0, 8.0, 4.0, 0.0],
        [52.0, 4.0, 8.0, 4.0, 0.3],
        [70.0, 40.0, 8.0, 4.0, 0.0],
        [28.0, 44.0, 8.0, 4.0, 0.0],
    ]
    quality, owner, classes = [0.5, 0.9, 0.7, 1.0, 0.2], np.array([0, 0, 0, 1, 1]), [1, 1, 1, 2, 2]
    every = _encode(g, quality=quality, classes=classes, grasp_object=owner)
    # Grasps 0, 1, 2 and 4 claim 3 cells each; e.g. grasp 0 at (4, 4): fx = fy = 0.5 -> cell (0, 0)
    # and, the fractions not being < 0.5, neighbours (1, 0) and (0, 1). Flat index = y * 8 + x.
    cells = {0: [0, 1, 8], 1: [3, 4, 11], 2: [6, 7, 14], 4: [43, 44, 51]}
    all_cells = sorted(sum(cells.values(), []))
    np.testing.assert_array_equal(np.flatnonzero(every["obj"]), all_cells)
    best = _encode(g, quality=quality, classes=classes, grasp_object=owner, grasps_per_object=1)
    np.testing.assert_array_equal(np.flatnonzero(best["obj"]), cells[1] + cells[4])
    # The other grasps keep geometry, class and weight: they only stop being objectness positives.
    np.testing.assert_array_equal(np.flatnonzero(best["weight"]), all_cells)
    for key in ("cls", "box", "angle", "objc", "weight"):
        np.testing.assert_array_equal(best[key], every[key], err_msg=key)
    # Object centres: object 0's grasps are centred at (28, 4) + (0, 0) on average, object 1's
    # at (49, 42), grasp 3 (outside the image) included; stride 8.
    np.testing.assert_allclose(every["objc"][cells[0]], [[3.0, 0.0]] * 3, atol=1e-6)
    np.testing.assert_allclose(every["objc"][cells[1]], [[0.0, 0.0]] * 3, atol=1e-6)
    np.testing.assert_allclose(every["objc"][cells[2]], [[-3.0, 0.0]] * 3, atol=1e-6)
    np.testing.assert_allclose(every["objc"][cells[4]], [[21 / 8, -2 / 8]] * 3, atol=1e-6)
    two = _encode(g, quality=quality, classes=classes, grasp_object=owner, grasps_per_object=2)
    np.testing.assert_array_equal(
        np.flatnonzero(two["obj"]), sorted(cells[1] + cells[2] + cells[4])
    )
    with np.testing.assert_raises(ValueError):
        _encode(g, grasps_per_object=1)


def test_object_balance_weighs_each_object_the_same_whatever_its_label_count():
    # The grasps of the test above without grasp 3 (outside): object 0 keeps 9 cells (three
    # grasps), object 1 keeps 3 (one grasp); n̄ = 12 / 2 = 6. Visibility 0.5 and 1.0.
    g = [
        [4.0, 4.0, 8.0, 4.0, 0.0],
        [28.0, 4.0, 8.0, 4.0, 0.0],
        [52.0, 4.0, 8.0, 4.0, 0.3],
        [28.0, 44.0, 8.0, 4.0, 0.0],
    ]
    owner, weight = np.array([0, 0, 0, 1]), [0.5, 0.5, 0.5, 1.0]
    cells0, cells1 = [0, 1, 8, 3, 4, 11, 6, 7, 14], [43, 44, 51]
    off = _encode(g, weight=weight, grasp_object=owner)
    np.testing.assert_allclose(off["weight"][cells0], 0.5)
    np.testing.assert_allclose(off["weight"][cells1], 1.0)
    full = _encode(g, weight=weight, grasp_object=owner, object_balance=1.0)
    # Factors 6 / 9 and 6 / 3: each object's cells sum to n̄ times its visibility.
    np.testing.assert_allclose(full["weight"][cells0], 0.5 * 6 / 9, rtol=1e-6)
    np.testing.assert_allclose(full["weight"][cells1], 1.0 * 2.0, rtol=1e-6)
    np.testing.assert_allclose(full["weight"][cells0].sum(), 3.0, rtol=1e-6)
    np.testing.assert_allclose(full["weight"][cells1].sum(), 6.0, rtol=1e-6)
    half = _encode(g, weight=weight, grasp_object=owner, object_balance=0.5)
    np.testing.assert_allclose(half["weight"][cells1], np.sqrt(2.0), rtol=1e-6)
    # Only the weights move, and only on the positives.
    np.testing.assert_array_equal(np.flatnonzero(full["weight"]), np.flatnonzero(off["weight"]))
    for key in ("obj", "cls", "box", "angle", "objc"):
        np.testing.assert_array_equal(full[key], off[key], err_msg=key)
    # One object, or every object with as many cells: nothing changes.
    single = _encode(g[:3], weight=weight[:3], grasp_object=owner[:3], object_balance=1.0)
    np.testing.assert_allclose(single["weight"][cells0], 0.5, rtol=1e-6)
    pair = _encode(g[2:], weight=weight[2:], grasp_object=owner[2:], object_balance=1.0)
    np.testing.assert_allclose(pair["weight"], _encode(g[2:], weight=weight[2:])["weight"])
    # An object without a cell inside the image (its grasp's centre outside) is left out of n̄.
    outside = [*g, [70.0, 40.0, 8.0, 4.0, 0.0]]
    left_out = _encode(
        outside, weight=[*weight, 1.0], grasp_object=[0, 0, 0, 1, 2], object_balance=1.0
    )
    np.testing.assert_array_equal(left_out["weight"], full["weight"])
    with pytest.raises(ValueError, match="object_balance"):
        _encode(g, grasp_object=owner, object_balance=-1.0)


def test_weight_floor_and_border_cells():
    # Centre (3, 3): fractions 0.375 -> neighbours at x = -1 and y = -1 do not exist: one cell only.
    t = _encode([[3.0, 3.0, 8.0, 8.0, 0.0]], weight=[0.1], min_weight=0.25)
    np.testing.assert_array_equal(np.flatnonzero(t["obj"]), [0])
    np.testing.assert_allclose(t["weight"][0], 0.25)


def test_grasp_with_centre_outside_is_ignored():
    t = _encode([[-1.0, 10.0, 8.0, 8.0, 0.0], [10.0, 64.0, 8.0, 8.0, 0.0]])
    assert t["obj"].sum() == 0


def test_attention_target_is_visibility_on_visible_pixels_area_averaged():
    mask = np.zeros((SIZE, SIZE), np.int32)
    mask[:32, :32] = 1  # top-left quarter, visibility 0.5
    mask[32:, 32:] = 2  # bottom-right quarter, visibility 1.0
    att_map = targets.attention_target(mask, np.array([0.5, 1.0], np.float32))
    assert att_map[0, 0] == 0.5 and att_map[63, 63] == 1.0 and att_map[0, 63] == 0.0
    att = _encode(np.zeros((0, 5)), att=att_map)["att"]
    levels = [att[s] for s in grid.level_slices(SIZE)]
    np.testing.assert_allclose(levels[2], [0.5, 0.0, 0.0, 1.0])  # 2x2 grid, one quarter per cell
    np.testing.assert_allclose(levels[0].reshape(8, 8)[:4, :4], 0.5)
    np.testing.assert_allclose(levels[1].reshape(4, 4)[2:, 2:], 1.0)


def test_max_gt_pads_the_ground_truth_in_claim_order_and_leaves_the_grid_targets_alone():
    grasps = [
        [19.0, 29.0, 16.0, 8.0, 0.1],
        [40.0, 10.0, 12.0, 6.0, -0.4],
        [70.0, 10.0, 9.0, 9.0, 0.0],
        [30.0, 30.0, 20.0, 4.0, 1.0],
    ]  # the third is outside the image
    kw = dict(quality=[0.5, 1.0, 1.0, 0.5], weight=[0.9, 0.1, 0.8, 0.6], classes=[1, 2, 3, 4])
    plain = _encode(grasps, **kw)
    t = _encode(grasps, max_gt=5, **kw)
    assert set(t) == set(plain) | {"gt_box", "gt_cls", "gt_weight", "gt_objc"}
    for k in plain:
        np.testing.assert_array_equal(t[k], plain[k])
    # Claim order: quality 1.0 first (grasp 1), then quality 0.5 by area
    # (grasp 3: 80 px², grasp 0: 128).
    np.testing.assert_array_equal(t["gt_cls"], [2, 4, 1, 0, 0])
    np.testing.assert_allclose(t["gt_box"][:3], np.asarray(grasps, np.float32)[[1, 3, 0]])
    np.testing.assert_allclose(t["gt_weight"], [0.25, 0.6, 0.9, 0.0, 0.0])  # floored at min_weight
    assert t["gt_box"].shape == (5, 5) and t["gt_box"].dtype == np.float32
    # Without grasp_object every grasp is its own object: its object centre is its centre.
    np.testing.assert_allclose(t["gt_objc"][:3], np.asarray(grasps, np.float32)[[1, 3, 0], :2])
    np.testing.assert_array_equal(t["gt_objc"][3:], 0.0)
    short = _encode(grasps, max_gt=2, **kw)
    np.testing.assert_array_equal(short["gt_cls"], [2, 4])
    empty = _encode(np.zeros((0, 5)), max_gt=3)
    assert empty["gt_weight"].tolist() == [0.0, 0.0, 0.0]


def test_attention_target_eq4_seams_lower_only_pixels_next_to_an_adjacent_object():
    mask = np.zeros((SIZE, SIZE), np.int32)
    mask[10:30, 10:20] = 1  # objects 1 and 2 touch along x = 19 | 20
    mask[10:30, 20:30] = 2
    mask[50:60, 50:60] = 3  # far from both
    vis = np.array([0.5, 1.0, 0.8], np.float32)
    a = np.array([[1.0, 0.6, 0.9], [0.6, 1.0, 0.9], [0.9, 0.9, 1.0]], np.float32)
    plain = targets.attention_target(mask, vis)
    seams = targets.attention_target(mask, vis, a, seam_px=2)
    # Within 2 px of the other object: v_i (1 − A_12); farther in: v_i; background stays 0.
    np.testing.assert_allclose(seams[20, 18:20], 0.5 * 0.4)
    np.testing.assert_allclose(seams[20, 20:22], 1.0 * 0.4)
    np.testing.assert_allclose(seams[20, 10:17], 0.5)
    np.testing.assert_allclose(seams[20, 23:30], 1.0)
    np.testing.assert_array_equal(seams[mask == 3], plain[mask == 3])  # A = 0.9, but no neighbour
    np.testing.assert_array_equal(seams[mask == 0], 0.0)
    # Unrelated neighbours (A = 0) and seam_px = 0 leave the map as it was.
    np.testing.assert_array_equal(targets.attention_target(mask, vis, np.eye(3), seam_px=2), plain)
    np.testing.assert_array_equal(targets.attention_target(mask, vis, a, seam_px=0), plain)


def test_attention_target_takes_the_strongest_neighbour_and_checks_the_adjacency_shape():
    mask = np.zeros((SIZE, SIZE), np.int32)
    mask[10:20, 10:20] = 1
    mask[10:20, 20:30] = 2  # right of 1
    mask[20:30, 10:20] = 3  # below 1
    a = np.array([[1.0, 0.2, 0.7], [0.2, 1.0, 0.0], [0.7, 0.0, 1.0]], np.float32)
    seams = targets.attention_target(mask, np.ones(3, np.float32), a, seam_px=3)
    np.testing.assert_allclose(seams[19, 19], 1.0 - 0.7)  # corner pixel near both 2 and 3
    np.testing.assert_allclose(seams[12, 19], 1.0 - 0.2)  # near 2 only
    np.testing.assert_allclose(seams[19, 12], 1.0 - 0.7)  # near 3 only
    with pytest.raises(ValueError, match=r"adjacency has shape \(2, 2\), expected \(3, 3\)"):
        targets.attention_target(mask, np.ones(3, np.float32), np.eye(2), seam_px=3)


def _reference_encode(g, cls, quality, weight, size, grasp_object, grasps_per_object):
    """The module docstring's rules 1-5 one claim at a time, as plain loops (the grid targets
    and ``*_alt`` keys only; ``objc`` from each object's mean grasp centre)."""
    shapes = grid.level_shapes(size)
    offsets = np.cumsum([0] + [h * w for h, w in shapes])
    p = grid.num_locations(size)
    out = {
        "obj": np.zeros(p, np.float32),
        "cls": np.zeros(p, np.int32),
        "box": np.zeros((p, 4), np.float32),
        "angle": np.tile(np.float32([0.0, 1.0]), (p, 1)),
        "objc": np.zeros((p, 2), np.float32),
        "weight": np.zeros(p, np.float32),
    }
    alt = {k: out[k].copy() for k in ("box", "angle", "objc")}
    centre = {o: g[grasp_object == o, :2].mean(0) for o in set(grasp_object.tolist())}
    order = sorted(
        (i for i in range(len(g)) if 0 <= g[i, 0] < size and 0 <= g[i, 1] < size),
        key=lambda i: (-quality[i], g[i, 2] * g[i, 3], i),
    )
    rank, winner, has_alt = {}, {}, set()
    for i in order:
        o = int(grasp_object[i])
        positive = grasps_per_object == 0 or rank.get(o, 0) < grasps_per_object
        rank[o] = rank.get(o, 0) + 1
        cx, cy, w, h, th = g[i]
        level = next((li for li, s in enumerate(grid.STRIDES) if 8 * s >= max(w, h)), 2)
        s = grid.STRIDES[level]
        gh, gw = shapes[level]
        ix, iy = int(cx / s), int(cy / s)
        nx = ix - 1 if cx / s - ix < 0.5 else ix + 1
        ny = iy - 1 if cy / s - iy < 0.5 else iy + 1
        for x, y in ((ix, iy), (nx, iy), (ix, ny)):
            if not (0 <= x < gw and 0 <= y < gh):
                continue
            k = offsets[level] + y * gw + x
            cell = (
                [cx / s - x, cy / s - y, np.log(w / s), np.log(h / s)],
                [np.sin(2 * th), np.cos(2 * th)],
                (centre[o] - g[i, :2]) / s,
            )
            if k in winner:
                j = winner[k]
                turn = abs((th - g[j, 4] + np.pi / 2) % np.pi - np.pi / 2)
                if k not in has_alt and grasp_object[j] == o and turn > np.deg2rad(30.0):
                    has_alt.add(k)
                    alt["box"][k], alt["angle"][k], alt["objc"][k] = cell
                continue
            winner[k] = i
            out["obj"][k] = float(positive)
            out["cls"][k] = cls[i]
            out["box"][k], out["angle"][k], out["objc"][k] = cell
            out["weight"][k] = max(float(weight[i]), 0.25)
            if k not in has_alt:
                alt["box"][k], alt["angle"][k], alt["objc"][k] = cell
    out.update({f"{k}_alt": v for k, v in alt.items()})
    return out


@pytest.mark.parametrize("case", range(40))
def test_encoding_equals_the_rules_applied_one_claim_at_a_time(case):
    """Random crowded images (shared cells, exact half-cell centres, equal qualities, grasps
    off the image, every level) against :func:`_reference_encode`."""
    rng = np.random.default_rng(case)
    size, n = 96, int(rng.integers(0, 80))
    g = np.stack(
        [
            rng.uniform(-8, size + 8, n),
            rng.uniform(-8, size + 8, n),
            rng.uniform(2, 300, n),
            np.where(rng.random(n) < 0.3, 16.0, rng.uniform(2, 100, n)),
            rng.uniform(-np.pi / 2, np.pi / 2, n),
        ],
        axis=1,
    )
    if case % 2:
        g[:, :2] = np.round(g[:, :2] / 4) * 4  # on cell corners and half cells, many per cell
    cls = rng.integers(0, 5, n)
    quality = np.round(rng.random(n), 1)  # ties broken by area, then index
    weight = rng.random(n).astype(np.float32)
    grasp_object = rng.integers(0, max(n // 4, 1), n)
    per_object = case % 3
    t = targets.encode_targets(
        g,
        cls,
        quality,
        weight,
        np.zeros((size, size), np.float32),
        size,
        grasp_object=grasp_object,
        grasps_per_object=per_object,
        alternatives=True,
    )
    want = _reference_encode(g, cls, quality, weight, size, grasp_object, per_object)
    assert t["obj"].sum() > 0 or n == 0
    for key, value in want.items():
        assert t[key].dtype == value.dtype, key
        np.testing.assert_allclose(t[key], value, rtol=0, atol=2e-6, err_msg=key)
