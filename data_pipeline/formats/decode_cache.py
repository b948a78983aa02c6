"""Decoded images of native records, kept on disk as ``.npy`` so the PNGs are decoded once.

Decoding a record's PNG fields (``rgb``, ``depth``, ``instance_mask``: ~5 ms of the ~6 ms a
320 × 320 record costs to read) gives the same arrays every epoch, while everything after
the read (augmentation, the Eq. 1 channels, targets) depends on the sample's random draw. So
:class:`~data_pipeline.formats.native.NativeSource` with a cache decodes a record once, writes
its decoded image fields here, and later reads them back (~1 ms with the checksum;
bit-identical arrays); the small fields are still unpacked from the record.

Layout of a cache folder (``config.data.decode_cache_dir``, default ``<root>/decode_cache``)::

    <split>-NNNNN.array_record.<key>/   one folder per shard *state*: ``key`` hashes the shard's
        000000.npy                      absolute path, size and mtime and the decoder
        000001.npy                      (:func:`shard_key`); one file per record, named by
        ...                             its index in the shard

A file holds one 0-d structured array: ``_crc`` (uint32, ``zlib.crc32`` of every byte after
it), then the decoded fields by name with their own dtypes and shapes (widest dtype first,
so every field is aligned). It is read into fresh memory, not memory-mapped: a sample's
arrays stay plain writable arrays that outlive the file, like decoded ones; the page cache
still shares the bytes between the grain worker processes.

Safety:

* Writes are atomic (a temporary name unique to the process, then ``os.replace``): grain
  workers that decode the same record at once each write a whole file and one of them wins.
* A changed shard (size, mtime) or decoder gets a new key, so stale entries are never read;
  the first process to make the new folder removes the shard's older ones.
* A file that does not parse, holds other fields, has the wrong length or fails its checksum
  is logged (naming it), removed and rebuilt from the record: never used.
* A cache that cannot be written (read-only folder, full disk) is logged once per process,
  which then stops writing and decodes what it does not find there.

Size on disk (and in the page cache, which the kernel may evict): 11 bytes per pixel (RGB 3,
depth 4, instance ids 4), 1.07 MiB per 320 × 320 record: 1.3 GiB for the 1200 quickstart scenes,
2.5 GiB for the 2400 of ``cpu_long``, about 4× the PNG shards; only the splits read are
written.
"""

from __future__ import annotations

import hashlib
import os
import re
import secrets
import shutil
import zlib

import numpy as np
from absl import logging

_CRC = "_crc"


def shard_key(shard: str, decoder: str) -> str:
    """The 16-hex key of ``shard``'s current state: absolute path, size, mtime, ``decoder``.

    ``decoder`` identifies the code that produced the cached arrays (a digest of it), so a
    cache written by another decoder is never read.
    """
    stat = os.stat(shard)
    ident = f"{os.path.abspath(shard)}|{stat.st_size}|{stat.st_mtime_ns}|{decoder}"
    return hashlib.sha256(ident.encode("utf-8")).hexdigest()[:16]


class DecodeCache:
    """One cache folder (module docstring). Picklable; pickles as its folder only."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = os.fspath(directory)
        self._folders: set[str] = set()  # shard folders this process has made or found
        self._writable = True  # False once a write failed: this process then only reads

    def __getstate__(self) -> dict:
        return {"directory": self.directory}  # the rest is per process

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["directory"])

    def entry_path(self, shard: str, key: str, position: int) -> str:
        """The file of record ``position`` of ``shard`` in the state ``key``."""
        return os.path.join(
            self.directory, f"{os.path.basename(shard)}.{key}", f"{position:06d}.npy"
        )

    def load(self, path: str, names: set[str]) -> dict[str, np.ndarray] | None:
        """The arrays stored at ``path`` (exactly the fields ``names``); None if there are none.

        A file that is there but is not a complete, intact entry with those fields is logged,
        removed and reported as missing, so the caller decodes the record and stores it again.
        """
        try:
            with open(path, "rb") as f:
                record = _read_entry(f, names)
        except FileNotFoundError:
            return None
        except (OSError, ValueError, TypeError, EOFError) as e:  # numpy's header errors too
            logging.warning(
                "%s: corrupt decode-cache entry (%s); decoding the record again", path, e
            )
            _remove(path)
            return None
        return {name: record[name] for name in names}

    def save(self, path: str, arrays: dict[str, np.ndarray]) -> None:
        """Stores ``arrays`` (name -> decoded array) at ``path``, atomically.

        A failure to write is logged once; this process then stops writing (reads go on).
        """
        if not self._writable:
            return
        folder = os.path.dirname(path)
        tmp = f"{path}.{os.getpid()}-{secrets.token_hex(4)}.tmp"
        try:
            if folder not in self._folders:
                self._open_folder(folder)
            with open(tmp, "wb") as f:
                np.save(f, _entry(arrays))
            os.replace(tmp, path)
        except OSError as e:
            self._writable = False
            logging.warning(
                "decode cache %s cannot be written (%s): this process goes on decoding what "
                "it does not find there (set config.data.decode_cache_dir to a writable "
                "folder, or config.data.decode_cache=False)",
                self.directory,
                e,
            )
        finally:
            _remove(tmp)

    def _open_folder(self, folder: str) -> None:
        """Makes the shard-state ``folder``; when new, removes the same shard's other states."""
        if not os.path.isdir(folder):
            os.makedirs(folder, exist_ok=True)
            shard, _, key = os.path.basename(folder).rpartition(".")
            stale = re.compile(rf"{re.escape(shard)}\.[0-9a-f]{{16}}")
            for name in os.listdir(self.directory):
                if name != f"{shard}.{key}" and stale.fullmatch(name):
                    shutil.rmtree(os.path.join(self.directory, name), ignore_errors=True)
        self._folders.add(folder)


def _entry(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """``arrays`` packed into one 0-d structured array with its checksum in ``_crc``."""
    names = sorted(arrays, key=lambda k: (-arrays[k].dtype.itemsize, k))
    dtype = np.dtype([(_CRC, "<u4")] + [(k, arrays[k].dtype, arrays[k].shape) for k in names])
    record = np.zeros((), dtype)
    for k in names:
        record[k] = arrays[k]
    record[_CRC] = zlib.crc32(_payload(record))
    return record


def _payload(record: np.ndarray) -> np.ndarray:
    """The bytes of a 0-d structured ``record`` after its leading uint32 checksum."""
    return record.reshape(1).view(np.uint8)[4:]


def _read_entry(f, names: set[str]) -> np.ndarray:
    """Reads and checks one entry from the open file ``f``; ValueError says what is wrong."""
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(f)
    elif version == (2, 0):
        shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise ValueError(f".npy version {version} is not one this cache writes")
    fields = dtype.names or ()
    if shape != () or fields[:1] != (_CRC,) or dtype[_CRC] != np.dtype("<u4"):
        raise ValueError(f"not a decode-cache entry (shape {shape}, fields {fields})")
    if set(fields[1:]) != names:
        raise ValueError(f"holds fields {sorted(fields[1:])}, the record has {sorted(names)}")
    record = np.empty((), dtype)
    raw = record.reshape(1).view(np.uint8)
    if f.readinto(raw) != raw.size or f.read(1):
        raise ValueError(f"length is not the {raw.size} data bytes its header declares")
    if int(record[_CRC]) != zlib.crc32(_payload(record)):
        raise ValueError("checksum mismatch")
    return record


def _remove(path: str) -> None:
    """Removes ``path`` if it is there; a file that cannot be removed is left (logged if so)."""
    try:
        os.remove(path)
    except FileNotFoundError:
        pass
    except OSError as e:
        logging.warning("%s: cannot remove (%s)", path, e)
