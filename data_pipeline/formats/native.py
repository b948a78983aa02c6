"""Our on-disk dataset format: ArrayRecord shards of compressed sample records.

Layout of a dataset folder ``<root>/``::

    manifest.json                  what the generator wrote (JSON, sorted keys)
    grasp_prior.npy                [S, S] float32 grasp-prior table (written by
                                   features.grasp_prior_from_grasps, read by
                                   features.load_grasp_prior)
    train-00000.array_record       shards: one ArrayRecord file per unit of work,
    train-00001.array_record       one record per sample, written with group_size:1
    val-00000.array_record         (grain's requirement for fast random access)
    test-00000.array_record
    *.tmp                          a shard being written; never read
    decode_cache/                  decoded PNG fields, written by the pipeline's reads
                                   (config.data.decode_cache; formats.decode_cache)

Shards are written atomically (``write_shard`` writes a ``.tmp`` file beside the
shard and ``os.replace``-s it), so a folder only ever shows complete shards and a killed
generator resumes by redoing the shards that are missing.

Record layout
-------------
One record is a msgpack map. msgpack (already a Flax dependency) was chosen
over a hand-made binary layout because it is self-describing and
language-neutral: any msgpack reader can list the fields of a record, and new
optional keys need no format change. The map is::

    {"format": "jgrasp-native", "version": 1, "fields": {key: field, ...}}

and every field names its own codec in ``"codec"``, so decoding is driven by
the data, not by a key list:

=============  ==========================================  =====================================
codec          used for                                    payload
=============  ==========================================  =====================================
``png_rgb``    ``rgb`` [H, W, 3] uint8                     lossless 8-bit PNG
``png_depth``  ``depth`` [H, W] float32 metres             16-bit PNG of ``round(depth / 1e-4)``
``png_u16``    ``instance_mask`` [H, W] int32 (< 65536)    lossless 16-bit PNG
``bits_zlib``  ``amodal_masks`` [M, H, W] bool             ``zlib(np.packbits(masks))`` + shape
``array``      every other ndarray / numpy scalar          raw little-endian bytes + dtype, shape
``str``        strings (``image_id``, ``scene_spec``, …)   utf-8 (msgpack str)
``py``         plain Python bool / int / float             msgpack native
=============  ==========================================  =====================================

Depth quantisation: depth is stored in units of 0.1 mm (``DEPTH_UNIT_M``) in a
uint16, so the round-trip error is at most 0.05 mm and the largest storable
depth is 6.5535 m (``MAX_DEPTH_M``); deeper values are an error, not a silent
clip. 0 stays 0 (no reading); a reading below 0.05 mm would become a hole, far
below any real sensor's near limit.

The decoded sample's ``source`` is where the record was read from
(``<shard path>#<record index>``), so later errors point at the record.
"""

from __future__ import annotations

import bisect
import dataclasses
import hashlib
import inspect
import json
import os
import re
import zlib
from collections.abc import Collection
from typing import Any

import cv2
import grain
import msgpack
import numpy as np
from array_record.python import array_record_module

from data_pipeline.formats import decode_cache
from data_pipeline.sample import REQUIRED_KEYS, Sample, SampleError, validate_sample
from jgrasp.core import files

FORMAT_NAME = "jgrasp-native"
FORMAT_VERSION = 1
DEPTH_UNIT_M = 1e-4
"""Depth quantum on disk, metres (0.1 mm)."""
MAX_DEPTH_M = 65535 * DEPTH_UNIT_M
MANIFEST_FILE = "manifest.json"
GRASP_PRIOR_FILE = "grasp_prior.npy"
SHARD_SUFFIX = ".array_record"
SPLITS = ("train", "val", "test")

# group_size:1 is what grain needs for O(1) random access (one record per chunk).
_WRITER_OPTIONS = "group_size:1"
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 3]  # speed/size balance; lossless at any level
_MISSING_DATA_HINT = "run `make data EXP=<experiment>` to generate it"


# --------------------------------------------------------------------------- records


def encode_sample(sample: Sample) -> bytes:
    """A sample dict -> one record (msgpack bytes). Validates the sample first.

    Raises :class:`SampleError` naming ``sample["source"]`` if the sample is
    invalid or a value cannot be stored (depth beyond ``MAX_DEPTH_M``, an
    instance id above 65535, an unsupported type).
    """
    validate_sample(sample)
    src = sample["source"]
    fields = {key: _encode_field(key, value, src) for key, value in sample.items()}
    return msgpack.packb(
        {"format": FORMAT_NAME, "version": FORMAT_VERSION, "fields": fields}, use_bin_type=True
    )


def decode_sample(data: bytes, source: str) -> Sample:
    """One record -> a validated sample dict whose ``source`` is ``source``.

    ``source`` names where the bytes came from (e.g. ``"shard.array_record#12"``);
    any corrupt, truncated or foreign record raises :class:`SampleError` naming it.
    """
    return _decode_record(_unpack_record(data, source), source)


def _unpack_record(data: bytes, source: str) -> dict:
    """One record's bytes -> its checked msgpack map (fields still encoded)."""
    try:
        record = msgpack.unpackb(data, raw=False)
    except Exception as e:  # msgpack raises several unrelated types on bad bytes.
        raise SampleError(f"{source}: corrupt record, not msgpack ({type(e).__name__}: {e})") from e
    if not isinstance(record, dict) or record.get("format") != FORMAT_NAME:
        raise SampleError(f"{source}: not a {FORMAT_NAME} record")
    if record.get("version") != FORMAT_VERSION:
        raise SampleError(
            f"{source}: record format version {record.get('version')!r}, "
            f"this reader reads {FORMAT_VERSION}"
        )
    return record


def _decode_record(
    record: dict,
    source: str,
    decoded: dict[str, Any] | None = None,
    skip: Collection[str] = (),
) -> Sample:
    """A record's map -> the validated sample; fields in ``decoded`` are taken from there, the
    fields named in ``skip`` are left out."""
    decoded = decoded or {}
    sample: Sample = {}
    key = "fields"
    try:
        for key, field in record["fields"].items():
            if key in skip:
                continue
            sample[key] = decoded[key] if key in decoded else _decode_field(field)
    except SampleError:
        raise
    except Exception as e:
        raise SampleError(
            f"{source}: corrupt record field {key!r} ({type(e).__name__}: {e})"
        ) from e
    sample["source"] = source
    validate_sample(sample)
    return sample


def _encode_field(key: str, value: Any, src: str) -> dict:
    if key == "rgb":
        return {"codec": "png_rgb", "png": _png(np.ascontiguousarray(value[..., ::-1]), key, src)}
    if key == "depth":
        depth = np.asarray(value, np.float64)
        if depth.max(initial=0.0) > MAX_DEPTH_M:
            raise SampleError(
                f"{src}: depth {depth.max():.4g} m exceeds the storable {MAX_DEPTH_M:.4f} m "
                f"(uint16 × 0.1 mm)"
            )
        quantised = np.round(depth / DEPTH_UNIT_M).astype(np.uint16)
        return {"codec": "png_depth", "unit_m": DEPTH_UNIT_M, "png": _png(quantised, key, src)}
    if key == "instance_mask":
        mask = np.asarray(value)
        if mask.size and (mask.min() < 0 or mask.max() > 65535):
            raise SampleError(
                f"{src}: instance ids must lie in [0, 65535] to be stored, "
                f"got [{mask.min()}, {mask.max()}]"
            )
        return {
            "codec": "png_u16",
            "dtype": mask.dtype.str,
            "png": _png(mask.astype(np.uint16), key, src),
        }
    if key == "amodal_masks":
        masks = np.asarray(value)
        if masks.dtype != np.bool_ or masks.ndim != 3:
            raise SampleError(
                f"{src}: amodal_masks must be [M, H, W] bool, got {masks.shape} {masks.dtype}"
            )
        return {
            "codec": "bits_zlib",
            "shape": list(masks.shape),
            "data": zlib.compress(np.packbits(masks, axis=None).tobytes(), 6),
        }
    if isinstance(value, str):
        return {"codec": "str", "value": value}
    if isinstance(value, (np.ndarray, np.generic)):
        a = np.asarray(value)
        if a.dtype.kind not in "biuf":
            raise SampleError(f"{src}: key {key!r} has unsupported dtype {a.dtype}")
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)
        return {"codec": "array", "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    if isinstance(value, (bool, int, float)):
        return {"codec": "py", "value": value}
    raise SampleError(f"{src}: key {key!r} has unsupported type {type(value).__name__}")


def _decode_field(field: dict) -> Any:
    codec = field["codec"]
    if codec == "png_rgb":
        return _unpng(field["png"], cv2.IMREAD_COLOR)[..., ::-1].copy()
    if codec == "png_depth":
        return (
            _unpng(field["png"], cv2.IMREAD_UNCHANGED).astype(np.float64) * field["unit_m"]
        ).astype(np.float32)
    if codec == "png_u16":
        return _unpng(field["png"], cv2.IMREAD_UNCHANGED).astype(np.dtype(field["dtype"]))
    if codec == "bits_zlib":
        shape = tuple(field["shape"])
        bits = np.frombuffer(zlib.decompress(field["data"]), np.uint8)
        return np.unpackbits(bits, count=int(np.prod(shape)), axis=None).reshape(shape).astype(bool)
    if codec == "array":
        dtype = np.dtype(field["dtype"])
        a = np.frombuffer(field["data"], dtype).reshape(field["shape"])
        a = a.astype(dtype.newbyteorder("="))  # native order, writable copy
        return a[()] if a.ndim == 0 else a  # 0-d -> numpy scalar, as make_sample stores `scenario`
    if codec in ("str", "py"):
        return field["value"]
    raise ValueError(f"unknown codec {codec!r}")


# The fields a decode cache keeps: the PNGs, most of a record's decoding time. The rest
# (small arrays, strings, the zlib-packed amodal masks) is cheaper to unpack than to cache.
_CACHED_CODECS = ("png_rgb", "png_depth", "png_u16")


def _cached_fields(record: dict) -> set[str]:
    """Names of ``record``'s fields a decode cache keeps (none if the map is malformed)."""
    fields = record.get("fields")
    if not isinstance(fields, dict):
        return set()
    return {
        k for k, f in fields.items() if isinstance(f, dict) and f.get("codec") in _CACHED_CODECS
    }


def _decoder_digest() -> str:
    """Digest of the decoding code: a cache written by a different decoder is never read."""
    code = "".join(inspect.getsource(f) for f in (_decode_field, _unpng))
    return hashlib.sha256(code.encode("utf-8")).hexdigest()[:16]


def _png(image: np.ndarray, key: str, src: str) -> bytes:
    ok, buf = cv2.imencode(".png", image, _PNG_PARAMS)
    if not ok:
        raise SampleError(f"{src}: could not PNG-encode {key!r} {image.shape} {image.dtype}")
    return buf.tobytes()


def _unpng(data: bytes, flags: int) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise ValueError("PNG payload does not decode")
    return image


# --------------------------------------------------------------------------- shards


def shard_path(root: str, split: str, index: int) -> str:
    """``<root>/<split>-NNNNN.array_record`` for shard ``index``."""
    return os.path.join(os.fspath(root), f"{split}-{index:05d}{SHARD_SUFFIX}")


def write_shard(path: str, samples: list[Sample]) -> None:
    """Writes ``samples`` as one ArrayRecord shard, atomically.

    Everything is encoded first (an invalid sample raises before any file
    exists), written to a temporary file beside ``path``, then renamed over it: readers
    see either no shard or the whole shard.
    """
    records = [encode_sample(s) for s in samples]
    with files.atomic_path(path) as tmp:
        writer = array_record_module.ArrayRecordWriter(tmp, _WRITER_OPTIONS)
        try:
            for record in records:
                writer.write(record)
        finally:
            writer.close()


def list_shards(root: str, split: str) -> list[str]:
    """Sorted paths of the complete shards of ``split`` (``*.tmp`` files are ignored)."""
    root = os.fspath(root)
    pattern = re.compile(rf"{re.escape(split)}-\d{{5,}}{re.escape(SHARD_SUFFIX)}")
    if not os.path.isdir(root):
        return []
    return sorted(os.path.join(root, f) for f in os.listdir(root) if pattern.fullmatch(f))


def count_records(path: str) -> int:
    """Number of records in one shard; :class:`SampleError` naming the file if it is unreadable."""
    try:
        reader = array_record_module.ArrayRecordReader(os.fspath(path))
        try:
            return int(reader.num_records())
        finally:
            reader.close()
    except Exception as e:
        raise SampleError(f"{path}: not a readable ArrayRecord shard ({e})") from e


# --------------------------------------------------------------------------- manifest, prior


def read_manifest(root: str) -> dict:
    """``<root>/manifest.json`` as a dict; a clear error if the dataset is missing."""
    path = os.path.join(os.fspath(root), MANIFEST_FILE)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no dataset manifest here; {_MISSING_DATA_HINT}")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: manifest is not valid JSON ({e})") from e


def write_manifest(root: str, manifest: dict) -> None:
    """Writes ``<root>/manifest.json`` atomically (JSON, sorted keys, indented)."""
    root = os.fspath(root)
    os.makedirs(root, exist_ok=True)
    path = os.path.join(root, MANIFEST_FILE)
    files.write_bytes(path, (json.dumps(manifest, sort_keys=True, indent=2) + "\n").encode("utf-8"))


def write_grasp_prior(root: str, prior: np.ndarray) -> None:
    """Writes ``<root>/grasp_prior.npy`` ([S, S] float32) atomically."""
    path = os.path.join(os.fspath(root), GRASP_PRIOR_FILE)
    with files.atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, np.asarray(prior, np.float32))


# --------------------------------------------------------------------------- source


@dataclasses.dataclass(frozen=True)
class _ShardSlice:
    """The FileInstruction protocol of array_record: read ``take`` records from ``skip`` on.

    Handing grain the counts we already know saves it opening every shard again.
    """

    filename: str
    skip: int
    take: int
    examples_in_shard: int


class NativeSource:
    """Random access over one split of a native dataset (grain ``RandomAccessDataSource``).

    ``source[i]`` is the decoded sample dict of the i-th record, counting
    through the split's shards in name order. The byte-level reading is grain's
    ``ArrayRecordDataSource`` (lazy per-process readers, pickles as paths only);
    this class adds decoding and errors that name ``<shard>#<record>``.
    The object holds only the root, the split, the shard paths and their record
    counts, so it pickles small and is cheap to send to grain workers.

    ``cache_dir``: a folder (:mod:`data_pipeline.formats.decode_cache`) where each record's
    decoded PNG fields are kept after its first read and read back afterwards, instead of
    decoding them again; the samples are the same, bit for bit. None: decode every read.
    Each shard's cache key is taken here, from the shard as it is when the source is made.

    ``skip_fields``: optional record fields left out of every sample, not decoded (the input
    pipeline skips ``amodal_masks``, which only the evaluation's slices read).
    """

    def __init__(
        self,
        root: str,
        split: str,
        cache_dir: str | os.PathLike | None = None,
        skip_fields: Collection[str] = (),
    ):
        self.root = os.fspath(root)
        self.split = split
        self.skip_fields = frozenset(skip_fields)
        if required := sorted(self.skip_fields & set(REQUIRED_KEYS)):
            raise ValueError(f"skip_fields {required}: every sample needs these fields")
        read_manifest(self.root)  # a missing dataset fails here with the `make data` hint
        self.shards = tuple(list_shards(self.root, split))
        if not self.shards:
            raise FileNotFoundError(
                f"{self.root}: no complete '{split}-NNNNN{SHARD_SUFFIX}' shards; "
                f"{_MISSING_DATA_HINT}"
            )
        counts = [count_records(p) for p in self.shards]
        self._ends = tuple(np.cumsum(counts).tolist())
        slices = [_ShardSlice(p, 0, n, n) for p, n in zip(self.shards, counts, strict=True)]
        # grain opens its readers with readahead_buffer_size:0, right for random access.
        self._records = grain.sources.ArrayRecordDataSource(slices)
        self._cache, self._cache_keys = None, {}
        if cache_dir is not None:
            self._cache = decode_cache.DecodeCache(cache_dir)
            digest = _decoder_digest()
            self._cache_keys = {p: decode_cache.shard_key(p, digest) for p in self.shards}

    def __len__(self) -> int:
        return self._ends[-1]

    def record_location(self, index: int) -> tuple[str, int]:
        """``(shard path, record index in the shard)`` of global ``index``."""
        shard = bisect.bisect_right(self._ends, index)
        start = self._ends[shard - 1] if shard else 0
        return self.shards[shard], index - start

    def _record(self, index) -> tuple[dict, str, str, int]:
        """Record ``index``'s checked map (fields still encoded), its source name, shard and
        position in the shard."""
        index = int(index)
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"{self!r}: index {index} out of range [0, {n})")
        shard, position = self.record_location(index)
        source = f"{shard}#{position}"
        try:
            data = self._records[index]
        except Exception as e:
            raise SampleError(f"{source}: cannot read record ({type(e).__name__}: {e})") from e
        return _unpack_record(data, source), source, shard, position

    def __getitem__(self, index) -> Sample:
        record, source, shard, position = self._record(index)
        if self._cache is None:
            return _decode_record(record, source, skip=self.skip_fields)
        names = _cached_fields(record) - self.skip_fields
        path = self._cache.entry_path(shard, self._cache_keys[shard], position)
        decoded = self._cache.load(path, names) if names else None
        sample = _decode_record(record, source, decoded, skip=self.skip_fields)
        if names and decoded is None:
            self._cache.save(path, {k: sample[k] for k in names})
        return sample

    def read_field(self, index: int, key: str) -> Any:
        """Field ``key`` of record ``index``, decoded alone (the others stay encoded): what a
        pass over a split's scenario ids costs without decoding its images."""
        record, source, _, _ = self._record(index)
        fields = record["fields"]
        if key not in fields:
            raise SampleError(f"{source}: record has no field {key!r}")
        try:
            return _decode_field(fields[key])
        except Exception as e:
            raise SampleError(
                f"{source}: corrupt record field {key!r} ({type(e).__name__}: {e})"
            ) from e

    def __repr__(self) -> str:
        return (
            f"NativeSource(root={self.root!r}, split={self.split!r}, "
            f"shards={len(self.shards)}, records={len(self)})"
        )
