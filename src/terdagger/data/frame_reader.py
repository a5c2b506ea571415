"""Random reads of a lossy image array's frames without zarr's per-chunk overhead (the training sampler's path).

A lossy image array (``image_codec.FrameCodec`` inside zarr v3's ``sharding_indexed`` codec) keeps
``S = FRAMES_PER_SHARD`` frames per file: shard ``k`` (frames ``kS .. kS + S - 1``) is the file
``<array>/c/k/0/0/0``, whose last ``16 S + 4`` bytes are its index (the sharding spec, ``index_location: end``):

    index = [(offset_j, nbytes_j) for j in 0 .. S-1]    little-endian uint64 pairs, (2^64-1, 2^64-1): not written
    crc32c(index)                                       4 bytes, little-endian

Frame ``i`` is inner chunk ``j = i mod S`` of shard ``k = i // S``: the bytes ``[offset_j, offset_j + nbytes_j)``
of that file, one ``FrameCodec`` chunk of one image. :class:`FrameReader` keeps each shard's index once read (and
reads it again when the file's size or mtime changes: zarr replaces a shard file whole, by rename), then reads a
frame with one ``os.pread`` and decodes it as zarr would (``image_codec.decode_chunk``), without the event-loop
round trip per chunk and per index read of zarr's ``oindex`` (the timings: docs/store.md). The frames are the same
bytes decoded by the same function (``tests/test_store_codec.py``). Anything else (another layout, a non-local
store) is read by zarr.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import google_crc32c
import numpy as np
import zarr
from zarr.codecs import BytesCodec, Crc32cCodec, ShardingCodec
from zarr.core.metadata import ArrayV3Metadata
from zarr.storage import LocalStore

from .image_codec import FrameCodec, decode_chunk
from .schema import StoreError

_EMPTY = np.uint64(2**64 - 1)  # an index entry of an inner chunk never written


class FrameReader:
    """Frames of the lossy image array ``z`` (use :meth:`of`, which says whether the fast path applies)."""

    def __init__(self, shard_dir: Path, frames_per_shard: int, frame_shape: tuple[int, ...], fill: int) -> None:
        self.shard_dir = shard_dir  # <array>/c
        self.frames_per_shard = frames_per_shard
        self.frame_shape = frame_shape  # (H, W, 3)
        self.fill = fill
        self._index: dict[int, tuple[tuple[int, int], np.ndarray]] = {}  # shard -> ((size, mtime_ns), (S, 2) u64)

    @classmethod
    def of(cls, z: zarr.Array) -> FrameReader | None:
        """The reader of ``z``, or None when ``z`` is not a local, sharded one-frame-per-chunk ``FrameCodec`` array
        laid out as the module docstring says (zarr then reads it)."""
        store, meta, shards = z.store, z.metadata, z.shards
        if not isinstance(store, LocalStore) or not isinstance(meta, ArrayV3Metadata) or shards is None:
            return None
        codecs = meta.codecs
        if len(codecs) != 1 or not isinstance(codecs[0], ShardingCodec):
            return None
        sharding = codecs[0]
        frame_shape = tuple(z.shape[1:])
        index_codecs = tuple(sharding.index_codecs)
        layout_ok = (
            len(z.shape) == 4
            and tuple(sharding.chunk_shape) == (1, *frame_shape)
            and len(sharding.codecs) == 1
            and isinstance(sharding.codecs[0], FrameCodec)
            and str(getattr(sharding.index_location, "value", sharding.index_location)) == "end"
            and len(index_codecs) == 2
            and isinstance(index_codecs[0], BytesCodec)
            and str(getattr(index_codecs[0].endian, "value", index_codecs[0].endian)) == "little"
            and isinstance(index_codecs[1], Crc32cCodec)
            and meta.chunk_key_encoding.to_dict() == {"name": "default", "configuration": {"separator": "/"}}
            and tuple(shards[1:]) == frame_shape
        )
        if not layout_ok:
            return None
        fill = int(meta.fill_value) if meta.fill_value is not None else 0
        return cls(Path(store.root) / z.path / "c", int(shards[0]), frame_shape, fill)

    def _shard_index(self, shard: int, fd: int, stamp: tuple[int, int]) -> np.ndarray:
        cached = self._index.get(shard)
        if cached is not None and cached[0] == stamp:
            return cached[1]
        n = 16 * self.frames_per_shard
        raw = os.pread(fd, n + 4, stamp[0] - n - 4)
        if len(raw) != n + 4 or google_crc32c.value(raw[:n]) != int.from_bytes(raw[n:], "little"):
            raise StoreError(f"{self.shard_dir / str(shard)}: the shard's index fails its checksum (a damaged file)")
        index = np.frombuffer(raw[:n], dtype="<u8").reshape(self.frames_per_shard, 2)
        self._index[shard] = (stamp, index)
        return index

    def read(self, rows: Any) -> np.ndarray:
        """Frames ``rows`` (1-D ints, each in the array) as ``(len(rows), H, W, 3)`` uint8."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        out = np.full((rows.size, *self.frame_shape), self.fill, dtype=np.uint8)
        shards = rows // self.frames_per_shard
        for shard in np.unique(shards).tolist():
            path = self.shard_dir / str(shard) / "0" / "0" / "0"
            try:
                fd = os.open(path, os.O_RDONLY)
            except FileNotFoundError:
                continue  # a shard never written: fill value, as zarr reads it
            try:
                st = os.fstat(fd)
                index = self._shard_index(shard, fd, (st.st_size, st.st_mtime_ns))
                for k in np.flatnonzero(shards == shard).tolist():
                    offset, nbytes = index[int(rows[k]) % self.frames_per_shard]
                    if offset == _EMPTY and nbytes == _EMPTY:
                        continue
                    raw = os.pread(fd, int(nbytes), int(offset))
                    out[k] = decode_chunk(raw, (1, *self.frame_shape))[0]
            finally:
                os.close(fd)
        return out


__all__ = ["FrameReader"]
