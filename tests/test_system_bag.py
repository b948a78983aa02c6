"""ROS 2 bag source: a bag written here with ``rosbags`` itself, read back through the runner."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from jgrasp.system import bag as bag_lib
from jgrasp.system import config as system_config
from jgrasp.system import runner
from tests.helpers import system_standin as st

GRASP = (40.0, 24.0, 8.0, 4.0, 0.3)
TS = get_typestore(Stores.ROS2_HUMBLE)


def _header(t: float, frame: str):
    Time = TS.types["builtin_interfaces/msg/Time"]
    Header = TS.types["std_msgs/msg/Header"]
    return Header(stamp=Time(sec=int(t), nanosec=int(round((t % 1) * 1e9))), frame_id=frame)


def _image(t, arr: np.ndarray, encoding: str):
    Image = TS.types["sensor_msgs/msg/Image"]
    h, w = arr.shape[:2]
    data = np.ascontiguousarray(arr).view(np.uint8).reshape(-1)
    return Image(
        header=_header(t, "cam"),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=data.size // h,
        data=data,
    )


def _info(t, K):
    CameraInfo = TS.types["sensor_msgs/msg/CameraInfo"]
    Roi = TS.types["sensor_msgs/msg/RegionOfInterest"]
    P = np.zeros((3, 4))
    P[:, :3] = K
    return CameraInfo(
        header=_header(t, "cam"),
        height=st.SIZE,
        width=st.SIZE,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=K.reshape(-1),
        r=np.eye(3).reshape(-1),
        p=P.reshape(-1),
        binning_x=0,
        binning_y=0,
        roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )


def _write_bag(folder, storage, n=5, depth_encoding="16UC1", hole_frame=None, lone_rgb=True):
    """``n`` RGB-D pairs of the flat table (1 ms skew between RGB and depth stamps), camera info
    first, one RGB image without depth; ``camera.json`` (extrinsics; a wrong K the bag's info must
    override)."""
    K, T = st.camera()
    folder.mkdir()
    (folder / "camera.json").write_text(
        json.dumps({"K": (2 * K).tolist(), "T_base_cam": T.tolist()})
    )
    path = folder / "rec"
    rng = np.random.default_rng(0)
    with Writer(path, version=9, storage_plugin=storage) as w:
        topics = {}
        for key, topic, typ in (
            ("info", bag_lib.INFO_TOPIC, "sensor_msgs/msg/CameraInfo"),
            ("rgb", bag_lib.RGB_TOPIC, "sensor_msgs/msg/Image"),
            ("depth", bag_lib.DEPTH_TOPIC, "sensor_msgs/msg/Image"),
        ):
            topics[key] = w.add_connection(topic, typ, typestore=TS)

        def put(key, t, msg):
            w.write(topics[key], int(t * 1e9), TS.serialize_cdr(msg, topics[key].msgtype))

        put("info", 10.0, _info(10.0, K))
        for k in range(n):
            t = 10.1 + 0.1 * k
            rgb = rng.integers(0, 255, (st.SIZE, st.SIZE, 3), dtype=np.uint8)
            depth_m = np.full((st.SIZE, st.SIZE), st.HEIGHT_M, np.float32)
            if k == hole_frame:
                depth_m[20:29, 36:45] = 0.0
            depth = (
                np.round(depth_m * 1000).astype(np.uint16) if depth_encoding == "16UC1" else depth_m
            )
            put("rgb", t, _image(t, rgb, "rgb8"))
            put("depth", t + 0.001, _image(t + 0.001, depth, depth_encoding))
        if lone_rgb:
            t = 10.1 + 0.1 * n
            put("rgb", t, _image(t, np.zeros((st.SIZE, st.SIZE, 3), np.uint8), "rgb8"))
    return path


@pytest.mark.parametrize(
    "storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP], ids=["sqlite3", "mcap"]
)
def test_bag_frames_through_the_runner(tmp_path, storage):
    path = _write_bag(tmp_path / "bag", storage)
    src = bag_lib.BagSource(str(path))
    res = runner.run(
        src,
        st.FixedPredictor([GRASP], [1], [0.9]),
        system_config.get_config(),
        str(tmp_path / "out"),
        progress=False,
    )
    assert res.summary["frames_read"] == res.summary["frames_processed"] == 5
    assert src.unpaired == 1  # the lone RGB image
    assert len(res.packets) == 1
    # K from the bag's camera info (the camera file's K, twice as large, would halve the offsets).
    np.testing.assert_allclose(res.packets[0].position, st.pixel_to_table(*GRASP[:2]), atol=1e-6)


def test_bag_depth_units_and_holes(tmp_path):
    path = _write_bag(
        tmp_path / "bag",
        StoragePlugin.SQLITE3,
        n=3,
        depth_encoding="32FC1",
        hole_frame=1,
        lone_rgb=False,
    )
    src = bag_lib.BagSource(str(path))
    frames = [src.read(float(k)) for k in range(3)]
    assert src.read(3.0) is None and src.unpaired == 0
    assert [f.frame_id for f in frames] == [0, 1, 2]
    assert frames[0].depth[10, 10] == pytest.approx(st.HEIGHT_M)
    assert frames[1].depth[24, 40] == 0.0 and frames[1].rgb.dtype == np.uint8
    assert frames[2].extras["stamp_s"] == pytest.approx(10.3)
    src.close()


def test_bag_errors_name_the_problem(tmp_path):
    path = _write_bag(tmp_path / "bag", StoragePlugin.SQLITE3, n=1)
    with pytest.raises(bag_lib.BagError, match="/camera/depth/other"):
        bag_lib.BagSource(str(path), depth_topic="/camera/depth/other")
    (tmp_path / "bag" / "camera.json").unlink()
    with pytest.raises(FileNotFoundError, match="T_base_cam"):
        bag_lib.BagSource(str(path))
    Image = TS.types["sensor_msgs/msg/Image"]
    msg = Image(
        header=_header(1.0, "cam"),
        height=2,
        width=2,
        encoding="yuv422",
        is_bigendian=0,
        step=4,
        data=np.zeros(8, np.uint8),
    )
    with pytest.raises(bag_lib.BagError, match="yuv422"):
        bag_lib.decode_image(msg, "here")
