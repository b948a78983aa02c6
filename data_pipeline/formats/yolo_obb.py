"""YOLO-OBB (Ultralytics oriented boxes, DOTA-style polygons): reader and exporter.

Folder layout::

    data.yaml                 names: [shaft, plate, ...] or {0: shaft, ...}; optional
                              path / train / val / test (image folders, Ultralytics style)
    images/{train,val,test}/  colour images (or a flat images/ folder: split by image-id hash)
    labels/{train,val,test}/  one <stem>.txt per image: lines "class x1 y1 x2 y2 x3 y3 x4 y4"
    depth/{train,val,test}/   optional <stem>.png (16-bit millimetres) or <stem>.tif[f]
                              (float metres)

Label paths follow the Ultralytics rule: the last ``/images/`` of an image
path becomes ``/labels/`` and the extension ``.txt``; depth likewise with
``/depth/``.

Coordinates are normalised by the image size: ``x_px = x · W``, ``y_px = y · H``
with 0 the left/top image *edge*, so they map to jgrasp's pixel-corner frame
with no half-pixel shift.

Corner order -> grasp: the polygon order carries the grasp's meaning, which
Ultralytics itself ignores (it fits a min-area rectangle). jgrasp writes the
corners in ``geometry.grasps_to_corners`` order: edge p0→p1 (and p2→p3) runs
along the closing direction (length = opening width ``w``), p1→p2 is a jaw
(length ``h``). The reader assumes the same (``jaw_edge_first=False``); pass
``jaw_edge_first=True`` for data whose first edge is a jaw.

Exporting (:func:`export_dataset_for_config`) writes images as PNG (lossless),
depth as 16-bit millimetre PNG (so the native format's 0.1 mm depth loses up to
0.5 mm), labels with 6 decimals (≤ 5e-7 · image side of error), classes from
``data_pipeline.vocabulary.PART_CLASSES``. Only grasps with
``grasp_quality >= min_quality`` are written (YOLO labels have no quality);
corners outside the image are clipped into [0, 1], as Ultralytics rejects
label files with coordinates outside it, and counted in the log.
"""

from __future__ import annotations

import os
import re

import cv2
import numpy as np
import yaml
from absl import logging
from tqdm import tqdm

from data_pipeline import vocabulary
from data_pipeline.formats import common, native, splits
from data_pipeline.sample import Sample, SampleError, make_sample
from jgrasp.core import geometry

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
DEPTH_EXTENSIONS = (".png", ".tiff", ".tif")
MISSING_LABEL_POLICIES = ("error", "empty")
DATA_YAML = "data.yaml"
# Normalised corners may lie this far outside [0, 1] (a grasp reaching past the image edge, as some
# exporters write them); pixel coordinates or another unit fail it for any label of a real image.
COORD_TOLERANCE = 0.01


# --------------------------------------------------------------------------- reading


def read_class_names(root: str) -> list[str]:
    """Class names from ``<root>/data.yaml`` (``names`` as a list or an ``{id: name}`` dict)."""
    data = _read_yaml(root)
    names = data.get("names")
    if isinstance(names, dict):
        ids = sorted(int(k) for k in names)
        if ids != list(range(len(ids))):
            raise ValueError(
                f"{os.path.join(root, DATA_YAML)}: names ids must be 0..{len(ids) - 1}, got {ids}"
            )
        return [str(names[k]) for k in sorted(names, key=int)]
    if isinstance(names, list) and names:
        return [str(n) for n in names]
    raise ValueError(
        f"{os.path.join(root, DATA_YAML)}: 'names' must be a non-empty list or dict, got {names!r}"
    )


def _read_yaml(root: str) -> dict:
    path = os.path.join(root, DATA_YAML)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: a YOLO-OBB folder needs a data.yaml with the class names")
    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f)
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: not valid YAML ({e})") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping, got {type(data).__name__}")
    return data


def sibling_path(image_path: str, folder: str, ext: str) -> str:
    """The Ultralytics rule: last ``/images/`` -> ``/<folder>/``, extension -> ``ext``."""
    sa, sb = f"{os.sep}images{os.sep}", f"{os.sep}{folder}{os.sep}"
    return os.path.splitext(sb.join(image_path.rsplit(sa, 1)))[0] + ext


def read_label_file(
    path: str, width: int, height: int, num_classes: int, jaw_edge_first: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """A label file -> ``(grasps [N, 5] px/rad, class ids [N] int32)``."""
    classes, polys = [], []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            parts = line.split()
            if not parts:
                continue
            try:
                if len(parts) != 9:
                    raise ValueError(f"{len(parts)} fields, expected 9")
                cls = int(parts[0])
                xy = np.array([float(v) for v in parts[1:]], np.float64).reshape(4, 2)
            except ValueError as e:
                raise SampleError(
                    f"{path}:{lineno}: expected 'class x1 y1 x2 y2 x3 y3 x4 y4' ({e})"
                ) from e
            if not 0 <= cls < num_classes:
                raise SampleError(
                    f"{path}:{lineno}: class {cls} not in data.yaml's {num_classes} names"
                )
            outside = (xy < -COORD_TOLERANCE) | (xy > 1 + COORD_TOLERANCE) | ~np.isfinite(xy)
            if outside.any():
                raise SampleError(
                    f"{path}:{lineno}: coordinate {xy[outside][0]:g} is outside [0, 1]: "
                    f"YOLO-OBB corners are normalised by the image size "
                    f"(x / width, y / height), not pixels"
                )
            classes.append(cls)
            polys.append(xy * (width, height))
    corners = np.array(polys, np.float64).reshape(-1, 4, 2)
    grasps = geometry.corners_to_grasps(corners, jaw_edge_first=jaw_edge_first).reshape(-1, 5)
    return grasps, np.array(classes, np.int32)


class YoloObbSource(common.FolderSource):
    """One split of a YOLO-OBB folder as sample dicts."""

    FORMAT = "YOLO-OBB"

    def __init__(
        self,
        root: str,
        split: str = "train",
        *,
        nan_depth: str = "zero",
        degenerate: str = "error",
        missing_labels: str = "error",
        jaw_edge_first: bool = False,
    ):
        super().__init__(root, split, nan_depth=nan_depth, degenerate=degenerate)
        self.missing_labels = common.check_choice(
            "missing_labels", missing_labels, MISSING_LABEL_POLICIES
        )
        self.jaw_edge_first = bool(jaw_edge_first)
        self.class_names = tuple(read_class_names(self.root))
        self._items = self._find_images(_read_yaml(self.root))

    def _find_images(self, data: dict) -> tuple[str, ...]:
        images_dir = os.path.join(self.root, "images")
        if self.split != splits.ALL and data.get(self.split):
            base = data.get("path") or self.root
            base = base if os.path.isabs(base) else os.path.join(self.root, base)
            dirs = data[self.split] if isinstance(data[self.split], list) else [data[self.split]]
            dirs = [
                d if os.path.isabs(d) else os.path.normpath(os.path.join(base, d)) for d in dirs
            ]
            for d in dirs:
                if not os.path.isdir(d):
                    raise FileNotFoundError(
                        f"{os.path.join(self.root, DATA_YAML)}: "
                        f"{self.split} folder {d} does not exist"
                    )
            return tuple(p for d in dirs for p in _list_images(d))
        if self.split != splits.ALL and os.path.isdir(os.path.join(images_dir, self.split)):
            return tuple(_list_images(os.path.join(images_dir, self.split)))
        paths = _list_images(images_dir)
        if not paths:
            raise FileNotFoundError(
                f"{images_dir}: no images ({', '.join(IMAGE_EXTENSIONS)}) found"
            )
        stems = [os.path.splitext(os.path.relpath(p, images_dir))[0] for p in paths]
        return self._select(paths, stems)

    def _load(self, image_path: str) -> Sample:
        rgb = common.read_rgb(image_path)
        h, w = rgb.shape[:2]
        label_path = sibling_path(image_path, "labels", ".txt")
        if os.path.isfile(label_path):
            grasps, classes = read_label_file(
                label_path, w, h, len(self.class_names), self.jaw_edge_first
            )
        elif self.missing_labels == "empty":  # Ultralytics' reading: a background image
            grasps, classes = np.zeros((0, 5)), np.zeros(0, np.int32)
        else:
            raise SampleError(
                f"{label_path}: label file for {image_path} is missing (set "
                "config.data.missing_labels='empty' to read such images as images without grasps)"
            )
        keep = common.keep_valid_grasps(grasps, self.degenerate, label_path)
        return make_sample(
            image_id=os.path.splitext(os.path.basename(image_path))[0],
            source=label_path,
            rgb=rgb,
            depth=self._depth(image_path, h, w),
            grasps=grasps[keep],
            grasp_class=classes[keep],
        )

    def _depth(self, image_path: str, h: int, w: int) -> np.ndarray | None:
        for ext in DEPTH_EXTENSIONS:
            path = sibling_path(image_path, "depth", ext)
            if os.path.isfile(path):
                return self._read_depth(path, h, w)
        return None


def _list_images(folder: str) -> list[str]:
    out = []
    for dirpath, _, files in os.walk(folder):
        out += [
            os.path.join(dirpath, f)
            for f in files
            if os.path.splitext(f)[1].lower() in IMAGE_EXTENSIONS
        ]
    return sorted(out)


# --------------------------------------------------------------------------- writing


def label_lines(
    grasps: np.ndarray, classes: np.ndarray, width: int, height: int
) -> tuple[list[str], int]:
    """Grasps ``[N, 5]`` -> ``(YOLO-OBB label lines, how many were clipped)``.

    Corners are written in ``geometry.grasps_to_corners`` order.
    """
    corners = geometry.grasps_to_corners(np.asarray(grasps, np.float64).reshape(-1, 5)) / (
        width,
        height,
    )
    clipped = int(((corners < 0) | (corners > 1)).any(axis=(1, 2)).sum())
    corners = np.clip(corners, 0.0, 1.0).reshape(-1, 8)
    lines = [
        f"{int(c)} " + " ".join(f"{v:.6f}" for v in xy)
        for c, xy in zip(classes, corners, strict=True)
    ]
    return lines, clipped


def write_sample(out: str, split: str, name: str, sample: Sample, min_quality: float = 0.5) -> int:
    """Writes one sample as ``images/<split>/<name>.png``, its label and depth.

    Returns how many of its grasps were clipped to the image.
    """
    h, w = sample["rgb"].shape[:2]
    keep = sample["grasp_quality"] >= min_quality
    lines, clipped = label_lines(sample["grasps"][keep], sample["grasp_class"][keep], w, h)
    paths = {k: os.path.join(out, k, split) for k in ("images", "labels", "depth")}
    for p in paths.values():
        os.makedirs(p, exist_ok=True)
    image_path = os.path.join(paths["images"], name + ".png")
    if not cv2.imwrite(image_path, np.ascontiguousarray(sample["rgb"][..., ::-1])):
        raise OSError(f"{image_path}: could not write the image")
    with open(os.path.join(paths["labels"], name + ".txt"), "w", encoding="utf-8") as f:
        f.write("".join(line + "\n" for line in lines))
    depth = sample["depth"]
    if depth.any():  # all-zero depth = no depth: the reader gives zeros without a file
        depth_mm = np.clip(np.round(depth.astype(np.float64) / common.MM), 0, 65535).astype(
            np.uint16
        )
        if not cv2.imwrite(os.path.join(paths["depth"], name + ".png"), depth_mm):
            raise OSError(f"{paths['depth']}/{name}.png: could not write the depth image")
    return clipped


def export_source(source, out: str, split: str, min_quality: float = 0.5) -> int:
    """Writes every sample of any Source to ``out`` as ``split``; returns the image count."""
    used: set[str] = set()
    clipped = 0
    for i in tqdm(range(len(source)), desc=f"YOLO-OBB {split}", unit="img"):
        sample = source[i]
        name = re.sub(r"[^A-Za-z0-9._-]+", "_", sample["image_id"]) or f"{i:06d}"
        if name in used:
            name = f"{name}_{i:06d}"
        used.add(name)
        clipped += write_sample(out, split, name, sample, min_quality)
    if clipped:
        logging.warning(
            "%s/%s: %d grasp rectangle(s) reached outside the image and were clipped",
            out,
            split,
            clipped,
        )
    return len(source)


def write_data_yaml(out: str, splits_written: list[str], names=vocabulary.PART_CLASSES) -> None:
    data = {"path": os.path.abspath(out), "names": dict(enumerate(names))}
    data.update({s: f"images/{s}" for s in splits_written})
    with open(os.path.join(out, DATA_YAML), "w", encoding="utf-8") as f:
        yaml.safe_dump(data, f, sort_keys=False)


def export_dataset_for_config(config, out: str | None = None) -> str:
    """Exports the native dataset at ``config.data.root`` to a YOLO-OBB folder; returns its path.

    ``out`` defaults to ``<root>_yolo_obb`` and must be empty or absent. Splits
    without shards are skipped.
    """
    root = os.fspath(config.data.root)
    native.read_manifest(root)  # the clear "make data" error if the dataset is missing
    out = out or root.rstrip("/\\") + "_yolo_obb"
    if os.path.isdir(out) and os.listdir(out):
        # Writing over an old export would mix its leftover images into the new splits.
        raise FileExistsError(
            f"{out}: already exists and is not empty; remove it or choose another --out"
        )
    written = []
    for split in splits.SPLITS:
        if not native.list_shards(root, split):
            logging.info("%s: no %s shards, split not exported", root, split)
            continue
        n = export_source(native.NativeSource(root, split), out, split)
        written.append(split)
        logging.info("%s: wrote %d %s images", out, n, split)
    os.makedirs(out, exist_ok=True)
    write_data_yaml(out, written)
    print(f"YOLO-OBB dataset written to {out} ({', '.join(written) or 'no splits'})")
    return out
