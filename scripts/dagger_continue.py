"""More TER-DAgger rounds after a finished round, rolled out with its residual or the mean of its seeds (resumable).

    python scripts/dagger_continue.py ROUND_DIR --rounds R [--residual-seeds K] [--rollout-seeds]

ROUND_DIR is a finished round r0's folder (``round_<tag>.json`` in it, e.g. ``runs/exp/usb_dagger/round_4``);
rounds r0 + 1 .. R go beside it (``ROUND_DIR/../round_r``), with round r0's recorded inputs (base policy, threshold,
simulated human, residual overrides such as ``gated_offset_mode``, corrections, trials; ``config_from_summary``).
Round r0 + 1 rolls out r0's residual (with ``--rollout-seeds``: the mean of it and every ``residual_<tag>_seed*``
beside it, e.g. from ``dagger_rounds.py --seed``) and trains K residuals (seeds 0..K-1) on the samples of rounds
1..r0 + 1; the rounds after roll out the mean of the round before (``terdagger.experiments.dagger.continue_rounds``).
"""
import argparse
import json
from pathlib import Path

import torch

from terdagger.experiments.dagger import config_from_summary, continue_rounds, summary_name


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("round_dir", type=Path)
    ap.add_argument("--rounds", type=int, required=True, help="the last round to run")
    ap.add_argument("--residual-seeds", type=int, default=1, help="residuals trained per round (their mean is used)")
    ap.add_argument("--rollout-seeds", action="store_true",
                    help="roll the next round out with the mean of ROUND_DIR's residual and its residual_*_seed*")
    args = ap.parse_args()
    torch.set_num_threads(1)
    path = args.round_dir / summary_name()
    if not path.exists():
        raise SystemExit(f"{args.round_dir} holds no finished round ({path.name} missing)")
    done = json.loads(path.read_text())
    residual = done["residual"] if isinstance(done["residual"], list) else [done["residual"]]
    if args.rollout_seeds:
        extra = sorted(str(p / "last.pt") for p in args.round_dir.glob("residual_*_seed*") if (p / "last.pt").exists())
        residual += [c for c in extra if c not in residual]  # a round trained with --residual-seeds lists them
    cfg = config_from_summary(done, args.round_dir.parent, args.rounds, args.residual_seeds)
    summary = continue_rounds(cfg, done["round"] + 1, residual[0] if len(residual) == 1 else residual,
                              done["residual_data"])
    print(json.dumps({"rounds": summary["rounds"]}))


if __name__ == "__main__":
    main()
