"""What ``jgrasp predict --input PATH`` reads: an image, a folder of images, or a dataset split.

An image's depth is found beside it by name (first match wins)::

    <dir>/<stem>_depth.{png,tiff,tif,npy}  foo.png -> foo_depth.png
    <dir>/<base>_depth.*                    foo_rgb.png / foo_color.png -> foo_depth.*
    .../depth/<stem>.{png,tiff,tif,npy}     YOLO-OBB layout: .../images/foo.png -> .../depth/foo.png
    <dir>/<stem>.{npy,tiff,tif}             foo.png -> foo.npy (not for a TIFF image itself)

Units by file type (data_pipeline.formats.common.read_depth): 16-bit PNG or integer
TIFF = millimetres, float TIFF = metres, ``.npy`` = float metres. A folder is every
image file in it (or in its ``images/`` subfolder, recursively) that is not some other
image's depth. With ``split`` PATH is a dataset folder in ``config.data.format``
(native, Cornell, Jacquard, YOLO-OBB) read by the loaders.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator

import ml_collections
import numpy as np

from data_pipeline.formats import common, sources
from data_pipeline.sample import SampleError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
DEPTH_EXTENSIONS = (".png", ".tiff", ".tif", ".npy")
_COLOUR_SUFFIXES = ("_rgb", "_RGB", "_color", "_colour")


@dataclasses.dataclass(frozen=True)
class Observation:
    """One input: ``rgb [H, W, 3] uint8``, ``depth [H, W] float32`` metres or ``None``, id, file."""

    image_id: str
    rgb: np.ndarray
    depth: np.ndarray | None
    source: str
    depth_source: str = ""


def depth_path_for(image_path: str) -> str | None:
    """The depth file beside ``image_path`` by the naming rules above, or ``None``."""
    folder, name = os.path.split(os.path.abspath(image_path))
    stem, ext = os.path.splitext(name)
    bases = [stem] + [
        stem[: -len(s)] for s in _COLOUR_SUFFIXES if stem.endswith(s) and len(stem) > len(s)
    ]
    candidates = [os.path.join(folder, f"{b}_depth{e}") for b in bases for e in DEPTH_EXTENSIONS]
    marker = f"{os.sep}images{os.sep}"
    if marker in os.path.abspath(image_path):
        sibling = os.path.splitext(
            f"{os.sep}depth{os.sep}".join(os.path.abspath(image_path).rsplit(marker, 1))
        )[0]
        candidates += [sibling + e for e in DEPTH_EXTENSIONS]
    candidates += [
        os.path.join(folder, stem + e) for e in (".npy", ".tiff", ".tif") if e != ext.lower()
    ]
    return next((c for c in candidates if os.path.isfile(c)), None)


def read_depth(path: str) -> np.ndarray:
    """A depth file -> ``[H, W] float32`` metres, holes 0 (NaN -> hole); errors name the file."""
    if os.path.splitext(path)[1].lower() != ".npy":
        return common.read_depth(path, "zero")
    try:
        depth = np.load(path)
    except (OSError, ValueError) as e:
        raise SampleError(f"{path}: cannot read the depth array ({e})") from e
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2 or depth.dtype.kind != "f":
        raise SampleError(
            f"{path}: depth .npy must be a float [H, W] array in metres, got {depth.dtype} "
            f"{depth.shape}"
        )
    return common.clean_depth(depth.astype(np.float32), "zero", path)


def read_observation(image_path: str, want_depth: bool = True) -> Observation:
    """An image file and (``want_depth``) its depth file, checked to match."""
    rgb = common.read_rgb(image_path)
    depth, depth_source = None, ""
    if want_depth:
        depth_source = depth_path_for(image_path) or ""
        if depth_source:
            depth = read_depth(depth_source)
            if depth.shape != rgb.shape[:2]:
                raise SampleError(
                    f"{depth_source}: depth is {depth.shape}, its image {image_path} "
                    f"{rgb.shape[:2]}: they must match"
                )
    return Observation(
        os.path.splitext(os.path.basename(image_path))[0], rgb, depth, image_path, depth_source
    )


def list_images(folder: str) -> list[str]:
    """The image files of a folder (see the module docstring), sorted."""
    images_dir = os.path.join(folder, "images")
    if os.path.isdir(images_dir):
        paths = [os.path.join(d, f) for d, _, files in os.walk(images_dir) for f in files]
    else:
        paths = [os.path.join(folder, f) for f in os.listdir(folder)]
    paths = sorted(
        p for p in paths if os.path.isfile(p) and os.path.splitext(p)[1].lower() in IMAGE_EXTENSIONS
    )
    depths = {os.path.abspath(d) for d in map(depth_path_for, paths) if d}
    return [
        p
        for p in paths
        if os.path.abspath(p) not in depths
        and not os.path.splitext(os.path.basename(p))[0].endswith("_depth")
    ]


def count(
    path: str, data_cfg: ml_collections.ConfigDict | None = None, split: str | None = None
) -> int:
    """How many observations :func:`observations` will yield."""
    if split:
        return len(_dataset_source(path, data_cfg, split))
    return len(list_images(path)) if os.path.isdir(path) else 1


def observations(
    path: str,
    *,
    want_depth: bool,
    data_cfg: ml_collections.ConfigDict | None = None,
    split: str | None = None,
) -> Iterator[Observation]:
    """The observations at ``path``, one at a time.

    ``path`` is an image, a folder of images, or with ``split`` a dataset folder.
    """
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such image or folder")
    if split:
        source = _dataset_source(path, data_cfg, split)
        for i in range(len(source)):
            s = source[i]
            depth = s["depth"] if want_depth and (np.asarray(s["depth"]) > 0).any() else None
            yield Observation(str(s["image_id"]), s["rgb"], depth, str(s.get("source", path)))
        return
    if os.path.isdir(path):
        paths = list_images(path)
        if not paths:
            raise FileNotFoundError(
                f"{path}: no images ({', '.join(IMAGE_EXTENSIONS)}) in this folder"
            )
        seen: dict[str, int] = {}
        for p in paths:
            obs = read_observation(p, want_depth)
            n = seen.get(obs.image_id, 0)
            seen[obs.image_id] = n + 1
            # Two files with one stem (foo.png, foo.jpg) keep distinct ids.
            yield obs if not n else dataclasses.replace(obs, image_id=os.path.basename(p))
        return
    yield read_observation(path, want_depth)


def _dataset_source(root: str, data_cfg: ml_collections.ConfigDict | None, split: str):
    if data_cfg is None:
        raise ValueError("reading a dataset split needs config.data (its format)")
    cfg = ml_collections.ConfigDict(data_cfg.to_dict())
    cfg.root = root
    return sources.make_source(cfg, split)
