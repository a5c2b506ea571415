"""More TER-DAgger rounds on top of a ``terdagger reproduce`` work folder's round 1 (resumable).

    python scripts/dagger_rounds.py TASK [--rounds R] [--work runs/cpu] [--out runs/exp/TASK_dagger] [--seed S]

The same as ``terdagger dagger --rounds R --round1 WORK/TASK/ter/<tag>/last.pt WORK/TASK/ter/residual_<tag>.zarr``
(``RoundConfig.round1``): round r = 2..R rolls out base + round r-1's residual with the same force threshold and
simulated human (seeds from 200000 + 10000 (r - 1)) until 50 corrections, builds their four-region samples,
trains a fresh residual on the samples of rounds 1..r and evaluates it over 50 trials, in ``OUT/round_r``;
rounds already evaluated are read back, not run again. ``--seed S`` (S > 0) then trains round R's residual
again with training seed S on the same samples, into ``OUT/round_R/residual_<tag>_seedS`` (the folder
``--residual-seeds`` gives seed S, so either reuses the other's run), and writes ``OUT/round_R/eval_seedS.json``.
"""
import argparse
import json
from pathlib import Path

import torch

from terdagger.editing import REGIONS
from terdagger.experiments.dagger import RoundConfig, round_dir, residual_tag, run_round, train_or_resume
from terdagger.experiments.evaluate import evaluate_policy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task")
    ap.add_argument("--rounds", type=int, default=2, help="the last round to run (>= 2)")
    ap.add_argument("--work", default="runs/cpu", help="the reproduction's work folder (per-task subfolders)")
    ap.add_argument("--out", default=None, help="default: runs/exp/TASK_dagger")
    ap.add_argument("--seed", type=int, default=0, help="training seed of the last round's residual")
    args = ap.parse_args()
    torch.set_num_threads(1)
    w = Path(args.work) / args.task
    out = Path(args.out or f"runs/exp/{args.task}_dagger")
    tag = residual_tag(REGIONS, 20)
    cfg = RoundConfig(task=args.task, policy=str(w / "base" / "last.pt"), out=str(out), rounds=args.rounds,
                      round1=(str(w / "ter" / tag / "last.pt"), str(w / "ter" / f"residual_{tag}.zarr")))
    summary = run_round(cfg)
    print(json.dumps({"rounds": summary["rounds"]}))
    if args.seed == 0:
        return
    last = round_dir(out, args.rounds)
    ckpt = train_or_resume("cpu", "residual", summary["residual_data"], last / f"residual_{tag}_seed{args.seed}",
                           progress=False, seed=args.seed, threads=1)
    ev = evaluate_policy(args.task, cfg.policy, ckpt, cfg.eval_episodes)
    (last / f"eval_seed{args.seed}.json").write_text(json.dumps(ev.to_json(), indent=1))
    print(json.dumps({"seed": args.seed, "rate": ev.rate, "ci95": list(ev.ci95)}))


if __name__ == "__main__":
    main()
