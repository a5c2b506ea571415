"""The episode store: one flat, chunked, compressed zarr array per key plus committed ``episode_ends``.

On-disk layout of a store at ``PATH`` (a directory)::

    PATH/zarr.json          zarr v3 root group; attribute "terdagger" = {schema_version, terdagger_version,
                            store_id, image_hw, image_codec (both from version 2), keys (name ->
                            kind/shape/dtype/doc), meta (task, fps, ...), frames_from (derived stores)}
    PATH/episodes.json      THE COMMIT RECORD: {schema_version, episode_ends [N], episode_meta [N],
                            frames_source (derived stores)}
    PATH/data/<key>/        one zarr array per key, shape (steps, *per_step), chunked along steps
    PATH/data/frame_row/    derived stores: (steps,) int64 rows of the source store; no image arrays
    PATH/.writer.lock       flock'd by the (single) appending process

Episode ``i`` is rows ``episode_ends[i-1]:episode_ends[i]`` of every array (``episode_ends[-1] = 0``).

Images are lossless (blosc/zstd, :data:`IMAGE_CHUNK_STEPS` frames per chunk) or, with a lossy ``image_codec``
(:mod:`terdagger.data.image_codec`), one JPEG/WebP per frame in shards of ``FRAMES_PER_SHARD`` frames; every
other key is lossless in either case. Schema version 1 stores (no ``image_codec``: lossless) open, read and
append as before. :func:`convert_store` rewrites a store with another image codec.

A derived store (``create(..., frames_from=source)``) serves the frames of its source store: each step records the
source row it shows, and reads resolve it there. It names the source by relative path and ``store_id``, and
commits with each episode a fingerprint of the source episodes its rows reach into; opening it with the source
missing, replaced or changed is one :class:`StoreError` line. ``docs/store.md`` has the details.

Crash safety: ``add_episode`` first writes the rows of every array past the committed end (resizing
the arrays), then commits by replacing ``episodes.json`` atomically (temp file, fsync, ``os.replace``).
Readers take the number of steps from the commit record only, so rows of an episode in progress are
never visible; zarr (>= 3.1.3) writes every chunk and ``zarr.json`` through a temporary file and a
rename, so the chunk an append shares with the last committed episode is replaced whole, never torn.
A SIGKILL at any point therefore leaves a store that opens with exactly its committed episodes;
opening it with ``mode="a"`` truncates the uncommitted tail and removes temporary files. Ctrl-C
(SIGINT) is held back while an episode is written and delivered right after its commit. Power loss is
not covered: zarr does not fsync its chunks.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import zarr
from zarr.codecs import BloscCodec
from zarr.storage import LocalStore

import terdagger

from ._fs import (
    TMP_MARKER,
    WriterLock,
    deferred_sigint,
    fsync_dir,
    move_into_place,
    remove_temporaries,
    write_json_atomic,
)
from .frame_reader import FrameReader
from .image_codec import FRAMES_PER_SHARD, LOSSLESS, FrameCodec, ImageCodec
from .schema import (
    READABLE_SCHEMA_VERSIONS,
    SCHEMA_VERSION,
    STEP_KEYS,
    InvalidEpisodeError,
    StepKey,
    StoreError,
    resolve_specs,
    to_jsonable,
    validate_episode,
    validate_store_meta,
)

ZARR_MIN = (3, 1, 3)  # first zarr with atomic (temp file + rename) writes in LocalStore


def _zarr_version() -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", zarr.__version__)[:3])


if _zarr_version() < ZARR_MIN:  # pragma: no cover - depends on the installed zarr
    raise ImportError(
        f"terdagger.data needs zarr >= {'.'.join(map(str, ZARR_MIN))} (atomic chunk writes), found {zarr.__version__}"
    )

COMMIT_FILE = "episodes.json"
LOCK_FILE = ".writer.lock"
DATA_GROUP = "data"
ROOT_ATTR = "terdagger"
IMAGE_CHUNK_STEPS = 4  # frames per image chunk: ~230 kB raw at 120x160
LOWDIM_CHUNK_STEPS = 1024  # rows per chunk of the small per-step arrays
IMAGE_CODEC = BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")  # best on rendered frames (see tests)
LOWDIM_CODEC = BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
FRAME_ROW = "frame_row"  # a derived store's array: the source row whose frames each step shows

Mode = Literal["r", "a"]

# Test hook: called with a stage name ("write:<key>", "before_commit", "commit_replace", "after_commit")
# during add_episode. Only tests set it (to raise or block there); it is None otherwise.
_test_hook: Callable[[str], None] | None = None


def _stage(name: str) -> None:
    if _test_hook is not None:
        _test_hook(name)


class StepArray:
    """Read-only view of one flat key array, limited to the committed steps: shape ``(N, *per_step)``.

    Index it like a numpy array along the first axis: an int, a slice, a 1-D integer array / list or a
    boolean mask of length N, optionally followed by indices into the per-step axes. Returns numpy.

    In a derived store (:meth:`EpisodeStore.create` with ``frames_from``) an image key's view holds no array of
    its own: step ``i`` is row ``rows[i]`` of the source store's view (``base``), read from there.
    """

    def __init__(
        self,
        z: zarr.Array | None,
        n_steps: int,
        key: str,
        *,
        base: StepArray | None = None,
        rows: np.ndarray | None = None,
    ) -> None:
        if (z is None) == (base is None) or (base is None) != (rows is None):
            raise ValueError("a StepArray reads a zarr array, or a base view through rows, not both")
        self._z = z
        self._base = base
        self._rows = rows  # (N,) int64 rows of `base` (derived image keys only)
        self._n = n_steps
        self.key = key
        # random frames of a lossy image array, read past zarr's per-chunk overhead (None: zarr reads them)
        self._frames = FrameReader.of(z) if z is not None else None

    @property
    def shape(self) -> tuple[int, ...]:
        per_step = self._base.shape[1:] if self._base is not None else self._z.shape[1:]  # type: ignore[union-attr]
        return (self._n, *per_step)

    @property
    def dtype(self) -> np.dtype:
        return self._base.dtype if self._base is not None else np.dtype(self._z.dtype)  # type: ignore[union-attr]

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def chunks(self) -> tuple[int, ...]:
        return self._base.chunks if self._base is not None else tuple(self._z.chunks)  # type: ignore[union-attr]

    @property
    def zarr(self) -> zarr.Array:
        """The raw zarr array; after a crash its rows past ``len(self)`` may hold an uncommitted episode. A derived
        store's image key has none (its steps are rows of the source's, see :attr:`source_rows`)."""
        if self._z is None:
            raise StoreError(f"{self.key!r} holds no frames of its own: its steps are rows of the source store's")
        return self._z

    @property
    def source_rows(self) -> np.ndarray | None:
        """``(N,)`` int64: the source store's row of each step (a derived store's image key), else None."""
        return None if self._rows is None else self._rows[: self._n].copy()

    def __len__(self) -> int:
        return self._n

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        out = self[:]
        return out if dtype is None else out.astype(dtype)

    def __getitem__(self, index: Any) -> np.ndarray:
        first, rest = (index[0], tuple(index[1:])) if isinstance(index, tuple) else (index, ())
        sel = self._steps(first, index)  # an int, a slice of step 1 or a 1-D int64 array, all in [0, N)
        if self._base is not None:
            return self._base[(self._rows[sel], *rest)]  # type: ignore[index]
        z = self._z
        assert z is not None
        if isinstance(sel, (int, slice)):
            return np.asarray(z[(sel, *rest)])
        if sel.size == 0:
            return np.empty((0, *z.shape[1:]), dtype=self.dtype)[(slice(None), *rest)]
        order = np.argsort(sel, kind="stable")  # read sorted, unique rows, then scatter back
        uniq, inverse = np.unique(sel[order], return_inverse=True)
        if self._frames is not None:
            rows = self._frames.read(uniq)
        else:
            rows = np.asarray(z.oindex[(uniq, *[slice(None)] * (z.ndim - 1))])
        out = np.empty_like(rows, shape=(sel.size, *rows.shape[1:]))
        out[order] = rows[inverse]
        return out[(slice(None), *rest)]

    def _steps(self, first: Any, index: Any) -> int | slice | np.ndarray:
        """The committed steps ``first`` selects, checked against ``N`` and made non-negative."""
        n = self._n
        if isinstance(first, slice):
            start, stop, step = first.indices(n)
            if step == 1:
                return slice(start, max(start, stop))
            first = np.arange(start, stop, step)
        if isinstance(first, (int, np.integer)):
            i = int(first)
            if not -n <= i < n:
                raise IndexError(f"step {i} out of range for {self.key!r} with {n} committed steps")
            return i % n
        idx = np.asarray(first)
        if idx.dtype == np.bool_:
            if idx.shape != (n,):
                raise IndexError(f"boolean mask for {self.key!r} must have shape ({n},), got {idx.shape}")
            idx = np.flatnonzero(idx)
        if idx.ndim != 1 or not (np.issubdtype(idx.dtype, np.integer) or idx.size == 0):
            raise IndexError(f"index {self.key!r} with an int, slice, 1-D int array or bool mask; got {index!r}")
        idx = idx.astype(np.int64)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"steps out of range for {self.key!r} with {n} committed steps")
        return idx % max(n, 1)

    def __repr__(self) -> str:
        return f"StepArray({self.key!r}, shape={self.shape}, dtype={self.dtype})"


class EpisodeStore:
    """Episodes of a task on disk; append-only. Build with :meth:`create` or :meth:`open`, not directly.

    One process at a time may hold a store in mode ``"a"`` (a file lock); any number may read. A reader
    sees the episodes committed when it opened (or last called :meth:`refresh`). Not thread-safe.
    """

    def __init__(self, path: Path, mode: Mode, lock: WriterLock | None) -> None:
        self._path = path
        self._mode: Mode = mode
        self._lock = lock
        self._closed = False
        self._info: dict[str, Any] = {}
        self._specs: dict[str, StepKey] = {}
        self._ends: list[int] = []
        self._episode_meta: list[dict[str, Any]] = []
        self._arrays: dict[str, zarr.Array] = {}  # key -> its array (a derived store: every non-image key)
        self._codec: ImageCodec = LOSSLESS
        self._source: EpisodeStore | None = None  # a derived store's frame source, open read-only
        self._frame_row_z: zarr.Array | None = None  # a derived store's data/frame_row: (steps,) int64
        self._frame_rows = np.empty(0, dtype=np.int64)  # its committed rows, in memory
        self._frames_cover = 0  # source episodes the committed frame rows reach into (the fingerprinted prefix)

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(
        cls,
        path: str | os.PathLike[str],
        meta: Mapping[str, Any],
        image_hw: tuple[int, int],
        extra_keys: Mapping[str, StepKey | tuple[int, ...] | int] | None = None,
        exist_ok: bool = False,
        image_codec: ImageCodec | str | None = None,
        frames_from: EpisodeStore | str | os.PathLike[str] | None = None,
    ) -> EpisodeStore:
        """Create an empty store at ``path`` and return it open for appending (mode ``"a"``).

        Args:
            path: a directory that must not exist yet (conventionally ``*.zarr``).
            meta: store-level metadata, JSON types; needs ``task`` (str) and ``fps`` (> 0), e.g. also
                ``seed``, ``controller`` (gains). ``image_hw`` and ``terdagger_version`` are added.
            image_hw: ``(H, W)`` of both cameras [px].
            extra_keys: extra float per-step keys, name -> :class:`StepKey` or per-step shape, e.g.
                ``{"base_action": pose_key(), "pred_wrench": (6,)}``.
            exist_ok: if ``path`` already holds a store with the same schema, image size, keys and the
                same values for every key of ``meta``, open it for appending instead of failing.
            image_codec: how camera frames are stored: an :class:`ImageCodec`, a type name (``"jpeg"``,
                ``"webp"``, ``"lossless"``) or None (lossless). Only images are ever lossy. With ``exist_ok``
                None accepts the existing store's codec and anything else must equal it.
            frames_from: make a *derived* store whose camera frames are rows of this source store (a path or
                an open store; ``image_hw`` must be the source's, ``image_codec`` None): it keeps no image bytes,
                only a row index per step (``add_episode(..., frame_rows=...)``), and records the source's
                path relative to ``path`` and a fingerprint of the source episodes it indexes. Reads resolve
                the frames from the source; opening it with the source missing or changed is a StoreError.

        Raises:
            StoreError: ``path`` exists (and not ``exist_ok``-compatible), or bad ``meta`` / keys / codec.
        """
        path = Path(path)
        meta_json = validate_store_meta(meta)
        hw = cast(tuple[int, int], tuple(image_hw))  # (callers may pass another sequence of two ints)
        specs = resolve_specs(hw, extra_keys)
        codec = ImageCodec.parse(image_codec)
        frames = None if frames_from is None else _frames_from_record(frames_from, path, hw, image_codec)
        if path.exists():
            if not exist_ok:
                raise StoreError(f"{path} already exists; use EpisodeStore.open(path, 'a') to append, or exist_ok=True")
            store = cls.open(path, "a")
            try:
                store._check_compatible(meta_json, specs)
                if frames is None and image_codec is not None and codec != store.image_codec:
                    raise StoreError(
                        f"{path} exists with image codec {store.image_codec.to_json()}, not {codec.to_json()} "
                        "(`terdagger store convert` rewrites a store with another codec)"
                    )
                recorded = store._info.get("frames_from")
                if (frames or {}).get("path") != (recorded or {}).get("path") or (frames or {}).get("store_id") != (
                    recorded or {}
                ).get("store_id"):
                    raise StoreError(
                        f"{path} exists with frames from {recorded}, not {frames} "
                        "(a derived store indexes exactly one source store)"
                    )
            except BaseException:
                store.close()
                raise
            return store
        if frames is not None:
            codec = ImageCodec.from_json(frames.pop("image_codec"), str(frames_from))
        path.parent.mkdir(parents=True, exist_ok=True)
        # Build the store under a temporary name and rename it into place: no half-made store at `path`.
        tmp = path.with_name(f".{path.name}{TMP_MARKER}{uuid.uuid4().hex}")
        try:
            root = zarr.open_group(LocalStore(tmp), mode="w-")
            attrs: dict[str, Any] = {
                "schema_version": SCHEMA_VERSION,
                "terdagger_version": terdagger.__version__,
                "store_id": uuid.uuid4().hex,
                "image_hw": [int(image_hw[0]), int(image_hw[1])],
                "image_codec": codec.to_json(),
                "keys": {name: spec.to_json() for name, spec in specs.items()},
                "meta": meta_json,
            }
            if frames is not None:
                attrs["frames_from"] = frames
            root.attrs[ROOT_ATTR] = attrs
            data = root.create_group(DATA_GROUP)
            if frames is not None:
                data.create_array(
                    FRAME_ROW, shape=(0,), chunks=(LOWDIM_CHUNK_STEPS,), dtype="int64", compressors=LOWDIM_CODEC
                )
            for name, spec in specs.items():
                if spec.kind == "image" and frames is not None:
                    continue  # a derived store's frames are rows of its source's arrays
                if spec.kind == "image" and codec.lossy:  # one image per inner chunk, FRAMES_PER_SHARD per file
                    layout: dict[str, Any] = {
                        "chunks": (1, *spec.shape),
                        "shards": (FRAMES_PER_SHARD, *spec.shape),
                        "serializer": codec.zarr_codec(),
                        "compressors": None,
                    }
                elif spec.kind == "image":
                    layout = {"chunks": (IMAGE_CHUNK_STEPS, *spec.shape), "compressors": IMAGE_CODEC}
                else:
                    layout = {"chunks": (LOWDIM_CHUNK_STEPS, *spec.shape), "compressors": LOWDIM_CODEC}
                data.create_array(name, shape=(0, *spec.shape), dtype=spec.dtype, fill_value=0, **layout)
            write_json_atomic(
                tmp / COMMIT_FILE, _commit_record([], [], SCHEMA_VERSION, None if frames is None else (0, None))
            )
            os.rename(tmp, path)
            fsync_dir(path.parent)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return cls.open(path, "a")

    @classmethod
    def open_or_create(
        cls,
        path: str | os.PathLike[str],
        meta: Mapping[str, Any],
        image_hw: tuple[int, int],
        extra_keys: Mapping[str, StepKey | tuple[int, ...] | int] | None = None,
        image_codec: ImageCodec | str | None = None,
    ) -> EpisodeStore:
        """Open the store at ``path`` for appending, or create it if there is none: a resumable recording's store.

        ``image_codec`` is a *new* store's codec (see :meth:`create`); a store that exists keeps the codec it has
        whatever ``image_codec`` says. Everything else is :meth:`create` with ``exist_ok``: an existing store
        must have the same schema, image size, keys and ``meta`` values.

        Raises:
            StoreError: as :meth:`create`.
        """
        codec = None if Path(path).exists() else image_codec  # (None: the existing store's, unchecked)
        return cls.create(path, meta, image_hw, extra_keys, exist_ok=True, image_codec=codec)

    @classmethod
    def open(cls, path: str | os.PathLike[str], mode: Mode = "r", verify: bool = True) -> EpisodeStore:
        """Open an existing store.

        Args:
            path: the store's directory.
            mode: ``"r"`` read-only, or ``"a"`` to append (takes the writer lock, truncates any
                uncommitted tail a crash left, removes temporary files).
            verify: also read every non-image array and check each episode for NaN/inf, non-unit
                quaternions and out-of-range tags (cheap: images are not read).

        Raises:
            StoreError: no store there, another schema version, missing arrays, arrays shorter than the
                committed episodes, a malformed commit record, or (mode ``"a"``) another writer.
            InvalidEpisodeError: ``verify`` found a bad episode (named in the message).
        """
        if mode not in ("r", "a"):
            raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
        path = Path(path)
        if not path.is_dir():
            raise StoreError(f"no episode store at {path}")
        _check_is_zarr_v3(path)  # before the lock file is made or temporaries are removed in there
        lock = None
        if mode == "a":
            try:
                lock = WriterLock(path / LOCK_FILE)
            except BlockingIOError:
                raise StoreError(f"{path} is open for appending by another process") from None
            except PermissionError as exc:
                raise StoreError(f"{path} is not writable: {exc}") from exc
        store = cls(path, mode, lock)
        try:
            store._load()
            if mode == "a":
                remove_temporaries(path)
                store._truncate_uncommitted()
            if verify:
                store.verify(images=False)
        except BaseException:
            store.close()
            raise
        return store

    def _load(self) -> None:
        """Read attributes, the commit record and the array handles; check they fit together."""
        path = self._path
        _check_is_zarr_v3(path)
        try:
            root = self._open_root()
            info = root.attrs.asdict().get(ROOT_ATTR)
        except Exception as exc:  # zarr raises several types for unreadable metadata
            raise StoreError(f"{path}: cannot read the zarr group: {exc}") from exc
        if not isinstance(info, dict):
            raise StoreError(f"{path} is a zarr group but not a terdagger episode store (no {ROOT_ATTR!r} attribute)")
        version = info.get("schema_version")
        if isinstance(version, bool) or version not in READABLE_SCHEMA_VERSIONS:
            raise StoreError(
                f"{path} was written with episode-store schema version {version!r} "
                f"(terdagger {info.get('terdagger_version', '?')}); this terdagger ({terdagger.__version__}) "
                f"reads schema versions {', '.join(map(str, READABLE_SCHEMA_VERSIONS))} only"
            )
        if version == 1:  # before image codecs and derived stores: lossless, frames of its own
            codec = LOSSLESS
            if "frames_from" in info:
                raise StoreError(f"{path}: a schema version 1 store cannot take its frames from another store")
        elif "image_codec" not in info:
            raise StoreError(f"{path}: schema version {version} store without an image_codec attribute")
        else:
            codec = ImageCodec.from_json(info["image_codec"], str(path))
        try:
            image_hw = tuple(int(s) for s in info["image_hw"])
            stored = {name: StepKey.from_json(d) for name, d in info["keys"].items()}
            extras = {k: v for k, v in stored.items() if k not in STEP_KEYS}
            expected = resolve_specs(image_hw, extras)  # type: ignore[arg-type]
        except (KeyError, TypeError, ValueError) as exc:
            raise StoreError(f"{path}: malformed {ROOT_ATTR!r} attributes: {exc}") from exc
        wrong = [k for k in expected if stored.get(k) != expected[k]]
        if wrong:
            raise StoreError(
                f"{path}: keys {wrong} differ from schema version {SCHEMA_VERSION}: "
                + "; ".join(f"{k}: stored {stored.get(k)}, expected {expected[k]}" for k in wrong)
            )
        self._info = info
        self._specs = expected
        self._codec = codec
        if "frames_from" in info and self._source is None:
            self._source = self._open_source(info["frames_from"])
        self._read_commit()
        self._open_arrays(root)

    def _read_commit(self) -> None:
        path = self._path / COMMIT_FILE
        try:
            record = json.loads(path.read_text())
            ends = [int(e) for e in record["episode_ends"]]
            metas = list(record["episode_meta"])
            version = record["schema_version"]
        except FileNotFoundError:
            raise StoreError(f"{self._path}: missing commit record {COMMIT_FILE}") from None
        except (ValueError, KeyError, TypeError) as exc:
            raise StoreError(f"{self._path}: malformed commit record {COMMIT_FILE}: {exc}") from exc
        if version != self.schema_version:
            raise StoreError(
                f"{self._path}: {COMMIT_FILE} has schema version {version!r}, expected {self.schema_version}"
            )
        if len(metas) != len(ends):
            raise StoreError(f"{self._path}: {len(ends)} episode_ends but {len(metas)} episode_meta entries")
        prev = 0
        for i, e in enumerate(ends):
            if e <= prev:
                raise StoreError(f"{self._path}: episode_ends must increase; episode {i} ends at {e} after {prev}")
            prev = e
        if self._source is not None:
            self._frames_cover = self._check_source(record.get("frames_source"))
        self._ends = ends
        self._episode_meta = metas

    def _open_arrays(self, root: zarr.Group) -> None:
        n = self.num_steps
        arrays: dict[str, zarr.Array] = {}
        for key, spec in self._specs.items():
            if spec.kind == "image" and self._source is not None:
                continue
            try:
                z = root[f"{DATA_GROUP}/{key}"]
            except KeyError:
                raise StoreError(
                    f"{self._path}: missing array {DATA_GROUP}/{key}"
                    + (f" (episodes 0-{len(self) - 1} lack key {key!r})" if len(self) else "")
                ) from None
            except Exception as exc:  # e.g. a codec this zarr does not know
                raise StoreError(f"{self._path}: cannot open array {DATA_GROUP}/{key}: {exc}") from exc
            if (
                not isinstance(z, zarr.Array)
                or np.dtype(z.dtype) != np.dtype(spec.dtype)
                or tuple(z.shape[1:]) != spec.shape
            ):
                raise StoreError(
                    f"{self._path}: array {key!r} is {getattr(z, 'dtype', '?')} {getattr(z, 'shape', '?')}, "
                    f"expected {spec.dtype} (steps, {', '.join(map(str, spec.shape))})"
                )
            if z.shape[0] < n:
                first_bad = next(i for i, e in enumerate(self._ends) if e > z.shape[0])
                raise StoreError(
                    f"{self._path}: array {key!r} holds {z.shape[0]} steps but the committed episodes "
                    f"need {n}: episode {first_bad} (steps {self._start(first_bad)}-{self._ends[first_bad]}) "
                    "is incomplete"
                )
            if spec.kind == "image":
                self._check_image_layout(key, z)
            arrays[key] = z
        self._arrays = arrays
        if self._source is not None:
            self._open_frame_rows(root)

    def _truncate_uncommitted(self) -> None:
        n = self.num_steps
        for z in self._own_arrays():
            if z.shape[0] != n:
                z.resize((n, *z.shape[1:]))

    def _own_arrays(self) -> list[zarr.Array]:
        """Every zarr array the store writes: its keys' and (a derived store) the frame rows."""
        return [*self._arrays.values(), *([self._frame_row_z] if self._frame_row_z is not None else [])]

    # ------------------------------------------------------------------ derived stores (frames of a source)
    def _open_source(self, record: Any) -> EpisodeStore:
        """The source store a derived store's ``frames_from`` attribute names, open read-only."""
        if not isinstance(record, Mapping) or not isinstance(record.get("path"), str):
            raise StoreError(f"{self._path}: malformed frames_from attribute {record!r} (expected {{'path': ...}})")
        src = (self._path.resolve() / record["path"]).resolve()
        if src == self._path.resolve():
            raise StoreError(f"{self._path}: frames_from names the store itself")
        if not src.is_dir():
            raise StoreError(
                f"{self._path}: its camera frames are rows of the store {record['path']!r} ({src}), which is missing"
            )
        try:
            source = EpisodeStore.open(src, "r", verify=False)
        except StoreError as exc:
            raise StoreError(f"{self._path}: its frame source {src} does not open: {exc}") from None
        if source._info.get("store_id") != record.get("store_id"):
            source.close()
            raise StoreError(
                f"{self._path}: its frame source {src} was replaced since this store was built (store id "
                f"{source._info.get('store_id')!r}, recorded {record.get('store_id')!r}); rebuild this store"
            )
        return source

    def _check_source(self, frames_source: Any) -> int:
        """Check the commit record's ``frames_source`` against the source store; the episodes it covers."""
        source = self._source
        assert source is not None
        try:
            cover = int(frames_source["episodes"])
            fingerprint = frames_source["fingerprint"]
        except (TypeError, KeyError, ValueError) as exc:
            raise StoreError(f"{self._path}: malformed frames_source in {COMMIT_FILE}: {exc!r}") from None
        if cover > len(source):
            source.refresh()
        if cover > len(source):
            raise StoreError(
                f"{self._path}: its frames come from the first {cover} episodes of {source.path}, "
                f"which holds {len(source)}; the source changed since this store was built"
            )
        if cover and _frames_fingerprint(source, cover) != fingerprint:
            raise StoreError(
                f"{self._path}: the first {cover} episodes of its frame source {source.path} changed since this "
                "store was built (episodes, their meta or the image codec differ); rebuild this store"
            )
        return cover

    def _open_frame_rows(self, root: zarr.Group) -> None:
        n = self.num_steps
        try:
            z = root[f"{DATA_GROUP}/{FRAME_ROW}"]
        except KeyError:
            raise StoreError(f"{self._path}: a derived store without its {DATA_GROUP}/{FRAME_ROW} array") from None
        if not isinstance(z, zarr.Array) or np.dtype(z.dtype) != np.int64 or z.ndim != 1 or z.shape[0] < n:
            raise StoreError(
                f"{self._path}: {DATA_GROUP}/{FRAME_ROW} is {getattr(z, 'dtype', '?')} {getattr(z, 'shape', '?')}, "
                f"expected int64 ({n},)"
            )
        rows = np.asarray(z[:n], dtype=np.int64)
        assert self._source is not None
        limit = self._source.episode_ends()[self._frames_cover - 1] if self._frames_cover else 0
        if rows.size and (rows.min() < 0 or rows.max() >= limit):
            raise StoreError(
                f"{self._path}: frame rows outside the {limit} steps of the source episodes it records "
                f"({self._source.path})"
            )
        self._frame_row_z = z
        self._frame_rows = rows

    def _check_image_layout(self, key: str, z: zarr.Array) -> None:
        """The image array is encoded as the ``image_codec`` attribute says (else one StoreError line)."""
        found = _frame_codec_of(z)
        want = self._codec
        if want.lossy and (found is None or (found.format, found.quality) != (want.type, want.quality)):
            got = "lossless" if found is None else f"{found.format} {found.quality}"
            raise StoreError(
                f"{self._path}: image_codec attribute {want.to_json()} but array {DATA_GROUP}/{key} is {got}"
            )
        if not want.lossy and found is not None:
            raise StoreError(
                f"{self._path}: image_codec attribute says lossless but array {DATA_GROUP}/{key} is "
                f"{found.format} {found.quality}"
            )

    def _check_compatible(self, meta_json: Mapping[str, Any], specs: Mapping[str, StepKey]) -> None:
        if dict(specs) != self._specs:
            raise StoreError(
                f"{self._path} exists with keys {_describe(self._specs)}, not {_describe(specs)} "
                "(image size or extras differ)"
            )
        stored = self._info["meta"]
        absent = object()
        differ = {k: (stored.get(k, "<absent>"), v) for k, v in meta_json.items() if stored.get(k, absent) != v}
        if differ:
            raise StoreError(
                f"{self._path} exists with different meta: "
                + ", ".join(f"{k}: stored {a!r} vs given {b!r}" for k, (a, b) in differ.items())
            )

    # ------------------------------------------------------------------ writing
    def add_episode(
        self,
        steps: Mapping[str, Any],
        episode_meta: Mapping[str, Any] | None = None,
        frame_rows: Any = None,
    ) -> int:
        """Validate and append one complete episode; it becomes visible only once fully written.

        Args:
            steps: key -> array ``(T, *per_step)`` for every key of :attr:`specs` (see
                :data:`terdagger.data.STEP_KEYS`), e.g. ``front`` (T, H, W, 3) uint8, ``ee_pose`` (T, 7).
                Not modified. A derived store (``frames_from``) takes no image keys: see ``frame_rows``.
            episode_meta: JSON-serialisable facts about the episode (seed, success, ...).
            frame_rows: derived stores only: ``(T,)`` integer rows of the source store whose camera frames
                (every image key) step ``t`` shows, e.g. ``source.episode_slice(j).start + t_j``.

        Returns:
            The new episode's index.

        Raises:
            InvalidEpisodeError: naming the episode index and the key; nothing is written.
            StoreError: the store is read-only or closed.
        """
        self._check_open()
        if self._mode != "a":
            raise StoreError(f"{self._path} is open read-only; open it with mode='a' to append")
        index = len(self)
        if self._source is None:
            if frame_rows is not None:
                raise InvalidEpisodeError(
                    f"episode {index}: frame_rows is for a derived store (frames_from); {self._path} has its own"
                )
            arrays = validate_episode(steps, self._specs, index)
            rows = None
        else:
            arrays, rows = self._validate_derived(steps, frame_rows, index)
        if episode_meta is not None and not isinstance(episode_meta, Mapping):
            raise InvalidEpisodeError(
                f"episode {index}: episode_meta must be a dict, got {type(episode_meta).__name__}"
            )
        try:
            meta_json = to_jsonable(dict(episode_meta or {}), f"episode {index} meta")
        except StoreError as exc:
            raise InvalidEpisodeError(str(exc)) from None
        start = self.num_steps
        end = start + len(next(iter(arrays.values())))
        frames_source = None
        if rows is not None:
            assert self._source is not None
            cover = max(self._frames_cover, int(np.searchsorted(self._source.episode_ends(), rows.max(), "right")) + 1)
            frames_source = (cover, _frames_fingerprint(self._source, cover))
            arrays = {**arrays, FRAME_ROW: rows}
        with deferred_sigint():
            # 1. rows past the committed end: invisible to readers until step 2.
            for key, arr in arrays.items():
                z = self._frame_row_z if key == FRAME_ROW else self._arrays[key]
                assert z is not None
                z.resize((end, *z.shape[1:]))
                z[start:end] = arr
                _stage(f"write:{key}")
            _stage("before_commit")
            # 2. commit: atomically replace the record listing the complete episodes.
            ends = [*self._ends, end]
            metas = [*self._episode_meta, meta_json]
            record = _commit_record(ends, metas, self.schema_version, frames_source)
            write_json_atomic(self._path / COMMIT_FILE, record, before_replace=lambda: _stage("commit_replace"))
            self._ends, self._episode_meta = ends, metas
            if rows is not None and frames_source is not None:
                self._frame_rows = np.concatenate([self._frame_rows, rows])
                self._frames_cover = frames_source[0]
        _stage("after_commit")
        return index

    def _validate_derived(self, steps: Mapping[str, Any], frame_rows: Any, index: int) -> tuple[dict, np.ndarray]:
        """A derived store's episode: the non-image keys, checked, and the source rows ``(T,)`` int64."""
        source = self._source
        assert source is not None
        images = [k for k, s in self._specs.items() if s.kind == "image"]
        if isinstance(steps, Mapping) and any(k in steps for k in images):
            raise InvalidEpisodeError(
                f"episode {index}: {self._path} takes its frames from {source.path}: give frame_rows, not "
                f"{[k for k in images if k in steps]}"
            )
        if frame_rows is None:
            raise InvalidEpisodeError(f"episode {index}: a derived store needs frame_rows (rows of {source.path})")
        arrays = validate_episode(steps, {k: s for k, s in self._specs.items() if s.kind != "image"}, index)
        rows = np.asarray(frame_rows)
        T = len(next(iter(arrays.values())))
        if rows.shape != (T,) or not np.issubdtype(rows.dtype, np.integer):
            raise InvalidEpisodeError(
                f"episode {index}: frame_rows must be ({T},) integers (one source row per step), got "
                f"{rows.dtype} {rows.shape}"
            )
        rows = rows.astype(np.int64)
        if rows.max() >= source.num_steps:
            source.refresh()  # another process may have appended to the source since it was opened
        if rows.min() < 0 or rows.max() >= source.num_steps:
            raise InvalidEpisodeError(
                f"episode {index}: frame_rows must lie in [0, {source.num_steps}) (the steps of {source.path}), "
                f"got [{rows.min()}, {rows.max()}]"
            )
        return arrays, rows

    # ------------------------------------------------------------------ reading
    def __len__(self) -> int:
        return len(self._ends)

    @property
    def path(self) -> Path:
        return self._path

    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def num_steps(self) -> int:
        """Committed steps over all episodes (rows of every flat array)."""
        return self._ends[-1] if self._ends else 0

    @property
    def specs(self) -> dict[str, StepKey]:
        """Key name -> spec, required keys first, then extras."""
        return dict(self._specs)

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self._specs)

    @property
    def schema_version(self) -> int:
        """The store's own schema version (appending keeps it)."""
        return int(self._info["schema_version"])

    @property
    def image_codec(self) -> ImageCodec:
        """How the camera frames are stored (lossless for schema version 1 stores; a derived store's are its
        source's)."""
        return self._codec

    @property
    def frames_source(self) -> EpisodeStore | None:
        """A derived store's frame source (open read-only), else None."""
        return self._source

    @property
    def image_hw(self) -> tuple[int, int]:
        h, w = self._info["image_hw"]
        return int(h), int(w)

    @property
    def meta(self) -> dict[str, Any]:
        """Store metadata (a copy): the ``meta`` given at creation plus ``image_hw``, ``terdagger_version``
        (that created the store) and ``schema_version``."""
        out = copy.deepcopy(self._info["meta"])
        out.update(
            image_hw=self.image_hw,
            terdagger_version=self._info["terdagger_version"],
            schema_version=self._info["schema_version"],
        )
        return out

    def episode_ends(self) -> np.ndarray:
        """``(N,)`` int64, exclusive end row of each episode."""
        return np.asarray(self._ends, dtype=np.int64)

    def episode_lengths(self) -> np.ndarray:
        """``(N,)`` int64, steps per episode."""
        return np.diff(np.asarray([0, *self._ends], dtype=np.int64))

    def episode_meta(self, i: int) -> dict[str, Any]:
        """The ``episode_meta`` given to :meth:`add_episode` for episode ``i`` (a copy)."""
        return copy.deepcopy(self._episode_meta[self._index(i)])

    def episode_slice(self, i: int) -> slice:
        """Rows of episode ``i`` in the flat arrays: ``store.array(k)[store.episode_slice(i)]``."""
        i = self._index(i)
        return slice(self._start(i), self._ends[i])

    def get_episode(self, i: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Episode ``i`` as fresh numpy arrays, key -> ``(T, *per_step)``; ``keys`` defaults to all keys."""
        self._check_open()
        sl = self.episode_slice(i)
        names = self._check_keys(keys)
        return {k: np.asarray(self._view(k)[sl]) for k in names}

    def array(self, key: str) -> StepArray:
        """The flat array of ``key`` over all committed steps, ``(num_steps, *per_step)``, read lazily (a derived
        store's image keys read the source's frames)."""
        self._check_open()
        (name,) = self._check_keys([key])
        return self._view(name)

    def _view(self, key: str) -> StepArray:
        if key in self._arrays:
            return StepArray(self._arrays[key], self.num_steps, key)
        assert self._source is not None
        return StepArray(None, self.num_steps, key, base=self._source.array(key), rows=self._frame_rows)

    def verify(self, images: bool = False) -> None:
        """Check every committed episode's values (NaN/inf, unit quaternions, tag ranges) and lengths.

        Args:
            images: also decode the image arrays (their dtype and shape are guaranteed by zarr; this
                only catches unreadable chunks).

        Raises:
            InvalidEpisodeError: naming the first bad episode and key.
        """
        self._check_open()
        keys = [k for k, s in self._specs.items() if images or s.kind != "image"]
        flat = {k: np.asarray(self._view(k)[: self.num_steps]) for k in keys}
        specs = {k: self._specs[k] for k in keys}
        for i in range(len(self)):
            sl = slice(self._start(i), self._ends[i])
            validate_episode({k: v[sl] for k, v in flat.items()}, specs, i)

    def refresh(self) -> None:
        """Re-read the commit record (and array shapes) to see episodes another process committed since."""
        self._check_open()
        self._read_commit()
        self._open_arrays(self._open_root())

    # ------------------------------------------------------------------ size on disk
    def nbytes_on_disk(self) -> int:
        """Bytes of all files of the store (apparent sizes), metadata and the commit record included."""
        return sum(p.stat().st_size for p in self._path.rglob("*") if p.is_file())

    def nbytes_by_key(self) -> dict[str, int]:
        """Bytes on disk of each key's array (chunks + its zarr.json); a derived store's image keys hold none and
        its frame rows are listed as ``frame_row``."""
        out = {}
        for key in (*self._specs, *([FRAME_ROW] if self._source is not None else [])):
            d = self._path / DATA_GROUP / key
            out[key] = sum(p.stat().st_size for p in d.rglob("*") if p.is_file()) if d.is_dir() else 0
        return out

    def bytes_per_episode(self) -> float:
        """Mean bytes on disk per committed episode (``nbytes_on_disk() / len(self)``)."""
        if not len(self):
            raise StoreError(f"{self._path} holds no episodes; bytes per episode is undefined")
        return self.nbytes_on_disk() / len(self)

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Release the writer lock; the object is unusable afterwards. Idempotent."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None
        if self._source is not None:
            self._source.close()
        self._closed = True

    def __enter__(self) -> EpisodeStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else self._mode
        return f"EpisodeStore({str(self._path)!r}, {state}, episodes={len(self)}, steps={self.num_steps})"

    # ------------------------------------------------------------------ helpers
    def _open_root(self) -> zarr.Group:
        read_only = self._mode == "r"
        return zarr.open_group(LocalStore(self._path, read_only=read_only), mode="r" if read_only else "r+")

    def _check_open(self) -> None:
        if self._closed:
            raise StoreError(f"{self._path}: the store is closed")

    def _index(self, i: int) -> int:
        n = len(self)
        if not isinstance(i, (int, np.integer)) or not -n <= int(i) < n:
            raise IndexError(f"episode {i!r} out of range: the store has {n} episodes")
        return int(i) % n

    def _start(self, i: int) -> int:
        return self._ends[i - 1] if i > 0 else 0

    def _check_keys(self, keys: Iterable[str] | None) -> list[str]:
        if keys is None:
            return list(self._specs)
        names = [keys] if isinstance(keys, str) else list(keys)
        unknown = [k for k in names if k not in self._specs]
        if unknown:
            raise KeyError(f"unknown keys {unknown}; the store's keys are {list(self._specs)}")
        return names


def convert_store(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    image_codec: ImageCodec | str | None,
    overwrite: bool = False,
) -> EpisodeStore:
    """Rewrite the store at ``src`` as a new store at ``dst`` whose frames use ``image_codec``.

    The new store (current schema version) has the same meta, keys, episodes and episode meta; every non-image
    array is copied bit-exact, images are re-encoded (a lossy source converted to lossless keeps its losses; a
    derived store's frames are read from its source, so the new store holds its own).
    It is built under a temporary name beside ``dst`` and renamed into place: an exception or a kill mid-way
    leaves nothing at ``dst`` (an old store there stays as it was). ``dst`` may equal ``src`` with ``overwrite``;
    an old store at ``dst`` is locked for the conversion, so one open for appending elsewhere is refused.

    Args:
        src: an episode store (any readable schema version); only read.
        dst: the new store's directory; must not exist unless ``overwrite`` (and then only an episode store
            or an empty directory is replaced).
        image_codec: see :meth:`EpisodeStore.create` (None: lossless).

    Returns:
        The new store, open read-only.
    """
    src, dst = Path(src), Path(dst)
    codec = ImageCodec.parse(image_codec)
    lock = None
    if dst.exists() or dst.is_symlink():
        if not overwrite:
            raise StoreError(f"{dst} already exists; pass overwrite=True (--overwrite) to replace it")
        if not dst.is_dir() or dst.is_symlink() or not ((dst / "zarr.json").is_file() or not any(dst.iterdir())):
            raise StoreError(f"{dst} exists and is not an episode store (no zarr.json); refusing to replace it")
        if (dst / "zarr.json").is_file():
            try:
                lock = WriterLock(dst / LOCK_FILE)
            except BlockingIOError:
                raise StoreError(f"{dst} is open for appending by another process; not replacing it") from None
    try:
        return _convert(src, dst, codec)
    finally:
        if lock is not None:
            lock.release()


def _convert(src: Path, dst: Path, codec: ImageCodec) -> EpisodeStore:
    with EpisodeStore.open(src, "r") as source:
        extras = {k: spec for k, spec in source.specs.items() if k not in STEP_KEYS}
        dst.parent.mkdir(parents=True, exist_ok=True)
        tmp = dst.with_name(f".{dst.name}{TMP_MARKER}{uuid.uuid4().hex}")
        try:
            out = EpisodeStore.create(tmp, source._info["meta"], source.image_hw, extras, image_codec=codec)
            try:
                for i in range(len(source)):
                    out.add_episode(source.get_episode(i), source.episode_meta(i))
                    _stage(f"convert:episode:{i}")
            finally:
                out.close()
            _stage("convert:before_rename")
            move_into_place(tmp, dst)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return EpisodeStore.open(dst, "r")


def _check_is_zarr_v3(path: Path) -> None:
    if not (path / "zarr.json").is_file():
        hint = " (found .zgroup: a zarr v2 store)" if (path / ".zgroup").exists() else ""
        raise StoreError(f"{path} is not a terdagger episode store: no zarr.json{hint}")


def _commit_record(
    ends: Sequence[int],
    metas: Sequence[Mapping[str, Any]],
    version: int,
    frames_source: tuple[int, str | None] | None = None,
) -> dict[str, Any]:
    """The commit record; a derived store's also names the source episodes its frame rows reach into and their
    fingerprint, ``frames_source = {episodes, fingerprint}``, committed with the episodes that need them."""
    record: dict[str, Any] = {"schema_version": version, "episode_ends": list(ends), "episode_meta": list(metas)}
    if frames_source is not None:
        record["frames_source"] = {"episodes": frames_source[0], "fingerprint": frames_source[1]}
    return record


def _frames_from_record(
    source: EpisodeStore | str | os.PathLike[str], path: Path, image_hw: tuple[int, int], image_codec: Any
) -> dict[str, Any]:
    """What a new derived store at ``path`` records of its frame source (plus the codec its frames have)."""
    if image_codec is not None:
        raise StoreError("a derived store (frames_from) keeps its source's frames: leave image_codec unset")
    opened = None if isinstance(source, EpisodeStore) else EpisodeStore.open(source, "r", verify=False)
    src = opened or source
    assert isinstance(src, EpisodeStore)
    try:
        if tuple(int(s) for s in image_hw) != src.image_hw:
            raise StoreError(f"image_hw {tuple(image_hw)} differs from the frame source's {src.image_hw} ({src.path})")
        if src.schema_version < 2:
            raise StoreError(
                f"{src.path} is a schema version {src.schema_version} store: `terdagger store convert` it to "
                f"version {SCHEMA_VERSION} to index its frames"
            )
        return {
            "path": os.path.relpath(src.path.resolve(), path.resolve()),
            "store_id": src._info.get("store_id"),
            "image_codec": src.image_codec.to_json(),
        }
    finally:
        if opened is not None:
            opened.close()


def _frames_fingerprint(source: EpisodeStore, episodes: int) -> str:
    """sha256 of what identifies the frames of a store's first ``episodes`` episodes: its id (new for every store
    made, a conversion included), image size and codec, and those episodes' ends and meta. Appending episodes
    leaves it unchanged."""
    doc = {
        "store_id": source._info.get("store_id"),
        "image_hw": list(source.image_hw),
        "image_codec": source.image_codec.to_json(),
        "episode_ends": source._ends[:episodes],
        "episode_meta": source._episode_meta[:episodes],
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _frame_codec_of(z: zarr.Array) -> FrameCodec | None:
    """The :class:`FrameCodec` an image array is written with (inside its sharding codec), or None (blosc)."""
    for codec in z.metadata.codecs:  # type: ignore[union-attr]
        if isinstance(codec, FrameCodec):
            return codec
        for inner in getattr(codec, "codecs", ()):
            if isinstance(inner, FrameCodec):
                return inner
    return None


def _describe(specs: Mapping[str, StepKey]) -> str:
    return "{" + ", ".join(f"{k}: {s.dtype}{list(s.shape)}" for k, s in specs.items()) + "}"


__all__ = ["EpisodeStore", "StepArray", "InvalidEpisodeError", "StoreError", "convert_store"]
