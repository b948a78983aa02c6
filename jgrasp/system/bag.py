"""A ROS 2 bag (SQLite3 or MCAP storage) or a ROS 1 bag as a frame source, read with ``rosbags``.

Pure Python: no ROS installation. Three topics (configurable): RGB
(``sensor_msgs/msg/Image``, encodings ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``),
depth (``sensor_msgs/msg/Image``, ``16UC1`` / ``mono16`` = millimetres, ``32FC1``
= metres; 0 or NaN = no reading) and camera info (``sensor_msgs/msg/CameraInfo``,
its ``k`` is ``K``). An RGB and a depth image pair up when their header stamps
agree to within ``max_skew_s``; unpaired images are counted (``unpaired``) and
skipped. The camera-to-base extrinsics are not in the three topics: they come
from a camera file next to the bag (``camera.json`` / ``camera.yaml`` in the bag's
folder or its parent, as for :class:`~jgrasp.system.sources.FolderSource`,
whose ``K`` is used only until the first camera info arrives).

Frames are stamped with the runner's clock, like every source (the scheduler
compares them with it); the RGB header stamp (s) is kept as ``extras["stamp_s"]``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from jgrasp.core.errors import UserError
from jgrasp.system.frames import SensorFrame
from jgrasp.system.sources import read_camera_file

RGB_TOPIC = "/camera/color/image_raw"
DEPTH_TOPIC = "/camera/depth/image_rect_raw"
INFO_TOPIC = "/camera/color/camera_info"


class BagError(UserError):
    """A bag message this reader cannot turn into a frame (the message says which and why)."""


def _stamp(msg) -> float:
    return float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)


def decode_image(msg, where: str) -> np.ndarray:
    """``sensor_msgs/msg/Image`` -> ``[H, W, 3] uint8`` RGB or ``[H, W] float32`` depth (m)."""
    h, w, enc, step = int(msg.height), int(msg.width), str(msg.encoding).lower(), int(msg.step)
    data = np.frombuffer(np.asarray(msg.data, np.uint8).tobytes(), np.uint8)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}
    if data.size < h * step:
        raise BagError(
            f"{where}: {h} rows of {step} bytes expected, {data.size} bytes in the message"
        )
    rows = data[: h * step].reshape(h, step)
    if enc in channels:
        c = channels[enc]
        img = rows[:, : w * c].reshape(h, w, c)[..., :3]
        return np.ascontiguousarray(img[..., ::-1] if enc.startswith("bgr") else img)
    if enc in ("16uc1", "mono16", "32fc1"):
        kind = "<u2" if enc != "32fc1" else "<f4"
        itemsize = 2 if enc != "32fc1" else 4
        dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
        depth = rows[:, : w * itemsize].copy().view(dtype).reshape(h, w).astype(np.float32)
        if enc != "32fc1":
            depth = depth / 1000.0
        return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    raise BagError(
        f"{where}: image encoding {msg.encoding!r} is not one of rgb8, bgr8, rgba8, bgra8 "
        "(colour) or 16UC1, mono16, 32FC1 (depth)"
    )


def _camera_near(path: str) -> dict:
    here = os.path.dirname(os.path.abspath(path)) if os.path.isfile(path) else os.path.abspath(path)
    for folder in (here, os.path.dirname(here)):
        try:
            return read_camera_file(folder)
        except FileNotFoundError:
            continue
    raise FileNotFoundError(
        f"{path}: no camera.json / camera.yaml with T_base_cam in {here} or its parent "
        "(the bag's topics carry K, not the camera-to-base extrinsics)"
    )


class BagSource:
    """Paired RGB-D frames of a bag, in recorded order (see the module docstring)."""

    def __init__(
        self,
        path: str,
        *,
        rgb_topic: str = RGB_TOPIC,
        depth_topic: str = DEPTH_TOPIC,
        info_topic: str = INFO_TOPIC,
        max_skew_s: float = 0.02,
        source_id: str | None = None,
    ):
        if not os.path.exists(path):
            raise FileNotFoundError(
                f"{path}: no such bag (a rosbag2 folder, an .mcap or a .bag file)"
            )
        self.path, self.max_skew_s = path, float(max_skew_s)
        self.camera = _camera_near(path)
        self.source_id = source_id or self.camera["source_id"]
        self.topics = {"rgb": rgb_topic, "depth": depth_topic, "info": info_topic}
        bag = Path(path)
        if bag.is_file() and bag.suffix == ".mcap":
            bag = bag.parent  # rosbags opens a rosbag2 recording by its folder (metadata.yaml)
        self.reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        self.reader.open()
        present = {c.topic for c in self.reader.connections}
        missing = [t for k, t in self.topics.items() if k != "info" and t not in present]
        if missing:
            self.reader.close()
            raise BagError(
                f"{path}: topics {missing} are not in the bag (it has {sorted(present)})"
            )
        conns = [c for c in self.reader.connections if c.topic in self.topics.values()]
        self._messages = self.reader.messages(connections=conns)
        self.K = self.camera["K"]
        self.unpaired = 0
        self._pending = {"rgb": [], "depth": []}
        self._next_id = 0

    def _pair(self):
        """The oldest RGB/depth pair within ``max_skew_s`` as ``(t, rgb, depth)``, or None.

        Images that can no longer pair are dropped (and counted in ``unpaired``).
        """
        rgbs, depths = self._pending["rgb"], self._pending["depth"]
        while rgbs and depths:
            (tr, r), (td, d) = rgbs[0], depths[0]
            if abs(tr - td) <= self.max_skew_s:
                rgbs.pop(0)
                depths.pop(0)
                return tr, r, d
            (rgbs if tr < td else depths).pop(0)
            self.unpaired += 1
        return None

    def read(self, now: float) -> SensorFrame | None:
        for conn, _, raw in self._messages:
            msg = self.reader.deserialize(raw, conn.msgtype)
            where = f"{self.path} {conn.topic} @ {_stamp(msg):.6f} s"
            if conn.topic == self.topics["info"]:
                K = np.asarray(msg.k, np.float64).reshape(3, 3)
                if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
                    raise BagError(
                        f"{where}: camera info k = {K.ravel().tolist()} is not a pinhole K"
                    )
                self.K = K
                continue
            kind = "rgb" if conn.topic == self.topics["rgb"] else "depth"
            self._pending[kind].append((_stamp(msg), decode_image(msg, where)))
            pair = self._pair()
            if pair is not None:
                t, rgb, depth = pair
                k = self._next_id
                self._next_id += 1
                return SensorFrame(
                    rgb=rgb,
                    depth=depth,
                    K=self.K,
                    T_base_cam=self.camera["T_base_cam"],
                    timestamp=float(now),
                    frame_id=k,
                    source_id=self.source_id,
                    name=f"{self.path} frame {k} @ {t:.6f} s",
                    extras={"stamp_s": t},
                )
        self.unpaired += len(self._pending["rgb"]) + len(self._pending["depth"])
        self._pending = {"rgb": [], "depth": []}
        return None

    def close(self) -> None:
        if self.reader is not None:
            self.reader.close()
            self.reader = None
