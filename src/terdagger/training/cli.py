"""``terdagger train``: argument parser and entry point (registered by ``terdagger.cli``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from terdagger.policies.checkpoint import checkpoint_config, read_checkpoint
from terdagger.policies.config import POLICY_TYPES
from terdagger.training.config import TrainConfig, make_train_config
from terdagger.training.datasets import SAMPLINGS
from terdagger.training.profiles import PROFILES


DESCRIPTION = """\
Train a policy on one or more episode stores.

  act       ACT baseline: images + ee_pose -> 100 future poses
  filic     FILIC baseline: act + the current wrench as an input token
  base      ours: force-aware CVAE, predicts 100 poses and 100 wrenches
  residual  pose correction from (pose, next base action, images); data from editing.residual_samples

Profiles: 'paper' = the paper's architecture and epochs (480x640, ResNet-18, d=512; needs a GPU),
'cpu' = a small model that trains on a 2-core CPU (120x160, small CNN, d=256). An epoch draws one
random start from every episode (ACT); the residual's epoch visits every step (--sampling).
Writes OUT/last.pt (resume point), OUT/checkpoints/, OUT/metrics.csv, OUT/train_config.json.
"""

EXAMPLES = """\
examples:
  terdagger train --policy base --data demos.zarr --out runs/base
  terdagger train --policy base --data demos.zarr --out runs/base --resume
  terdagger train --policy residual --data residual.zarr --out runs/res --epochs 50
  terdagger train --policy base --data corrections.zarr --init runs/base/last.pt --out runs/finetune
  terdagger train --policy act --profile paper --device auto --data demos.zarr --out runs/act
  terdagger train --policy base --data demos.zarr --out runs/small --set d_model=128 --set n_heads=4
"""


def _key_value(text: str) -> tuple[str, str]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (e.g. d_model=256), got {text!r}")
    key, value = text.split("=", 1)
    return key.strip(), value.strip()


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def add_train_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register the ``train`` subcommand; its handler is ``args.func(args) -> int`` (exit status)."""
    p = subparsers.add_parser("train", help="train act / filic / base / residual policies",
                              description=DESCRIPTION, epilog=EXAMPLES,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", required=True, choices=POLICY_TYPES, help="policy type to train")
    p.add_argument("--data", required=True, nargs="+", metavar="STORE", help="one or more episode stores (zarr)")
    p.add_argument("--out", required=True, metavar="DIR", help="run directory (checkpoints, metrics)")
    p.add_argument("--profile", choices=PROFILES, default="cpu", help="architecture and schedule (default: cpu)")
    p.add_argument("--epochs", type=_positive_int, help="override the profile's epochs (paper: 2000 / 200)")
    p.add_argument("--batch-size", type=_positive_int, help="override the profile's batch size (8)")
    p.add_argument("--lr", type=float, help="learning rate (also of the image encoder); profile default")
    p.add_argument("--device", default="auto", help="auto (GPU when present), cpu, cuda, cuda:N (default: auto)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last.pt")
    p.add_argument("--init", metavar="CKPT", help="fine-tune from this checkpoint (its architecture and statistics)")
    p.add_argument("--seed", type=int, default=0, help="seed of the split, sampling and initialisation (default: 0)")
    p.add_argument("--val-frac", type=float, default=0.1, help="fraction of episodes for validation (default: 0.1)")
    p.add_argument("--sampling", choices=SAMPLINGS, help="epoch = one start per episode / every step / "
                   "every region in equal shares (residual stores) (default: episode; step for residual)")
    p.add_argument("--items-per-epoch", type=_positive_int, metavar="N",
                   help="cap an epoch at N random samples, fresh each epoch (default: the profile's; cpu residual 2048)")
    p.add_argument("--checkpoint-every", type=_positive_int, metavar="EPOCHS", help="checkpoint period (profile)")
    p.add_argument("--backbone-weights", metavar="PATH", help="torchvision ResNet-18 state dict for the image encoders")
    p.add_argument("--num-workers", type=int, default=0, help="DataLoader worker processes (default: 0)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: 0 = torch's choice)")
    p.add_argument("--set", dest="overrides", type=_key_value, action="append", default=[], metavar="KEY=VALUE",
                   help="override a policy config field, e.g. --set d_model=256 --set cnn_channels=16,32,64")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_train)
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    overrides = dict(args.overrides or [])
    policy = None
    if args.resume:
        last = Path(args.out) / "last.pt"
        if overrides:
            raise ValueError("--set cannot change the architecture of a run being resumed")
        if last.is_file():
            policy = checkpoint_config(read_checkpoint(last), last)
    elif args.init:
        policy = checkpoint_config(read_checkpoint(args.init), args.init)
    if policy is not None and policy.type != args.policy:
        raise ValueError(f"--policy {args.policy} but the checkpoint holds a {policy.type!r} policy")
    return make_train_config(
        args.profile, args.policy, args.data, args.out, epochs=args.epochs, batch_size=args.batch_size,
        lr=args.lr, init=args.init, overrides=overrides, policy=policy, seed=args.seed, val_frac=args.val_frac,
        device=args.device, resume=args.resume, sampling=args.sampling, checkpoint_every=args.checkpoint_every,
        backbone_weights=args.backbone_weights, num_workers=args.num_workers, threads=args.threads,
        progress=not args.no_progress, items_per_epoch=args.items_per_epoch)


def run_train(args: argparse.Namespace) -> int:
    """Handler of ``terdagger train``. Usage errors (bad options, a mismatched checkpoint or store, a
    run directory that holds a run without ``--resume``) raise ``ValueError`` subclasses with the reason."""
    from terdagger.training.loop import train

    last = train(config_from_args(args))
    print(f"last checkpoint: {last}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m terdagger.training.cli``), same options as ``terdagger train``."""
    parser = argparse.ArgumentParser(prog="terdagger")
    sub = parser.add_subparsers(dest="command", required=True)
    add_train_parser(sub)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as exc:  # PolicyConfigError, CheckpointError, DatasetError, RunDirError, ...
        parser.exit(2, f"terdagger train: error: {exc}\n")


if __name__ == "__main__":
    raise SystemExit(main())
