"""The shared grasp drawer: jaws and opening edges where the convention puts them."""

import numpy as np
import pytest

from data_pipeline import drawing


def test_jaws_are_the_edges_across_the_closing_direction():
    img = np.zeros((60, 60, 3), np.uint8)
    # θ = 0: closing along x (w = 30 spans x 15..45), jaws vertical at x = 15 and x = 45.
    out = drawing.draw_grasps(
        img,
        np.array([[30, 30, 30, 10, 0.0]]),
        (0, 255, 0),
        jaw_colours=(255, 0, 0),
        jaw_thickness=1,
    )
    assert out[30, 14, 0] > 0 and out[30, 44, 0] > 0  # jaw pixels (pixel 14 holds x ∈ [14, 15))
    assert out[25, 30, 1] > 0 and out[34, 30, 1] > 0  # opening edges at y = 25 and y = 35
    assert out[30, 30].sum() == 0  # inside stays clear
    assert not img.any()  # the input is not modified


def test_per_grasp_colours_and_axis():
    img = np.zeros((40, 40, 3), np.uint8)
    grasps = np.array([[10, 10, 8, 4, 0.0], [30, 30, 8, 4, 0.0]])
    out = drawing.draw_grasps(img, grasps, [(255, 0, 0), (0, 0, 255)], axis_colour=(0, 255, 0))
    assert out[:20, :20, 0].any() and not out[:20, :20, 2].any()
    assert out[20:, 20:, 2].any() and not out[20:, 20:, 0].any()
    assert out[9, 9, 1] > 0  # centre dot
    with pytest.raises(ValueError, match="3 colours for 2 grasps"):
        drawing.draw_grasps(img, grasps, [(1, 2, 3)] * 3)
