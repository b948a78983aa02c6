"""What the public-format readers share: image/depth decoding, bad-input policies, a base Source.

:class:`FolderSource` is the base of the three folder readers (Cornell, Jacquard, YOLO-OBB): it
checks the split, the policies and the folder, lists files, selects the split's images and reads
depth under the source's policy, so each reader only says where its files are and how to parse them.

Every function raises :class:`~data_pipeline.sample.SampleError` naming the
file and the problem; nothing here returns a silently wrong array.

Policies (constructor arguments of every Source, set from ``config.data``):

* ``nan_depth``: ``"zero"`` turns NaN/inf depth pixels into holes (0 m, the
  sample convention), ``"error"`` raises.
* ``degenerate``: a grasp rectangle with non-finite corners or zero size is
  ``"error"`` (raise, naming the label file) or ``"skip"`` (dropped, counted
  and logged with the file name).
"""

from __future__ import annotations

import glob
import os
from typing import Any

import cv2
import numpy as np
import tifffile
from absl import logging

from data_pipeline.formats import splits
from data_pipeline.sample import Sample, SampleError

NAN_DEPTH_POLICIES = ("zero", "error")
DEGENERATE_POLICIES = ("error", "skip")
MM = 1e-3  # metres per millimetre: the unit of integer depth images (16-bit PNG / TIFF)
INDEX_TO_CORNER = 0.5
"""Cornell and Jacquard give pixel *indices* (pixel i spans [i - 0.5, i + 0.5]);
jgrasp.core.geometry puts pixel i's centre at i + 0.5. Label x/y get this offset."""


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value


def require_file(path: str, what: str) -> str:
    if not os.path.isfile(path):
        raise SampleError(f"{path}: {what} file is missing")
    return path


def read_rgb(path: str) -> np.ndarray:
    """A colour image file -> ``[H, W, 3] uint8`` RGB. 8-bit, exactly 3 channels."""
    require_file(path, "image")
    image = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise SampleError(
            f"{path}: cannot decode the image (corrupt, truncated or not an image file)"
        )
    channels = 1 if image.ndim == 2 else image.shape[2]
    if channels != 3:
        raise SampleError(
            f"{path}: expected a 3-channel colour image, got {channels} channel(s) {image.shape}"
        )
    if image.dtype != np.uint8:
        raise SampleError(f"{path}: expected an 8-bit colour image, got {image.dtype}")
    return np.ascontiguousarray(image[..., ::-1])  # OpenCV decodes BGR


def read_depth(path: str, nan_depth: str) -> np.ndarray:
    """A depth image file -> ``[H, W] float32`` metres, holes 0.

    Units by file type: float TIFF = metres (Jacquard, ggcnn's Cornell
    ``pcdNNNNd.tiff``); 16-bit PNG or integer TIFF = millimetres.
    """
    require_file(path, "depth")
    ext = os.path.splitext(path)[1].lower()
    if ext in (".tif", ".tiff"):
        try:
            raw = tifffile.imread(path)
        except Exception as e:
            raise SampleError(
                f"{path}: cannot read the depth TIFF ({type(e).__name__}: {e})"
            ) from e
        if raw.size == 0:  # tifffile warns and returns an empty array for a broken page table
            raise SampleError(
                f"{path}: cannot read the depth TIFF (no image data: corrupt or truncated?)"
            )
    else:
        raw = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise SampleError(f"{path}: cannot decode the depth image (corrupt or truncated?)")
    raw = np.asarray(raw)
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[..., 0]
    if raw.ndim != 2:
        raise SampleError(f"{path}: depth must be a single-channel image, got shape {raw.shape}")
    if raw.dtype.kind == "f":
        depth = raw.astype(np.float32)
    elif raw.dtype in (np.uint16, np.int32, np.uint32):
        depth = (raw.astype(np.float64) * MM).astype(np.float32)
    else:
        raise SampleError(
            f"{path}: depth must be float metres or 16-bit millimetres, got {raw.dtype}"
        )
    return clean_depth(depth, nan_depth, path)


def clean_depth(depth: np.ndarray, nan_depth: str, source: str) -> np.ndarray:
    """Applies the ``nan_depth`` policy; negative depth is always an error."""
    bad = ~np.isfinite(depth)
    if bad.any():
        if nan_depth == "error":
            raise SampleError(
                f"{source}: depth has {int(bad.sum())} NaN/inf pixels "
                "(nan_depth='error'; 'zero' would treat them as holes)"
            )
        depth = np.where(bad, 0.0, depth).astype(np.float32)
    if (depth < 0).any():
        raise SampleError(f"{source}: depth has negative values (min {float(depth.min()):.4g} m)")
    return depth


def keep_valid_grasps(grasps: np.ndarray, degenerate: str, source: str) -> np.ndarray:
    """Boolean ``[N]`` of usable grasps under the ``degenerate`` policy.

    A grasp is degenerate when a value is non-finite or w or h is not positive
    (jgrasp.core.geometry.validate_grasps' rule).
    """
    g = np.asarray(grasps, np.float64).reshape(-1, 5)
    ok = np.isfinite(g).all(axis=1) & (np.nan_to_num(g[:, 2]) > 0) & (np.nan_to_num(g[:, 3]) > 0)
    if not ok.all():
        i = int(np.argmax(~ok))
        if degenerate == "error":
            raise SampleError(
                f"{source}: grasp rectangle {i} is degenerate (cx, cy, w, h, θ = {g[i].round(3)}); "
                "degenerate='skip' would drop it"
            )
        logging.warning(
            "%s: skipped %d degenerate grasp rectangle(s) of %d", source, int((~ok).sum()), len(g)
        )
    return ok


class FolderSource:
    """Base of the public-format Sources: random access over one split of a user folder.

    ``__init__`` checks ``split`` and the ``nan_depth`` / ``degenerate`` policies (ValueError
    naming the argument) and that ``root`` is a folder (FileNotFoundError naming it). A subclass
    calls it first, then fills ``self._items`` (a tuple of picklable per-image records, e.g. path
    prefixes; :meth:`_find_prefixes` and :meth:`_select` do the usual listing and split) and
    implements ``_load(item) -> Sample``. Only paths and options are stored, so instances pickle
    small for grain workers.
    """

    FORMAT = "dataset"
    """The format's name in error messages."""

    root: str
    split: str
    nan_depth: str
    degenerate: str
    _items: tuple[Any, ...]

    def __init__(self, root: str, split: str, *, nan_depth: str, degenerate: str):
        self.root = os.fspath(root)
        self.split = splits.check_split(split)
        self.nan_depth = check_choice("nan_depth", nan_depth, NAN_DEPTH_POLICIES)
        self.degenerate = check_choice("degenerate", degenerate, DEGENERATE_POLICIES)
        if not os.path.isdir(self.root):
            raise FileNotFoundError(f"{self.root}: {self.FORMAT} folder does not exist")

    def _find_prefixes(self, pattern: str, suffix: str) -> list[str]:
        """Files matching ``<root>/**/<pattern>`` (any nesting), ``suffix`` cut off, sorted."""
        paths = glob.glob(os.path.join(glob.escape(self.root), "**", pattern), recursive=True)
        return sorted(p[: -len(suffix)] for p in paths)

    def _select(self, items: list[Any], image_ids: list[str]) -> tuple[Any, ...]:
        """The ``items`` whose image id falls in this source's split (:func:`splits.select`)."""
        if not items:
            raise FileNotFoundError(f"{self.root}: no {type(self).__name__} images found")
        return tuple(items[i] for i in splits.select(image_ids, self.split))

    def _read_depth(self, path: str, height: int, width: int) -> np.ndarray:
        """:func:`read_depth` under this source's ``nan_depth``; SampleError unless it is H × W."""
        depth = read_depth(path, self.nan_depth)
        if depth.shape != (height, width):
            raise SampleError(f"{path}: depth is {depth.shape}, the colour image {(height, width)}")
        return depth

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, index) -> Sample:
        index = int(index)
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"{self!r}: index {index} out of range [0, {len(self)})")
        return self._load(self._items[index])

    def _load(self, item: Any) -> Sample:
        raise NotImplementedError

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(root={self.root!r}, split={self.split!r}, images={len(self)})"
        )
