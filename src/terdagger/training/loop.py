"""The training loop shared by every policy type: :func:`train` (``terdagger train``).

Run directory ``out/``::

    train_config.json           the TrainConfig of the run (checked again on --resume)
    metrics.csv                 one row per epoch: losses (train / val), lr, seconds, samples/s
    last.pt                     latest checkpoint, with optimiser state (what --resume continues)
    checkpoints/epoch_NNNN.pt   periodic snapshots (weights, config, statistics; no optimiser state)

Reproducibility: epoch ``e`` draws its samples with ``numpy.random.default_rng([seed, e])`` and seeds
torch with ``(seed, e)`` before its first batch, so a resumed run continues exactly as an
uninterrupted one would (on the same device and thread count).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import queue
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

import terdagger
from terdagger.policies.backbones import load_resnet18_weights
from terdagger.policies.checkpoint import (
    PolicyModel,
    build_model,
    check_matches,
    checkpoint_config,
    load_weights,
    read_checkpoint,
    save_checkpoint,
)
from terdagger.policies.config import ResidualConfig, config_diff
from terdagger.policies.errors import CheckpointMismatchError
from terdagger.policies.normalization import fit_stats
from terdagger.policies.runtime import resolve_device
from terdagger.training.config import TrainConfig
from terdagger.training.datasets import ChunkDataset, EpisodeSource, ResidualDataset, all_episodes, split_episodes

log = logging.getLogger(__name__)

# Fields that may differ between an --init checkpoint and the fine-tuning config (no weight shapes).
NON_ARCHITECTURE_FIELDS = frozenset(
    {"dropout", "kl_weight", "wrench_loss_weight", "shift_px", "max_dp_m", "max_dr_rad"}
)


class RunDirError(ValueError):
    """The run directory does not fit the request (a run exists without --resume, or none with it)."""


def open_sources(paths: tuple[str, ...]) -> list[EpisodeSource]:
    from terdagger.data import EpisodeStore

    return [EpisodeStore.open(p, "r") for p in paths]


def build_datasets(config: TrainConfig, sources: list[EpisodeSource]):
    """``(train, val | None)`` datasets of the run's policy type, split by episode."""
    pcfg = config.policy
    train_eps, val_eps = split_episodes(all_episodes(sources), config.val_frac, config.seed)
    if isinstance(pcfg, ResidualConfig):

        def make(eps):
            gated = pcfg.head == "gated_offset"
            return ResidualDataset(sources, eps, pcfg.cameras, pcfg.image_hw, aux_offset=gated, region=gated)
    else:

        def make(eps):
            return ChunkDataset(sources, eps, pcfg.cameras, pcfg.image_hw, pcfg.chunk_size)

    return make(train_eps), (make(val_eps) if val_eps else None)


def _batches(dataset, plan: list, batch_size: int, num_workers: int, pin: bool):
    return DataLoader(
        dataset, batch_size=batch_size, sampler=plan, num_workers=num_workers, pin_memory=pin, drop_last=False
    )


def _spare_core() -> bool:
    """Whether torch's threads leave a core for the prefetching thread. On 2 cores with 2 torch threads the
    thread took a core from the compute in three of four idle ``benchmarks/bench_train.py`` runs (docs/speed.md),
    so it runs only with a core to spare. The batches are the same either way."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cores > torch.get_num_threads()


def prefetch(batches: Iterable, depth: int = 2) -> Iterator:
    """``batches`` read ``depth`` ahead by a background thread, so reading and decoding the next batch overlaps
    the training step (the store's decompression and numpy release the GIL). Same items in the same order; an
    error in the reader is raised here; closing the generator stops the thread."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            for b in batches:
                if not put(b):
                    return
            put(done)
        except BaseException as exc:  # handed to the consumer
            put(exc)

    thread = threading.Thread(target=run, name="batch-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()


def _to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _param_groups(model: PolicyModel, lr: float, lr_backbone: float) -> list[dict[str, Any]]:
    backbone = [p for n, p in model.named_parameters() if n.startswith("images.backbones.")]
    rest = [p for n, p in model.named_parameters() if not n.startswith("images.backbones.")]
    return [{"params": rest, "lr": lr}, {"params": backbone, "lr": lr_backbone}]


def evaluate(model: PolicyModel, dataset, plan: list, batch_size: int, device: torch.device) -> dict[str, float]:
    """Mean losses over ``plan`` in eval mode (deterministic: ``z`` = posterior mean)."""
    was_training = model.training
    model.eval()
    sums: dict[str, float] = {}
    count = 0
    with torch.no_grad():
        for batch in _batches(dataset, plan, batch_size, 0, False):
            b = next(iter(batch.values())).shape[0]
            for k, v in model.compute_loss(_to_device(batch, device)).items():
                sums[k] = sums.get(k, 0.0) + float(v) * b
            count += b
    model.train(was_training)
    return {k: v / max(count, 1) for k, v in sums.items()}


def _init_from(model: PolicyModel, config: TrainConfig, init: str) -> None:
    """Fine-tuning: weights and normalisation statistics from ``init`` (``config.init``; architecture must
    match)."""
    ckpt = read_checkpoint(init)
    found = checkpoint_config(ckpt, init)
    check_matches(found, None, config.policy.type, init)
    arch = {k: v for k, v in config_diff(found, config.policy).items() if k not in NON_ARCHITECTURE_FIELDS}
    if arch:
        lines = ", ".join(f"{k}: checkpoint {a!r} vs requested {b!r}" for k, (a, b) in arch.items())
        raise CheckpointMismatchError(f"{init}: cannot fine-tune into another architecture ({lines})")
    load_weights(model, ckpt["model"], init)


def _check_resumable(config: TrainConfig, ckpt: dict[str, Any], path: Path) -> None:
    found = checkpoint_config(ckpt, path)
    check_matches(found, config.policy, None, path)
    if "train_state" not in ckpt:
        raise RunDirError(f"{path} has no optimiser state to resume from")
    saved = ckpt.get("meta", {}).get("train_config", {})
    for key in ("data", "batch_size", "lr", "lr_backbone", "sampling", "seed", "val_frac"):
        if key in saved and saved[key] != config.to_json()[key]:
            log.warning("resuming with %s = %r (the run started with %r)", key, config.to_json()[key], saved[key])


def _epoch_plan(train_ds, config: TrainConfig, epoch: int) -> list[tuple[int, int]]:
    """The (episode, start) items of one epoch: the sampling plan, shuffled, cut to ``items_per_epoch``."""
    plan = train_ds.plan(config.sampling, np.random.default_rng([config.seed, epoch]))
    return plan if config.items_per_epoch is None else plan[: config.items_per_epoch]


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True))
    tmp.replace(path)


def train(config: TrainConfig) -> Path:
    """Train (or resume / fine-tune) one policy; returns the path of the last checkpoint (``out/last.pt``)."""
    out = config.out_dir
    last = out / "last.pt"
    if config.resume and not last.is_file():
        raise RunDirError(f"--resume: no checkpoint {last} to continue from")
    if not config.resume and last.exists():
        raise RunDirError(f"{out} already holds a run ({last}); pass --resume to continue it or choose another --out")
    if config.threads:
        torch.set_num_threads(config.threads)
    device = resolve_device(config.device)
    sources = open_sources(config.data)
    train_ds, val_ds = build_datasets(config, sources)

    torch.manual_seed(config.seed)
    model = build_model(config.policy)
    start_epoch, global_step = 0, 0
    ckpt: dict[str, Any] | None = None
    if config.resume:
        ckpt = read_checkpoint(last)
        _check_resumable(config, ckpt, last)
        load_weights(model, ckpt["model"], last)
        start_epoch = int(ckpt["train_state"]["epoch"])
        global_step = int(ckpt["train_state"]["global_step"])
    elif config.init:
        _init_from(model, config, config.init)
    else:
        model.normalizer.load_stats(fit_stats(train_ds.stat_arrays()))
        if config.backbone_weights:
            for net in model.images.backbones:
                load_resnet18_weights(net, config.backbone_weights)
    model.to(device).train()
    optimizer = torch.optim.AdamW(_param_groups(model, config.lr, config.lr_backbone), weight_decay=config.weight_decay)
    if ckpt is not None:
        optimizer.load_state_dict(ckpt["train_state"]["optimizer"])
        del ckpt

    out.mkdir(parents=True, exist_ok=True)
    (out / "checkpoints").mkdir(exist_ok=True)
    if not config.resume:
        _write_json(out / "train_config.json", config.to_json())
    metrics_path = out / "metrics.csv"
    if config.resume:
        _rewind_metrics(metrics_path, start_epoch)
    val_plan = val_ds.fixed_plan(config.val_starts_per_episode) if val_ds is not None else []

    n_items = len(_epoch_plan(train_ds, config, 0))
    per_epoch = math.ceil(n_items / config.batch_size)
    total = per_epoch * max(config.epochs - start_epoch, 0)
    bar = tqdm(
        total=total, desc=f"train {config.policy.type}", unit="batch", disable=not config.progress, dynamic_ncols=True
    )
    last_val: dict[str, float] = {}
    pin = device.type == "cuda"
    try:
        for epoch in range(start_epoch, config.epochs):
            torch.manual_seed(config.seed * 1_000_003 + epoch)
            plan = _epoch_plan(train_ds, config, epoch)
            t0 = time.perf_counter()
            sums: dict[str, float] = {}
            seen = 0
            loader = _batches(train_ds, plan, config.batch_size, config.num_workers, pin)
            for batch in prefetch(loader) if config.num_workers == 0 and _spare_core() else loader:
                batch = _to_device(batch, device)
                losses = model.compute_loss(batch)
                optimizer.zero_grad(set_to_none=True)
                losses["loss"].backward()
                if config.grad_clip_norm > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip_norm)
                optimizer.step()
                global_step += 1
                b = batch["ee_pose"].shape[0]
                seen += b
                values = {k: float(v.detach()) for k, v in losses.items()}
                for k, v in values.items():
                    sums[k] = sums.get(k, 0.0) + v * b
                bar.update(1)
                bar.set_postfix(
                    {
                        "ep": epoch + 1,
                        **{k: f"{v / seen:.4g}" for k, v in sums.items()},
                        **({"val": f"{last_val['loss']:.4g}"} if "loss" in last_val else {}),
                    }
                )
                if not math.isfinite(values["loss"]):
                    raise FloatingPointError(
                        f"training loss became {values['loss']} at epoch {epoch + 1}, "
                        f"step {global_step}; lower the learning rate"
                    )
            elapsed = time.perf_counter() - t0
            train_means = {k: v / max(seen, 1) for k, v in sums.items()}
            final = epoch + 1 == config.epochs
            checkpoint = (epoch + 1) % config.checkpoint_every == 0 or final
            validated: dict[str, float] = {}  # this epoch's validation (none: the metrics row leaves it empty)
            if val_ds is not None and ((epoch + 1) % config.val_every == 0 or checkpoint or epoch == start_epoch):
                last_val = validated = evaluate(model, val_ds, val_plan, config.batch_size, device)
            row = {
                "epoch": epoch + 1,
                "step": global_step,
                "lr": config.lr,
                **{f"train_{k}": v for k, v in train_means.items()},
                **{f"val_{k}": v for k, v in validated.items()},
                "epoch_s": elapsed,
                "samples_per_s": seen / max(elapsed, 1e-9),
            }
            _append_metrics(metrics_path, row)
            if checkpoint:
                meta = _meta(config, epoch + 1, global_step, train_means, last_val)
                save_checkpoint(
                    last,
                    model,
                    meta=meta,
                    train_state={"epoch": epoch + 1, "global_step": global_step, "optimizer": optimizer.state_dict()},
                )
                save_checkpoint(out / "checkpoints" / f"epoch_{epoch + 1:04d}.pt", model, meta=meta)
                if not config.progress:  # no bar (a log file): say how far the run is at each checkpoint
                    log.info(
                        "%s: epoch %d/%d, train loss %.4g, val loss %s, %.0f samples/s; checkpoint %s",
                        out,
                        epoch + 1,
                        config.epochs,
                        train_means.get("loss", math.nan),
                        f"{last_val['loss']:.4g}" if "loss" in last_val else "-",
                        row["samples_per_s"],
                        last,
                    )
    finally:
        bar.close()
    if not last.is_file():  # epochs already done before --resume: nothing new, but say where it is
        raise RunDirError(f"no checkpoint was written to {last}")
    return last


def _meta(config: TrainConfig, epoch: int, step: int, train: dict[str, float], val: dict[str, float]) -> dict:
    return {
        "epoch": epoch,
        "global_step": step,
        "profile": config.profile,
        "train_config": config.to_json(),
        "train_losses": train,
        "val_losses": val,
        "terdagger_version": terdagger.__version__,
        "torch_version": str(torch.__version__),
        "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def _rewind_metrics(path: Path, epoch: int) -> None:
    """Before resuming from ``epoch``: drop the rows of epochs after it (the killed run got past its last
    checkpoint) and keep one row per epoch (the last), so metrics.csv has each epoch once. Atomic."""
    if not path.is_file() or path.stat().st_size == 0:
        return
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    col = header.index("epoch")
    last: dict[int, list[str]] = {}
    for r in body:
        try:
            e = int(r[col])
        except (ValueError, IndexError):  # a line cut by a crash
            continue
        if e <= epoch:
            last[e] = r
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(last[e] for e in sorted(last))
    tmp.replace(path)


def _append_metrics(path: Path, row: dict[str, Any]) -> None:
    """Append a row; the header is written once (a resumed run keeps the first run's columns)."""
    exists = path.is_file() and path.stat().st_size > 0
    if exists:
        with path.open() as f:
            header = next(csv.reader(f))
    else:
        header = list(row)
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=header, extrasaction="ignore")
        if not exists:
            w.writeheader()
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


__all__ = ["train", "evaluate", "prefetch", "build_datasets", "open_sources", "RunDirError", "NON_ARCHITECTURE_FIELDS"]
