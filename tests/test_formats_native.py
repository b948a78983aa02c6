"""The native ArrayRecord format: record round trip, shards, manifest, source."""

import json
import os
import pickle

import msgpack
import numpy as np
import pytest

from data_pipeline import features
from data_pipeline.formats import native
from data_pipeline.sample import SampleError, make_sample


def _sample(seed=0, h=24, w=32, image_id="scene_0"):
    """A synthetic-looking sample with every key, including the optional ones."""
    rng = np.random.default_rng(seed)
    grasps = np.array([[8, 8, 6, 3, 0.3], [20, 14, 9, 4, -1.2], [25, 5, 5, 2, 1.0]], np.float32)
    mask = np.zeros((h, w), np.int32)
    mask[2:10, 3:12] = 1
    mask[12:20, 15:30] = 2
    amodal = np.zeros((2, h, w), bool)
    amodal[0, 1:11, 2:13] = True
    amodal[1, 12:22, 14:31] = True
    depth = rng.uniform(0.3, 1.5, (h, w)).astype(np.float32)
    depth[0, :5] = 0.0  # holes stay holes
    s = make_sample(
        image_id=image_id,
        source=f"{image_id}.gen",
        rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        depth=depth,
        grasps=grasps,
        grasp_class=np.array([1, 3, 3]),
        grasp_object=np.array([0, 1, 1]),
        grasp_quality=np.array([1.0, 0.7, 0.2]),
        instance_mask=mask,
        object_class=np.array([1, 3]),
        object_visibility=np.array([1.0, 0.625]),
        K=np.array([[50, 0, 16], [0, 50, 12], [0, 0, 1]]),
        T_base_cam=np.diag([1.0, -1.0, -1.0, 1.0]),
        scenario=2,
    )
    s["amodal_masks"] = amodal
    s["scene_spec"] = json.dumps({"parts": ["shaft", "block"], "seed": seed, "note": "ünïcode"})
    return s


def test_record_round_trip_every_key_and_dtype():
    s = _sample()
    out = native.decode_sample(native.encode_sample(s), "shard#0")
    assert set(out) == set(s)
    assert out["source"] == "shard#0"
    for key, value in s.items():
        if key in ("source", "depth"):
            continue
        if isinstance(value, str):
            assert out[key] == value, key
        else:
            got = out[key]
            assert got.dtype == value.dtype and got.shape == value.shape, key
            np.testing.assert_array_equal(got, value, err_msg=key)
    assert isinstance(out["scenario"], np.int32) and out["scenario"] == 2
    assert out["depth"].dtype == np.float32


def test_depth_quantisation_bound():
    s = _sample(seed=3)
    depth = s["depth"]
    out = native.decode_sample(native.encode_sample(s), "x")["depth"]
    err = np.abs(out.astype(np.float64) - depth.astype(np.float64))
    # half a 0.1 mm quantum, plus float32 rounding of ~1.5 m values
    assert err.max() <= native.DEPTH_UNIT_M / 2 + 2e-7
    assert err.max() > 1e-6  # really quantised, not stored raw
    assert (out[depth == 0] == 0).all()


def test_depth_beyond_range_is_an_error_naming_the_source():
    s = _sample()
    s["depth"][3, 3] = 7.0
    with pytest.raises(SampleError, match=r"scene_0\.gen.*exceeds"):
        native.encode_sample(s)


def test_records_are_compressed():
    s = _sample(h=64, w=64)
    s["rgb"][:] = 128
    raw = sum(v.nbytes for v in s.values() if isinstance(v, np.ndarray))
    assert len(native.encode_sample(s)) < raw / 4


@pytest.mark.parametrize(
    "mangle, msg",
    [
        (lambda b: b[: len(b) // 2], "corrupt record"),
        (lambda b: b"\x00\x01garbage", "record"),
        (
            lambda b: msgpack.packb({"format": "jgrasp-native", "version": 99, "fields": {}}),
            "version 99",
        ),
        (lambda b: msgpack.packb({"format": "other"}), "not a jgrasp-native record"),
    ],
)
def test_corrupt_record_raises_naming_source(mangle, msg):
    data = mangle(native.encode_sample(_sample()))
    with pytest.raises(SampleError, match=msg) as err:
        native.decode_sample(data, "data/x/train-00003.array_record#7")
    assert "train-00003.array_record#7" in str(err.value)


def test_corrupt_png_payload_names_field():
    record = msgpack.unpackb(native.encode_sample(_sample()), raw=False)
    record["fields"]["rgb"]["png"] = record["fields"]["rgb"]["png"][:40]
    with pytest.raises(SampleError, match=r"s#1: corrupt record field 'rgb'"):
        native.decode_sample(msgpack.packb(record, use_bin_type=True), "s#1")


def _write_dataset(root, counts=(2, 3), split="train"):
    samples = []
    for shard, n in enumerate(counts):
        batch = [_sample(seed=10 * shard + i, image_id=f"s{shard}_{i}") for i in range(n)]
        native.write_shard(native.shard_path(root, split, shard), batch)
        samples += batch
    native.write_manifest(root, {"splits": {split: sum(counts)}, "name": "t"})
    return samples


def test_source_reads_across_shards_and_pickles(tmp_path):
    samples = _write_dataset(tmp_path, counts=(2, 3))
    (tmp_path / "train-00002.array_record.tmp").write_bytes(b"half a shard")  # ignored
    src = native.NativeSource(str(tmp_path), "train")
    assert len(src) == 5 and "records=5" in repr(src)
    assert [src[i]["image_id"] for i in range(5)] == [s["image_id"] for s in samples]
    assert src[-1]["image_id"] == "s1_2"
    assert src[3]["source"].endswith("train-00001.array_record#1")
    np.testing.assert_array_equal(src[4]["rgb"], samples[4]["rgb"])
    clone = pickle.loads(pickle.dumps(src))
    np.testing.assert_array_equal(clone[2]["grasps"], samples[2]["grasps"])
    assert len(pickle.dumps(src)) < 4000  # paths and counts, no data
    with pytest.raises(IndexError):
        src[5]


@pytest.mark.parametrize("cached", [False, True])
def test_source_leaves_out_skipped_fields_and_keeps_the_rest(tmp_path, cached):
    """``skip_fields`` (the input pipeline's unread amodal masks): the field is absent, every
    other field is the full read's, with and without the decode cache; a required field
    cannot be skipped."""
    _write_dataset(tmp_path, counts=(2,))
    cache = tmp_path / "cache" if cached else None
    full = native.NativeSource(str(tmp_path), "train", cache_dir=cache)
    lean = native.NativeSource(
        str(tmp_path), "train", cache_dir=cache, skip_fields=["amodal_masks"]
    )
    for i in range(2):
        want, got = full[i], lean[i]
        assert "amodal_masks" in want and set(got) == set(want) - {"amodal_masks"}
        for key, value in got.items():
            np.testing.assert_array_equal(np.asarray(value), np.asarray(want[key]), err_msg=key)
    assert pickle.loads(pickle.dumps(lean)).skip_fields == {"amodal_masks"}
    with pytest.raises(ValueError, match="depth"):
        native.NativeSource(str(tmp_path), "train", skip_fields=["depth"])


def test_read_field_decodes_one_field_as_the_full_read_does(tmp_path, monkeypatch):
    samples = _write_dataset(tmp_path, counts=(2, 3))
    src = native.NativeSource(str(tmp_path), "train")
    pngs, unpng = [], native._unpng
    monkeypatch.setattr(native, "_unpng", lambda *a: pngs.append(1) or unpng(*a))
    assert [src.read_field(i, "scenario") for i in range(5)] == [2] * 5
    assert pngs == []  # the images stay encoded ...
    src[0]
    assert pngs  # ... where a full read decodes them
    for i, want in enumerate(samples):
        assert src.read_field(i, "scenario") == want["scenario"] == 2
        assert src.read_field(i, "image_id") == want["image_id"]
        np.testing.assert_array_equal(src.read_field(i, "grasps"), want["grasps"])
    assert src.read_field(-1, "image_id") == "s1_2"
    with pytest.raises(SampleError, match=r"train-00001\.array_record#0: record has no field 'x'"):
        src.read_field(2, "x")
    with pytest.raises(IndexError):
        src.read_field(5, "scenario")


def test_source_works_in_grain_map_dataset(tmp_path):
    import grain

    _write_dataset(tmp_path, counts=(2, 1))
    ds = grain.MapDataset.source(native.NativeSource(tmp_path, "train")).map(
        lambda s: s["image_id"]
    )
    assert list(ds) == ["s0_0", "s0_1", "s1_0"]


def test_missing_dataset_says_how_to_make_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="make data EXP="):
        native.NativeSource(str(tmp_path / "nope"), "train")
    _write_dataset(tmp_path, counts=(1,))
    with pytest.raises(FileNotFoundError, match="'val-NNNNN"):
        native.NativeSource(str(tmp_path), "val")


def test_corrupt_shard_names_the_file(tmp_path):
    _write_dataset(tmp_path, counts=(1,))
    bad = tmp_path / "train-00001.array_record"
    bad.write_bytes(b"not an array record at all" * 10)
    with pytest.raises(SampleError, match="train-00001.array_record"):
        native.NativeSource(str(tmp_path), "train")


def test_write_shard_is_atomic(tmp_path, monkeypatch):
    path = native.shard_path(tmp_path, "train", 0)
    good = _sample()
    bad = _sample(seed=1)
    bad["depth"][0, 0] = np.nan
    with pytest.raises(SampleError):
        native.write_shard(path, [good, bad])
    assert os.listdir(tmp_path) == []  # invalid input fails before any file

    # A failure while writing (disk full, kill) leaves neither the shard nor the tmp file.
    real_writer = native.array_record_module.ArrayRecordWriter

    class FailingWriter:
        def __init__(self, p, opts):
            self._w = real_writer(p, opts)
            self.n = 0

        def write(self, record):
            if self.n == 1:
                raise OSError("disk full")
            self._w.write(record)
            self.n += 1

        def close(self):
            self._w.close()

    monkeypatch.setattr(native.array_record_module, "ArrayRecordWriter", FailingWriter)
    with pytest.raises(OSError, match="disk full"):
        native.write_shard(path, [good, good, good])
    assert os.listdir(tmp_path) == []
    assert native.list_shards(tmp_path, "train") == []


def test_list_shards_and_manifest(tmp_path):
    for name in [
        "train-00001.array_record",
        "train-00000.array_record",
        "val-00000.array_record",
        "train-00002.array_record.tmp",
        "train-x.array_record",
        "trainer-00000.array_record",
    ]:
        (tmp_path / name).write_bytes(b"")
    assert [os.path.basename(p) for p in native.list_shards(tmp_path, "train")] == [
        "train-00000.array_record",
        "train-00001.array_record",
    ]
    native.write_manifest(tmp_path, {"b": 1, "a": {"z": 2, "y": [1, 2]}})
    text = (tmp_path / "manifest.json").read_text()
    assert text.index('"a"') < text.index('"b"') and text.index('"y"') < text.index('"z"')
    assert native.read_manifest(tmp_path) == {"a": {"y": [1, 2], "z": 2}, "b": 1}
    assert not (tmp_path / "manifest.json.tmp").exists()
    (tmp_path / "manifest.json").write_text("{broken")
    with pytest.raises(ValueError, match="manifest.json"):
        native.read_manifest(tmp_path)


def test_grasp_prior_round_trip(tmp_path):
    prior = np.random.default_rng(0).random((16, 16)).astype(np.float32)
    native.write_grasp_prior(tmp_path, prior)
    loaded = features.load_grasp_prior(tmp_path / native.GRASP_PRIOR_FILE)
    assert loaded.dtype == np.float32
    np.testing.assert_array_equal(loaded, prior)
