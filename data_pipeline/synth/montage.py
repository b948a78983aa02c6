"""A PNG montage of the generator's output: one scene per scenario, grasps drawn, depth and masks.

Each row is one scenario: RGB with every grasp rectangle (jaws, the edges of
length ``h``, drawn thick; the opening edges, length ``w``, thin: so the
geometry.py convention can be checked by eye), the depth map (holes black) and
the visible instance mask next to the amodal masks' union.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from data_pipeline import drawing
from data_pipeline.synth import fingerprint, generate
from data_pipeline.vocabulary import PART_CLASSES, SCENARIOS

# One BGR colour per part class.
_CLASS_BGR = ((60, 200, 255), (255, 160, 40), (80, 220, 80), (60, 60, 240), (220, 80, 220))


def draw_grasps(
    rgb: np.ndarray, grasps: np.ndarray, grasp_class: np.ndarray, scale: int = 2
) -> np.ndarray:
    """BGR image ``[scale·H, scale·W, 3]``, grasps drawn (jaws thick, opening edges thin)."""
    img = cv2.resize(rgb[..., ::-1], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    g = np.asarray(grasps, np.float64).reshape(-1, 5).copy()
    g[:, :4] *= scale
    colours = [_CLASS_BGR[int(k) % len(_CLASS_BGR)] for k in grasp_class]
    return drawing.draw_grasps(img, g, colours, jaw_thickness=3)


def _depth_bgr(depth: np.ndarray) -> np.ndarray:
    valid = depth > 0
    lo, hi = np.percentile(depth[valid], [1, 99]) if valid.any() else (0.0, 1.0)
    d = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    img = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    img[~valid] = 0
    return img


def _masks_bgr(instance_mask: np.ndarray, amodal: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(0)
    palette = rng.integers(60, 255, (int(instance_mask.max()) + 1, 3)).astype(np.uint8)
    palette[0] = 0
    vis = palette[instance_mask]
    union = amodal.any(axis=0) if len(amodal) else np.zeros_like(instance_mask, bool)
    occluded = union & (instance_mask == 0)
    vis[occluded] = (90, 90, 90)  # amodal but hidden (by an unlabelled object or a fixture)
    return vis


def scene_panel(sample: dict) -> np.ndarray:
    """One montage row for one sample: [RGB + grasps (2x) | depth | masks] as 2x2 quarters."""
    g = draw_grasps(sample["rgb"], sample["grasps"], sample["grasp_class"])
    H, W = sample["rgb"].shape[:2]
    depth = _depth_bgr(sample["depth"])
    masks = _masks_bgr(
        sample["instance_mask"], sample.get("amodal_masks", np.zeros((0, H, W), bool))
    )
    amodal_union = np.zeros((H, W, 3), np.uint8)
    if len(sample.get("amodal_masks", [])):
        counts = sample["amodal_masks"].sum(axis=0)
        amodal_union[..., 1] = np.clip(counts * 90, 0, 255).astype(np.uint8)
    right = np.concatenate(
        [
            np.concatenate([depth, masks], axis=0),
            np.concatenate([amodal_union, np.zeros_like(depth)], axis=0),
        ],
        axis=1,
    )
    panel = np.concatenate([g, right], axis=1)
    scenario = SCENARIOS[int(sample["scenario"])]
    n_objects, n_grasps = len(sample["object_class"]), len(sample["grasps"])
    text = f"{scenario}: {n_objects} objects, {n_grasps} grasps"
    cv2.putText(
        panel, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA
    )
    return panel


def _legend(width: int) -> np.ndarray:
    bar = np.zeros((26, width, 3), np.uint8)
    x = 6
    for name, colour in zip(PART_CLASSES, _CLASS_BGR, strict=True):
        cv2.rectangle(bar, (x, 8), (x + 12, 20), colour, -1)
        cv2.putText(
            bar, name, (x + 16, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA
        )
        x += 30 + 9 * len(name)
    cv2.putText(
        bar,
        "thick = jaws (h), thin = opening (w)",
        (x + 10, 19),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (200, 200, 200),
        1,
        cv2.LINE_AA,
    )
    return bar


def montage_for_config(config, out: str | None = None) -> str:
    """Renders one scene per scenario of ``config.scenes`` (each scenario's first scene index).

    Scenes are generated afresh (same seeds as the dataset, so they are
    dataset scenes); the PNG goes to ``out`` or ``<config.workdir>/montage.png``.
    Returns (and prints) the path.
    """
    seed = fingerprint.root_seed(config)
    found: dict[int, dict] = {}
    for index in range(500):
        sid = SCENARIOS.index(generate.scene_scenario(config.scenes, seed, index))
        if sid not in found:
            found[sid] = generate.scene_sample(config.scenes, seed, index)
        if len(found) == len(SCENARIOS):
            break
    rows = [scene_panel(found[k]) for k in sorted(found)]
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    image = np.concatenate([_legend(width), *rows], axis=0)
    path = out or os.path.join(os.fspath(config.workdir), "montage.png")
    if os.path.isdir(path):
        path = os.path.join(path, "montage.png")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if not cv2.imwrite(path, image):
        raise OSError(f"{path}: could not write the montage PNG")
    print(path)
    return path
