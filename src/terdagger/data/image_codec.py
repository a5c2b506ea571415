"""How the episode store keeps camera frames: lossless (blosc/zstd) or a lossy per-frame image codec (Pillow).

:class:`ImageCodec` is the choice (``type`` + ``quality``), recorded in the store's attributes and checked when
a store is opened; :class:`FrameCodec` is the zarr v3 array-to-bytes codec that the lossy choices write, one
JPEG or WebP image per frame, registered with zarr as ``"terdagger.frame"`` when this module is imported.

A lossy image array is sharded: one frame per inner chunk (so a random frame decodes one image and appending an
episode never re-encodes a frame of an earlier one) and :data:`FRAMES_PER_SHARD` frames per file. Only images
are ever lossy; every other key stays lossless and bit-exact. ``docs/store.md`` has the measurements behind the
default (JPEG quality 90, 4:4:4).
"""

from __future__ import annotations

import io
import struct
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from PIL import Image
from zarr.abc.codec import ArrayBytesCodec
from zarr.registry import register_codec

from .schema import StoreError

if TYPE_CHECKING:
    from typing import Self

    from zarr.core.array_spec import ArraySpec
    from zarr.core.buffer import Buffer, NDBuffer

ImageCodecType = Literal["lossless", "jpeg", "webp"]
IMAGE_CODEC_TYPES: tuple[str, ...] = ("lossless", "jpeg", "webp")
LOSSY_TYPES: tuple[str, ...] = ("jpeg", "webp")
DEFAULT_QUALITY = 90  # Pillow's quality scale, 1-100 (higher: larger and closer to the source)
FRAMES_PER_SHARD = 64  # frames per file of a lossy image array (~260 kB at 120x160, JPEG 90)
ZARR_CODEC_NAME = "terdagger.frame"
_PIL_FORMAT = {"jpeg": "JPEG", "webp": "WEBP"}
_HEADER = struct.Struct("<I")  # frames in the chunk; then one uint32 byte length per frame, then the images


@dataclass(frozen=True)
class ImageCodec:
    """How a store encodes its camera frames.

    Attributes:
        type: ``lossless`` (blosc/zstd, bit-exact; the layout of schema version 1), ``jpeg`` (4:4:4 chroma,
            libjpeg-turbo through Pillow) or ``webp`` (lossy WebP through Pillow: ~3.5x smaller than
            JPEG at the same quality, ~10x slower to encode).
        quality: 1-100 for the lossy types (ignored, and recorded as None, for ``lossless``).
    """

    type: ImageCodecType = "jpeg"
    quality: int | None = DEFAULT_QUALITY

    def __post_init__(self) -> None:
        if self.type not in IMAGE_CODEC_TYPES:
            raise StoreError(f"unknown image codec {self.type!r}; valid: {', '.join(IMAGE_CODEC_TYPES)}")
        if self.type == "lossless":
            object.__setattr__(self, "quality", None)
            return
        q = self.quality
        if isinstance(q, bool) or not isinstance(q, int) or not 1 <= q <= 100:
            raise StoreError(f"image codec {self.type!r}: quality must be an int in 1..100, got {q!r}")

    @property
    def lossy(self) -> bool:
        return self.type in LOSSY_TYPES

    @classmethod
    def parse(cls, value: ImageCodec | str | None, quality: int | None = None) -> ImageCodec:
        """An :class:`ImageCodec` from itself, a type name (``"jpeg"``, ``"lossless"``, ...) or None (lossless)."""
        if value is None:
            return cls("lossless")
        if isinstance(value, ImageCodec):
            return value if quality is None else replace(value, quality=quality)
        if not isinstance(value, str):
            raise StoreError(f"image_codec must be an ImageCodec or one of {IMAGE_CODEC_TYPES}, got {value!r}")
        return cls(value, DEFAULT_QUALITY if quality is None else quality)  # type: ignore[arg-type]

    def to_json(self) -> dict[str, Any]:
        """What the store records (its attribute ``image_codec``): the choice and the settings it implies."""
        if not self.lossy:
            return {"type": "lossless", "compressor": "blosc-zstd-3-bitshuffle"}
        out: dict[str, Any] = {"type": self.type, "quality": self.quality, "library": "pillow"}
        if self.type == "jpeg":
            out["subsampling"] = "4:4:4"
        out.update(frames_per_chunk=1, frames_per_shard=FRAMES_PER_SHARD)
        return out

    @classmethod
    def from_json(cls, d: Any, where: str = "store") -> ImageCodec:
        """The codec a store recorded; a malformed or unknown entry is one :class:`StoreError` line."""
        if not isinstance(d, Mapping) or "type" not in d:
            raise StoreError(f"{where}: malformed image_codec attribute {d!r} (expected {{'type': ..., ...}})")
        kind = d["type"]
        if kind not in IMAGE_CODEC_TYPES:
            raise StoreError(
                f"{where}: unknown image codec {kind!r}; this terdagger reads {', '.join(IMAGE_CODEC_TYPES)}"
            )
        try:
            return cls(kind, d.get("quality"))
        except StoreError as exc:
            raise StoreError(f"{where}: {exc}") from None

    def zarr_codec(self) -> FrameCodec:
        """The array-to-bytes codec of a lossy image array's inner chunks."""
        if not self.lossy:
            raise ValueError("a lossless image array uses blosc, not a frame codec")
        return FrameCodec(format=self.type, quality=int(self.quality))  # type: ignore[arg-type]


LOSSLESS = ImageCodec("lossless")
DEFAULT_LOSSY = ImageCodec("jpeg", DEFAULT_QUALITY)


def encode_frame(img: np.ndarray, fmt: str, quality: int) -> bytes:
    """One ``(H, W, 3)`` uint8 RGB frame -> JPEG / WebP bytes."""
    buf = io.BytesIO()
    if fmt == "jpeg":
        Image.fromarray(img).save(buf, "JPEG", quality=quality, subsampling=0)  # 0: 4:4:4
    else:
        Image.fromarray(img).save(buf, _PIL_FORMAT[fmt], quality=quality, method=4)
    return buf.getvalue()


def decode_frame(data: bytes | memoryview) -> np.ndarray:
    """JPEG / WebP bytes -> ``(H, W, 3)`` uint8 RGB."""
    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB") if im.mode != "RGB" else im)


def decode_chunk(raw: bytes, shape: tuple[int, ...]) -> np.ndarray:
    """One :class:`FrameCodec` chunk (a header of the frame count and byte lengths, then the images) -> ``shape``
    ``(n, H, W, 3)`` uint8; a chunk of another count or frame size is a ``ValueError``."""
    (n,) = _HEADER.unpack_from(raw)
    if n != shape[0]:
        raise ValueError(f"{ZARR_CODEC_NAME}: chunk holds {n} frames, expected {shape[0]}")
    lengths = np.frombuffer(raw, dtype="<u4", count=n, offset=_HEADER.size)
    out = np.empty(shape, dtype=np.uint8)
    pos = _HEADER.size + 4 * n
    view = memoryview(raw)
    for i, length in enumerate(lengths.tolist()):
        img = decode_frame(view[pos : pos + length])
        if img.shape != shape[1:]:
            raise ValueError(f"{ZARR_CODEC_NAME}: frame {i} is {img.shape}, expected {shape[1:]}")
        out[i] = img
        pos += length
    return out


@dataclass(frozen=True)
class FrameCodec(ArrayBytesCodec):
    """zarr v3 codec: a chunk ``(n, H, W, 3)`` uint8 as ``n`` images (a header of byte lengths, then the images)."""

    is_fixed_size = False

    format: str
    quality: int

    def __init__(self, *, format: str = "jpeg", quality: int = DEFAULT_QUALITY) -> None:
        if format not in _PIL_FORMAT:
            raise ValueError(f"{ZARR_CODEC_NAME}: unknown format {format!r}; valid: {', '.join(_PIL_FORMAT)}")
        object.__setattr__(self, "format", format)
        object.__setattr__(self, "quality", int(quality))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Self:
        if data.get("name") != ZARR_CODEC_NAME:
            raise ValueError(f"expected codec {ZARR_CODEC_NAME!r}, got {data.get('name')!r}")
        return cls(**dict(data.get("configuration") or {}))

    def to_dict(self) -> dict[str, Any]:
        return {"name": ZARR_CODEC_NAME, "configuration": {"format": self.format, "quality": self.quality}}

    def evolve_from_array_spec(self, array_spec: ArraySpec) -> Self:
        shape = tuple(array_spec.shape)
        if np.dtype(array_spec.dtype.to_native_dtype()) != np.uint8 or len(shape) != 4 or shape[-1] != 3:
            raise ValueError(f"{ZARR_CODEC_NAME} encodes uint8 (n, H, W, 3) chunks, got {array_spec.dtype} {shape}")
        return self

    def _encode_sync(self, chunk_array: NDBuffer, chunk_spec: ArraySpec) -> Buffer | None:
        frames = np.ascontiguousarray(chunk_array.as_numpy_array())  # (n, H, W, 3)
        blobs = [encode_frame(f, self.format, self.quality) for f in frames]
        header = _HEADER.pack(len(blobs)) + np.asarray([len(b) for b in blobs], dtype="<u4").tobytes()
        return chunk_spec.prototype.buffer.from_bytes(header + b"".join(blobs))

    def _decode_sync(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> NDBuffer:
        out = decode_chunk(chunk_bytes.to_bytes(), tuple(chunk_spec.shape))
        return chunk_spec.prototype.nd_buffer.from_numpy_array(out)

    async def _encode_single(self, chunk_array: NDBuffer, chunk_spec: ArraySpec) -> Buffer | None:
        return self._encode_sync(chunk_array, chunk_spec)

    async def _decode_single(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> NDBuffer:
        return self._decode_sync(chunk_bytes, chunk_spec)

    def compute_encoded_size(self, input_byte_length: int, _chunk_spec: ArraySpec) -> int:
        raise NotImplementedError(f"{ZARR_CODEC_NAME} has no fixed encoded size")


register_codec(ZARR_CODEC_NAME, FrameCodec)

__all__ = [
    "DEFAULT_LOSSY",
    "DEFAULT_QUALITY",
    "FRAMES_PER_SHARD",
    "IMAGE_CODEC_TYPES",
    "LOSSLESS",
    "FrameCodec",
    "ImageCodec",
    "ImageCodecType",
    "decode_chunk",
    "decode_frame",
    "encode_frame",
]
