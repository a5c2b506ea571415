"""The training run's typed configuration (one dataclass, validated on construction)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from terdagger.policies.config import PolicyConfig, ResidualConfig, config_to_dict, with_overrides
from terdagger.training.datasets import SAMPLINGS
from terdagger.training.profiles import PROFILES, policy_config, train_defaults

DEVICES_HINT = "'auto', 'cpu', 'cuda' or 'cuda:N'"


@dataclass(frozen=True)
class TrainConfig:
    """Everything one ``terdagger train`` run needs.

    An *epoch* with ``sampling="episode"`` (ACT's, the default for act / filic / base) draws one
    random start step from every training episode; with ``sampling="step"`` (the default for the
    residual, whose data are per-step tuples) it visits every step of every training episode once.
    ``items_per_epoch`` caps an epoch at that many items, drawn afresh (without replacement) each epoch:
    the cpu profile's residual uses it so an epoch is minutes, not an hour, on 2 cores.
    """

    policy: PolicyConfig
    data: tuple[str, ...]  # one or more episode stores
    out: str  # run directory: last.pt, checkpoints/, metrics.csv, train_config.json
    epochs: int
    batch_size: int = 8
    lr: float = 1e-5
    lr_backbone: float = 1e-5
    weight_decay: float = 1e-4
    grad_clip_norm: float = 0.0  # 0 = no clipping
    sampling: str = "episode"  # one of SAMPLINGS
    items_per_epoch: int | None = None  # None: the whole plan of ``sampling``
    val_frac: float = 0.1  # fraction of episodes held out (split by episode, seeded)
    # epochs between validations (and always at the first epoch of a run, at each checkpoint and after the last);
    # a cpu base epoch is 12 batches and its validation 10 forward passes, so validating every epoch cost ~40 %
    val_every: int = 10
    val_starts_per_episode: int = 8  # fixed, evenly spaced validation samples per episode
    checkpoint_every: int = 50  # epochs between checkpoints (and always after the last epoch)
    seed: int = 0
    device: str = "auto"  # DEVICES_HINT
    resume: bool = False  # continue from out/last.pt
    init: str | None = None  # checkpoint to fine-tune from (weights and normalisation statistics)
    backbone_weights: str | None = None  # a torchvision ResNet-18 state dict for the image encoders
    num_workers: int = 0  # DataLoader workers (0 = load in the training process)
    threads: int = 0  # torch.set_num_threads; 0 = leave torch's default
    progress: bool = True  # tqdm progress bar with losses
    profile: str = "custom"  # recorded in the checkpoint only

    def __post_init__(self) -> None:
        def bad(msg: str) -> None:
            raise ValueError(msg)

        if not self.data:
            bad("data must name at least one episode store")
        object.__setattr__(self, "data", tuple(str(d) for d in self.data))
        optional = ("items_per_epoch",) if self.items_per_epoch is not None else ()
        for name in ("epochs", "batch_size", "val_every", "checkpoint_every", "val_starts_per_episode", *optional):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                bad(f"{name} must be an int >= 1, got {v!r}")
        for name in ("lr", "lr_backbone"):
            if not getattr(self, name) > 0:
                bad(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.weight_decay < 0 or self.grad_clip_norm < 0:
            bad("weight_decay and grad_clip_norm must be >= 0")
        if self.sampling not in SAMPLINGS:
            bad(f"sampling must be one of {SAMPLINGS}, got {self.sampling!r}")
        if not 0.0 <= self.val_frac < 1.0:
            bad(f"val_frac must be in [0, 1), got {self.val_frac!r}")
        if self.resume and self.init:
            bad("use either resume (continue this run) or init (start a new run from a checkpoint), not both")
        if self.num_workers < 0 or self.threads < 0:
            bad("num_workers and threads must be >= 0")
        dev = str(self.device)
        if not (dev in ("auto", "cpu", "cuda") or dev.startswith("cuda:") or dev == "mps"):
            bad(f"device must be {DEVICES_HINT}, got {self.device!r}")

    @property
    def out_dir(self) -> Path:
        return Path(self.out)

    def to_json(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "policy"}
        d["data"] = list(self.data)
        d["policy_type"] = self.policy.type
        d["policy"] = config_to_dict(self.policy)
        return d


def make_train_config(
    profile: str,
    policy_type: str,
    data: tuple[str, ...] | list[str],
    out: str,
    *,
    epochs: int | None = None,
    batch_size: int | None = None,
    lr: float | None = None,
    init: str | None = None,
    overrides: dict[str, str] | None = None,
    policy: PolicyConfig | None = None,
    seed: int = 0,
    val_frac: float = 0.1,
    device: str = "auto",
    resume: bool = False,
    sampling: str | None = None,
    checkpoint_every: int | None = None,
    backbone_weights: str | None = None,
    num_workers: int = 0,
    threads: int = 0,
    progress: bool = True,
    items_per_epoch: int | None = None,
) -> TrainConfig:
    """A :class:`TrainConfig` from a profile's defaults, with explicit overrides.

    ``policy`` (e.g. the config of the ``init`` checkpoint) replaces the profile's architecture;
    ``overrides`` (``{"d_model": "128"}``) are then applied to it. With ``init``, ``epochs`` defaults to
    the profile's fine-tuning epochs; ``items_per_epoch`` to the profile's.
    """
    defaults = train_defaults(profile, policy_type)
    pcfg = policy if policy is not None else policy_config(profile, policy_type)
    if pcfg.type != policy_type:
        raise ValueError(f"policy config is for {pcfg.type!r}, but policy_type is {policy_type!r}")
    if overrides:
        pcfg = with_overrides(pcfg, overrides)
    if epochs is None:
        epochs = defaults.epochs_for(bool(init))
    residual = isinstance(pcfg, ResidualConfig)
    return TrainConfig(
        policy=pcfg,
        data=tuple(data),
        out=out,
        epochs=epochs,
        batch_size=batch_size or defaults.batch_size,
        lr=lr or defaults.lr,
        lr_backbone=lr or defaults.lr_backbone,
        weight_decay=defaults.weight_decay,
        sampling=sampling or ("step" if residual else "episode"),
        val_frac=val_frac,
        items_per_epoch=items_per_epoch if items_per_epoch is not None else defaults.items_per_epoch,
        checkpoint_every=checkpoint_every or min(defaults.checkpoint_every, epochs),
        seed=seed,
        device=device,
        resume=resume,
        init=init,
        backbone_weights=backbone_weights,
        num_workers=num_workers,
        threads=threads,
        progress=progress,
        profile=profile,
    )


__all__ = ["TrainConfig", "make_train_config", "PROFILES"]
