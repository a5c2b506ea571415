"""A second TER-DAgger round on top of a ``terdagger reproduce`` work folder's round 1 (resumable).

    python scripts/dagger_round2.py TASK [--work runs/cpu] [--out runs/exp/TASK_dagger] [--seed S]

Round 2 as ``terdagger dagger --rounds 2`` runs it (``RoundConfig``, round 2 of ``run_round``): roll out base +
the reproduction's full round-1 residual with the same force threshold and simulated human (seeds from
210000) until 50 corrections, build their four-region samples, train a fresh residual on the samples of both
rounds, evaluate over 50 trials; it writes ``OUT/round_2/round_<tag>.json``. ``--seed S`` (S > 0) trains
the round-2 residual again with training seed S on the same samples and writes ``OUT/round_2/eval_seedS.json``.
"""
import argparse
import json
from pathlib import Path

import torch

from terdagger.experiments.dagger import RoundConfig, _one_round, residual_tag, train_or_resume
from terdagger.experiments.evaluate import evaluate_policy
from terdagger.editing import REGIONS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task")
    ap.add_argument("--work", default="runs/cpu", help="the reproduction's work folder (per-task subfolders)")
    ap.add_argument("--out", default=None, help="default: runs/exp/TASK_dagger")
    ap.add_argument("--seed", type=int, default=0, help="training seed of the round-2 residual")
    args = ap.parse_args()
    torch.set_num_threads(1)
    w = Path(args.work) / args.task
    out = Path(args.out or f"runs/exp/{args.task}_dagger")
    tag = residual_tag(REGIONS, 20)
    round1 = [str(w / "ter" / f"residual_{tag}.zarr")]
    if args.seed == 0:
        cfg = RoundConfig(task=args.task, policy=str(w / "base" / "last.pt"), out=str(out), rounds=2)
        summary = _one_round(cfg, 2, str(w / "ter" / tag / "last.pt"), round1)
        print(json.dumps({"success_rate": summary["success_rate"], "interventions": summary["interventions"]}))
        return
    r2 = out / "round_2"
    ckpt = train_or_resume("cpu", "residual", [*round1, str(r2 / f"residual_{tag}.zarr")],
                           r2 / f"residual_seed{args.seed}", progress=False, seed=args.seed, threads=1)
    ev = evaluate_policy(args.task, str(w / "base" / "last.pt"), ckpt, 50)
    (r2 / f"eval_seed{args.seed}.json").write_text(json.dumps(ev.to_json(), indent=1))
    print(json.dumps({"seed": args.seed, "rate": ev.rate, "ci95": list(ev.ci95)}))


if __name__ == "__main__":
    main()
