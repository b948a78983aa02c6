"""make_source dispatch and the shared split rule."""

import ml_collections
import numpy as np
import pytest

from data_pipeline.formats import cornell, jacquard, native, sources, splits, yolo_obb
from data_pipeline.sample import make_sample


def test_split_rule_is_stable_and_proportioned():
    ids = [f"img_{i}" for i in range(3000)]
    names = [splits.split_of(i) for i in ids]
    frac = {s: names.count(s) / len(ids) for s in splits.SPLITS}
    assert frac["train"] == pytest.approx(0.70, abs=0.03)
    assert frac["val"] == pytest.approx(0.15, abs=0.02) and frac["test"] == pytest.approx(
        0.15, abs=0.02
    )
    # pinned: a change of the hash or the order of the fractions would move images between splits
    assert [splits.split_of(k) for k in ("pcd0100", "img_0", "img_1", "img_2")] == [
        "train",
        "train",
        "test",
        "train",
    ]
    assert splits.hash_fraction("pcd0100") == pytest.approx(0.2674961500071266)
    picked = [splits.select(ids, s) for s in splits.SPLITS]
    assert sorted(sum(picked, [])) == list(range(len(ids)))
    with pytest.raises(ValueError, match="split must be one of"):
        splits.select(ids, "training")


def _cfg(fmt, root, **kw):
    return ml_collections.ConfigDict({"format": fmt, "root": str(root), "nan_depth": "zero", **kw})


def test_make_source_dispatch(tmp_path):
    s = make_sample(
        image_id="a",
        source="a",
        rgb=np.zeros((8, 8, 3), np.uint8),
        depth=None,
        grasps=np.array([[4, 4, 3, 2, 0.0]]),
    )
    native.write_shard(native.shard_path(tmp_path / "n", "train", 0), [s])
    native.write_manifest(tmp_path / "n", {})
    assert isinstance(
        sources.make_source(_cfg("native", tmp_path / "n"), "train"), native.NativeSource
    )
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "pcd0100cpos.txt").write_text("")
    src = sources.make_source(_cfg("cornell", tmp_path / "c", cornell_depth="pcd"), "all")
    assert isinstance(src, cornell.CornellSource) and src.depth == "pcd"
    (tmp_path / "j").mkdir()
    (tmp_path / "j" / "0_x_grasps.txt").write_text("")
    src = sources.make_source(_cfg("jacquard", tmp_path / "j", jacquard_depth="stereo"), "all")
    assert isinstance(src, jacquard.JacquardSource) and src.depth == "stereo"
    (tmp_path / "y" / "images").mkdir(parents=True)
    (tmp_path / "y" / "images" / "a.png").write_bytes(b"")
    (tmp_path / "y" / "data.yaml").write_text("names: [a]\n")
    assert isinstance(
        sources.make_source(_cfg("yolo_obb", tmp_path / "y"), "all"), yolo_obb.YoloObbSource
    )
    with pytest.raises(ValueError, match="config.data.format must be one of"):
        sources.make_source(_cfg("coco", tmp_path), "train")
    with pytest.raises(ValueError, match="nan_depth must be one of"):
        sources.make_source(_cfg("cornell", tmp_path / "c", nan_depth="ignore"), "all")


def test_preview_draws_jaws_across_the_closing_direction():
    from data_pipeline.formats import preview

    rgb = np.zeros((40, 60, 3), np.uint8)
    out = preview.draw_grasps(
        rgb, np.array([[30, 20, 30, 10, 0.0]])
    )  # closing along x, jaws vertical
    red = (out[..., 0] > 150) & (out[..., 1] < 100)
    green = (out[..., 1] > 150) & (out[..., 0] < 100)
    assert red[16:24, 14:16].any() and red[16:24, 44:46].any()  # jaws at x = 15 and 45
    assert green[14:16, 20:40].any() and not red[14:16, 25:35].any()  # opening sides at y = 15, 25
    sheet = preview.contact_sheet(
        [{"rgb": rgb, "grasps": np.zeros((0, 5)), "grasp_quality": np.zeros(0), "image_id": "x"}]
        * 3,
        count=3,
        columns=2,
        tile=32,
    )
    assert sheet.shape == (64, 64, 3)


def test_class_count_must_agree_with_the_data(tmp_path):
    """8 names in data.yaml and a config for 5 would train ids 5-7 as all-zero one-hot targets."""
    from jgrasp.core.errors import ConfigError

    (tmp_path / "data.yaml").write_text("names: [a, b, c, d, e, f, g, h]\n")
    with pytest.raises(
        ConfigError,
        match=r"config.data.num_classes = 5 but .*data.yaml names 8 classes: "
        r"set --config.data.num_classes=8",
    ):
        sources.check_num_classes(_cfg("yolo_obb", tmp_path, num_classes=5))
    sources.check_num_classes(_cfg("yolo_obb", tmp_path, num_classes=8))
    with pytest.raises(ConfigError, match="the synthetic part vocabulary"):
        sources.check_num_classes(_cfg("native", tmp_path, num_classes=3))
    sources.check_num_classes(_cfg("native", tmp_path, num_classes=5))
    sources.check_num_classes(_cfg("cornell", tmp_path, num_classes=5))  # no class names: any count
