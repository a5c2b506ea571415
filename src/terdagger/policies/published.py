"""Published checkpoints: a policy's weights as one ``.safetensors`` file, and a folder of them named by a manifest.

A published file holds the model's state dict (the normaliser's buffers included) and, in the safetensors
header's metadata (string -> string), what loading needs; no optimiser state::

    {"schema": "terdagger.published", "schema_version": "1",
     "policy_type": "base", "config": "{...}",              # json of config_to_dict(config)
     "config_schema_version": "2",                           # the policy checkpoint schema the config is of
     "normalizer": "{...}",                                  # json: a readable copy of the statistics
     "dtype": "float32" | "float16", "meta": "{...}"}        # json: the source checkpoint's meta

``float16`` stores the floating-point weights in half precision (the normaliser's statistics stay float32);
reading casts them back to float32. :func:`read_published` returns the dict :func:`~terdagger.policies.
checkpoint.read_checkpoint` returns for a torch checkpoint, and ``read_checkpoint`` (so ``load_model``,
``load_policy``, ``terdagger eval``, ``--init``) reads a ``.safetensors`` path through it, with the same checks.

A published folder (``terdagger publish``)::

    DIR/manifest.json      {"schema": "terdagger.published", "schema_version": 1, "dtype": ...,
                            "base": {"file", "policy_type", "sha256", "bytes", "source"},
                            "residuals": [{...}, ...],        # none, one, or several (an ensemble: their mean)
                            "eval_options": {"seam_blend_steps": B}, "created_by": "terdagger X.Y.Z"}
    DIR/base.safetensors, DIR/residual.safetensors (or residual_0, residual_1, ... for an ensemble)

Every file is written atomically (temporary file, fsync, rename) and the manifest last, after any old one was
removed: an interrupted publish leaves no manifest, never one naming files it did not write. Reading checks each
file's sha256 against the manifest: the folder's (:func:`read_manifest`), and a single file's too when a manifest
beside it names it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import struct
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import torch

from terdagger.errors import UsageError
from terdagger.policies.checkpoint import SCHEMA, SCHEMA_VERSION, PolicyModel, load_model
from terdagger.policies.config import ChunkPolicyConfig, config_to_dict
from terdagger.policies.errors import CheckpointError, CheckpointMismatchError

PUBLISHED_SCHEMA = "terdagger.published"
PUBLISHED_VERSION = 1
SUFFIX = ".safetensors"
MANIFEST = "manifest.json"
DTYPES = ("float32", "float16")
EVAL_OPTIONS = ("seam_blend_steps",)  # the eval options a manifest may name (EvalOptions' fields)
_TORCH_DTYPES = {"float32": torch.float32, "float16": torch.float16}
_FP16_MAX = float(torch.finfo(torch.float16).max)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _write_bytes_atomic(path: Path, data: bytes) -> None:
    """``data`` to ``path``: readers (and a crash) see the old file or the new one, never a part."""
    from terdagger.data._fs import TMP_MARKER, fsync_dir  # (here: reading a published file needs no zarr)

    tmp = path.with_name(f"{path.name}{TMP_MARKER}{uuid.uuid4().hex}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    fsync_dir(path.parent)


def published_bytes(model: PolicyModel, dtype: str = "float32", meta: dict[str, Any] | None = None) -> bytes:
    """``model`` as the bytes of a published file; ``dtype`` float16 halves the floating-point weights (not the
    normaliser's statistics) and refuses weights beyond float16's range."""
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    from safetensors.torch import save

    tensors: dict[str, torch.Tensor] = {}
    for key, value in model.state_dict().items():
        t = value.detach().cpu().contiguous().clone()  # a copy: safetensors refuses tensors sharing storage
        if dtype != "float32" and t.is_floating_point() and not key.startswith("normalizer."):
            peak = float(t.abs().max()) if t.numel() else 0.0
            if peak > _FP16_MAX:
                raise ValueError(f"weight {key} reaches {peak:.3g}, beyond float16's {_FP16_MAX:.0f}: publish float32")
            t = t.to(_TORCH_DTYPES[dtype])
        tensors[key] = t
    metadata = {
        "schema": PUBLISHED_SCHEMA,
        "schema_version": str(PUBLISHED_VERSION),
        "policy_type": model.config.type,
        "config": json.dumps(config_to_dict(model.config)),
        "config_schema_version": str(SCHEMA_VERSION),
        "normalizer": json.dumps(model.normalizer.stats()),
        "dtype": dtype,
        "meta": json.dumps(meta or {}),
    }
    return save(tensors, metadata=metadata)


def save_published(
    path: str | Path, model: PolicyModel, dtype: str = "float32", meta: dict[str, Any] | None = None
) -> str:
    """Write ``model`` as a published file at ``path`` (atomically); returns its sha256."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = published_bytes(model, dtype, meta)
    _write_bytes_atomic(path, data)
    return _sha256(data)


def _header_metadata(data: bytes) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors file's header (the file already parsed by safetensors)."""
    (n,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8 : 8 + n]).get("__metadata__") or {}


def _json_field(meta: dict[str, str], key: str, path: Path) -> Any:
    if key not in meta:
        raise CheckpointError(f"{path}: published file has no {key!r} in its metadata")
    try:
        return json.loads(meta[key])
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}: its metadata {key!r} is not JSON ({exc})") from None


def read_published(path: str | Path) -> dict[str, Any]:
    """A published file as the dict ``read_checkpoint`` returns for a torch checkpoint (float32 weights), after
    checking that it is one (and, when a manifest beside it names it, its sha256). ``read_checkpoint`` then
    checks its policy type and config schema as for any checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such published file")
    from safetensors import SafetensorError
    from safetensors.torch import load

    data = path.read_bytes()
    try:
        tensors = load(data)
        meta = _header_metadata(data)
    except (SafetensorError, struct.error, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable safetensors file ({type(exc).__name__}: {exc})") from None
    if meta.get("schema") != PUBLISHED_SCHEMA:
        raise CheckpointError(
            f"{path}: not a terdagger published policy (expected schema {PUBLISHED_SCHEMA!r}, "
            f"got {meta.get('schema')!r})"
        )
    if meta.get("schema_version") != str(PUBLISHED_VERSION):
        raise CheckpointError(
            f"{path}: published format version {meta.get('schema_version')!r}; this terdagger reads version "
            f"{PUBLISHED_VERSION}"
        )
    _check_beside_manifest(path, data)
    try:
        config_version = int(meta.get("config_schema_version", ""))
    except ValueError:
        raise CheckpointError(
            f"{path}: config_schema_version {meta.get('config_schema_version')!r} is not a version number"
        ) from None
    return {
        "schema": SCHEMA,
        "schema_version": config_version,  # read_checkpoint migrates or refuses another one
        "policy_type": meta.get("policy_type"),
        "config": _json_field(meta, "config", path),
        "model": {k: v.float() if v.dtype == torch.float16 else v for k, v in tensors.items()},
        "normalizer": _json_field(meta, "normalizer", path),
        "meta": _json_field(meta, "meta", path),
        "published": {"dtype": meta.get("dtype", "float32"), "sha256": _sha256(data)},
    }


def _check_beside_manifest(path: Path, data: bytes) -> None:
    """Check ``data`` against the sha256 that a terdagger manifest beside ``path`` records for it (if any)."""
    manifest = path.parent / MANIFEST
    if not manifest.is_file():
        return
    with contextlib.suppress(OSError, UnicodeDecodeError, json.JSONDecodeError):  # unreadable: refused below
        doc = json.loads(manifest.read_text())
        if not isinstance(doc, dict) or doc.get("schema") != PUBLISHED_SCHEMA:
            return  # another tool's manifest
    doc = _manifest_doc(manifest)
    for entry in _entries(doc, manifest):
        if entry["file"] == path.name:
            _check_sha256(path, _sha256(data), entry["sha256"], manifest)


def _check_sha256(path: Path, found: str, recorded: str, manifest: Path) -> None:
    if found != recorded:
        raise CheckpointError(
            f"{path}: sha256 mismatch: {manifest} records {recorded[:16]}..., the file has {found[:16]}... "
            "(changed or damaged since it was published)"
        )


@dataclass(frozen=True)
class Published:
    """A published folder as its manifest names it (paths absolute within the folder)."""

    manifest: Path
    base: Path
    residuals: tuple[Path, ...]
    eval_options: dict[str, int]
    dtype: str


def is_published_folder(path: str | Path) -> bool:
    """Whether ``path`` names a published folder: a directory, or its ``manifest.json``."""
    path = Path(path)
    return path.is_dir() or path.name == MANIFEST


def _manifest_doc(manifest: Path) -> dict[str, Any]:
    try:
        doc = json.loads(manifest.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{manifest}: not a readable manifest ({type(exc).__name__}: {exc})") from None
    if not isinstance(doc, dict) or doc.get("schema") != PUBLISHED_SCHEMA:
        got = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
        raise CheckpointError(
            f"{manifest}: not a terdagger manifest (expected schema {PUBLISHED_SCHEMA!r}, got {got!r})"
        )
    if doc.get("schema_version") != PUBLISHED_VERSION:
        raise CheckpointError(
            f"{manifest}: manifest version {doc.get('schema_version')!r}; this terdagger reads version "
            f"{PUBLISHED_VERSION}"
        )
    return doc


def _entries(doc: dict[str, Any], manifest: Path) -> list[dict[str, Any]]:
    """The manifest's file entries (base first), each checked for a plain file name and a sha256."""
    residuals = doc.get("residuals", [])
    if "base" not in doc or not isinstance(residuals, list):
        raise CheckpointError(f"{manifest}: a manifest needs 'base' and a list 'residuals'")
    entries = [doc["base"], *residuals]
    for entry in entries:
        name = entry.get("file") if isinstance(entry, dict) else None
        if not isinstance(name, str) or Path(name).name != name or not name.endswith(SUFFIX):
            raise CheckpointError(f"{manifest}: an entry's file must be a {SUFFIX} name in the folder, got {name!r}")
        if not isinstance(entry.get("sha256"), str):
            raise CheckpointError(f"{manifest}: the entry of {name} has no sha256")
    return entries


def read_manifest(path: str | Path) -> Published:
    """The published folder ``path`` (the folder or its ``manifest.json``), after checking the manifest and every
    file it names against its sha256 (:class:`CheckpointError` with the reason)."""
    path = Path(path)
    manifest = path / MANIFEST if path.is_dir() else path
    if not manifest.is_file():
        raise CheckpointError(f"{path}: no {MANIFEST} (not a published folder; `terdagger publish` writes one)")
    doc = _manifest_doc(manifest)
    entries = _entries(doc, manifest)
    for entry in entries:
        file = manifest.parent / entry["file"]
        if not file.is_file():
            raise CheckpointError(f"{manifest}: names {entry['file']}, which is not in {manifest.parent}")
        _check_sha256(file, _sha256(file.read_bytes()), entry["sha256"], manifest)
    options = doc.get("eval_options", {})
    if not isinstance(options, dict):
        raise CheckpointError(f"{manifest}: eval_options must be an object, got {options!r}")
    unknown = sorted(set(options) - set(EVAL_OPTIONS))
    if unknown:
        raise CheckpointError(
            f"{manifest}: eval option(s) {unknown} this terdagger does not know (known: {EVAL_OPTIONS})"
        )
    for key, value in options.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise CheckpointError(f"{manifest}: eval option {key} must be an int >= 0, got {value!r}")
    return Published(
        manifest=manifest,
        base=manifest.parent / entries[0]["file"],
        residuals=tuple(manifest.parent / e["file"] for e in entries[1:]),
        eval_options=dict(options),
        dtype=str(doc.get("dtype", "float32")),
    )


class EvalInputs(NamedTuple):
    """What an evaluation loads: the base file, the residual files, the seam blend, and the manifest (if any)."""

    policy: Path
    residual: tuple[Path, ...]
    seam_blend_steps: int
    manifest: Path | None


def resolve_eval_inputs(
    policy: str | Path, residual: tuple[str | Path, ...] = (), seam_blend_steps: int | None = None
) -> EvalInputs:
    """``policy`` a checkpoint or published file: as given (``seam_blend_steps`` None: 0). A published folder (or
    its manifest): its base, residual(s) and eval options; a ``residual`` beside it, or a ``seam_blend_steps``
    other than the manifest's, is a :class:`UsageError` (the manifest names what its files are evaluated with)."""
    if not is_published_folder(policy):
        return EvalInputs(Path(policy), tuple(Path(p) for p in residual), seam_blend_steps or 0, None)
    pub = read_manifest(policy)
    if residual:
        raise UsageError(
            f"--residual cannot be combined with the published folder {pub.manifest.parent}, whose manifest names "
            f"its residual(s); drop --residual, or pass --policy {pub.base} with the residual files"
        )
    blend = pub.eval_options.get("seam_blend_steps", 0)
    if seam_blend_steps is not None and seam_blend_steps != blend:
        raise UsageError(
            f"--seam-blend-steps {seam_blend_steps} differs from the {blend} that {pub.manifest} names; drop it"
        )
    return EvalInputs(pub.base, pub.residuals, blend, pub.manifest)


def publish(
    out: str | Path,
    policy: str | Path,
    residuals: tuple[str | Path, ...] = (),
    dtype: str = "float32",
    seam_blend_steps: int = 0,
    overwrite: bool = False,
) -> Published:
    """Write the base checkpoint ``policy`` and its ``residuals`` (several: an ensemble) as a published folder
    ``out``, with ``seam_blend_steps`` as its eval option; returns it as :func:`read_manifest` reads it back."""
    from terdagger import __version__
    from terdagger.data._fs import fsync_dir, write_json_atomic

    out = Path(out)
    manifest = out / MANIFEST
    if manifest.exists() and not overwrite:
        raise FileExistsError(f"{out} already holds a published folder ({manifest}); pass overwrite to replace it")
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    base, base_ckpt = load_model(policy)
    if not isinstance(base.config, ChunkPolicyConfig):
        raise CheckpointMismatchError(
            f"{policy}: holds a {base.config.type!r} policy; the base must be a chunk policy (act, filic, base)"
        )
    room = base.config.chunk_size - max(1, base.config.chunk_size // 2)  # eval executes half of each chunk
    if not isinstance(seam_blend_steps, int) or not 0 <= seam_blend_steps <= room:
        raise ValueError(f"seam_blend_steps must be an int in [0, {room}] for this base, got {seam_blend_steps!r}")
    members = [load_model(p, expect_type="residual") for p in residuals]
    names = ["residual.safetensors"] if len(members) == 1 else [f"residual_{i}{SUFFIX}" for i in range(len(members))]
    blobs = [
        ("base.safetensors", policy, base, published_bytes(base, dtype, base_ckpt.get("meta"))),
        *(
            (name, src, model, published_bytes(model, dtype, ckpt.get("meta")))
            for name, src, (model, ckpt) in zip(names, residuals, members)
        ),
    ]
    out.mkdir(parents=True, exist_ok=True)
    stale: set[str] = set()  # the old manifest's files (an unreadable one's: none)
    if manifest.exists():  # from here until the new manifest is in place the folder has none
        with contextlib.suppress(CheckpointError):
            stale = {e["file"] for e in _entries(_manifest_doc(manifest), manifest)}
        manifest.unlink()
        fsync_dir(out)
    entries = []
    for name, src, model, data in blobs:
        _write_bytes_atomic(out / name, data)
        entries.append(
            {
                "file": name,
                "policy_type": model.config.type,
                "sha256": _sha256(data),
                "bytes": len(data),
                "source": str(src),
            }
        )
    doc = {
        "schema": PUBLISHED_SCHEMA,
        "schema_version": PUBLISHED_VERSION,
        "dtype": dtype,
        "base": entries[0],
        "residuals": entries[1:],
        "eval_options": {"seam_blend_steps": seam_blend_steps},
        "created_by": f"terdagger {__version__}",
    }
    write_json_atomic(manifest, doc, indent=1)
    for old_file in stale - {e["file"] for e in entries}:  # named by the old manifest, not by the new one
        with contextlib.suppress(FileNotFoundError):
            (out / old_file).unlink()
    return read_manifest(manifest)


__all__ = [
    "PUBLISHED_SCHEMA",
    "PUBLISHED_VERSION",
    "SUFFIX",
    "MANIFEST",
    "DTYPES",
    "EVAL_OPTIONS",
    "published_bytes",
    "save_published",
    "read_published",
    "Published",
    "is_published_folder",
    "read_manifest",
    "EvalInputs",
    "resolve_eval_inputs",
    "publish",
]
