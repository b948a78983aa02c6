"""Cornell grasp dataset reader (Jiang, Moseson, Saxena 2011; Lenz et al. 2015).

Folder layout (any nesting; files are found by ``**/pcd*cpos.txt``)::

    01/pcd0100r.png       RGB, 640 x 480
    01/pcd0100cpos.txt    positive grasp rectangles
    01/pcd0100cneg.txt    negative grasp rectangles (optional)
    01/pcd0100d.tiff      depth, float32 metres (optional; from ggcnn's generate_cornell_depth.py)
    01/pcd0100.txt        point cloud, PCD v0.7 ASCII (optional)

Rectangle files hold four ``x y`` lines per rectangle (pixel indices, x right,
y down). Rectangles with a NaN line exist in the release and are skipped.

Corner convention (verified, not taken from the README): the release README
says "the first two coordinates define the line representing the orientation
of the gripper plate", which reads as if edge p0→p1 were a jaw. The data say
otherwise: ggcnn's ``GraspRectangle`` (dougsm/ggcnn,
utils/dataset_processing/grasp.py) takes ``|p1 − p0|`` as the grasp *length*
"along the axis of the grasp" (the gripper opening it regresses as width) and
``|p2 − p1|`` as the jaw, and the CoSTAR authors, after plotting the files
(jhu-lcsr/costar_plan, cornell_grasp_dataset_writer.py, and their issue #446),
found p0→p1 to be the gap between the plates (varies, up to 149 px) and p1→p2
a plate (nearly constant). So edge 0→1 is the closing direction, our
``grasps_to_corners`` order: ``corners_to_grasps(..., jaw_edge_first=False)``.
θ is then the direction of p0→p1 in image axes (y down), which is ggcnn's
angle with the sign flipped (ggcnn measures anticlockwise on screen).

Depth (``depth=``): ``"tiff"`` reads ``pcdNNNNd.tiff`` (float metres, ggcnn's
convention); ``"pcd"`` builds it from the point cloud like ggcnn's
``DepthImage.from_pcd``: the PCD's x y z are millimetres in the robot-base
frame, a point's pixel is ``index = row * 640 + col`` (0-based), and its
depth is the Euclidean norm ``sqrt(x² + y² + z²) / 1000`` metres (the range
from the base-frame origin, *not* a camera z: the release gives no camera
pose). Pixels without a point are holes (0); unlike ggcnn we do not inpaint.
``"auto"`` takes the TIFF if present, else the PCD, else no depth (zeros);
``"none"`` never reads depth.

Negatives: ``include_negatives=True`` adds the ``cneg`` rectangles with
``grasp_quality = 0``; by default they are ignored (positives only, as in
the usual Cornell protocol).

No intrinsics ship with the dataset: ``K`` is make_sample's default.
"""

from __future__ import annotations

import os

import numpy as np

from data_pipeline.formats import common
from data_pipeline.sample import Sample, SampleError, make_sample, rasterize_grasps
from jgrasp.core import geometry

DEPTH_CHOICES = ("auto", "tiff", "pcd", "none")


def read_rectangles(path: str) -> np.ndarray:
    """A ``cpos``/``cneg`` file -> corners ``[N, 4, 2]`` (x, y) pixel indices, NaN ones dropped."""
    common.require_file(path, "grasp rectangle")
    with open(path, encoding="utf-8") as f:
        lines = [(lineno, ln.split()) for lineno, ln in enumerate(f, 1) if ln.strip()]
    for lineno, fields in lines:
        try:
            if len(fields) != 2:
                raise ValueError(f"{len(fields)} fields")
            [float(v) for v in fields]
        except ValueError as e:
            raise SampleError(f"{path}:{lineno}: expected two numbers 'x y' ({e})") from e
    if len(lines) % 4:
        raise SampleError(
            f"{path}: {len(lines)} coordinate lines, not a multiple of 4 "
            f"(four corners per rectangle)"
        )
    points = np.array([[float(v) for v in ln] for _, ln in lines], np.float64).reshape(-1, 4, 2)
    return points[np.isfinite(points).all(axis=(1, 2))]


def rectangles_to_grasps(corners: np.ndarray) -> np.ndarray:
    """Cornell corners ``[N, 4, 2]`` (pixel indices) -> grasps ``[N, 5]`` in jgrasp's convention."""
    return geometry.corners_to_grasps(corners + common.INDEX_TO_CORNER, jaw_edge_first=False)


def read_pcd_depth(path: str, height: int, width: int) -> np.ndarray:
    """Cornell PCD (ASCII) -> ``[H, W] float32`` metres.

    Each pixel holds ``‖(x, y, z)‖ / 1000`` of its point, 0 where there is no point.
    """
    common.require_file(path, "point cloud")
    with open(path, encoding="utf-8") as f:
        fields = None
        for line in f:
            key, *rest = line.split() or [""]
            if key == "FIELDS":
                fields = rest
            elif key == "DATA":
                if rest != ["ascii"]:
                    raise SampleError(
                        f"{path}: only ASCII PCD files are supported, got DATA {' '.join(rest)}"
                    )
                break
        else:
            raise SampleError(f"{path}: no 'DATA ascii' line: not a PCD file")
        if fields is None or not {"x", "y", "z", "index"} <= set(fields):
            raise SampleError(f"{path}: PCD FIELDS must include x y z index, got {fields}")
        try:
            values = np.array(f.read().split(), np.float64).reshape(-1, len(fields))
        except ValueError as e:
            raise SampleError(
                f"{path}: PCD data block is not a table of {len(fields)} numbers ({e})"
            ) from e
    xyz = values[:, [fields.index("x"), fields.index("y"), fields.index("z")]]
    index = values[:, fields.index("index")].astype(np.int64)
    if len(index) and (index.min() < 0 or index.max() >= height * width):
        raise SampleError(f"{path}: pixel index {index.max()} outside the {width}x{height} image")
    depth = np.zeros(height * width, np.float32)
    rng = np.linalg.norm(xyz, axis=1) * common.MM
    good = np.isfinite(rng)
    depth[index[good]] = rng[good]
    return depth.reshape(height, width)


class CornellSource(common.FolderSource):
    """One split of a Cornell folder as sample dicts (split by ``splits.split_of(image_id)``)."""

    FORMAT = "Cornell"

    def __init__(
        self,
        root: str,
        split: str = "train",
        *,
        depth: str = "auto",
        include_negatives: bool = False,
        nan_depth: str = "zero",
        degenerate: str = "error",
        class_id: int = 0,
    ):
        super().__init__(root, split, nan_depth=nan_depth, degenerate=degenerate)
        self.depth = common.check_choice("depth", depth, DEPTH_CHOICES)
        self.include_negatives = include_negatives
        self.class_id = int(class_id)
        prefixes = self._find_prefixes("pcd*cpos.txt", "cpos.txt")
        self._items = self._select(prefixes, [os.path.basename(p) for p in prefixes])

    def _load(self, prefix: str) -> Sample:
        image_id = os.path.basename(prefix)
        rgb = common.read_rgb(prefix + "r.png")
        h, w = rgb.shape[:2]
        cpos = prefix + "cpos.txt"
        corners = read_rectangles(cpos)
        quality = np.ones(len(corners), np.float32)
        if self.include_negatives and os.path.isfile(prefix + "cneg.txt"):
            neg = read_rectangles(prefix + "cneg.txt")
            corners = np.concatenate([corners, neg])
            quality = np.concatenate([quality, np.zeros(len(neg), np.float32)])
        grasps = rectangles_to_grasps(corners).reshape(-1, 5)
        keep = common.keep_valid_grasps(grasps, self.degenerate, cpos)
        grasps, n = grasps[keep], int(keep.sum())
        # Cornell shows one object per image: its rectangles are alternative grasps of that one
        # object (one evaluation target). It has no object masks: the union of the positive
        # rectangles stands in for the object (label 1) in the attention target.
        positive = quality[keep] > 0
        mask = (rasterize_grasps(grasps[positive], h, w) > 0).astype(np.int32)
        return make_sample(
            image_id=image_id,
            source=cpos,
            rgb=rgb,
            depth=self._depth(prefix, h, w),
            grasps=grasps,
            grasp_quality=quality[keep],
            grasp_class=np.full(n, self.class_id, np.int32),
            grasp_object=np.zeros(n, np.int32),
            object_class=np.array([self.class_id], np.int32),
            instance_mask=mask,
        )

    def _depth(self, prefix: str, h: int, w: int) -> np.ndarray | None:
        tiff, pcd = prefix + "d.tiff", prefix + ".txt"
        mode = self.depth
        if mode == "auto":
            mode = "tiff" if os.path.isfile(tiff) else "pcd" if os.path.isfile(pcd) else "none"
        if mode == "none":
            return None
        if mode == "tiff":
            return self._read_depth(tiff, h, w)
        return common.clean_depth(read_pcd_depth(pcd, h, w), self.nan_depth, pcd)  # made h × w
