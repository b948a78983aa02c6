"""Label-consistent augmentation and letterboxing: pure functions of (arrays, parameters).

Geometry is one 2x3 affine in the continuous pixel frame of
:mod:`jgrasp.core.geometry` (origin at the top-left pixel *corner*, pixel ``(col,
row)`` centred at ``(col + 0.5, row + 0.5)``). The augmentation affine
(rotation by any angle, flips, zoom + shift) is composed with the letterbox
affine so that RGB, depth and the instance mask are resampled **once**, and
the same matrix maps the grasps with :func:`jgrasp.core.geometry.transform_grasps`.
Because images and labels go through the same matrix, a rectangle drawn on
the image stays under its transformed label (tested).

Photometric jitter and depth noise act on the resampled observation, before
the derived Eq. 1 channels (M_e, M_g) are computed from it, so those see what
a noisier sensor would give, as at test time.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from jgrasp.core import geometry

Affine = np.ndarray  # [2, 3] float64: q = A[:, :2] @ p + A[:, 2], continuous pixel coordinates


def compose(*affines: Affine) -> Affine:
    """``compose(A, B)`` applies ``B`` first, then ``A`` (like matrix products)."""
    out = np.eye(3)
    m = np.eye(3)  # each affine's 2 rows above (0, 0, 1)
    for a in affines:
        m[:2] = np.asarray(a, np.float64).reshape(2, 3)
        out = out @ m
    return out[:2]


def apply_to_points(affine: Affine, points: np.ndarray) -> np.ndarray:
    """``[..., 2]`` points (x, y) pixels -> mapped points."""
    a = np.asarray(affine, np.float64)
    return np.asarray(points, np.float64) @ a[:, :2].T + a[:, 2]


# ---------------------------------------------------------------------------------------------
# Geometric transforms
# ---------------------------------------------------------------------------------------------


def augmentation_affine(
    height: int,
    width: int,
    *,
    angle: float = 0.0,
    scale: float = 1.0,
    hflip: bool = False,
    vflip: bool = False,
    shift: tuple[float, float] = (0.0, 0.0),
) -> Affine:
    """Affine of the original ``height × width`` image onto itself.

    Flip, then zoom by ``scale`` and rotate by ``angle`` (radians, from +x
    towards +y, i.e. clockwise on screen like grasp θ) about the image centre,
    then shift by ``shift`` (dx, dy) pixels.
    """
    cx, cy = width / 2.0, height / 2.0
    to_origin = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy]])
    flip = np.array([[-1.0 if hflip else 1.0, 0.0, 0.0], [0.0, -1.0 if vflip else 1.0, 0.0]])
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    rotate = np.array([[c, -s, 0.0], [s, c, 0.0]])
    back = np.array([[1.0, 0.0, cx + shift[0]], [0.0, 1.0, cy + shift[1]]])
    return compose(back, rotate, flip, to_origin)


def letterbox_affine(height: int, width: int, size: int) -> tuple[Affine, np.ndarray]:
    """Fits a ``height × width`` image into ``size × size`` keeping its aspect ratio.

    Returns ``(affine, letterbox)`` with ``letterbox = [scale, pad_x, pad_y]``
    float32: ``input px = original px · scale + pad`` and therefore
    ``original px = (input px − pad) / scale``. Pads are whole pixels, split
    evenly (the extra pixel, if any, goes right/bottom).
    """
    scale = size / max(height, width)
    pad_x = float(np.floor((size - width * scale) / 2))
    pad_y = float(np.floor((size - height * scale) / 2))
    affine = np.array([[scale, 0.0, pad_x], [0.0, scale, pad_y]])
    return affine, np.array([scale, pad_x, pad_y], np.float32)


def unletterbox_points(points: np.ndarray, letterbox: np.ndarray) -> np.ndarray:
    """Input-pixel points ``[..., 2]`` -> original-image pixels, with ``letterbox [3]``."""
    scale, pad_x, pad_y = (float(v) for v in letterbox)
    return (np.asarray(points, np.float64) - [pad_x, pad_y]) / scale


def unletterbox_grasps(grasps: np.ndarray, letterbox: np.ndarray) -> np.ndarray:
    """Input-pixel grasps ``[N, 5]`` -> original-image grasps (centre and size rescaled, θ kept)."""
    scale, pad_x, pad_y = (float(v) for v in letterbox)
    return geometry.transform_grasps(
        grasps, [[1 / scale, 0, -pad_x / scale], [0, 1 / scale, -pad_y / scale]]
    )


def _cv2_affine(affine: Affine) -> np.ndarray:
    # OpenCV puts pixel centres at integer coordinates; ours are at +0.5.
    return compose([[1, 0, -0.5], [0, 1, -0.5]], affine, [[1, 0, 0.5], [0, 1, 0.5]]).astype(
        np.float64
    )


def warp_image(
    image: np.ndarray,
    affine: Affine,
    size: int,
    *,
    pad_value: float = 0.0,
    border: str = "constant",
    nearest: bool = False,
) -> np.ndarray:
    """Resamples ``[H, W, C]`` (any C) or ``[H, W]`` through ``affine`` onto ``size × size``.

    The dtype (uint8 or float32) is kept. ``border="constant"`` gives pixels
    from outside the source ``pad_value``; ``"replicate"`` extends the edge
    pixels instead, so that features computed on the result (edges) see no
    artificial step at the image border. ``nearest`` resamples nearest-neighbour
    (depth: no mixing of holes and readings across discontinuities), otherwise
    bilinear; downscaling by more than 2x then first block-averages the source
    (bilinear alone would alias).
    """
    image = np.asarray(image)
    dtype = image.dtype
    a = np.asarray(affine, np.float64)
    shrink = 1.0 / max(np.sqrt(abs(np.linalg.det(a[:, :2]))), 1e-12)
    if shrink > 2.0 and not nearest:
        # Integer block average first; the remaining < 2x is left to the bilinear warp.
        f = int(np.floor(shrink))
        h, w = image.shape[:2]
        hc, wc = h // f * f, w // f * f
        if image.ndim == 2 or image.shape[2] <= 4:  # cv2's INTER_AREA (fast) stops at 4 channels
            small = cv2.resize(image[:hc, :wc], (wc // f, hc // f), interpolation=cv2.INTER_AREA)
            image = small.reshape(hc // f, wc // f, *image.shape[2:])
        else:
            blocks = image[:hc, :wc].reshape(hc // f, f, wc // f, f, *image.shape[2:])
            image = blocks.mean(axis=(1, 3), dtype=np.float32).astype(dtype)
        a = compose(a, [[f, 0, 0], [0, f, 0]])
    border_mode = {"constant": cv2.BORDER_CONSTANT, "replicate": cv2.BORDER_REPLICATE}[border]
    out = cv2.warpAffine(
        image,
        _cv2_affine(a),
        (size, size),
        flags=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
        borderMode=border_mode,
        borderValue=(pad_value,) * 4,
    )
    if image.ndim == 3 and out.ndim == 2:
        out = out[..., None]
    if border == "constant" and image.ndim == 3 and image.shape[2] > 4 and pad_value != 0.0:
        # borderValue carries at most 4 channels; fill the rest explicitly.
        out[~inside_mask(image.shape[0], image.shape[1], a, size)] = pad_value
    return out.astype(dtype, copy=False)


def inside_mask(height: int, width: int, affine: Affine, size: int) -> np.ndarray:
    """``[size, size] bool``: which input pixels come from inside the ``height × width`` source."""
    ones = np.ones((height, width), np.uint8)
    return (
        cv2.warpAffine(
            ones,
            _cv2_affine(affine),
            (size, size),
            flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        > 0
    )


def warp_mask(mask: np.ndarray, affine: Affine, size: int) -> np.ndarray:
    """Resamples an ``[H, W]`` int label map (nearest neighbour, 0 outside)."""
    return cv2.warpAffine(
        np.asarray(mask, np.int32),
        _cv2_affine(affine),
        (size, size),
        flags=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def transform_labels(
    grasps: np.ndarray, affine: Affine, size: int
) -> tuple[np.ndarray, np.ndarray]:
    """Maps ``[N, 5]`` grasps through ``affine``; returns ``(grasps, keep [N] bool)``.

    ``keep`` is False for grasps whose centre left the ``size × size`` input:
    their cell does not exist, and half a rectangle is not a grasp to learn.
    """
    g = geometry.transform_grasps(np.asarray(grasps, np.float32).reshape(-1, 5), affine)
    keep = (g[:, 0] >= 0) & (g[:, 0] < size) & (g[:, 1] >= 0) & (g[:, 1] < size)
    return g, keep


def crop_window(points: np.ndarray, size: int, crop: int, shift: np.ndarray) -> tuple[float, float]:
    """Top-left ``(x0, y0)`` (whole px) of a ``crop × crop`` window in the ``size × size`` frame.

    The window is centred on the bounding box of the ``points [N, 2]`` (px) that lie inside
    the frame (on the frame's centre if none do), moved by ``shift [2]`` px and clamped so it
    stays inside the frame.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    pts = pts[((pts >= 0) & (pts < size)).all(axis=1)]
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2 if len(pts) else np.full(2, size / 2)
    x0, y0 = np.clip(np.round(centre + np.asarray(shift, np.float64) - crop / 2), 0, size - crop)
    return float(x0), float(y0)


# ---------------------------------------------------------------------------------------------
# Random parameters
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Augmentation:
    """One draw of augmentation parameters (identity by default)."""

    angle: float = 0.0  # rad
    scale: float = 1.0
    hflip: bool = False
    vflip: bool = False
    shift: tuple[float, float] = (0.0, 0.0)  # px
    brightness: float = 0.0  # additive, RGB in [0, 1]
    contrast: float = 1.0
    saturation: float = 1.0
    depth_noise_std: float = 0.0  # m
    depth_dropout: float = 0.0  # fraction of valid pixels

    def flips_only(self) -> Augmentation:
        """The same draw without its rotation, zoom and shift (flips, colour and depth kept)."""
        return dataclasses.replace(self, angle=0.0, scale=1.0, shift=(0.0, 0.0))

    def affine(self, height: int, width: int) -> Affine:
        return augmentation_affine(
            height,
            width,
            angle=self.angle,
            scale=self.scale,
            hflip=self.hflip,
            vflip=self.vflip,
            shift=self.shift,
        )


def draw_augmentation(rng: np.random.Generator, cfg, height: int, width: int) -> Augmentation:
    """Draws parameters from ``config.data.augment`` (see data_pipeline.config) for one sample.

    Every op draws its random numbers whether or not it fires, so the stream
    (and so every other op) does not shift when one probability is changed.
    """
    u = rng.uniform(size=6)
    rot = np.deg2rad(cfg.rotation_range_deg) * rng.uniform(-1.0, 1.0)
    zoom = rng.uniform(*cfg.scale_range)
    shift = rng.uniform(-1.0, 1.0, size=2) * cfg.translate_frac * np.array([width, height])
    bright = rng.uniform(-cfg.brightness, cfg.brightness)
    contrast = rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)
    sat = rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)
    photometric = u[4] < cfg.photometric_prob
    noisy = u[5] < cfg.depth_noise_prob
    scaled = u[3] < cfg.scale_prob
    return Augmentation(
        angle=float(rot) if u[0] < cfg.rotation_prob else 0.0,
        scale=float(zoom) if scaled else 1.0,
        hflip=bool(u[1] < cfg.hflip_prob),
        vflip=bool(u[2] < cfg.vflip_prob),
        shift=(float(shift[0]), float(shift[1])) if scaled else (0.0, 0.0),
        brightness=float(bright) if photometric else 0.0,
        contrast=float(contrast) if photometric else 1.0,
        saturation=float(sat) if photometric else 1.0,
        depth_noise_std=float(cfg.depth_noise_std) if noisy else 0.0,
        depth_dropout=float(cfg.depth_dropout) if noisy else 0.0,
    )


# ---------------------------------------------------------------------------------------------
# Photometric and depth
# ---------------------------------------------------------------------------------------------


_LUMA = np.array([0.299, 0.587, 0.114])  # ITU-R BT.601 grey


def jitter_colour(rgb: np.ndarray, aug: Augmentation) -> np.ndarray:
    """``[H, W, 3] uint8`` -> jittered ``uint8``: saturation, then contrast, then brightness.

    With ``y = grey(x)`` and ``m`` the mean of the saturated image, the three
    steps ``x1 = y + s (x − y)``, ``x2 = m + c (x1 − m)``, ``x3 = x2 + b`` are
    one colour-affine map, applied by ``cv2.transform`` (rounds and saturates
    to uint8) in a single pass.
    """
    if aug.brightness == 0.0 and aug.contrast == 1.0 and aug.saturation == 1.0:
        return rgb
    s, c = aug.saturation, aug.contrast
    mix = s * np.eye(3) + (1.0 - s) * np.outer(np.ones(3), _LUMA)  # x1 = mix @ x
    channel_means = np.asarray(cv2.mean(rgb)[:3])
    m = float((mix @ channel_means).mean())  # mean of x1 over pixels and channels, 0..255
    offset = (1.0 - c) * m + aug.brightness * 255.0
    matrix = np.concatenate([c * mix, np.full((3, 1), offset)], axis=1)
    return cv2.transform(np.ascontiguousarray(rgb), matrix)


def noisy_depth(depth: np.ndarray, aug: Augmentation, rng: np.random.Generator) -> np.ndarray:
    """Adds Gaussian noise (metres) to valid depth and drops a fraction of it to holes (0)."""
    if aug.depth_noise_std == 0.0 and aug.depth_dropout == 0.0:
        return depth
    valid = depth > 0
    noise = rng.standard_normal(size=depth.shape, dtype=np.float32) * np.float32(
        aug.depth_noise_std
    )
    drop = rng.random(size=depth.shape, dtype=np.float32) < aug.depth_dropout
    out = np.where(valid, np.maximum(depth + noise, 1e-4), 0.0)
    return np.where(drop, 0.0, out).astype(np.float32)
