"""The decode cache of native records (data_pipeline.formats.decode_cache through NativeSource)."""

import os

import ml_collections
import numpy as np
import pytest

from data_pipeline import config as data_config
from data_pipeline import pipeline
from data_pipeline.formats import decode_cache, native, sources
from tests.helpers import train_data


@pytest.fixture
def root(tmp_path):
    return train_data.write_dataset(str(tmp_path / "data"), size=64)


def _config(root, cache: bool, cache_dir: str = "", num_workers: int = 0):
    c = ml_collections.ConfigDict({"seed": 3})
    c.data = data_config.default()
    c.data.root = root
    c.data.image_size = 64
    c.data.batch_size = 2
    c.data.max_grasps = 8
    c.data.decode_cache = cache
    c.data.decode_cache_dir = cache_dir
    c.data.num_workers = num_workers
    return c


def _take(config, n):
    it = pipeline.make_iterator(config, "train", train=True)
    try:
        return [next(it) for _ in range(n)]
    finally:
        if hasattr(it, "close"):
            it.close()


def _assert_bitwise_equal(a, b):
    if isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_bitwise_equal(x, y)
        return
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_bitwise_equal(a[k], b[k])
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape
    assert a.tobytes() == b.tobytes()


def _entries(cache_dir):
    return sorted(
        os.path.join(dirpath, f)
        for dirpath, _, files in os.walk(cache_dir)
        for f in files
        if f.endswith(".npy")
    )


def test_cached_samples_are_the_decoded_ones_bit_for_bit(root, tmp_path):
    plain = native.NativeSource(root, "train")
    cached = native.NativeSource(root, "train", cache_dir=tmp_path / "cache")
    for _ in range(2):  # the first pass writes the cache, the second reads it
        for i in range(len(plain)):
            a, b = plain[i], cached[i]
            assert a.keys() == b.keys()
            for k, v in a.items():
                if isinstance(v, np.ndarray):
                    _assert_bitwise_equal(v, b[k])
                else:
                    assert v == b[k], k
            assert b["rgb"].flags.writeable and b["depth"].flags.writeable
    assert len(_entries(tmp_path / "cache")) == len(plain)


def test_cached_and_uncached_batches_are_bitwise_equal(root):
    # Two epochs of the 6 train samples: the second reads what the first wrote.
    expected = _take(_config(root, cache=False), 6)
    assert not os.path.exists(os.path.join(root, "decode_cache"))
    got = _take(_config(root, cache=True), 6)
    _assert_bitwise_equal(expected, got)
    assert len(_entries(os.path.join(root, "decode_cache"))) == 6  # the default folder


def test_worker_processes_write_and_read_one_cache(root, tmp_path):
    cache_dir = str(tmp_path / "cache")
    expected = _take(_config(root, cache=False), 6)
    got = _take(_config(root, cache=True, cache_dir=cache_dir, num_workers=2), 6)
    _assert_bitwise_equal(expected, got)
    assert len(_entries(cache_dir)) == 6
    assert not [f for f in os.listdir(os.path.dirname(_entries(cache_dir)[0])) if "tmp" in f]


def test_a_changed_shard_gets_a_fresh_cache_and_the_stale_one_is_removed(root, tmp_path):
    cache_dir = tmp_path / "cache"
    first = native.NativeSource(root, "train", cache_dir=cache_dir)
    old = first[0]["rgb"]
    (stale_folder,) = os.listdir(cache_dir)
    # Regenerate the data with another seed: same shard names, other pixels.
    train_data.write_dataset(root, size=64, seed=1)
    shard = native.shard_path(root, "train", 0)
    os.utime(shard, ns=(os.stat(shard).st_atime_ns, os.stat(shard).st_mtime_ns + 1))
    again = native.NativeSource(root, "train", cache_dir=cache_dir)[0]
    truth = native.NativeSource(root, "train")[0]
    assert not np.array_equal(truth["rgb"], old)
    _assert_bitwise_equal(truth["rgb"], again["rgb"])
    assert stale_folder not in os.listdir(cache_dir) and len(os.listdir(cache_dir)) == 1


def _corrupt_flip_a_pixel(path):
    data = bytearray(open(path, "rb").read())
    data[-1] ^= 0xFF
    open(path, "wb").write(bytes(data))


def _corrupt_truncate(path):
    data = open(path, "rb").read()
    open(path, "wb").write(data[: len(data) // 2])


def _corrupt_header(path):
    open(path, "wb").write(b"\x93NUMPY garbage" * 20)


def _corrupt_other_fields(path):
    np.save(path, np.zeros((), [("_crc", "<u4"), ("rgb", "u1", (4, 4, 3))]))


@pytest.mark.parametrize(
    "corrupt", [_corrupt_flip_a_pixel, _corrupt_truncate, _corrupt_header, _corrupt_other_fields]
)
def test_a_corrupt_entry_is_named_rebuilt_and_never_used(root, tmp_path, corrupt, caplog):
    cache_dir = tmp_path / "cache"
    source = native.NativeSource(root, "train", cache_dir=cache_dir)
    truth = native.NativeSource(root, "train")[1]
    source[1]
    (path,) = [p for p in _entries(cache_dir) if p.endswith("000001.npy")]
    corrupt(path)
    with caplog.at_level("WARNING"):
        got = source[1]
    assert f"{path}: corrupt decode-cache entry" in caplog.text
    for k in ("rgb", "depth", "instance_mask"):
        _assert_bitwise_equal(truth[k], got[k])
    names = {"rgb", "depth", "instance_mask"}
    rebuilt = decode_cache.DecodeCache(cache_dir).load(path, names)
    assert rebuilt is not None and np.array_equal(rebuilt["depth"], truth["depth"])


def test_an_unwritable_cache_is_reported_once_and_reads_go_on(root, tmp_path, caplog):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    source = native.NativeSource(root, "train", cache_dir=blocker / "cache")
    truth = native.NativeSource(root, "train")
    with caplog.at_level("WARNING"):
        got = [source[i] for i in range(3)]
    assert caplog.text.count("cannot be written") == 1
    assert "config.data.decode_cache" in caplog.text
    for a, b in zip(got, [truth[i] for i in range(3)], strict=True):
        _assert_bitwise_equal(a["rgb"], b["rgb"])


def test_the_config_switches_and_places_the_cache(root, tmp_path):
    assert sources.decode_cache_dir(_config(root, cache=False).data) is None
    assert sources.decode_cache_dir(_config(root, cache=True).data) == os.path.join(
        root, "decode_cache"
    )
    there = str(tmp_path / "elsewhere")
    assert sources.decode_cache_dir(_config(root, cache=True, cache_dir=there).data) == there
