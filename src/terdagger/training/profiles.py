"""Training profiles: ``paper`` (the paper's / ACT's scale, needs a GPU) and ``cpu`` (fits 2 CPU cores).

``paper`` keeps the published architecture exactly: 480x640 images, one ResNet-18 per camera
(shared by both cameras for the residual), d = 512, 8 heads, feed-forward 3200, 4 encoder / 7 decoder
layers (ACT paper), 4-layer CVAE encoder, latent 32, chunk 100; the residual is the paper's 2-layer
transformer (hidden 256, 8 heads). Epochs as in the paper: 2000 for act / filic / base, 200 for
fine-tuning (``--init``) and for the residual. Optimiser as in ACT: AdamW, lr 1e-5, weight decay 1e-4,
batch 8.

``cpu`` is the largest model that met the CPU targets in ``benchmarks/bench_policies.py`` (see
docs/policies.md for the numbers): 120x160 images, a 5-layer stride-2 CNN (16-32-64-128-128
channels, GroupNorm) instead of ResNet-18, d = 256, feed-forward 512, 2 encoder / 1 decoder / 1 CVAE
encoder layer, no dropout (dropout's random masks cost ~10 % of a CPU step); the residual keeps the
paper's transformer (2 layers, d = 256, 8 heads) on the same small CNN (shared by both cameras).
The chunk stays n = 100. Fewer epochs and a larger learning rate (1e-4), because the model is small
and trained from scratch on a CPU.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from terdagger.policies.config import POLICY_TYPES, PolicyConfig, ResidualConfig, config_class

PROFILES: tuple[str, ...] = ("cpu", "paper")

CPU_IMAGE_HW = (120, 160)
CPU_CNN = (16, 32, 64, 128, 128)


@dataclass(frozen=True)
class TrainDefaults:
    epochs: int
    finetune_epochs: int  # with --init
    batch_size: int
    lr: float
    lr_backbone: float
    weight_decay: float
    checkpoint_every: int  # epochs
    items_per_epoch: int | None = None  # cap on an epoch's samples (None: the whole sampling plan)

    def epochs_for(self, init: bool) -> int:
        """The default training length: the fine-tuning epochs when starting from a checkpoint (``--init``)."""
        return self.finetune_epochs if init else self.epochs


def _check_profile(profile: str) -> None:
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; valid profiles: {PROFILES}")


# The cpu profile's image encoder and transformer sizes, the same for the chunk policies and the residual.
_CPU_ENCODER: dict[str, Any] = {
    "image_hw": CPU_IMAGE_HW,
    "backbone": "small_cnn",
    "cnn_channels": CPU_CNN,
    "d_model": 256,
    "n_heads": 8,
    "dim_feedforward": 512,
    "dropout": 0.0,
}


def policy_config(profile: str, policy_type: str) -> PolicyConfig:
    """The policy architecture of ``profile`` for ``policy_type`` (act, filic, base, residual)."""
    _check_profile(profile)
    cls = config_class(policy_type)
    if profile == "paper":
        return cls()
    if cls is ResidualConfig:
        return replace(cls(), **_CPU_ENCODER, n_layers=2)
    return replace(cls(), **_CPU_ENCODER, n_encoder_layers=2, n_decoder_layers=1, n_vae_encoder_layers=1)


def train_defaults(profile: str, policy_type: str) -> TrainDefaults:
    _check_profile(profile)
    if policy_type not in POLICY_TYPES:
        raise ValueError(f"unknown policy type {policy_type!r}; valid types: {POLICY_TYPES}")
    residual = policy_type == "residual"
    if profile == "paper":
        return TrainDefaults(
            epochs=200 if residual else 2000,
            finetune_epochs=200,
            batch_size=8,
            lr=1e-5,
            lr_backbone=1e-5,
            weight_decay=1e-4,
            checkpoint_every=20 if residual else 100,
        )
    # A residual epoch is capped at 2048 fresh random samples (a full step-sampled epoch of 50 corrections is
    # ~18-25k samples); 40 such epochs are ~4.7 passes over a usb store (docs/policies.md).
    return TrainDefaults(
        epochs=40 if residual else 500,
        finetune_epochs=50,
        batch_size=8,
        lr=1e-4,
        lr_backbone=1e-4,
        weight_decay=1e-4,
        checkpoint_every=5 if residual else 50,
        items_per_epoch=2048 if residual else None,
    )


__all__ = ["PROFILES", "TrainDefaults", "policy_config", "train_defaults"]
