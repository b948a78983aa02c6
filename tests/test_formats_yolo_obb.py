"""YOLO-OBB reader/exporter: hand-worked corners, native -> export -> read round trip, bad input."""

import logging
import pickle

import cv2
import ml_collections
import numpy as np
import pytest
import yaml

from data_pipeline import vocabulary
from data_pipeline.formats import native, splits, yolo_obb
from data_pipeline.sample import SampleError, make_sample
from jgrasp.core import geometry

H, W = 50, 100


def _folder(tmp_path, labels, *, names=("a", "b"), split="train", stem="img0", depth=None):
    (tmp_path / "images" / split).mkdir(parents=True, exist_ok=True)
    (tmp_path / "labels" / split).mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(tmp_path / "images" / split / f"{stem}.png"), np.full((H, W, 3), 77, np.uint8))
    if labels is not None:
        (tmp_path / "labels" / split / f"{stem}.txt").write_text(
            "".join(line + "\n" for line in labels)
        )
    if depth is not None:
        (tmp_path / "depth" / split).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tmp_path / "depth" / split / f"{stem}.png"), depth)
    (tmp_path / "data.yaml").write_text(yaml.safe_dump({"names": dict(enumerate(names))}))
    return tmp_path


# corners (10,10) (50,10) (50,20) (10,20) px on a 100 x 50 image
AXIS_ALIGNED = "1 0.1 0.2 0.5 0.2 0.5 0.4 0.1 0.4"


def test_hand_worked_label(tmp_path):
    s = yolo_obb.YoloObbSource(_folder(tmp_path, [AXIS_ALIGNED]), "train")[0]
    # edge p0->p1 (along +x, 40 px) is the closing direction: θ = 0, w = 40, jaw h = 10
    np.testing.assert_allclose(s["grasps"], [[30, 15, 40, 10, 0]], atol=1e-5)
    assert s["grasp_class"].tolist() == [1] and s["source"].endswith("labels/train/img0.txt")
    g = yolo_obb.YoloObbSource(tmp_path, "train", jaw_edge_first=True)[0]["grasps"]
    np.testing.assert_allclose(g[:, :4], [[30, 15, 10, 40]], atol=1e-5)
    assert geometry.angle_difference(g[0, 4], np.pi / 2) < 1e-6  # ±π/2: the same grasp


def test_depth_png_is_millimetres(tmp_path):
    depth = np.full((H, W), 834, np.uint16)
    depth[0, 0] = 0
    s = yolo_obb.YoloObbSource(_folder(tmp_path, [AXIS_ALIGNED], depth=depth), "train")[0]
    assert s["depth"][1, 1] == pytest.approx(0.834) and s["depth"][0, 0] == 0


def _native_samples():
    rng = np.random.default_rng(0)
    out = []
    for k in range(4):
        grasps = np.array(
            [[20 + 5 * k, 18, 14, 5, 0.4 - k], [60, 30, 20, 8, 1.4 + 0.05 * k]], np.float32
        )
        depth = rng.uniform(0.4, 1.1, (H, W)).astype(np.float32)
        out.append(
            make_sample(
                image_id=f"scene/{k:03d}",
                source=f"gen{k}",
                rgb=rng.integers(0, 256, (H, W, 3), np.uint8),
                depth=depth,
                grasps=grasps,
                grasp_class=np.array([k % 5, 4]),
                grasp_quality=np.array([1.0, 0.9 if k else 0.1]),
            )
        )
    return out


def test_native_export_read_round_trip(tmp_path):
    root = tmp_path / "ds"
    samples = _native_samples()
    native.write_shard(native.shard_path(root, "train", 0), samples[:3])
    native.write_shard(native.shard_path(root, "test", 0), samples[3:])
    native.write_manifest(root, {"name": "t"})
    config = ml_collections.ConfigDict({"data": {"root": str(root)}})
    out = yolo_obb.export_dataset_for_config(config)
    assert out == str(root) + "_yolo_obb"
    with pytest.raises(FileExistsError, match="not empty"):
        yolo_obb.export_dataset_for_config(config)
    data = yaml.safe_load(open(f"{out}/data.yaml"))
    assert data["names"] == dict(enumerate(vocabulary.PART_CLASSES)) and "val" not in data
    stored = {s: native.NativeSource(root, s) for s in ("train", "test")}
    for split, src in stored.items():
        back = yolo_obb.YoloObbSource(out, split)
        assert len(back) == len(src)
        for i in range(len(src)):
            ref, got = src[i], back[i]
            assert got["image_id"] == ref["image_id"].replace("/", "_")
            np.testing.assert_array_equal(got["rgb"], ref["rgb"])
            keep = ref["grasp_quality"] >= 0.5  # the failed grasp of scene 0 is not exported
            want = ref["grasps"][keep]
            np.testing.assert_allclose(
                got["grasps"][:, :4], want[:, :4], atol=2e-3
            )  # 6-decimal labels
            assert geometry.angle_difference(got["grasps"][:, 4], want[:, 4]).max() < 1e-4
            np.testing.assert_array_equal(got["grasp_class"], ref["grasp_class"][keep])
            assert np.abs(got["depth"] - ref["depth"]).max() <= 0.5e-3 + 1e-6  # mm PNG


def test_export_clips_outside_corners():
    lines, clipped = yolo_obb.label_lines(
        np.array([[2, 25, 20, 6, 0.0], [50, 25, 10, 4, 0.3]]), np.array([0, 1]), W, H
    )
    assert clipped == 1 and lines[0].split()[1] == "0.000000" and lines[1].startswith("1 ")


@pytest.mark.parametrize(
    "labels, msg",
    [
        (["1 0.1 0.2 0.5"], r"img0\.txt:1: expected 'class x1 y1"),
        (
            [AXIS_ALIGNED, "7 0.1 0.2 0.5 0.2 0.5 0.4 0.1 0.4"],
            r"img0\.txt:2: class 7 not in data.yaml's 2 names",
        ),
        (["0 0.1 0.2 0.1 0.2 0.1 0.2 0.1 0.2"], r"img0\.txt: grasp rectangle 0 is degenerate"),
        (
            None,
            r"img0\.txt: label file for .*img0\.png is missing "
            r"\(set config\.data\.missing_labels='empty'",
        ),
        # Pixel coordinates, or corners far outside the image, are not normalised labels.
        (
            ["1 10 20 50 20 50 40 10 40"],
            r"img0\.txt:1: coordinate 10 is outside \[0, 1\]: .* not pixels",
        ),
        (
            [AXIS_ALIGNED, "1 0.1 0.2 1.5 0.2 1.5 0.4 0.1 0.4"],
            r"img0\.txt:2: coordinate 1\.5 is outside",
        ),
    ],
)
def test_bad_labels(tmp_path, labels, msg):
    _folder(tmp_path, labels)
    with pytest.raises(SampleError, match=msg):
        yolo_obb.YoloObbSource(tmp_path, "train")[0]


def test_missing_label_empty_policy_and_degenerate_skip(tmp_path, caplog):
    from data_pipeline import config as data_config
    from data_pipeline.formats import sources

    _folder(tmp_path, None)
    assert len(yolo_obb.YoloObbSource(tmp_path, "train", missing_labels="empty")[0]["grasps"]) == 0
    data_cfg = data_config.default()  # the config field the error message names
    data_cfg.update(format="yolo_obb", root=str(tmp_path), missing_labels="empty")
    assert len(sources.make_source(data_cfg, "train")[0]["grasps"]) == 0
    # Corners just past the image edge (within the tolerance) still read.
    _folder(tmp_path, ["1 -0.005 0.2 0.5 0.2 0.5 0.4 -0.005 0.4"])
    assert yolo_obb.YoloObbSource(tmp_path, "train")[0]["grasps"].shape == (1, 5)
    _folder(tmp_path, [AXIS_ALIGNED, "0 0.1 0.2 0.1 0.2 0.1 0.2 0.1 0.2"])
    with caplog.at_level(logging.WARNING):
        assert len(yolo_obb.YoloObbSource(tmp_path, "train", degenerate="skip")[0]["grasps"]) == 1
    assert "img0.txt: skipped 1" in caplog.text


def test_corrupt_image_and_depth(tmp_path):
    _folder(tmp_path, [AXIS_ALIGNED], depth=np.full((H, W), 500, np.uint16))
    cv2.imwrite(str(tmp_path / "depth/train/img0.png"), np.full((H, W, 3), 5, np.uint8))
    with pytest.raises(SampleError, match=r"img0\.png: depth must be a single-channel"):
        yolo_obb.YoloObbSource(tmp_path, "train")[0]
    img = tmp_path / "images/train/img0.png"
    img.write_bytes(img.read_bytes()[:50])
    with pytest.raises(SampleError, match=r"images/train/img0\.png: cannot decode"):
        yolo_obb.YoloObbSource(tmp_path, "train")[0]


def test_flat_folder_uses_hash_split_and_yaml_dirs(tmp_path):
    for k in range(12):
        _folder(tmp_path, [AXIS_ALIGNED], split="", stem=f"im{k}", names=["x", "y"])
    parts = {s: yolo_obb.YoloObbSource(tmp_path, s) for s in splits.SPLITS}
    assert sum(map(len, parts.values())) == 12
    assert all(
        splits.split_of(parts["val"][i]["image_id"]) == "val" for i in range(len(parts["val"]))
    )
    (tmp_path / "data.yaml").write_text(
        yaml.safe_dump({"path": ".", "train": "images", "names": ["x", "y"]})
    )
    assert len(yolo_obb.YoloObbSource(tmp_path, "train")) == 12
    src = pickle.loads(pickle.dumps(yolo_obb.YoloObbSource(tmp_path, "all")))
    assert len(src) == 12 and src[0]["grasps"].shape == (1, 5)
    (tmp_path / "data.yaml").write_text(yaml.safe_dump({"val": "nope", "names": ["x"]}))
    with pytest.raises(FileNotFoundError, match="val folder .*nope does not exist"):
        yolo_obb.YoloObbSource(tmp_path, "val")


def test_data_yaml_problems(tmp_path):
    with pytest.raises(FileNotFoundError, match="data.yaml"):
        yolo_obb.YoloObbSource(tmp_path, "train")
    (tmp_path / "data.yaml").write_text("names: {0: a, 2: b}\n")
    with pytest.raises(ValueError, match="0..1"):
        yolo_obb.read_class_names(str(tmp_path))
