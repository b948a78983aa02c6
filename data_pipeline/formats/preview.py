"""A contact sheet of a Source's samples, grasps drawn: the eye check of a reader's conventions.

Each grasp is drawn with its two jaws (edges 1→2 and 3→0 of
``geometry.grasps_to_corners``) thick red and its opening sides thin green: on
a correct reading the red jaws lie on either side of the object, across the
closing direction. Use it on a new folder before training on it::

    python -m data_pipeline.formats.preview --format=cornell --root=/data/cornell --out=cornell.png
"""

from __future__ import annotations

import cv2
import ml_collections
import numpy as np
from absl import app, flags

from data_pipeline import drawing
from data_pipeline.formats import sources

JAW_RGB = (255, 0, 0)
OPENING_RGB = (0, 200, 0)


def draw_grasps(
    rgb: np.ndarray, grasps: np.ndarray, quality: np.ndarray | None = None
) -> np.ndarray:
    """``[H, W, 3]`` uint8 RGB with grasps ``[N, 5]`` drawn -> a new ``[H, W, 3]`` uint8 RGB image.

    Jaws thick red, opening edges thin green; failed grasps (quality < 0.5) thin and grey.
    """
    n = len(np.asarray(grasps).reshape(-1, 5))
    good = np.ones(n, bool) if quality is None else np.asarray(quality) >= 0.5
    grey = (128, 128, 128)
    canvas = drawing.draw_grasps(rgb, np.asarray(grasps)[~good], grey, jaw_thickness=1)
    return drawing.draw_grasps(canvas, np.asarray(grasps)[good], OPENING_RGB, jaw_colours=JAW_RGB)


def contact_sheet(source, count: int = 8, columns: int = 4, tile: int = 320) -> np.ndarray:
    """``[rows·tile, columns·tile, 3]`` uint8 RGB: the first ``count`` samples, drawn and tiled."""
    count = min(count, len(source))
    columns = max(1, min(columns, count))
    rows = max(1, -(-count // columns))
    sheet = np.full((rows * tile, columns * tile, 3), 255, np.uint8)
    for i in range(count):
        s = source[i]
        image = draw_grasps(s["rgb"], s["grasps"], s["grasp_quality"])
        scale = tile / max(image.shape[:2])
        image = cv2.resize(
            image,
            (int(image.shape[1] * scale), int(image.shape[0] * scale)),
            interpolation=cv2.INTER_AREA,
        )
        r, c = divmod(i, columns)
        sheet[r * tile : r * tile + image.shape[0], c * tile : c * tile + image.shape[1]] = image
        cv2.putText(
            sheet,
            s["image_id"][:28],
            (c * tile + 4, r * tile + 14),
            cv2.FONT_HERSHEY_PLAIN,
            1.0,
            (255, 255, 0),
            1,
            cv2.LINE_AA,
        )  # Hershey fonts are built into OpenCV: nothing to download
    return sheet


def main(_):

    data_cfg = ml_collections.ConfigDict(
        {"format": _FORMAT.value, "root": _ROOT.value, "nan_depth": "zero"}
    )
    source = sources.make_source(data_cfg, _SPLIT.value)
    sheet = contact_sheet(source, _COUNT.value)
    if not cv2.imwrite(_OUT.value, sheet[..., ::-1]):
        raise OSError(f"{_OUT.value}: could not write the preview")
    print(f"{source!r}: {min(_COUNT.value, len(source))} samples drawn to {_OUT.value}")


if __name__ == "__main__":
    # Flags are defined here, not at import, so importing this module next to jgrasp.app.cli
    # (which defines --out too) cannot raise DuplicateFlagError.
    _FORMAT = flags.DEFINE_enum(
        "format", "native", ["native", "cornell", "jacquard", "yolo_obb"], "Dataset format."
    )
    _ROOT = flags.DEFINE_string("root", None, "Dataset folder.", required=True)
    _SPLIT = flags.DEFINE_string(
        "split", "train", "train | val | test (public formats also 'all')."
    )
    _COUNT = flags.DEFINE_integer("count", 8, "Samples to draw.")
    _OUT = flags.DEFINE_string("out", "preview.png", "Output PNG.")
    app.run(main)
