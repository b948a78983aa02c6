"""``jgrasp predict``: a checkpoint or an exported ONNX file run on images -> PNGs + one JSON.

Per input image (:mod:`jgrasp.export.inputs`) it writes ``<out>/<image_id>.png``
(the grasps scoring at least 0.25 drawn on the original image: jaws thick, opening
edges thin, ``class score`` at the centre) and, for all images and detections,
``<out>/detections.json``::

    {image_id: [{cx, cy, w, h, theta, cls, class_name, score}, ...]}

in original-image pixels, θ in radians (the closing direction, :mod:`jgrasp.core.geometry`).
"""

from __future__ import annotations

import dataclasses
import json
import os

import cv2
import ml_collections
import numpy as np
from tqdm import tqdm

from data_pipeline import drawing
from jgrasp.core import files
from jgrasp.core.errors import UserError
from jgrasp.eval import run as eval_run
from jgrasp.export import inputs as inputs_lib
from jgrasp.export.predictor import Detections, Predictor

# One colour per class (RGB), cycled; the jaws are drawn darker than the opening edges.
_COLOURS = (
    (230, 25, 75),
    (60, 180, 75),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
    (210, 245, 60),
)


def draw(rgb: np.ndarray, det: Detections, min_score: float = 0.25) -> np.ndarray:
    """``rgb [H, W, 3] uint8`` with the detections scoring ``>= min_score`` drawn (RGB, same size).

    The picture leaves out the low-scoring tail that ``detections.json`` keeps (every detection
    above the contract's score threshold): drawn, its dozens of overlapping rectangles hide the
    good ones.
    """
    keep = np.asarray(det.score) >= min_score
    det = dataclasses.replace(
        det, grasps=det.grasps[keep], cls=det.cls[keep], score=det.score[keep]
    )
    colours = [_COLOURS[int(c) % len(_COLOURS)] for c in det.cls]
    jaws = [tuple(int(v * 0.6) for v in c) for c in colours]
    thick = max(2, round(max(rgb.shape[:2]) / 250))
    out = (
        drawing.draw_grasps(rgb, det.grasps, colours, jaw_colours=jaws, jaw_thickness=thick)
        if len(det)
        else rgb.copy()
    )
    scale = max(0.35, max(rgb.shape[:2]) / 1200)
    for g, c, s in zip(det.grasps, det.cls, det.score, strict=True):
        org = (int(round(g[0])), int(round(g[1])))
        text = f"{det.class_names[int(c)]} {s:.2f}"
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(
            out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA
        )
    return out


def make_predictor(
    config: ml_collections.ConfigDict | None,
    ckpt: str | None,
    onnx_path: str | None,
    threads: int = 0,
) -> Predictor:
    """The predictor of ``--onnx`` or ``--ckpt`` (default: the experiment's best checkpoint)."""
    if ckpt and onnx_path:
        raise UserError("give --ckpt or --onnx, not both")
    size = int(config.data.image_size) if config is not None else None
    if onnx_path:
        return Predictor.from_onnx(onnx_path, threads=threads, image_size=size)
    if not ckpt:
        ckpt = eval_run.default_checkpoint(config)
    return Predictor.from_checkpoint(ckpt, image_size=size)


def predict_folder(
    predictor: Predictor,
    path: str,
    out: str,
    *,
    data_cfg=None,
    split: str | None = None,
    draw_images: bool = True,
) -> dict[str, str]:
    """Runs ``predictor`` on everything at ``path``; writes PNGs and ``detections.json`` to ``out``.

    Returns ``{"json": path, "images": out}``.
    """
    os.makedirs(out, exist_ok=True)
    total = inputs_lib.count(path, data_cfg, split)
    results: dict[str, list[dict]] = {}
    observations = inputs_lib.observations(
        path, want_depth=predictor.contract.needs_depth, data_cfg=data_cfg, split=split
    )
    with tqdm(total=total, desc="predict", unit="img", disable=total <= 1) as bar:
        for obs in observations:
            det = predictor.predict(obs.rgb, obs.depth, name=obs.source)
            results[obs.image_id] = det.to_json()
            if draw_images:
                png = os.path.join(out, f"{obs.image_id}.png")
                os.makedirs(os.path.dirname(png), exist_ok=True)
                cv2.imwrite(png, draw(obs.rgb, det)[..., ::-1])
            bar.update(1)
    path_json = os.path.join(out, "detections.json")
    files.write_json(path_json, results, indent=1)
    return {"json": path_json, "images": out}


def predict_for_config(
    config: ml_collections.ConfigDict,
    *,
    input_path: str,
    ckpt: str | None = None,
    onnx_path: str | None = None,
    split: str | None = None,
    out: str | None = None,
    threads: int = 0,
) -> dict[str, str]:
    """``jgrasp predict``: see the module docstring; ``out`` defaults to ``<workdir>/predict``."""
    if not input_path:
        raise UserError(
            "--input PATH is required (an image, a folder, or a dataset folder with --split)"
        )
    predictor = make_predictor(config, ckpt, onnx_path, threads)
    out = out or os.path.join(config.workdir, "predict")
    written = predict_folder(predictor, input_path, out, data_cfg=config.data, split=split)
    with open(written["json"]) as f:
        n = len(json.load(f))
    print(f"{predictor.backend.name} ({predictor.name}): {n} image(s)")
    print(f" detections: {written['json']}")
    print(f"   pictures: {written['images']}")
    return written
