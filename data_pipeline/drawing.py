"""Drawing grasp rectangles: the one drawer behind the montage, format preview and eval overlays.

Every picture shows the convention of :mod:`jgrasp.core.geometry` the same way: the
jaws (edges 1→2 and 3→0, length ``h``) thick, the opening edges (0→1 and 2→3,
along the closing direction, length ``w``) thin, optionally the closing axis
and the centre.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from jgrasp.core import geometry

Colour = tuple[int, int, int]


def draw_grasps(
    image: np.ndarray,
    grasps: np.ndarray,
    colours: Colour | Sequence[Colour],
    *,
    jaw_colours: Colour | Sequence[Colour] | None = None,
    opening_thickness: int = 1,
    jaw_thickness: int = 2,
    axis_colour: Colour | None = None,
) -> np.ndarray:
    """Draws ``[N, 5]`` pixel grasps on a copy of ``image`` ``[H, W, 3] uint8``.

    Colours are given in the image's own channel order (RGB or BGR): one colour
    for all grasps or one per grasp. ``colours`` are the opening edges;
    ``jaw_colours`` the jaws (default: the same). With ``axis_colour`` the
    closing axis and the centre are drawn too. Returns the new image.
    """
    out = np.ascontiguousarray(image).copy()
    g = np.asarray(grasps, np.float64).reshape(-1, 5)
    opening = _per_grasp(colours, len(g))
    jaws = opening if jaw_colours is None else _per_grasp(jaw_colours, len(g))
    for i, corners in enumerate(geometry.grasps_to_corners(g)):
        p = np.round(corners - 0.5).astype(
            np.int32
        )  # our pixel centres sit at +0.5, OpenCV's at integers
        for a, b in ((0, 1), (2, 3)):
            cv2.line(out, tuple(p[a]), tuple(p[b]), opening[i], opening_thickness, cv2.LINE_AA)
        for a, b in ((1, 2), (3, 0)):
            cv2.line(out, tuple(p[a]), tuple(p[b]), jaws[i], jaw_thickness, cv2.LINE_AA)
        if axis_colour is not None:
            u, _ = geometry.grasp_axes(g[i, 4])
            ends = np.round(g[i, :2] + np.outer([-0.5, 0.5], u) * g[i, 2] - 0.5).astype(int)
            cv2.line(out, tuple(ends[0]), tuple(ends[1]), axis_colour, 1, cv2.LINE_AA)
            cv2.circle(
                out, tuple(np.round(g[i, :2] - 0.5).astype(int)), jaw_thickness, axis_colour, -1
            )
    return out


def _per_grasp(colours, n: int) -> list[Colour]:
    if len(colours) == 3 and all(np.isscalar(c) for c in colours):
        return [tuple(int(c) for c in colours)] * n
    if len(colours) != n:
        raise ValueError(f"{len(colours)} colours for {n} grasps")
    return [tuple(int(c) for c in colour) for colour in colours]
