"""Typed, validated configuration of every policy type.

One frozen dataclass per policy type (``act``, ``filic``, ``base``, ``residual``). The dataclass
defaults are the paper's architecture; the ``cpu`` profile (``terdagger.training.profiles``) derives a
smaller one with :func:`dataclasses.replace`. A config is validated on construction, serialised into
every checkpoint (:func:`config_to_dict` / :func:`config_from_dict`) and compared on load.

What each chunk policy sees (fixed by its type, never by user flags):

========  ====================================  =====================================  ==============
type      CVAE encoder (posterior q(z|.))        decoder (transformer + image tokens)   predicts
========  ====================================  =====================================  ==============
act       pose x_t, actions A_{t:t+n}            z, x_t, images                         A_{t+1:t+n}
filic     pose x_t, actions A_{t:t+n}            z, x_t, F_t, images                    A_{t+1:t+n}
base      pose x_t, actions A, wrenches F        z, x_t, F_t, images                    A and F chunks
========  ====================================  =====================================  ==============
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass
from typing import Any, ClassVar

POLICY_TYPES: tuple[str, ...] = ("act", "filic", "base", "residual")
BACKBONES: tuple[str, ...] = ("resnet18", "small_cnn")
CAMERAS: tuple[str, ...] = ("front", "wrist")
RESIDUAL_HEADS: tuple[str, ...] = ("paper", "gated_offset")  # ResidualConfig.head


class PolicyConfigError(ValueError):
    """An invalid policy configuration (the message names the field and the valid choices)."""


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise PolicyConfigError(msg)


def _check_positive_int(name: str, value: object) -> None:
    _check(
        isinstance(value, int) and not isinstance(value, bool) and value > 0,
        f"{name} must be a positive int, got {value!r}",
    )


def _check_common_vision(cfg: "ChunkPolicyConfig | ResidualConfig") -> None:
    _check(cfg.backbone in BACKBONES, f"backbone must be one of {BACKBONES}, got {cfg.backbone!r}")
    _check(
        len(cfg.image_hw) == 2 and all(isinstance(v, int) and v >= 16 for v in cfg.image_hw),
        f"image_hw must be (H, W) with H, W >= 16 pixels, got {cfg.image_hw!r}",
    )
    _check(
        len(cfg.cameras) >= 1 and len(set(cfg.cameras)) == len(cfg.cameras) and all(c in CAMERAS for c in cfg.cameras),
        f"cameras must be a non-empty tuple of distinct names from {CAMERAS}, got {cfg.cameras!r}",
    )
    _check(
        len(cfg.cnn_channels) >= 1 and all(isinstance(c, int) and c > 0 for c in cfg.cnn_channels),
        f"cnn_channels must be a non-empty tuple of positive ints, got {cfg.cnn_channels!r}",
    )
    _check_positive_int("d_model", cfg.d_model)
    _check_positive_int("n_heads", cfg.n_heads)
    _check(cfg.d_model % cfg.n_heads == 0, f"d_model ({cfg.d_model}) must be divisible by n_heads ({cfg.n_heads})")
    _check(cfg.d_model % 4 == 0, f"d_model must be divisible by 4 (2-D sine embedding), got {cfg.d_model}")
    _check_positive_int("dim_feedforward", cfg.dim_feedforward)
    _check(
        isinstance(cfg.dropout, (int, float)) and 0.0 <= cfg.dropout < 1.0,
        f"dropout must be in [0, 1), got {cfg.dropout!r}",
    )
    _check(
        type(cfg.shift_px) is int and 0 <= cfg.shift_px < min(cfg.image_hw) // 2,
        f"shift_px must be an int in [0, {min(cfg.image_hw) // 2}) pixels, got {cfg.shift_px!r}",
    )


@dataclass(frozen=True)
class ChunkPolicyConfig:
    """Shared architecture of the ACT-style CVAE chunk policies (``act``, ``filic``, ``base``).

    Defaults are the paper profile: ACT's transformer (d = 512, 8 heads, feed-forward 3200,
    4 encoder / 7 decoder layers as in the ACT paper, 4-layer CVAE encoder, latent 32), one
    ResNet-18 per camera on 480x640 images, chunks of n = 100 poses.
    """

    type: ClassVar[str] = ""
    # what the type sees (class constants, set by each subclass; never user flags)
    wrench_input: ClassVar[bool] = False  # current wrench F_t as a decoder-side token
    wrench_in_posterior: ClassVar[bool] = False  # wrench chunk in the CVAE encoder
    predicts_wrench: ClassVar[bool] = False  # a wrench head predicting F_{t+1:t+n}

    chunk_size: int = 100  # n: predicted future steps (2 s at 50 Hz)
    image_hw: tuple[int, int] = (480, 640)  # (H, W) the image encoder sees; other sizes are resized
    cameras: tuple[str, ...] = CAMERAS
    backbone: str = "resnet18"  # one of BACKBONES; one backbone instance per camera
    cnn_channels: tuple[int, ...] = (32, 64, 128, 128)  # small_cnn only: channels of its stride-2 convs
    d_model: int = 512
    n_heads: int = 8
    dim_feedforward: int = 3200
    n_encoder_layers: int = 4
    n_decoder_layers: int = 7
    n_vae_encoder_layers: int = 4
    latent_dim: int = 32
    dropout: float = 0.1
    kl_weight: float = 10.0  # beta of the CVAE loss, as in ACT
    shift_px: int = 0  # training only: random-shift augmentation of every camera image [px] (0: none; backbones.py)

    def __post_init__(self) -> None:
        _check(
            self.type in POLICY_TYPES[:3],
            "instantiate ActConfig, FilicConfig or BasePolicyConfig, not ChunkPolicyConfig",
        )
        _check_positive_int("chunk_size", self.chunk_size)
        _check_common_vision(self)
        for name in ("n_encoder_layers", "n_decoder_layers", "n_vae_encoder_layers", "latent_dim"):
            _check_positive_int(name, getattr(self, name))
        _check(
            isinstance(self.kl_weight, (int, float)) and self.kl_weight >= 0,
            f"kl_weight must be >= 0, got {self.kl_weight!r}",
        )


@dataclass(frozen=True)
class ActConfig(ChunkPolicyConfig):
    """Plain ACT (the paper's ACT baseline): images + ``ee_pose`` -> chunk of future poses."""

    type: ClassVar[str] = "act"


@dataclass(frozen=True)
class FilicConfig(ChunkPolicyConfig):
    """The paper's FILIC baseline as implemented here: ACT plus the current wrench as an input token.

    Kept from FILIC (Ge et al. 2025): force as a third input modality next to images and pose, in
    the same ACT/CVAE backbone. Left out: FILIC's dedicated force encoder over a wrench history, its
    force-informed fusion module and its compliance/impedance adaptation; it predicts poses only.
    """

    type: ClassVar[str] = "filic"
    wrench_input: ClassVar[bool] = True


@dataclass(frozen=True)
class BasePolicyConfig(ChunkPolicyConfig):
    """Ours: force-aware base policy (wrench chunk in the encoder, wrench token, wrench head)."""

    type: ClassVar[str] = "base"
    wrench_input: ClassVar[bool] = True
    wrench_in_posterior: ClassVar[bool] = True
    predicts_wrench: ClassVar[bool] = True

    wrench_loss_weight: float = 1.0  # weight of the L1 loss on normalised predicted wrenches

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(
            isinstance(self.wrench_loss_weight, (int, float)) and self.wrench_loss_weight >= 0,
            f"wrench_loss_weight must be >= 0, got {self.wrench_loss_weight!r}",
        )


@dataclass(frozen=True)
class ResidualConfig:
    """Residual policy: 2-layer transformer encoder (hidden 256, 8 heads), shared image encoder.

    Inputs: current pose x_t, next base action A_{t+1}, both images. Output: ``[dp (3) m, dr (3) rad]``,
    composed in the world frame as ``p = p_base + dp``, ``q = exp(dr) * q_base``. The output layer
    starts at zero (an untrained residual changes nothing); at run time the correction is clipped to
    ``|dp| <= max_dp_m`` and ``|dr| <= max_dr_rad``.
    """

    type: ClassVar[str] = "residual"

    image_hw: tuple[int, int] = (480, 640)
    cameras: tuple[str, ...] = CAMERAS
    backbone: str = "resnet18"  # ONE instance shared by all cameras
    cnn_channels: tuple[int, ...] = (32, 64, 128, 128)
    d_model: int = 256
    n_heads: int = 8
    dim_feedforward: int = 1024
    n_layers: int = 2
    dropout: float = 0.1
    shift_px: int = 0  # training only: random-shift augmentation of every camera image [px] (0: none; backbones.py)
    # run-time bound on |dp| [m] (not in the paper, which bounds nothing): a safety limit, sized to reach the
    # socket from a base action centimetres off
    max_dp_m: float = 0.03
    max_dr_rad: float = 0.05  # run-time bound on |dr| [rad]
    # the read-out of the encoder's CLS output (RESIDUAL_HEADS; terdagger.policies.residual): "paper", one
    # linear layer, dA = Linear(CLS); "gated_offset" (not in the paper), dp_xy = (1 - g) head_xy + g offset_xy
    # with a gate g in [0, 1] and the lateral offset to the socket that the images show (docs/policies.md)
    head: str = "paper"
    offset_loss_weight: float = 1.0  # "gated_offset": weight of its offset L1 and gate cross entropy

    def __post_init__(self) -> None:
        _check_common_vision(self)
        _check(self.head in RESIDUAL_HEADS, f"head must be one of {RESIDUAL_HEADS}, got {self.head!r}")
        _check_positive_int("n_layers", self.n_layers)
        _check(
            isinstance(self.offset_loss_weight, (int, float)) and self.offset_loss_weight > 0,
            f"offset_loss_weight must be > 0, got {self.offset_loss_weight!r}",
        )
        _check(
            isinstance(self.max_dp_m, (int, float)) and self.max_dp_m > 0,
            f"max_dp_m must be > 0 [m], got {self.max_dp_m!r}",
        )
        _check(
            isinstance(self.max_dr_rad, (int, float)) and self.max_dr_rad > 0,
            f"max_dr_rad must be > 0 [rad], got {self.max_dr_rad!r}",
        )


# ChunkPolicyConfig stands for its subclasses ActConfig, FilicConfig and BasePolicyConfig (it refuses to be
# instantiated itself): the chunk models (ChunkCVAE) hold one as their config
PolicyConfig = ChunkPolicyConfig | ResidualConfig

CONFIG_CLASSES: dict[str, type] = {
    "act": ActConfig,
    "filic": FilicConfig,
    "base": BasePolicyConfig,
    "residual": ResidualConfig,
}


def config_class(policy_type: str) -> type:
    try:
        return CONFIG_CLASSES[policy_type]
    except KeyError:
        raise PolicyConfigError(f"unknown policy type {policy_type!r}; valid types: {POLICY_TYPES}") from None


def config_to_dict(config: PolicyConfig) -> dict[str, Any]:
    """Plain-JSON form (tuples become lists); the type is stored beside it, not inside."""
    return {
        f.name: (list(v) if isinstance(v := getattr(config, f.name), tuple) else v) for f in dataclasses.fields(config)
    }


def _coerce(name: str, annotation: Any, value: Any) -> Any:
    """Convert a JSON value (or a CLI string) to the annotated field type."""
    hint = annotation
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.lower() == "none"):
            return None
        hint, origin = args[0], typing.get_origin(args[0])
    if origin is tuple:
        elem = typing.get_args(hint)[0]
        if isinstance(value, str):
            value = [v for v in value.split(",") if v.strip()]
        return tuple(elem(v.strip()) if isinstance(v, str) else elem(v) for v in value)
    if hint is bool and isinstance(value, str):
        if value.lower() not in ("true", "false", "1", "0"):
            raise PolicyConfigError(f"{name} must be true or false, got {value!r}")
        return value.lower() in ("true", "1")
    if hint in (int, float, str):
        try:
            out = hint(value)
        except (TypeError, ValueError):
            raise PolicyConfigError(f"{name} must be {hint.__name__}, got {value!r}") from None
        if hint is int and isinstance(value, float) and value != out:
            raise PolicyConfigError(f"{name} must be an int, got {value!r}")
        return out
    return value


def config_from_dict(policy_type: str, values: dict[str, Any]) -> PolicyConfig:
    """Rebuild (and validate) a config; unknown keys are an error naming the valid fields."""
    cls = config_class(policy_type)
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise PolicyConfigError(f"unknown {policy_type} config field(s) {unknown}; valid fields: {names}")
    return cls(**{k: _coerce(k, hints[k], v) for k, v in values.items()})


def with_overrides(config: PolicyConfig, overrides: dict[str, str]) -> PolicyConfig:
    """``config`` with fields replaced from ``{"d_model": "256", "cnn_channels": "16,32"}`` strings."""
    values = config_to_dict(config)
    names = list(values)
    for key in overrides:
        if key not in values:
            raise PolicyConfigError(f"unknown {config.type} config field {key!r}; valid fields: {names}")
    values.update(overrides)
    return config_from_dict(config.type, values)


def config_diff(a: PolicyConfig, b: PolicyConfig) -> dict[str, tuple[Any, Any]]:
    """``{field: (a_value, b_value)}`` for every field that differs (types included as ``type``)."""
    diff: dict[str, tuple[Any, Any]] = {}
    if a.type != b.type:
        diff["type"] = (a.type, b.type)
    da, db = config_to_dict(a), config_to_dict(b)
    for k in sorted(set(da) | set(db)):
        if da.get(k, "<absent>") != db.get(k, "<absent>"):
            diff[k] = (da.get(k, "<absent>"), db.get(k, "<absent>"))
    return diff


__all__ = [
    "POLICY_TYPES",
    "BACKBONES",
    "CAMERAS",
    "PolicyConfigError",
    "ChunkPolicyConfig",
    "ActConfig",
    "FilicConfig",
    "BasePolicyConfig",
    "ResidualConfig",
    "PolicyConfig",
    "CONFIG_CLASSES",
    "config_class",
    "config_to_dict",
    "config_from_dict",
    "with_overrides",
    "config_diff",
]
