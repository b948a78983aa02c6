"""The grain pipeline (data_pipeline.pipeline) on an in-memory source of painted rectangles."""

import copy
import os
import pickle

import grain
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
import pytest

from data_pipeline import augment, features, pipeline
from data_pipeline import config as data_config
from data_pipeline.formats import native
from data_pipeline.sample import SampleError
from data_pipeline.synth.rectangles import synthetic_samples
from jgrasp.core import geometry, grid
from jgrasp.core.errors import ConfigError

SIZE, BATCH, NUM = 64, 4, 10


@pytest.fixture(scope="module")
def samples():
    return synthetic_samples(NUM, 48, 64, seed=1)


def _config(**data_overrides):
    c = ml_collections.ConfigDict({"seed": 7})
    c.data = data_config.default()
    c.data.root = "/nonexistent-dataset"  # no grasp_prior.npy: uniform prior
    c.data.image_size = SIZE
    c.data.batch_size = BATCH
    c.data.max_grasps = 8
    for k, v in data_overrides.items():
        c.data[k] = v
    return c


def _take(it, n):
    return [next(it) for _ in range(n)]


def _assert_same_batches(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        for k in ("image", "gt_grasps", "index", "letterbox"):
            np.testing.assert_array_equal(x[k], y[k])
        for k in x["targets"]:
            np.testing.assert_array_equal(x["targets"][k], y["targets"][k])


@pytest.mark.parametrize("channels,c", [("full", 6), ("rgbd", 4), ("rgb", 3)])
def test_batch_layout_matches_the_contract(samples, channels, c):
    batch = next(
        pipeline.make_iterator(_config(channels=channels), "train", train=True, source=samples)
    )
    p, n = grid.num_locations(SIZE), 8
    expected = {
        "image": ((BATCH, SIZE, SIZE, c), np.float32),
        "gt_grasps": ((BATCH, n, 5), np.float32),
        "gt_class": ((BATCH, n), np.int32),
        "gt_object": ((BATCH, n), np.int32),
        "gt_valid": ((BATCH, n), np.bool_),
        "gt_visibility": ((BATCH, n), np.float32),
        "scenario": ((BATCH,), np.int32),
        "letterbox": ((BATCH, 3), np.float32),
        "index": ((BATCH,), np.int32),
        "valid": ((BATCH,), np.bool_),
    }
    assert set(batch) == set(expected) | {"targets"}
    for k, (shape, dtype) in expected.items():
        assert batch[k].shape == shape and batch[k].dtype == dtype, k
    t = batch["targets"]
    assert {k: (v.shape, v.dtype) for k, v in t.items()} == {
        "obj": ((BATCH, p), np.float32),
        "cls": ((BATCH, p), np.int32),
        "box": ((BATCH, p, 4), np.float32),
        "angle": ((BATCH, p, 2), np.float32),
        "objc": ((BATCH, p, 2), np.float32),
        "weight": ((BATCH, p), np.float32),
        "att": ((BATCH, p), np.float32),
    }
    assert batch["valid"].all() and np.isfinite(batch["image"]).all()
    assert (t["obj"].sum(1) > 0).all()  # every synthetic image has a grasp left after augmentation
    assert (batch["gt_grasps"][batch["gt_valid"]][:, :2] < SIZE).all()
    # gt_object follows its grasps through augmentation and dropping: the class and visibility
    # carried beside it must be those of the object it names (classes i % 5, random visibilities).
    assert (batch["gt_object"][~batch["gt_valid"]] == -1).all()
    for row in range(BATCH):
        s, ok = samples[batch["index"][row]], batch["gt_valid"][row]
        obj = batch["gt_object"][row][ok]
        assert len(obj) and (obj >= 0).all()
        np.testing.assert_array_equal(batch["gt_class"][row][ok], s["object_class"][obj])
        np.testing.assert_array_equal(batch["gt_visibility"][row][ok], s["object_visibility"][obj])


def test_eval_sees_every_image_once_unaugmented_and_maps_back(samples):
    cfg = _config()
    batches = list(pipeline.make_iterator(cfg, "test", train=False, source=samples))
    assert len(batches) == 3  # 10 images, batch 4: the last batch has 2 real rows
    index = np.concatenate([b["index"] for b in batches])
    valid = np.concatenate([b["valid"] for b in batches])
    np.testing.assert_array_equal(index[valid], np.arange(NUM))
    np.testing.assert_array_equal(index[~valid], [-1, -1])
    assert not np.concatenate([b["gt_valid"] for b in batches])[~valid].any()
    again = list(pipeline.make_iterator(cfg, "test", train=False, source=samples))
    _assert_same_batches(batches, again)  # no augmentation, fixed order
    for b in batches:
        for row in np.flatnonzero(b["valid"]):
            s = samples[b["index"][row]]
            gt = b["gt_grasps"][row][b["gt_valid"][row]]
            back = augment.unletterbox_grasps(gt, b["letterbox"][row])
            np.testing.assert_allclose(back[:, :4], s["grasps"][:, :4], atol=1e-3)
            np.testing.assert_allclose(
                geometry.angle_difference(back[:, 4], s["grasps"][:, 4]), 0, atol=1e-5
            )
            np.testing.assert_allclose(
                b["gt_visibility"][row][: len(s["grasps"])], s["object_visibility"]
            )
            np.testing.assert_array_equal(
                b["gt_object"][row][: len(s["grasps"])], s["grasp_object"]
            )
            assert b["scenario"][row] == s["scenario"]


def test_train_is_seeded_and_reshuffles_every_epoch(samples):
    a = _take(pipeline.make_iterator(_config(), "train", train=True, source=samples), 4)
    b = _take(pipeline.make_iterator(_config(), "train", train=True, source=samples), 4)
    _assert_same_batches(a, b)
    other = _config()
    other.seed = 8
    c = next(pipeline.make_iterator(other, "train", train=True, source=samples))
    assert not np.array_equal(a[0]["image"], c["image"])
    # Two epochs of 10 = 20 elements = 5 batches; each epoch is a permutation, drawn anew.
    two = list(pipeline.make_iterator(_config(), "train", train=True, num_epochs=2, source=samples))
    order = np.concatenate([x["index"] for x in two])
    assert len(two) == 5
    np.testing.assert_array_equal(np.sort(order[:NUM]), np.arange(NUM))
    np.testing.assert_array_equal(np.sort(order[NUM:]), np.arange(NUM))
    assert not np.array_equal(order[:NUM], order[NUM:])


def test_same_batches_with_0_and_2_workers_and_checkpoint_restores_next_batch(samples):
    k = 3
    serial = pipeline.make_iterator(_config(num_workers=0), "train", train=True, source=samples)
    expected = _take(serial, k + 2)
    parallel = pipeline.make_iterator(_config(num_workers=2), "train", train=True, source=samples)
    try:
        got = _take(parallel, k)
        state = copy.deepcopy(parallel.get_state())
        after = next(parallel)
    finally:
        parallel.close()
    _assert_same_batches(expected[:k], got)
    _assert_same_batches([expected[k]], [after])
    resumed = pipeline.make_iterator(_config(num_workers=2), "train", train=True, source=samples)
    try:
        resumed.set_state(state)
        _assert_same_batches(expected[k : k + 2], _take(resumed, 2))
    finally:
        resumed.close()


def test_orbax_checkpoint_of_the_iterator_resumes_exactly(samples, tmp_path):
    it = pipeline.make_iterator(_config(), "train", train=True, source=samples)
    _take(it, 2)
    with ocp.CheckpointManager(tmp_path) as mngr:
        mngr.save(2, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it)))
        mngr.wait_until_finished()
        expected = _take(it, 2)
        fresh = pipeline.make_iterator(_config(), "train", train=True, source=samples)
        mngr.restore(2, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(fresh)))
    _assert_same_batches(expected, _take(fresh, 2))


def _train_epoch_per_host(config, samples, hosts: int) -> list[np.ndarray]:
    """The sample indices of one train epoch on each of ``hosts`` hosts (batch size 1)."""
    return [
        np.concatenate(
            [
                b["index"]
                for b in pipeline.make_iterator(
                    config,
                    "train",
                    train=True,
                    num_epochs=1,
                    source=samples,
                    process_index=host,
                    process_count=hosts,
                )
            ]
        )
        for host in range(hosts)
    ]


def test_hosts_read_disjoint_shards_of_equal_length(samples):
    # 10 samples on 3 hosts: eval pads every host to ceil(10/3) = 4 rows = 1 batch and sees
    # every sample once; train uses 9 (3 per host) so that hosts stay in lockstep.
    seen, batches = [], []
    for host in range(3):
        host_batches = list(
            pipeline.make_iterator(
                _config(), "test", train=False, source=samples, process_index=host, process_count=3
            )
        )
        batches.append(len(host_batches))
        seen.extend(np.concatenate([b["index"][b["valid"]] for b in host_batches]))
    assert batches == [1, 1, 1]
    np.testing.assert_array_equal(np.sort(seen), np.arange(NUM))
    train = _train_epoch_per_host(_config(batch_size=1), samples, 3)
    assert [len(t) for t in train] == [3, 3, 3]
    np.testing.assert_array_equal(np.sort(np.concatenate(train)), np.arange(9))


# --- bad input -------------------------------------------------------------------------------


class _CorruptAt:
    """A source whose record ``bad`` fails as a reader reports it (SampleError naming the file)."""

    def __init__(self, samples, bad, error=None):
        self.samples, self.bad, self.error = samples, bad, error

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        if i == self.bad:
            raise self.error or SampleError(
                f"/data/x/train-00000.array_record: record {i} is corrupt"
            )
        return self.samples[i]


def test_reader_error_names_the_file(samples):
    it = pipeline.make_iterator(_config(), "test", train=False, source=_CorruptAt(samples, 5))
    with pytest.raises(SampleError, match="train-00000.array_record: record 5 is corrupt"):
        list(it)


def test_reader_error_without_a_file_names_the_source_and_index(samples):
    src = _CorruptAt(samples, 2, KeyError("label"))
    src.root = "/data/cornell"
    with pytest.raises(SampleError, match=r"/data/cornell\[2\]: KeyError"):
        list(pipeline.make_iterator(_config(), "test", train=False, source=src))


def test_nan_depth_policy(samples):
    broken = [dict(s) for s in samples]
    broken[3]["depth"] = broken[3]["depth"].copy()
    broken[3]["depth"][5, 5] = np.nan
    with pytest.raises(SampleError, match=r"<synthetic 3>: depth has 1 NaN"):
        list(pipeline.make_iterator(_config(nan_depth="error"), "test", train=False, source=broken))
    batches = list(
        pipeline.make_iterator(_config(nan_depth="zero"), "test", train=False, source=broken)
    )
    assert all(np.isfinite(b["image"]).all() for b in batches)


def test_degenerate_rectangle_and_internal_errors_name_the_file(samples):
    broken = [dict(s) for s in samples]
    broken[1]["grasps"] = broken[1]["grasps"].copy()
    broken[1]["grasps"][0, 2] = 0.0
    with pytest.raises(SampleError, match=r"<synthetic 1>: grasp 0 is degenerate"):
        list(pipeline.make_iterator(_config(), "test", train=False, source=broken))
    broken = [dict(s) for s in samples]
    broken[4]["grasp_object"] = broken[4]["grasp_object"] + 50  # indexes past the objects
    with pytest.raises(SampleError, match=r"<synthetic 4>: sample 4: IndexError"):
        list(pipeline.make_iterator(_config(), "test", train=False, source=broken))


def test_skip_policy_counts_and_continues(samples, caplog):
    src = _CorruptAt(samples, 5)
    batches = list(
        pipeline.make_iterator(_config(bad_sample="skip"), "test", train=False, source=src)
    )
    index = np.concatenate([b["index"] for b in batches])
    valid = np.concatenate([b["valid"] for b in batches])
    assert 5 in index[~valid] and 5 not in index[valid] and valid.sum() == NUM - 1
    assert "Skipping bad sample 5 (1 skipped so far" in caplog.text
    assert "train-00000.array_record: record 5 is corrupt" in caplog.text
    train = _take(
        pipeline.make_iterator(
            _config(bad_sample="skip"), "train", train=True, num_epochs=1, source=src
        ),
        2,
    )
    drawn = np.concatenate([b["index"] for b in train])
    assert 5 not in drawn and all(b["valid"].all() for b in train)


def test_native_dataset_on_disk(samples, tmp_path):
    sources = pytest.importorskip("data_pipeline.formats.sources")
    native.write_shard(native.shard_path(str(tmp_path), "train", 0), samples[:6])
    native.write_shard(native.shard_path(str(tmp_path), "train", 1), samples[6:])
    native.write_manifest(str(tmp_path), {"splits": {"train": NUM}})
    native.write_grasp_prior(str(tmp_path), np.ones((16, 16), np.float32))
    cfg = _config()
    cfg.data.root = str(tmp_path)
    source = pickle.loads(
        pickle.dumps(sources.make_source(cfg.data, "train"))
    )  # as grain workers get it
    assert len(source) == NUM
    from_disk = _take(pipeline.make_iterator(cfg, "train", train=True), 2)
    in_memory = _take(pipeline.make_iterator(cfg, "train", train=True, source=samples), 2)
    # PNG depth is quantised to 0.1 mm: images agree closely, labels exactly.
    for a, b in zip(from_disk, in_memory, strict=True):
        np.testing.assert_array_equal(a["index"], b["index"])
        np.testing.assert_allclose(a["gt_grasps"], b["gt_grasps"], atol=1e-4)
        np.testing.assert_allclose(a["image"][..., :3], b["image"][..., :3], atol=1e-6)
        np.testing.assert_allclose(a["image"], b["image"], atol=0.05)


def test_augmented_batches_keep_labels_on_the_painted_objects():
    # One bright rectangle per image on a dark table; after rotation/flip/zoom in the full
    # pipeline the bright input pixels must lie under the transformed grasp label.
    from data_pipeline.sample import make_sample, rasterize_grasps

    rng = np.random.default_rng(0)
    one = []
    for k in range(8):
        g = np.array(
            [[rng.uniform(25, 40), rng.uniform(20, 28), 22.0, 9.0, rng.uniform(-1.5, 1.5)]],
            np.float32,
        )
        rgb = np.full((48, 64, 3), 20, np.uint8)
        rgb[rasterize_grasps(g, 48, 64) > 0] = 250
        one.append(
            make_sample(image_id=str(k), source=f"<painted {k}>", rgb=rgb, depth=None, grasps=g)
        )
    cfg = _config(channels="rgb")
    cfg.data.augment.photometric_prob = 0.0
    cfg.data.augment.scale_range = (0.9, 1.1)
    cfg.data.augment.translate_frac = 0.05
    batch = next(pipeline.make_iterator(cfg, "train", train=True, source=one))
    for row in range(BATCH):
        assert batch["gt_valid"][row, 0]
        label = rasterize_grasps(batch["gt_grasps"][row, :1], SIZE, SIZE) > 0
        bright = batch["image"][row, ..., 0] > 0.6
        assert bright.sum() > 50
        assert (bright & label).sum() / bright.sum() > 0.9
        assert (bright & label).sum() / (bright | label).sum() > 0.75


def test_unletterbox_grasps_by_hand():
    # An original 200x100 image letterboxed to 64: scale 0.32, pad_y = (64 - 32) / 2 = 16.
    # (The evaluator maps its predictions back with this same function.)
    original = np.array([[100.0, 50.0, 40.0, 10.0, 0.3]])
    lb = np.array([0.32, 0.0, 16.0])
    letterboxed = original.copy()
    letterboxed[:, :4] *= 0.32
    letterboxed[:, 1] += 16.0
    np.testing.assert_allclose(augment.unletterbox_grasps(letterboxed, lb), original, rtol=1e-6)


def test_too_many_grasps_keeps_the_best_and_preprocess_matches_eval(samples):
    from data_pipeline.sample import make_sample

    s = samples[0]
    g = np.array(
        [[20, 20, 10, 5, 0], [30, 20, 10, 5, 0], [40, 20, 10, 5, 0], [20, 30, 10, 5, 0]], np.float32
    )
    crowded = make_sample(
        image_id="c",
        source="<crowded>",
        rgb=s["rgb"],
        depth=s["depth"],
        grasps=g,
        grasp_quality=np.array([0.2, 0.9, 0.5, 0.95], np.float32),
    )
    cfg = _config(max_grasps=2)
    b = next(pipeline.make_iterator(cfg, "test", train=False, source=[crowded] * BATCH))
    assert b["gt_valid"][0].tolist() == [True, True]
    np.testing.assert_allclose(
        augment.unletterbox_grasps(b["gt_grasps"][0], b["letterbox"][0])[:, :2],
        g[[3, 1], :2],
        atol=1e-4,
    )  # qualities 0.95 and 0.9
    assert b["gt_object"][0].tolist() == [
        3,
        1,
    ]  # each kept grasp keeps its own object (default: one per grasp)
    prior = features.load_grasp_prior(os.path.join(cfg.data.root, native.GRASP_PRIOR_FILE))
    image, letterbox = pipeline.preprocess(s["rgb"], s["depth"], cfg.data, prior)
    first = next(pipeline.make_iterator(cfg, "test", train=False, source=samples))
    np.testing.assert_array_equal(image, first["image"][0])
    np.testing.assert_array_equal(letterbox, first["letterbox"][0])


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("image_size", 100, "multiple of stride"),
        ("channels", "rgbx", "channels"),
        ("bad_sample", "ignore", "bad_sample"),
        ("nan_depth", "nan", "nan_depth"),
        ("train_crop", 48, "train_crop"),
        ("train_crop", 96, "train_crop"),
    ],
)
def test_bad_config_values_are_rejected_up_front(samples, field, value, message):
    with pytest.raises(ValueError, match=message):
        pipeline.make_dataset(_config(**{field: value}), "train", train=True, source=samples)


def test_grasps_per_object_reaches_the_targets(samples):
    """``data.targets.grasps_per_object`` is passed through: fewer objectness positives, same
    geometry mask."""
    # Every grasp of an image on its object 0 (the synthetic samples have one grasp per object).
    one_object = [dict(s, grasp_object=np.zeros_like(s["grasp_object"])) for s in samples]
    assert sum(len(s["grasps"]) > 1 for s in one_object) >= 5
    every = list(pipeline.make_iterator(_config(), "test", train=False, source=one_object))
    cfg = _config()
    cfg.data.targets.grasps_per_object = 1
    best = list(pipeline.make_iterator(cfg, "test", train=False, source=one_object))
    for a, b in zip(every, best, strict=True):
        np.testing.assert_array_equal(a["targets"]["weight"], b["targets"]["weight"])
        assert (b["targets"]["obj"] <= a["targets"]["obj"]).all()
    assert sum(b["targets"]["obj"].sum() for b in best) < sum(
        a["targets"]["obj"].sum() for a in every
    )


def test_object_balance_reaches_the_targets(samples):
    """``data.targets.object_balance`` is passed through: the positives' weights move, the
    positives and the rest of the targets do not."""
    plain = list(pipeline.make_iterator(_config(), "test", train=False, source=samples))
    cfg = _config()
    cfg.data.targets.object_balance = 1.0
    balanced = list(pipeline.make_iterator(cfg, "test", train=False, source=samples))
    moved = 0
    for a, b in zip(plain, balanced, strict=True):
        np.testing.assert_array_equal(a["targets"]["weight"] > 0, b["targets"]["weight"] > 0)
        for key in ("obj", "cls", "box", "angle", "objc", "att"):
            np.testing.assert_array_equal(a["targets"][key], b["targets"][key], err_msg=key)
        moved += int(not np.allclose(a["targets"]["weight"], b["targets"]["weight"]))
    assert moved > 0


def test_train_crop_is_a_window_of_the_frame_with_labels_that_map_back(samples):
    """``data.train_crop``: train batches are crop × crop windows; labels and letterbox stay
    consistent."""
    crop = 32
    plain = _config()
    plain.data.augment.enabled = False
    cropped = copy.deepcopy(plain)
    cropped.data.train_crop = crop
    cropped.data.train_crop_jitter = 0.0
    full = next(pipeline.make_iterator(plain, "train", train=True, source=samples))
    b = next(pipeline.make_iterator(cropped, "train", train=True, source=samples))
    np.testing.assert_array_equal(b["index"], full["index"])
    assert b["image"].shape == (BATCH, crop, crop, 6)
    assert b["targets"]["obj"].shape == (BATCH, grid.num_locations(crop))
    for row in range(BATCH):
        # The window is a whole-pixel shift of the full frame: RGB is the same pixels ...
        x0, y0 = (full["letterbox"][row, 1:] - b["letterbox"][row, 1:]).astype(int)
        np.testing.assert_array_equal(
            b["image"][row, ..., :3], full["image"][row, y0 : y0 + crop, x0 : x0 + crop, :3]
        )
        # ... centred on the labelled grasps (no jitter) and inside the frame.
        g = full["gt_grasps"][row][full["gt_valid"][row]]
        expected = augment.crop_window(g[:, :2], SIZE, crop, [0.0, 0.0])
        assert (x0, y0) == expected
        # Every kept label has its centre in the window and maps back to an original grasp.
        kept = b["gt_grasps"][row][b["gt_valid"][row]]
        assert ((kept[:, :2] >= 0) & (kept[:, :2] < crop)).all()
        inside = ((g[:, :2] - [x0, y0] >= 0) & (g[:, :2] - [x0, y0] < crop)).all(axis=1)
        assert len(kept) == inside.sum()
        back = augment.unletterbox_grasps(kept, b["letterbox"][row])
        original = samples[b["index"][row]]["grasps"]
        dist = np.abs(back[:, None, :4] - original[None, :, :4]).max(axis=2).min(axis=1)
        np.testing.assert_allclose(dist, 0.0, atol=1e-3)
    # Eval ignores the crop: whole frames.
    assert (
        next(pipeline.make_iterator(cropped, "test", train=False, source=samples))["image"].shape[1]
        == SIZE
    )


def test_crop_batches_switches_to_whole_frames_at_a_batch_boundary(samples):
    """The first ``crop_batches`` batches are crops, later ones whole frames; the data stream is
    unchanged."""
    cfg = _config(train_crop=32)
    mixed = _take(
        pipeline.make_iterator(cfg, "train", train=True, source=samples, crop_batches=2), 4
    )
    assert [b["image"].shape[1] for b in mixed] == [32, 32, SIZE, SIZE]
    whole = _take(pipeline.make_iterator(_config(), "train", train=True, source=samples), 4)
    _assert_same_batches(mixed[2:], whole[2:])  # same elements, same augmentation draws
    for a, b in zip(mixed[:2], whole[:2], strict=True):
        np.testing.assert_array_equal(a["index"], b["index"])


def test_whole_frame_geometry_flips_keeps_only_the_flips_of_the_same_draws(samples):
    """``augment.whole_frame_geometry = "flips"``: whole-frame batches are those of a config
    without rotation, zoom and shift (the same random stream: every op draws whether it fires);
    the crop batches before them keep the full geometry."""

    def batches(geometry, **augment):
        cfg = _config(train_crop=32)
        cfg.data.augment.whole_frame_geometry = geometry
        cfg.data.augment.update(augment)
        it = pipeline.make_iterator(cfg, "train", train=True, source=samples, crop_batches=2)
        return _take(it, 4)

    flips = batches("flips")
    full = batches("full")
    no_geometry = batches("full", rotation_prob=0.0, scale_prob=0.0)
    _assert_same_batches(flips[:2], full[:2])  # crops: untouched
    _assert_same_batches(flips[2:], no_geometry[2:])
    assert not np.array_equal(flips[2]["image"], full[2]["image"])  # full rotated and zoomed
    # The flips are still drawn: not the unaugmented frames.
    plain = _config(train_crop=32)
    plain.data.augment.update(rotation_prob=0.0, scale_prob=0.0, hflip_prob=0.0)
    unflipped = _take(
        pipeline.make_iterator(plain, "train", train=True, source=samples, crop_batches=2), 4
    )
    assert any(
        not np.array_equal(a["gt_grasps"], b["gt_grasps"])
        for a, b in zip(flips[2:], unflipped[2:], strict=True)
    )


def test_unknown_whole_frame_geometry_is_rejected_up_front(samples):
    cfg = _config()
    cfg.data.augment.whole_frame_geometry = "flip"
    with pytest.raises(ValueError, match="whole_frame_geometry must be one of"):
        pipeline.make_dataset(cfg, "train", train=True, source=samples)


def test_flips_only_drops_rotation_zoom_and_shift_and_keeps_the_rest():
    a = augment.Augmentation(
        angle=0.3,
        scale=1.2,
        hflip=True,
        vflip=True,
        shift=(4.0, -2.0),
        brightness=0.1,
        contrast=1.1,
        saturation=0.9,
        depth_noise_std=0.002,
        depth_dropout=0.01,
    )
    assert a.flips_only() == augment.Augmentation(
        hflip=True,
        vflip=True,
        brightness=0.1,
        contrast=1.1,
        saturation=0.9,
        depth_noise_std=0.002,
        depth_dropout=0.01,
    )


def test_max_gt_carries_the_padded_ground_truth_in_the_targets(samples):
    cfg = _config()
    cfg.data.targets.max_gt = 6
    batch = next(pipeline.make_iterator(cfg, "train", train=True, source=samples))
    t = batch["targets"]
    assert t["gt_box"].shape == (BATCH, 6, 5) and t["gt_cls"].shape == t["gt_weight"].shape == (
        BATCH,
        6,
    )
    assert (t["gt_weight"].max(1) > 0).all()  # every image keeps a grasp
    # The same grasps as the gt_* arrays of the batch (in the claim order of targets.py).
    for row in range(BATCH):
        kept = t["gt_box"][row][t["gt_weight"][row] > 0]
        gt = batch["gt_grasps"][row][batch["gt_valid"][row]]
        for box in kept:
            assert np.abs(gt - box).max(1).min() < 1e-4
    # Eval batches, padding included, have the same structure.
    for b in pipeline.make_iterator(cfg, "test", train=False, source=samples):
        assert b["targets"]["gt_box"].shape[1:] == (6, 5)
        assert (b["targets"]["gt_weight"][~b["valid"]] == 0).all()


def test_alternatives_reach_the_targets_of_train_and_eval_batches(samples):
    """``data.targets.alternatives`` adds the ``*_alt`` targets (off: no such keys); where a
    positive has no alternative they repeat its own targets, and eval padding has them too."""
    off = next(pipeline.make_iterator(_config(), "train", train=True, source=samples))
    assert not [k for k in off["targets"] if k.endswith("_alt")]
    cfg = _config()
    cfg.data.targets.alternatives = True
    t = next(pipeline.make_iterator(cfg, "train", train=True, source=samples))["targets"]
    for key in ("box", "angle", "objc"):
        assert t[f"{key}_alt"].shape == t[key].shape
        np.testing.assert_array_equal(t[f"{key}_alt"][t["weight"] == 0], t[key][t["weight"] == 0])
    for b in pipeline.make_iterator(cfg, "test", train=False, source=samples):
        assert b["targets"]["box_alt"].shape == b["targets"]["box"].shape


def test_att_seam_px_lowers_the_attention_target_between_adjacent_objects(samples):
    """``data.targets.att_seam_px`` reaches the targets: with every object pair adjacent
    (A = 1) and two objects side by side, the cells on their seam get a lower ``att``."""
    halves = []
    for s in samples:
        if len(s["object_visibility"]) < 2:
            continue
        mask = np.zeros_like(s["instance_mask"])
        w = mask.shape[1]
        mask[:, : w // 2], mask[:, w // 2 :] = 1, 2
        m = len(s["object_visibility"])
        halves.append(dict(s, instance_mask=mask, adjacency=np.ones((m, m), np.float32)))
    assert len(halves) >= 3
    plain = list(pipeline.make_iterator(_config(), "test", train=False, source=halves))
    cfg = _config()
    cfg.data.targets.att_seam_px = 2
    seams = list(pipeline.make_iterator(cfg, "test", train=False, source=halves))
    for a, b in zip(plain, seams, strict=True):
        assert (b["targets"]["att"] <= a["targets"]["att"] + 1e-6).all()
        valid = a["valid"]
        assert (b["targets"]["att"][valid].sum(1) < a["targets"]["att"][valid].sum(1)).all()


# --- scenario repeats (data_pipeline.repeats) --------------------------------------------------


def _repeats_config(**factors):
    c = _config(batch_size=1)
    for name, r in factors.items():
        c.data.scenario_repeats[name] = r
    return c


def test_scenario_repeats_list_a_scenario_r_times_per_epoch_each_copy_augmented_anew(samples):
    # synthetic_samples: sample k is scenario k % 4, so mixed_stacking (id 3) is samples 3 and 7.
    piles = [k for k in range(NUM) if samples[k]["scenario"] == 3]
    assert piles == [3, 7]
    epoch = list(
        pipeline.make_iterator(
            _repeats_config(mixed_stacking=2, in_box=3),
            "train",
            train=True,
            num_epochs=1,
            source=samples,
        )
    )
    order = np.concatenate([b["index"] for b in epoch])
    # 10 samples, piles (3, 7) twice, in_box (1, 5, 9) three times: 10 + 2 + 6 = 18 per epoch.
    counts = np.bincount(order, minlength=NUM)
    want = np.ones(NUM, int)
    want[piles] = 2
    want[[1, 5, 9]] = 3
    np.testing.assert_array_equal(counts, want)
    first, second = (np.flatnonzero(order == 3)[j] for j in range(2))
    assert not np.array_equal(epoch[first]["image"], epoch[second]["image"])


def test_scenario_repeats_of_1_are_the_plain_data_order(samples):
    plain = _config(batch_size=1)
    del plain.data["scenario_repeats"]  # a config from before the option
    ones = _repeats_config()
    assert all(r == 1 for r in ones.data.scenario_repeats.values())
    got = _take(pipeline.make_iterator(ones, "train", train=True, source=samples), NUM)
    _assert_same_batches(
        _take(pipeline.make_iterator(plain, "train", train=True, source=samples), NUM), got
    )
    # ... which is grain's shuffle of 0 .. n-1, as before the option existed.
    shuffled = grain.MapDataset.source(list(range(NUM))).shuffle(
        seed=pipeline.derived_seed(7, pipeline._SHUFFLE_STREAM)
    )
    np.testing.assert_array_equal(np.concatenate([b["index"] for b in got]), list(shuffled))
    # Eval never repeats.
    test = list(
        pipeline.make_iterator(
            _repeats_config(mixed_stacking=4), "test", train=False, source=samples
        )
    )
    np.testing.assert_array_equal(np.concatenate([b["index"] for b in test]), np.arange(NUM))


def test_scenario_repeats_keep_hosts_in_lockstep(samples):
    # 10 + 2 (piles twice) = 12 listed samples: 4 per host on 3 hosts, together all 12.
    per_host = _train_epoch_per_host(_repeats_config(mixed_stacking=2), samples, 3)
    assert [len(t) for t in per_host] == [4, 4, 4]
    want = np.ones(NUM, int)
    want[[3, 7]] = 2
    np.testing.assert_array_equal(np.bincount(np.concatenate(per_host), minlength=NUM), want)
    # 10 + 2 + 3 (in_box, samples 1, 5, 9, twice too) = 15 on 2 hosts: 7 each, the last listed
    # (sample 9's second copy) dropped so that the hosts stay in step.
    per_host = _train_epoch_per_host(_repeats_config(mixed_stacking=2, in_box=2), samples, 2)
    assert [len(t) for t in per_host] == [7, 7]
    want[[1, 5]] = 2
    np.testing.assert_array_equal(np.bincount(np.concatenate(per_host), minlength=NUM), want)


@pytest.mark.parametrize(
    "factors,message",
    [
        ({"mixed_stacking": 0}, r"scenario_repeats\.mixed_stacking = 0: must be an integer >= 1"),
        ({"mixed_stacking": 1.5}, r"scenario_repeats\.mixed_stacking = 1\.5"),
        ({"piles": 2}, r"scenario_repeats\.piles: not a scenario"),
    ],
)
def test_bad_scenario_repeats_are_rejected_naming_the_field(samples, factors, message):
    c = _config()
    c.data.scenario_repeats = ml_collections.ConfigDict(factors)
    with pytest.raises(ConfigError, match=message):
        pipeline.make_dataset(c, "train", train=True, source=samples)


def test_scenario_repeats_on_data_without_scenarios_is_an_error_naming_the_source(samples):
    unknown = [dict(s, scenario=np.int32(-1)) for s in samples]

    class _Public(list):
        reads = 0

        def __getitem__(self, i):
            _Public.reads += 1
            return super().__getitem__(i)

        def __repr__(self):
            return "CornellSource(root='/data/cornell')"

    with pytest.raises(ConfigError, match=r"CornellSource\(root='/data/cornell'\) has no sample"):
        pipeline.make_dataset(
            _repeats_config(mixed_stacking=2), "train", train=True, source=_Public(unknown)
        )
    assert _Public.reads == 1  # told by the first sample, not after reading the whole split


@pytest.mark.parametrize("policy", ["error", "skip"])
def test_scenario_repeats_and_a_bad_record_follow_the_bad_sample_policy(samples, policy):
    c = _repeats_config(mixed_stacking=2)
    c.data.bad_sample = policy
    source = _CorruptAt(samples, bad=7)  # a pile scene
    if policy == "error":
        with pytest.raises(SampleError, match="train-00000.array_record: record 7"):
            pipeline.make_dataset(c, "train", train=True, source=source)
        return
    order = np.concatenate(
        [
            b["index"][b["valid"]]
            for b in pipeline.make_iterator(c, "train", train=True, num_epochs=1, source=source)
        ]
    )
    want = np.ones(NUM, int)
    want[3] = 2  # the other pile twice; the bad one listed once, and the pipeline's skip policy
    want[7] = 0  # puts the next good sample (8) in its place
    want[8] = 2
    np.testing.assert_array_equal(np.bincount(order, minlength=NUM), want)
