"""Cornell reader: hand-worked corner convention, PCD depth, bad input."""

import logging
import pickle

import cv2
import numpy as np
import pytest
import tifffile

from data_pipeline.formats import cornell, splits
from data_pipeline.sample import SampleError

H, W = 48, 64


def _write_item(folder, stem, rects, *, rgb=None, depth=None, cneg=None, pcd_lines=None):
    folder.mkdir(parents=True, exist_ok=True)
    rgb = np.full((H, W, 3), 90, np.uint8) if rgb is None else rgb
    cv2.imwrite(str(folder / f"{stem}r.png"), rgb)
    (folder / f"{stem}cpos.txt").write_text("".join(f"{x} {y}\n" for r in rects for x, y in r))
    if cneg is not None:
        (folder / f"{stem}cneg.txt").write_text("".join(f"{x} {y}\n" for r in cneg for x, y in r))
    if depth is not None:
        tifffile.imwrite(str(folder / f"{stem}d.tiff"), depth.astype(np.float32))
    if pcd_lines is not None:
        header = [
            "# .PCD v.7 - Point Cloud Data file format",
            "FIELDS x y z rgb index",
            "SIZE 4 4 4 4 4",
            "TYPE F F F F U",
            "COUNT 1 1 1 1 1",
            f"WIDTH {len(pcd_lines)}",
            "HEIGHT 1",
            f"POINTS {len(pcd_lines)}",
            "DATA ascii",
        ]
        (folder / f"{stem}.txt").write_text("\n".join(header + pcd_lines) + "\n")
    return folder / f"{stem}cpos.txt"


def _one(tmp_path, **kw):
    return cornell.CornellSource(tmp_path, "all", **kw)[0]


# Opening along +x (edge p0->p1, 40 px), jaws vertical (p1->p2, 10 px).
AXIS_ALIGNED = [(10, 20), (50, 20), (50, 30), (10, 30)]
# p0->p1 = (30, 40): 50 px, pointing right and down; p1->p2 = (-8, 6): 10 px, perpendicular.
TILTED = [(0, 0), (30, 40), (22, 46), (-8, 6)]


def test_vertical_jaw_edge_gives_theta_zero_and_w_the_horizontal_side(tmp_path):
    _write_item(tmp_path / "01", "pcd0100", [AXIS_ALIGNED])
    g = _one(tmp_path)["grasps"]
    # centre: mean of corners (30, 25) plus the half-pixel index->corner shift
    np.testing.assert_allclose(g, [[30.5, 25.5, 40.0, 10.0, 0.0]], atol=1e-5)


def test_tilted_rectangle_hand_worked(tmp_path):
    _write_item(tmp_path / "01", "pcd0100", [TILTED])
    cx, cy, w, h, theta = _one(tmp_path)["grasps"][0]
    assert (cx, cy) == pytest.approx((11.5, 23.5))
    assert (w, h) == pytest.approx((50.0, 10.0), abs=1e-4)
    # closing direction (3, 4)/5 in image axes: +53.13°, i.e. clockwise on screen (y down);
    # ggcnn's GraspRectangle.angle reports -53.13° (it measures anticlockwise).
    assert theta == pytest.approx(np.arctan2(4, 3), abs=1e-6)


def test_nan_rectangles_skipped_and_negatives_optional(tmp_path):
    nan_rect = [(1, 2), ("NaN", "NaN"), (3, 4), (5, 6)]
    _write_item(tmp_path / "01", "pcd0100", [AXIS_ALIGNED, nan_rect, TILTED], cneg=[TILTED])
    s = _one(tmp_path)
    assert len(s["grasps"]) == 2 and (s["grasp_quality"] == 1).all()
    np.testing.assert_array_equal(
        s["grasp_object"], [0, 0]
    )  # one object: its rectangles are one target
    np.testing.assert_array_equal(s["object_class"], [0])
    assert set(np.unique(s["instance_mask"])) == {
        0,
        1,
    }  # the rectangles' union stands in for the object
    s = _one(tmp_path, include_negatives=True)
    np.testing.assert_array_equal(s["grasp_quality"], [1, 1, 0])
    assert s["source"].endswith("pcd0100cpos.txt") and s["image_id"] == "pcd0100"


def test_depth_from_tiff_and_from_point_cloud(tmp_path):
    depth = np.linspace(0.5, 0.9, H * W, dtype=np.float32).reshape(H, W)
    _write_item(tmp_path / "a", "pcd0100", [AXIS_ALIGNED], depth=depth)
    np.testing.assert_array_equal(_one(tmp_path)["depth"], depth)
    # index = row * W + col; x y z in mm, depth = |xyz| / 1000 (ggcnn's DepthImage.from_pcd)
    pcd = [f"300 400 1200 4.2e+06 {1 * W + 1}", f"0 0 -500 4.2e+06 {H * W - 1}"]
    _write_item(tmp_path / "b", "pcd0200", [AXIS_ALIGNED], pcd_lines=pcd)
    d = cornell.CornellSource(tmp_path / "b", "all", depth="pcd")[0]["depth"]
    assert d[1, 1] == pytest.approx(1.3) and d[H - 1, W - 1] == pytest.approx(0.5)
    assert np.count_nonzero(d) == 2  # pixels without a point are holes


def test_pcd_index_outside_image_is_an_error(tmp_path):
    _write_item(tmp_path, "pcd0100", [AXIS_ALIGNED], pcd_lines=[f"1 1 1 0 {H * W}"])
    with pytest.raises(SampleError, match=r"pcd0100\.txt: pixel index"):
        _one(tmp_path, depth="pcd")


def test_nan_depth_policy(tmp_path):
    depth = np.full((H, W), 0.7, np.float32)
    depth[3, 4] = np.nan
    _write_item(tmp_path, "pcd0100", [AXIS_ALIGNED], depth=depth)
    with pytest.raises(SampleError, match=r"pcd0100d\.tiff: depth has 1 NaN"):
        _one(tmp_path, nan_depth="error")
    d = _one(tmp_path, nan_depth="zero")["depth"]
    assert d[3, 4] == 0 and d[0, 0] == pytest.approx(0.7)


def test_degenerate_rectangle_error_or_skip(tmp_path, caplog):
    point = [(5, 5)] * 4
    _write_item(tmp_path, "pcd0100", [AXIS_ALIGNED, point])
    with pytest.raises(SampleError, match=r"pcd0100cpos\.txt: grasp rectangle 1 is degenerate"):
        _one(tmp_path)
    with caplog.at_level(logging.WARNING):
        s = _one(tmp_path, degenerate="skip")
    assert len(s["grasps"]) == 1
    assert "skipped 1 degenerate" in caplog.text and "pcd0100cpos.txt" in caplog.text


@pytest.mark.parametrize(
    "corrupt, msg",
    [
        (
            lambda p: (p / "pcd0100r.png").write_bytes((p / "pcd0100r.png").read_bytes()[:60]),
            "cannot decode",
        ),
        (lambda p: (p / "pcd0100r.png").unlink(), "image file is missing"),
        (lambda p: cv2.imwrite(str(p / "pcd0100r.png"), np.zeros((H, W), np.uint8)), "3-channel"),
        (lambda p: (p / "pcd0100cpos.txt").write_text("1 2\n3 4\n5 6\n"), "not a multiple of 4"),
        (
            lambda p: (p / "pcd0100cpos.txt").write_text("1 2\n3 x\n5 6\n7 8\n"),
            r"cpos\.txt:2: expected two numbers",
        ),
        # Whole rectangles' worth of numbers (24 and 8), but in lines of 3 or 1, not corners 'x y'.
        (
            lambda p: (p / "pcd0100cpos.txt").write_text("10 20 30\n" * 8),
            r"cpos\.txt:1: expected two numbers 'x y' \(3 fields\)",
        ),
        (
            lambda p: (p / "pcd0100cpos.txt").write_text("10\n" * 8),
            r"cpos\.txt:1: expected two numbers .*1 fields",
        ),
    ],
)
def test_bad_files_name_the_file(tmp_path, corrupt, msg):
    _write_item(tmp_path, "pcd0100", [AXIS_ALIGNED])
    corrupt(tmp_path)
    with pytest.raises(SampleError, match=msg) as err:
        _one(tmp_path)
    assert "pcd0100" in str(err.value)


def test_split_is_the_hash_rule_and_source_pickles(tmp_path):
    stems = [f"pcd{i:04d}" for i in range(40)]
    for stem in stems:
        _write_item(tmp_path / stem[3:5], stem, [AXIS_ALIGNED])
    parts = {s: cornell.CornellSource(tmp_path, s) for s in splits.SPLITS}
    assert sum(len(p) for p in parts.values()) == 40
    for name, src in parts.items():
        assert all(splits.split_of(src[i]["image_id"]) == name for i in range(len(src)))
    clone = pickle.loads(pickle.dumps(parts["train"]))
    assert clone[0]["image_id"] == parts["train"][0]["image_id"] and "CornellSource" in repr(clone)


def test_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        cornell.CornellSource(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="no CornellSource images"):
        cornell.CornellSource(tmp_path)
