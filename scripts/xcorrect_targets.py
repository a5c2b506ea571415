"""Does X_correct's action target hold Finetune back? The paper's X_correct (pose) against one whose actions carry
the source's command lead (command), each fine-tuning the same base policy as the reproduction's Finetune does.

    python scripts/xcorrect_targets.py --work runs/cpu_libccd/cpu/two_pin --task two_pin \
        --out results/cpu/libccd/diagnostics/two_pin_xcorrect_targets.json

The scripted demonstrations the base learned from command poses ~1 mm ahead of the arm into the socket while
inserting (``scripts/trajectory_smoothness.py``: ``lead_mm``); X_correct's action is the next *measured* pose, so
a policy fine-tuned on it learns to command where the plug already is. ``action_target="command"``
(:func:`terdagger.experiments.dagger.build_corrected_store`) adds the source's lead back. Per target this script
builds the store (in ``--work``), fine-tunes the base (the profile's fine-tune epochs, seed 0, one thread) into
``--work/finetune_<target>`` and evaluates it on the reproduction's 50 trial seeds. Resumable: stores, training
and evaluations already done are reused (an evaluation's JSON sits beside its checkpoint).
"""
import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from terdagger.data import EpisodeStore
from terdagger.experiments.dagger import build_corrected_store, train_or_resume
from terdagger.experiments.evaluate import evaluate_policy
from terdagger.experiments.ledger import fingerprint


def lead_mm(store: EpisodeStore) -> float:
    """Mean over episodes of the median |a_t - x_{t+1}| [mm] in the insertion phase (phase 2)."""
    out = []
    for i in range(len(store)):
        ep = store.get_episode(i)
        a, x, ph = ep["action"][:-1, :3], ep["ee_pose"][1:, :3], ep["phase"][:-1]
        d = 1e3 * np.linalg.norm(a - x, axis=1)[ph == 2]
        if d.size:
            out.append(float(np.median(d)))
    return float(np.mean(out))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, required=True, help="a task's work folder (base/last.pt, ter/corrections.zarr)")
    p.add_argument("--task", required=True)
    p.add_argument("--targets", nargs="+", default=["pose", "command"], choices=["pose", "command"])
    p.add_argument("--profile", default="cpu")
    p.add_argument("--trials", type=int, default=50)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--epochs", type=int, default=None, help="fine-tune epochs (default: the profile's)")
    p.add_argument("--ledger", type=Path, default=None,
                   help="stages.json whose '<task>/xcorrect/data' fingerprint the pose store is checked against")
    p.add_argument("--out", type=Path, required=True, help="JSON with both targets' rates")
    args = p.parse_args()

    base, corr = args.work / "base" / "last.pt", args.work / "ter" / "corrections.zarr"
    for f in (base, corr):
        if not f.exists():
            sys.exit(f"{f} is missing: run the reproduction's base policy and corrections first")
    report = {"task": args.task, "base": str(base), "corrections": str(corr), "trials": args.trials, "targets": {}}
    for target in args.targets:
        store_path = args.work / f"xcorrect_{target}.zarr"
        t0 = time.perf_counter()
        store = build_corrected_store(corr, store_path, 20, action_target=target)  # appends what is missing
        row = {"store": str(store_path), "episodes": len(store), "insert_lead_mm": lead_mm(store),
               "fingerprint": fingerprint(store_path)}
        if args.ledger is not None and target == "pose":
            recorded = json.loads(args.ledger.read_text()).get(f"{args.task}/xcorrect/data", {}).get("files", {})
            row["same_as_reproduction"] = row["fingerprint"] in recorded.values()
        run_dir = args.work / f"finetune_{target}"
        ckpt = train_or_resume(args.profile, "base", [str(store_path)], run_dir, init=str(base), epochs=args.epochs,
                               threads=1, progress=False)
        row["train_s"] = time.perf_counter() - t0
        eval_path = run_dir / f"eval_{args.trials}.json"
        if eval_path.exists():
            ev = json.loads(eval_path.read_text())
        else:
            ev = evaluate_policy(args.task, ckpt, None, args.trials, workers=args.workers).to_json()
            eval_path.write_text(json.dumps(ev, indent=1))
        row.update(checkpoint=str(ckpt), successes=int(sum(ev["success"])), rate=ev["rate"], ci95=ev["ci95"],
                   seeds=[ev["seeds"][0], ev["seeds"][-1]],
                   terminations=dict(Counter(ev["terminations"])))
        report["targets"][target] = row
        print(json.dumps({target: row}), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
