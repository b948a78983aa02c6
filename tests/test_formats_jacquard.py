"""Jacquard reader: angle/width convention against ggcnn's formula, mask, depth, bad input."""

import logging
import pickle

import cv2
import numpy as np
import pytest
import tifffile

from data_pipeline.formats import jacquard
from data_pipeline.sample import SampleError
from jgrasp.core import geometry

S = 40


def _write_item(folder, stem, lines, *, depth=None, stereo=None, mask=True):
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / f"{stem}_RGB.png"), np.full((S, S, 3), 120, np.uint8))
    (folder / f"{stem}_grasps.txt").write_text("".join(line + "\n" for line in lines))
    tifffile.imwrite(
        str(folder / f"{stem}_perfect_depth.tiff"),
        np.full((S, S), 1.2, np.float32) if depth is None else depth,
    )
    if stereo is not None:
        tifffile.imwrite(str(folder / f"{stem}_stereo_depth.tiff"), stereo)
    if mask:
        m = np.zeros((S, S), np.uint8)
        m[10:20, 5:30] = 255
        cv2.imwrite(str(folder / f"{stem}_mask.png"), m)


def _one(tmp_path, **kw):
    return jacquard.JacquardSource(tmp_path, "all", **kw)[0]


def _ggcnn_corners(x, y, theta_deg, w, h):
    """ggcnn's load_from_jacquard_file + Grasp.as_gr, re-derived: (row, col) points -> (x, y)."""
    cy, cx, a, length, width = y, x, -theta_deg / 180 * np.pi, w, h
    xo, yo = np.cos(a), np.sin(a)
    y1, x1 = cy + length / 2 * yo, cx - length / 2 * xo
    y2, x2 = cy - length / 2 * yo, cx + length / 2 * xo
    rc = np.array(
        [
            [y1 - width / 2 * xo, x1 - width / 2 * yo],
            [y2 - width / 2 * xo, x2 - width / 2 * yo],
            [y2 + width / 2 * xo, x2 + width / 2 * yo],
            [y1 + width / 2 * xo, x1 + width / 2 * yo],
        ]
    )
    return rc[:, ::-1], np.array([x2 - x1, y2 - y1])  # corners (x, y), opening axis vector


def test_jacquard_line_maps_to_our_convention(tmp_path):
    _write_item(tmp_path / "obj", "0_obj", ["20;15;30;16;6"])
    cx, cy, w, h, theta = _one(tmp_path)["grasps"][0]
    assert (cx, cy, w, h) == pytest.approx((20.5, 15.5, 16, 6))
    assert theta == pytest.approx(np.pi / 6)  # 30° from +x towards +y: down-right on screen


@pytest.mark.parametrize("theta_deg", [0.0, 30.0, -75.0, 89.0, 135.0])
def test_same_rectangle_as_ggcnn(tmp_path, theta_deg):
    _write_item(tmp_path, "0_o", [f"20;18;{theta_deg};16;6"])
    g = _one(tmp_path)["grasps"]
    ref, axis = _ggcnn_corners(20.5, 18.5, theta_deg, 16, 6)
    ours = geometry.grasps_to_corners(g)[0]
    # same corner set (order may differ by the half-turn symmetry)
    d = np.linalg.norm(ours[:, None] - ref[None], axis=-1).min(axis=1)
    assert d.max() < 1e-4
    # and our closing direction is ggcnn's grasp axis (the opening, `length`)
    u = np.array([np.cos(g[0, 4]), np.sin(g[0, 4])])
    assert abs(abs(u @ axis) - np.linalg.norm(axis)) < 1e-6


def test_mask_is_one_object_and_depth_choice(tmp_path):
    stereo = np.full((S, S), 1.0, np.float32)
    stereo[0, 0] = np.nan
    _write_item(tmp_path, "0_o", ["20;15;0;16;6", "10;10;90;8;4"], stereo=stereo)
    s = _one(tmp_path)
    assert s["object_class"].shape == (1,) and (s["grasp_object"] == 0).all()
    assert s["instance_mask"][15, 10] == 1 and s["instance_mask"][0, 0] == 0
    assert s["depth"][0, 0] == pytest.approx(1.2)
    s = _one(tmp_path, depth="stereo")
    assert s["depth"][0, 0] == 0 and s["depth"][1, 1] == pytest.approx(1.0)
    with pytest.raises(SampleError, match=r"0_o_stereo_depth\.tiff: depth has 1 NaN"):
        _one(tmp_path, depth="stereo", nan_depth="error")
    assert not _one(tmp_path, depth="none")["depth"].any()


@pytest.mark.parametrize(
    "lines, msg",
    [
        (["20;15;0;16"], r"0_o_grasps\.txt:1: expected 'x;y;theta;w;h'"),
        (["20;15;0;16;6", "a;b;c;d;e"], r"0_o_grasps\.txt:2:"),
        (["20;15;0;0;6"], r"0_o_grasps\.txt: grasp rectangle 0 is degenerate"),
    ],
)
def test_bad_grasp_lines(tmp_path, lines, msg):
    _write_item(tmp_path, "0_o", lines)
    with pytest.raises(SampleError, match=msg):
        _one(tmp_path)


def test_degenerate_skip_logs(tmp_path, caplog):
    _write_item(tmp_path, "0_o", ["20;15;0;16;6", "20;15;0;nan;6"])
    with caplog.at_level(logging.WARNING):
        assert len(_one(tmp_path, degenerate="skip")["grasps"]) == 1
    assert "0_o_grasps.txt: skipped 1" in caplog.text


def test_bad_images(tmp_path):
    _write_item(tmp_path, "0_o", ["20;15;0;16;6"])
    (tmp_path / "0_o_perfect_depth.tiff").write_bytes(b"II*\x00garbage")
    with pytest.raises(SampleError, match=r"0_o_perfect_depth\.tiff: cannot read"):
        _one(tmp_path)
    tifffile.imwrite(
        str(tmp_path / "0_o_perfect_depth.tiff"), np.ones((S, S, 3), np.float32), photometric="rgb"
    )
    with pytest.raises(SampleError, match="single-channel"):
        _one(tmp_path)
    cv2.imwrite(str(tmp_path / "0_o_RGB.png"), np.zeros((S, S, 4), np.uint8))
    with pytest.raises(
        SampleError, match=r"0_o_RGB\.png: expected a 3-channel colour image, got 4"
    ):
        _one(tmp_path)


def test_pickles(tmp_path):
    _write_item(tmp_path / "a", "0_a", ["20;15;0;16;6"])
    src = jacquard.JacquardSource(tmp_path, "all")
    assert pickle.loads(pickle.dumps(src))[0]["image_id"] == "0_a"
