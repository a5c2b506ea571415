"""Policy checkpoints: one ``torch.save`` dict holding schema, type, config, weights and statistics.

::

    {"schema": "terdagger.policy", "schema_version": 2,
     "policy_type": "base", "config": {...},           # config_to_dict(config)
     "model": state_dict,                                # includes the normaliser's buffers
     "normalizer": {"ee_pose_mean": [...], ...},         # readable copy of the same statistics
     "meta": {...},                                      # JSON-able: versions, epoch, data, losses
     "train_state": {...}}                               # optional: optimiser, epoch (for --resume)

Loading is ``weights_only=True`` (no pickled code runs). Every mismatch (not a checkpoint, another
schema version, another policy type, another config) raises :class:`CheckpointError` with the reason.
Version 1 checkpoints are migrated on reading (:func:`migrate_v1`; CHANGELOG.md says what changed).
A published ``.safetensors`` file (weights only, ``terdagger.policies.published``) reads through the same checks.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from terdagger.policies.config import (
    POLICY_TYPES,
    PolicyConfig,
    PolicyConfigError,
    ResidualConfig,
    config_diff,
    config_from_dict,
    config_to_dict,
)
from terdagger.policies.cvae import ChunkCVAE
from terdagger.policies.errors import CheckpointError, CheckpointMismatchError
from terdagger.policies.residual import ResidualModel

SCHEMA = "terdagger.policy"
SCHEMA_VERSION = 2

# version 1 residual configs spelled the heads as flags; these are the two settings that became named heads
_V1_HEAD_FLAGS = (
    "aux_offset_weight",
    "head_hidden",
    "base_action_noise_m",
    "position_anchor",
    "gated_offset",
    "aux_offset_anchor",
    "gated_offset_mode",
)
_V1_HEADS = {
    "paper": {
        "aux_offset_weight": 0.0,
        "head_hidden": 0,
        "base_action_noise_m": 0.0,
        "position_anchor": "base",
        "gated_offset": False,
        "aux_offset_anchor": "base",
        "gated_offset_mode": "add",
    },
    "gated_offset": {
        "aux_offset_weight": 1.0,
        "head_hidden": 0,
        "base_action_noise_m": 0.0,
        "position_anchor": "base",
        "gated_offset": True,
        "aux_offset_anchor": "current",
        "gated_offset_mode": "replace",
    },
}
_V1_WEIGHTS = {"head.": "head.residual.", "aux_head.": "head.error.", "gate_head.": "head.gate."}

PolicyModel = ChunkCVAE | ResidualModel


def build_model(config: PolicyConfig) -> PolicyModel:
    """A randomly initialised model (identity normalisation) for ``config``."""
    if isinstance(config, ResidualConfig):
        return ResidualModel(config)
    return ChunkCVAE(config)


def _jsonable(meta: dict[str, Any]) -> dict[str, Any]:
    """``meta`` as plain JSON types (what ``weights_only`` loading accepts)."""
    try:
        return json.loads(json.dumps(meta))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"checkpoint meta must be JSON-serialisable: {exc}") from exc


def save_checkpoint(
    path: str | Path, model: PolicyModel, meta: dict[str, Any] | None = None, train_state: dict[str, Any] | None = None
) -> Path:
    """Write atomically (temporary file + rename) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload: dict[str, Any] = {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "policy_type": model.config.type,
        "config": config_to_dict(model.config),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "normalizer": model.normalizer.stats(),
        "meta": _jsonable(meta or {}),
    }
    if train_state is not None:
        payload["train_state"] = train_state
    fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The raw checkpoint dict, after checking that it is one of ours and of this schema version. A
    ``.safetensors`` path is a published file (``terdagger.policies.published``), read into the same dict."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if path.suffix == ".safetensors":
        from terdagger.policies.published import read_published  # (it imports this module)

        ckpt = read_published(path)
    else:
        try:
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as exc:  # torch raises several types for corrupt / foreign files
            raise CheckpointError(f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("schema") != SCHEMA:
        raise CheckpointError(
            f"{path}: not a terdagger policy checkpoint (expected schema {SCHEMA!r}, "
            f"got {ckpt.get('schema') if isinstance(ckpt, dict) else type(ckpt).__name__!r})"
        )
    if ckpt.get("schema_version") == 1:
        ckpt = migrate_v1(ckpt, path)
    if ckpt.get("schema_version") != SCHEMA_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint schema version {ckpt.get('schema_version')!r}; this "
            f"terdagger reads version {SCHEMA_VERSION}"
        )
    if ckpt.get("policy_type") not in POLICY_TYPES:
        raise CheckpointError(f"{path}: unknown policy type {ckpt.get('policy_type')!r}; valid: {POLICY_TYPES}")
    for key in ("config", "model"):
        if key not in ckpt:
            raise CheckpointError(f"{path}: checkpoint has no {key!r} entry")
    return ckpt


def migrate_v1(ckpt: dict[str, Any], path: str | Path = "<checkpoint>") -> dict[str, Any]:
    """A version 1 checkpoint as version 2: a residual's head flags become ``head`` (only the two settings that
    are named heads now; any other raises), its head weights move under ``head.``; other types are unchanged."""
    ckpt = {**ckpt, "schema_version": 2}
    if ckpt.get("policy_type") != "residual":
        return ckpt
    config = dict(ckpt.get("config", {}))
    flags = {k: config.pop(k) for k in _V1_HEAD_FLAGS if k in config}
    for name, values in _V1_HEADS.items():
        if all(flags.get(k, v) == v for k, v in values.items()):
            config["head"] = name
            if name == "gated_offset":
                config["offset_loss_weight"] = float(flags["aux_offset_weight"])
            break
    else:
        raise CheckpointError(
            f"{path}: a version 1 residual with head flags {flags} that no named head has "
            f"(heads: {', '.join(_V1_HEADS)})"
        )
    model = {}
    for key, value in ckpt["model"].items():
        for old, new in _V1_WEIGHTS.items():
            if key.startswith(old):
                key = new + key[len(old) :]
                break
        model[key] = value
    return {**ckpt, "config": config, "model": model}


def checkpoint_config(ckpt: dict[str, Any], path: str | Path = "<checkpoint>") -> PolicyConfig:
    try:
        return config_from_dict(ckpt["policy_type"], ckpt["config"])
    except PolicyConfigError as exc:
        raise CheckpointError(f"{path}: its {ckpt['policy_type']} config is not valid here: {exc}") from exc


def check_matches(
    found: PolicyConfig, expected: PolicyConfig | None, expect_type: str | None, path: str | Path = "<checkpoint>"
) -> None:
    """Raise :class:`CheckpointMismatchError` naming every differing field."""
    if expect_type is not None and found.type != expect_type:
        raise CheckpointMismatchError(f"{path}: checkpoint holds a {found.type!r} policy, expected {expect_type!r}")
    if expected is not None:
        diff = config_diff(found, expected)
        if diff:
            lines = ", ".join(f"{k}: checkpoint {a!r} vs requested {b!r}" for k, (a, b) in diff.items())
            raise CheckpointMismatchError(f"{path}: checkpoint config differs from the requested one ({lines})")


def load_model(
    path: str | Path,
    device: str | torch.device = "cpu",
    config: PolicyConfig | None = None,
    expect_type: str | None = None,
) -> tuple[PolicyModel, dict[str, Any]]:
    """Model (in eval mode, on ``device``) and the checkpoint dict. ``config``/``expect_type`` must match."""
    ckpt = read_checkpoint(path)
    found = checkpoint_config(ckpt, path)
    check_matches(found, config, expect_type, path)
    model = build_model(found)
    load_weights(model, ckpt["model"], path)
    return model.to(device).eval(), ckpt


def load_weights(model: nn.Module, state: dict[str, torch.Tensor], path: str | Path = "<checkpoint>") -> None:
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise CheckpointMismatchError(f"{path}: weights do not fit this architecture: {exc}") from exc
