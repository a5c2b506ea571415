"""The full TER-DAgger residual with the human demonstration X_h starting at the approach pose or at its first
insertion step (the default since this experiment: ``terdagger.experiments.dagger.DEFAULT_HUMAN_FROM``).

From the approach pose X_h holds the simulated human's 0.3 s settle hold there (the hand still braking the
plug, ~7 N measured), and the base policy, re-run on those observations, keeps descending, so those samples are
labelled "up" (``scripts/human_region_labels.py``). This trains the same four-region residual as the
reproduction's TER-DAgger row (N = 20, the cpu profile's 40 x 2048 samples) from the same 50 corrections with
X_h starting at ``START``, and evaluates it on the same 50 seeds. With ``insert`` it is the reproduction's own
run (same store and run folder, so whichever finishes first is reused). Resumable: rerun it.

    python scripts/experiment_human_from.py two_pin approach > results/cpu/diagnostics/two_pin_human_from_approach.json
"""
import json
import sys
from pathlib import Path

from terdagger.experiments.dagger import HUMAN_FROM, build_residual_store, residual_tag, train_or_resume
from terdagger.experiments.evaluate import evaluate_policy
from terdagger.experiments.reproduce import FULL, _outcomes

if len(sys.argv) != 3 or sys.argv[2] not in HUMAN_FROM:
    sys.exit(f"usage: {sys.argv[0]} TASK {{{','.join(HUMAN_FROM)}}}")
task, start = sys.argv[1], sys.argv[2]
T = Path("runs/cpu") / task
tag = residual_tag(FULL, 20, start)  # n20_pre-transition-human-post[_from-approach]
store = build_residual_store(T / "ter" / "corrections.zarr", T / "ter" / f"residual_{tag}.zarr", 20, FULL,
                             human_from=start)
print(f"{len(store)} episodes, {store.num_steps} samples", file=sys.stderr, flush=True)
residual = train_or_resume("cpu", "residual", [str(store.path)], T / "ter" / tag, threads=1, progress=False)
r = evaluate_policy(task, T / "base" / "last.pt", residual, 50, workers=1).to_json()
print(json.dumps({"task": task, "variant": tag, "human_from": start, "rate": r["rate"], "ci95": r["ci95"],
                  "seeds": [r["seeds"][0], r["seeds"][-1]], "outcomes": _outcomes(r)}, indent=1))
